//! Benchmarks (figures, not tests): PPO update throughput at the thesis's sizes and at
//! Stable-Baselines3's default sizes, next to Stable-Baselines3 measured in the same run on the
//! same CPU and thread count, and against this libtorch's matmul peak on the same threads.

use std::time::Instant;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::buffer::RolloutBuffer;
use crate::config::PpoConfig;
use crate::ppo::Ppo;
use pnp_common::rng::LearnerRng;

/// What to measure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchOpts {
    /// Timed PPO updates (after one warm-up); the median is reported.
    pub repeats: usize,
    /// Observation and action sizes of the benchmark nets (the thesis layout: 8 and 5).
    pub obs_dim: usize,
    pub act_dim: usize,
    /// libtorch intra-op threads for both sides; `None` keeps libtorch's default.
    pub threads: Option<i32>,
    /// Also measure Stable-Baselines3 / imitation through `$PNP_PYTHON` (fails if missing).
    pub with_reference: bool,
    /// `cpu` or `cuda` (both sides).
    pub device: String,
    /// Hidden widths of policy and value nets (thesis: `[256, 256]`).
    pub hidden: Vec<i64>,
    /// PPO minibatch size (thesis: 256; Stable-Baselines3's default: 64).
    pub minibatch_size: usize,
    /// Also time the update at Stable-Baselines3's default sizes ([`BenchOpts::at_sb3_sizes`]),
    /// and with `with_reference` Stable-Baselines3 at those sizes.
    pub sb3_sizes: bool,
}

impl Default for BenchOpts {
    fn default() -> Self {
        Self {
            repeats: 5,
            obs_dim: 8,
            act_dim: 5,
            threads: None,
            with_reference: true,
            device: "cpu".into(),
            hidden: vec![256, 256],
            minibatch_size: 256,
            sb3_sizes: true,
        }
    }
}

impl BenchOpts {
    pub fn tch_device(&self) -> anyhow::Result<tch::Device> {
        let name: pnp_common::DeviceName = self.device.parse().map_err(|e| anyhow::anyhow!("bench device: {e}"))?;
        Ok(name.open()?)
    }

    /// The same options at Stable-Baselines3's default PPO sizes: `[64, 64]` nets, minibatch 64
    /// (2048 steps and 10 epochs as always).
    pub fn at_sb3_sizes(&self) -> Self {
        Self { hidden: vec![64, 64], minibatch_size: 64, ..self.clone() }
    }

    /// Applies `threads` and returns the thread count in effect.
    pub fn apply_threads(&self) -> i32 {
        if let Some(n) = self.threads {
            tch::set_num_threads(n);
        }
        tch::get_num_threads()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A full rollout of random data at the given sizes, advantages computed.
pub fn random_rollout(ppo: &Ppo, num_steps: usize, seed: u64) -> RolloutBuffer {
    let mut rng = LearnerRng::seed_from_u64(seed);
    let (od, ad) = (ppo.obs_dim(), ppo.act_dim());
    let mut buf = RolloutBuffer::new(num_steps, 1, od, ad);
    for _ in 0..num_steps {
        let obs = rng.normals(od);
        let act = rng.normals(ad);
        let r = rng.normals(2);
        buf.add(&obs, &act, &[r[0] - 3.0], &[r[1]], &[r[0]], &rng.normals(od), &[false], &[false]);
    }
    buf.last_obs = rng.normals(od);
    ppo.compute_advantages(&mut buf);
    buf
}

/// The PPO config a benchmark times: 2048 steps of one env, 10 epochs, `opts.hidden` tanh
/// nets, `opts.minibatch_size`.
pub fn bench_config(opts: &BenchOpts) -> anyhow::Result<PpoConfig> {
    let mut cfg = PpoConfig::thesis();
    anyhow::ensure!(opts.minibatch_size > 0 && 2048 % opts.minibatch_size == 0, "bench `minibatch_size` must divide 2048, got {}", opts.minibatch_size);
    cfg.num_minibatches = 2048 / opts.minibatch_size;
    cfg.net.pi_hidden = opts.hidden.clone();
    cfg.net.vf_hidden = opts.hidden.clone();
    Ok(cfg)
}

/// Seconds per PPO update (2048 steps, 10 epochs; the thesis's minibatch 256 and `[256, 256]`
/// tanh nets by default), median of `opts.repeats`.
pub fn time_ppo_update(opts: &BenchOpts) -> anyhow::Result<f64> {
    let cfg = bench_config(opts)?;
    let mut ppo = Ppo::new(cfg.clone(), opts.obs_dim, opts.act_dim, 0, 1, opts.tch_device()?)?;
    let mut times = Vec::new();
    for r in 0..=opts.repeats {
        let buf = random_rollout(&ppo, cfg.num_steps, r as u64);
        let t0 = Instant::now();
        ppo.update(&buf);
        if r > 0 {
            times.push(t0.elapsed().as_secs_f64());
        }
    }
    Ok(median(times))
}

/// Floating-point operations of the matrix products in one PPO update of `cfg` (all epochs, no
/// target-KL stop) for nets `obs_dim -> pi_hidden -> act_dim` and `obs_dim -> vf_hidden -> 1`.
///
/// Counted, per sample and per epoch (every sample is in one minibatch per epoch), for every
/// linear layer `in -> out` of both nets, at `2 * in * out` each (a multiply and an add per
/// weight, the `2 m n k` of a `[m x k] @ [k x n]` product per sample row):
/// - the forward product;
/// - the backward product for the weight gradient (`grad_out^T @ input`);
/// - the backward product for the input gradient (`grad_out @ W`), except at the first layer of
///   each net, whose input (the observation) needs no gradient and gets none from autograd.
///
/// So the backward counts 2x the forward for every layer but the first (1x there); counting
/// the first layer's input gradient too would add 2 * 2 * obs_dim * width per sample (1 % at
/// the thesis's sizes). Not counted: bias additions, activations, the Gaussian log-probability,
/// the losses, the gradient clip and Adam (element-wise work, about 1-2 % of these FLOPs at the
/// thesis's sizes), the minibatch gathering.
pub fn ppo_update_flops(cfg: &PpoConfig, obs_dim: usize, act_dim: usize) -> f64 {
    fn net(obs_dim: usize, hidden: &[i64], out: usize) -> f64 {
        let widths: Vec<f64> = std::iter::once(obs_dim as f64).chain(hidden.iter().map(|&h| h as f64)).chain(std::iter::once(out as f64)).collect();
        widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let products = if i == 0 { 2.0 } else { 3.0 };
                products * 2.0 * w[0] * w[1]
            })
            .sum()
    }
    let per_sample = net(obs_dim, &cfg.net.pi_hidden, act_dim) + net(obs_dim, &cfg.net.vf_hidden, 1);
    per_sample * (cfg.num_steps * cfg.num_envs * cfg.update_epochs) as f64
}

/// GFLOP/s of float32 `[m x k] @ [k x n]` products (`mm_out` into a preallocated result), best
/// of 5 trials of at least `min_secs` each. With `streams > 1` (CPU only), `streams` threads
/// each multiply their own matrices at once with libtorch's intra-op threads set to one (how
/// `PpoConfig::parallel_nets` runs the update), and the rate is their sum over the span from the
/// first thread's start to the last one's end; otherwise one stream at the current libtorch
/// thread count.
pub fn matmul_gflops(m: i64, k: i64, n: i64, streams: usize, device: tch::Device, min_secs: f64) -> f64 {
    use tch::{Kind, Tensor};
    let flop = 2.0 * (m * k * n) as f64;
    let sync = || {
        if let tch::Device::Cuda(i) = device {
            tch::Cuda::synchronize(i as i64);
        }
    };
    let operands = || {
        let a = Tensor::randn([m, k], (Kind::Float, device));
        let b = Tensor::randn([k, n], (Kind::Float, device));
        let c = Tensor::zeros([m, n], (Kind::Float, device));
        (a, b, c)
    };
    let run = |(a, b, c): &(Tensor, Tensor, Tensor), reps: usize| {
        for _ in 0..reps {
            let _ = a.mm_out(c, b);
        }
    };
    let multi = streams > 1 && device == tch::Device::Cpu;
    let threads_before = tch::get_num_threads();
    if multi {
        tch::set_num_threads(1);
    }
    // The repetitions of one trial, calibrated on one stream at the trials' thread count.
    let ops = operands();
    run(&ops, 3);
    sync();
    let mut reps = 1usize;
    loop {
        let t0 = Instant::now();
        run(&ops, reps);
        sync();
        let dt = t0.elapsed().as_secs_f64();
        if dt >= min_secs || reps >= 1 << 24 {
            break;
        }
        reps = (reps * 2).max((reps as f64 * min_secs / dt.max(1e-9) * 1.1) as usize);
    }
    let mut best: f64 = 0.0;
    if !multi {
        for _ in 0..5 {
            let t0 = Instant::now();
            run(&ops, reps);
            sync();
            best = best.max(flop * reps as f64 / t0.elapsed().as_secs_f64() / 1e9);
        }
        return best;
    }
    for trial in 0..6 {
        let barrier = std::sync::Barrier::new(streams);
        let spans: Vec<(Instant, Instant)> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..streams)
                .map(|_| {
                    let (barrier, operands, run) = (&barrier, &operands, &run);
                    s.spawn(move || {
                        let ops = operands();
                        run(&ops, 2);
                        barrier.wait();
                        let t0 = Instant::now();
                        run(&ops, reps);
                        (t0, Instant::now())
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().expect("matmul stream")).collect()
        });
        let first = spans.iter().map(|s| s.0).min().expect("streams");
        let last = spans.iter().map(|s| s.1).max().expect("streams");
        // The first trial warms the threads' libtorch state up.
        if trial > 0 {
            best = best.max(streams as f64 * flop * reps as f64 / (last - first).as_secs_f64() / 1e9);
        }
    }
    tch::set_num_threads(threads_before);
    best
}

/// The matmul products one PPO update of `opts` multiplies (minibatch `B`, hidden widths `h`):
/// `B x obs_dim x h[0]` (first layer, forward), `B x h[i] x h[i+1]` (hidden layers, forward and
/// input gradient), `h[i+1] x B x h[i]` (hidden layers, weight gradient), and a large square
/// 1024^3 product; each at `threads` (one stream) and, on CPU with 2 or more threads, as
/// `threads` one-thread streams at once. Returns `(peak GFLOP/s, every figure)`.
pub fn matmul_peak(opts: &BenchOpts, threads: i32) -> anyhow::Result<(f64, serde_json::Value)> {
    let device = opts.tch_device()?;
    let b = opts.minibatch_size as i64;
    let mut shapes: Vec<(&str, i64, i64, i64)> = vec![("first layer, forward", b, opts.obs_dim as i64, opts.hidden[0])];
    for w in opts.hidden.windows(2) {
        shapes.push(("hidden layer, forward and input gradient", b, w[0], w[1]));
        shapes.push(("hidden layer, weight gradient", w[1], b, w[0]));
    }
    shapes.push(("large square", 1024, 1024, 1024));
    shapes.dedup_by_key(|s| (s.1, s.2, s.3));
    let mut modes = vec![1usize];
    if device == tch::Device::Cpu && threads >= 2 {
        modes.push(threads as usize);
    }
    let mut peak: f64 = 0.0;
    let mut rows = Vec::new();
    for &(what, m, k, n) in &shapes {
        for &streams in &modes {
            let g = matmul_gflops(m, k, n, streams, device, 0.05);
            peak = peak.max(g);
            let threads_per_stream = if streams > 1 { 1 } else { threads };
            rows.push(json!({"m": m, "k": k, "n": n, "what": what, "streams": streams, "threads_per_stream": threads_per_stream, "gflops": g}));
        }
    }
    Ok((peak, json!(rows)))
}

/// Runs `scripts/parity/bench_reference.py` and returns its JSON: Stable-Baselines3 at `opts`'s
/// sizes (`ppo_update_seconds`) and, with `opts.sb3_sizes`, at its default sizes
/// (`ppo_update_seconds_sb3_sizes`), imitation's discriminator update with `airl`.
pub fn reference_figures(opts: &BenchOpts, threads: i32, ppo: bool, airl: bool) -> anyhow::Result<serde_json::Value> {
    crate::parity::require_python_modules(&["stable_baselines3", "gymnasium", "imitation"])?;
    let sb3 = opts.at_sb3_sizes();
    let args = json!({
        "obs_dim": opts.obs_dim, "act_dim": opts.act_dim, "threads": threads, "repeats": opts.repeats,
        "ppo": ppo, "airl": airl, "hidden": opts.hidden, "minibatch_size": opts.minibatch_size, "device": opts.device,
        "sb3_sizes": ppo && opts.sb3_sizes, "sb3_hidden": sb3.hidden, "sb3_minibatch_size": sb3.minibatch_size,
    });
    let out = crate::parity::run_script("bench_reference.py", &[&args.to_string()])?;
    let line = out.lines().last().context("bench_reference.py printed nothing")?;
    serde_json::from_str(line).with_context(|| format!("parsing bench_reference.py output `{line}`"))
}

/// Writes Stable-Baselines3's PPO figures from [`reference_figures`]'s `r` into `out` (a
/// [`bench_ppo`] result) with the ratios: `ppo_vs_sb3_update_ratio` (SB3 seconds per update /
/// ours, at `opts`'s sizes) and, where both sides timed them, `ppo_vs_sb3_update_ratio_sb3_sizes`
/// (the same at SB3's default sizes).
pub fn add_sb3_figures(out: &mut serde_json::Value, r: &serde_json::Value) -> anyhow::Result<()> {
    let samples = (2048 * 10) as f64;
    let sb3 = r["ppo_update_seconds"].as_f64().context("no ppo_update_seconds from SB3")?;
    let ours = out["ppo_update_seconds"].as_f64().context("no ppo_update_seconds of ours")?;
    out["sb3_ppo_update_seconds"] = json!(sb3);
    out["sb3_ppo_update_samples_per_s"] = json!(samples / sb3);
    out["ppo_vs_sb3_update_ratio"] = json!(sb3 / ours);
    if let (Some(sb3), Some(ours)) = (r["ppo_update_seconds_sb3_sizes"].as_f64(), out["ppo_update_seconds_sb3_sizes"].as_f64()) {
        out["sb3_ppo_update_seconds_sb3_sizes"] = json!(sb3);
        out["ppo_vs_sb3_update_ratio_sb3_sizes"] = json!(sb3 / ours);
    }
    out["reference_torch"] = r["torch_version"].clone();
    Ok(())
}

/// PPO update figures: seconds per update at `opts`'s sizes; this libtorch's matmul peak on the
/// same threads ([`matmul_peak`], best of a measurement just before and one just after the
/// update's) and the update's share of it (`ppo_update_gflop` from [`ppo_update_flops`] over
/// the update's seconds, over the peak); with `opts.sb3_sizes` the update at SB3's default
/// sizes; and with `with_reference` Stable-Baselines3 at both, measured in the same run with the
/// same thread count ([`add_sb3_figures`]).
pub fn bench_ppo(opts: &BenchOpts) -> anyhow::Result<serde_json::Value> {
    let threads = opts.apply_threads();
    let cfg = bench_config(opts)?;
    let (peak_before, matmuls_before) = matmul_peak(opts, threads)?;
    let secs = time_ppo_update(opts)?;
    let (peak_after, matmuls_after) = matmul_peak(opts, threads)?;
    let peak = peak_before.max(peak_after);
    let flops = ppo_update_flops(&cfg, opts.obs_dim, opts.act_dim);
    let samples = (cfg.num_steps * cfg.update_epochs) as f64;
    let mut out = json!({
        "ppo_update_seconds": secs,
        "ppo_update_samples_per_s": samples / secs,
        "ppo_config": format!("2048 steps x 1 env, minibatch {}, 10 epochs, {:?} tanh, Adam", opts.minibatch_size, opts.hidden),
        "matmul_peak_gflops": peak,
        "matmul_gflops_before": matmuls_before,
        "matmul_gflops_after": matmuls_after,
        "ppo_update_gflop": flops / 1e9,
        "ppo_update_gflops_achieved": flops / secs / 1e9,
        "ppo_update_share_of_peak": flops / secs / 1e9 / peak,
        "obs_dim": opts.obs_dim,
        "act_dim": opts.act_dim,
        "threads": threads,
        "device": opts.device,
    });
    if opts.sb3_sizes {
        let small = opts.at_sb3_sizes();
        let secs_small = time_ppo_update(&small)?;
        let flops_small = ppo_update_flops(&bench_config(&small)?, opts.obs_dim, opts.act_dim);
        out["ppo_config_sb3_sizes"] = json!(format!("2048 steps x 1 env, minibatch {}, 10 epochs, {:?} tanh, Adam", small.minibatch_size, small.hidden));
        out["ppo_update_seconds_sb3_sizes"] = json!(secs_small);
        out["ppo_update_gflop_sb3_sizes"] = json!(flops_small / 1e9);
        out["ppo_update_share_of_peak_sb3_sizes"] = json!(flops_small / secs_small / 1e9 / peak);
    }
    if opts.with_reference {
        let r = reference_figures(opts, threads, true, false)?;
        add_sb3_figures(&mut out, &r)?;
    }
    out["load_average_1min"] = json!(std::fs::read_to_string("/proc/loadavg").ok().and_then(|s| s.split_whitespace().next().map(String::from)));
    Ok(out)
}

/// Learning speed on Pendulum: wall-clock seconds until the episodes finished in one rollout
/// average at least `target` return (checked after each update), ours against
/// Stable-Baselines3 with the same hyperparameters ([`crate::tasks::pendulum::ppo_config`]) on
/// gymnasium's Pendulum-v1 with actions rescaled to [-1, 1], in one run (the reference only
/// with `with_reference`). `sb3_over_ours_time_ratio` is SB3's seconds over ours.
pub fn pendulum_speed(target: f64, max_steps: u64, threads: i32, seed: u64, with_reference: bool) -> anyhow::Result<serde_json::Value> {
    use crate::rollout::Collector;
    use crate::tasks::pendulum::{ppo_config, Pendulum};
    use crate::train::{env_reward, train};
    tch::set_num_threads(threads);
    let cfg = ppo_config();
    let mut ppo = Ppo::new(cfg.clone(), 3, 1, seed, max_steps, tch::Device::Cpu)?;
    let mut col = Collector::new(vec![Pendulum::default(); cfg.num_envs], seed + 1)?;
    let t0 = Instant::now();
    let mut reached = None;
    let mut last = f64::NAN;
    train(&mut ppo, &mut col, max_steps, env_reward, |p, row| {
        last = row.mean_episode_return;
        if row.mean_episode_return >= target {
            reached = Some((t0.elapsed().as_secs_f64(), p.counters.num_timesteps));
            return false;
        }
        true
    })?;
    let ours = serde_json::json!({
        "seconds_to_target": reached.map(|r| r.0), "steps_to_target": reached.map(|r| r.1),
        "last_rollout_mean_return": last, "total_seconds": t0.elapsed().as_secs_f64(),
    });
    let mut out = serde_json::json!({"target_return": target, "max_steps": max_steps, "threads": threads, "seed": seed, "ours": ours});
    if with_reference {
        crate::parity::require_python_modules(&["stable_baselines3", "gymnasium"])?;
        let args = serde_json::json!({"target": target, "max_steps": max_steps, "threads": threads, "seed": seed});
        let s = crate::parity::run_script("pendulum_sb3.py", &[&args.to_string()])?;
        out["sb3"] = serde_json::from_str(s.lines().last().unwrap_or("null"))?;
        if let (Some(o), Some(r)) = (out["ours"]["seconds_to_target"].as_f64(), out["sb3"]["seconds_to_target"].as_f64()) {
            out["sb3_over_ours_time_ratio"] = serde_json::json!(r / o);
        }
    }
    Ok(out)
}
