//! `pnp bench transport`: throughput and one-way latency of rollout chunks, and weight-broadcast
//! latency, over iceoryx2 and over gRPC, with the real chunk layout. The sender validates and
//! encodes every chunk, the receiver checks and decodes every byte (checksum, finite values,
//! copy into columns): what the actor and the learner pay.
//!
//! Both ends run as threads of this process (the shared memory and the loopback socket are real;
//! the clock is shared, which one-way latency needs). On a 2-core machine each end gets a core.

use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde_json::json;

use pnp_proto::{LayoutHash, NetKind, RolloutChunk};

use crate::grpc::GrpcTransport;
use crate::shm::ShmTransport;
use crate::{ActorEnd, LearnerEnd, StreamSpec, Transport};

/// Options of [`bench_transport`].
#[derive(Debug, Clone)]
pub struct BenchTransportOpts {
    /// Steps per chunk (2048 steps of obs 11, act 5: 252 KiB).
    pub t_steps: usize,
    pub obs_dim: u16,
    pub act_dim: u16,
    /// Chunks timed for throughput (after `warmup_chunks`).
    pub throughput_chunks: usize,
    pub warmup_chunks: usize,
    /// Chunks sent one at a time (each after the previous arrived) for latency.
    pub latency_samples: usize,
    /// Weight broadcasts timed.
    pub weight_samples: usize,
    /// Hidden layers of the policy and value nets whose weights are broadcast.
    pub hidden: Vec<usize>,
}

impl Default for BenchTransportOpts {
    fn default() -> Self {
        Self { t_steps: 2048, obs_dim: 11, act_dim: 5, throughput_chunks: 2000, warmup_chunks: 100, latency_samples: 500, weight_samples: 200, hidden: vec![256, 256] }
    }
}

/// f32 parameters of an MLP with these layer widths (weights and biases).
fn mlp_params(widths: &[usize]) -> usize {
    widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}

/// Bytes of a policy weight blob's payload for the Gaussian policy (mean MLP and a state-free
/// log-std) plus the value MLP: the f32 tensors and about 1 KiB of safetensors header and
/// metadata, as `pnp_common::nets::encode_net` writes them.
pub fn policy_payload_bytes(obs_dim: usize, act_dim: usize, hidden: &[usize]) -> usize {
    let mut pi = vec![obs_dim];
    pi.extend_from_slice(hidden);
    pi.push(act_dim);
    let mut v = vec![obs_dim];
    v.extend_from_slice(hidden);
    v.push(1);
    4 * (mlp_params(&pi) + act_dim + mlp_params(&v)) + 1024
}

fn percentile(sorted_us: &[f64], p: f64) -> f64 {
    if sorted_us.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted_us.len() - 1) as f64 * p).round() as usize;
    sorted_us[i]
}

fn summary(mut us: Vec<f64>) -> serde_json::Value {
    us.sort_by(|a, b| a.partial_cmp(b).unwrap());
    json!({ "p50_us": percentile(&us, 0.5), "p99_us": percentile(&us, 0.99), "min_us": percentile(&us, 0.0), "samples": us.len() })
}

fn run<T: Transport>(mut t: T, opts: &BenchTransportOpts) -> anyhow::Result<serde_json::Value> {
    let name = t.name();
    let spec = StreamSpec::new(LayoutHash(0x00c0_ffee_0000_0011), opts.obs_dim, opts.act_dim);
    let mut learner = t.bind_learner().with_context(|| format!("{name}: learner end"))?;
    let actor = t.connect_actor(0).with_context(|| format!("{name}: actor end"))?;
    let epoch = Instant::now();
    let chunk_len = RolloutChunk::synthetic(Default::default(), opts.t_steps, opts.obs_dim, opts.act_dim, 0).encoded_len();
    let timeout = Duration::from_secs(30);

    // Throughput: the actor sends as fast as backpressure lets it.
    let (go_tx, go_rx) = mpsc::channel::<u64>();
    let (lat_tx, lat_rx) = mpsc::channel::<()>();
    let total = opts.warmup_chunks + opts.throughput_chunks;
    let (t_steps, od, ad, lat_n) = (opts.t_steps, opts.obs_dim, opts.act_dim, opts.latency_samples);
    let send_ns = Arc::new((0..lat_n).map(|_| std::sync::atomic::AtomicU64::new(0)).collect::<Vec<_>>());
    let send_ns2 = Arc::clone(&send_ns);
    let sender = std::thread::spawn(move || -> anyhow::Result<(Box<dyn ActorEnd>, f64)> {
        let mut actor: Box<dyn ActorEnd> = Box::new(actor);
        let meta = pnp_proto::ChunkMeta { layout_hash: spec.layout_hash, policy_version: 1, ..Default::default() };
        let mut chunks: Vec<RolloutChunk> = (0..4).map(|k| RolloutChunk::synthetic(meta, t_steps, od, ad, k)).collect();
        let mut busy = Duration::ZERO;
        for i in 0..total {
            let c = &mut chunks[i % 4];
            c.meta.sequence = i as u64;
            let t0 = Instant::now();
            actor.publish_chunk(c)?;
            busy += t0.elapsed();
        }
        let sender_us = busy.as_secs_f64() * 1e6 / total as f64;
        // Latency: one chunk in flight at a time.
        go_rx.recv()?;
        for i in 0..lat_n {
            let c = &mut chunks[i % 4];
            c.meta.sequence = i as u64;
            send_ns2[i].store(epoch.elapsed().as_nanos() as u64, std::sync::atomic::Ordering::Release);
            actor.publish_chunk(c)?;
            lat_rx.recv()?;
        }
        Ok((actor, sender_us))
    });

    let mut checksum = 0f64;
    for _ in 0..opts.warmup_chunks {
        let c = learner.recv_chunk(timeout)?.context("warm-up chunk did not arrive")?;
        checksum += c.rewards[0] as f64;
    }
    let start = Instant::now();
    let mut recv_busy = Duration::ZERO;
    for _ in 0..opts.throughput_chunks {
        let t0 = Instant::now();
        let c = learner.recv_chunk(timeout)?.context("chunk did not arrive")?;
        recv_busy += t0.elapsed();
        checksum += c.rewards[c.rewards.len() - 1] as f64 + c.obs[c.obs.len() - 1] as f64;
    }
    let secs = start.elapsed().as_secs_f64();
    let receiver_us = recv_busy.as_secs_f64() * 1e6 / opts.throughput_chunks as f64;
    let chunks_per_s = opts.throughput_chunks as f64 / secs;

    go_tx.send(0)?;
    let mut lat_us = Vec::with_capacity(lat_n);
    for _ in 0..lat_n {
        let c = learner.recv_chunk(timeout)?.context("latency chunk did not arrive")?;
        let now = epoch.elapsed().as_nanos() as u64;
        let sent = send_ns[c.meta.sequence as usize].load(std::sync::atomic::Ordering::Acquire);
        lat_us.push((now.saturating_sub(sent)) as f64 / 1e3);
        checksum += c.log_probs[0] as f64;
        lat_tx.send(())?;
    }
    let (mut actor, sender_us) = sender.join().map_err(|_| anyhow::anyhow!("sender thread panicked"))??;

    // Weight broadcast: the learner publishes, the actor waits on its end.
    let payload_len = policy_payload_bytes(opts.obs_dim as usize, opts.act_dim as usize, &opts.hidden);
    let payload: Vec<u8> = (0..payload_len).map(|i| (i * 31 % 251) as u8).collect();
    let (wgo_tx, wgo_rx) = mpsc::channel::<u64>();
    let (wdone_tx, wdone_rx) = mpsc::channel::<(u64, u64)>();
    let w_n = opts.weight_samples;
    let receiver = std::thread::spawn(move || -> anyhow::Result<()> {
        for _ in 0..w_n {
            let want = wgo_rx.recv()?;
            let w = actor.wait_weights(want - 1, Duration::from_secs(30))?.context("weights did not arrive")?;
            let now = epoch.elapsed().as_nanos() as u64;
            anyhow::ensure!(w.payload().len() == payload_len, "weight payload of {} bytes, sent {payload_len}", w.payload().len());
            wdone_tx.send((w.version, now))?;
        }
        Ok(())
    });
    let mut w_us = Vec::with_capacity(w_n);
    for v in 1..=w_n as u64 {
        let blob = pnp_proto::weights::encode(NetKind::Policy, spec.layout_hash, v, &payload)?;
        wgo_tx.send(v)?;
        let t0 = epoch.elapsed().as_nanos() as u64;
        learner.publish_weights(&blob)?;
        let (got, t1) = wdone_rx.recv()?;
        anyhow::ensure!(got == v, "weights v{got} arrived, v{v} sent");
        w_us.push(t1.saturating_sub(t0) as f64 / 1e3);
    }
    receiver.join().map_err(|_| anyhow::anyhow!("weights thread panicked"))??;
    let stats = learner.stats();
    anyhow::ensure!(stats.chunks_refused == 0, "{name}: {} chunks refused", stats.chunks_refused);
    std::hint::black_box(checksum);

    Ok(json!({
        "transport": name,
        "chunk_bytes": chunk_len,
        "chunks_per_s": chunks_per_s,
        "mb_per_s": chunks_per_s * chunk_len as f64 / 1e6,
        "env_steps_per_s": chunks_per_s * opts.t_steps as f64,
        // Time inside publish_chunk (encode + send, including backpressure waits) and inside
        // recv_chunk (waiting + decode), per chunk, during the throughput phase.
        "sender_us_per_chunk": sender_us,
        "receiver_us_per_chunk": receiver_us,
        "latency": summary(lat_us),
        "weights": { "blob_bytes": payload_len + pnp_proto::WEIGHT_HEADER_LEN, "latency": summary(w_us) },
    }))
}

/// What bounds a transport on this machine, measured with no transport at all, in one thread:
/// the sender's validated encode and the receiver's checked decode of the same chunks (the work
/// every transport pays), and memory bandwidth (`memcpy` of one chunk, cache-resident, and of a
/// 64 MiB buffer, from DRAM).
fn bounds(opts: &BenchTransportOpts, spec: &StreamSpec) -> anyhow::Result<serde_json::Value> {
    let meta = pnp_proto::ChunkMeta { layout_hash: spec.layout_hash, policy_version: 1, ..Default::default() };
    let chunks: Vec<RolloutChunk> = (0..4).map(|k| RolloutChunk::synthetic(meta, opts.t_steps, opts.obs_dim, opts.act_dim, k)).collect();
    let len = chunks[0].encoded_len();
    let expect = spec.chunk_expect();
    let n = opts.throughput_chunks.max(4);
    let mut bufs = vec![vec![0u8; len]; 4];
    let t0 = Instant::now();
    for i in 0..n {
        chunks[i % 4].encode_into(&mut bufs[i % 4])?;
    }
    let encode_us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
    let mut into = RolloutChunk::zeros(meta, opts.t_steps, opts.obs_dim, opts.act_dim);
    let t0 = Instant::now();
    for i in 0..n {
        into.decode_from(&bufs[i % 4], &expect)?;
        std::hint::black_box(&into);
    }
    let decode_us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
    let copy_gb_s = |bytes: usize, reps: usize| {
        let src = vec![1u8; bytes];
        let mut dst = vec![0u8; bytes];
        dst.copy_from_slice(&src);
        let t0 = Instant::now();
        for _ in 0..reps {
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&mut dst);
        }
        (bytes * reps) as f64 / t0.elapsed().as_secs_f64() / 1e9
    };
    let chunk_copy = copy_gb_s(len, n);
    let dram_copy = copy_gb_s(64 << 20, 8);
    Ok(json!({
        "encode_us_per_chunk": encode_us,
        "decode_us_per_chunk": decode_us,
        // Each end on a core of its own: the slower end's work per chunk; both on one core: the sum.
        "codec_bound_chunks_per_s_two_cores": 1e6 / encode_us.max(decode_us),
        "codec_bound_chunks_per_s_one_core": 1e6 / (encode_us + decode_us),
        "memcpy_gb_per_s_chunk_in_cache": chunk_copy,
        "memcpy_gb_per_s_dram": dram_copy,
        "memcpy_us_per_chunk_dram": len as f64 / (dram_copy * 1e3),
    }))
}

/// Runs the benchmark over iceoryx2 and gRPC (loopback) and returns
/// `{ "shm": {...}, "grpc": {...}, "shm_vs_grpc_throughput_ratio", "grpc_vs_shm_latency_ratio", ... }`.
pub fn bench_transport(opts: &BenchTransportOpts) -> anyhow::Result<serde_json::Value> {
    let spec = StreamSpec::new(LayoutHash(0x00c0_ffee_0000_0011), opts.obs_dim, opts.act_dim);
    let ns = format!("bench-{}-{}", std::process::id(), std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH)?.as_nanos());
    let mut shm_t = ShmTransport::new(ns, spec);
    shm_t.limits.queue_chunks = std::env::var("PNP_BENCH_SHM_QUEUE").ok().and_then(|v| v.parse().ok()).unwrap_or(4);
    shm_t.limits.chunk_bytes_hint = RolloutChunk::synthetic(Default::default(), opts.t_steps, opts.obs_dim, opts.act_dim, 0).encoded_len();
    let shm = run(shm_t, opts)?;
    let retries = crate::shm::UNDELIVERED_RETRIES.load(std::sync::atomic::Ordering::Relaxed);
    let grpc = run(GrpcTransport::new("127.0.0.1:0".parse()?, spec), opts)?;
    let f = |v: &serde_json::Value, path: &[&str]| path.iter().fold(v, |v, k| &v[*k]).as_f64().unwrap_or(f64::NAN);
    let bound = bounds(opts, &spec)?;
    let two_cores = f(&bound, &["codec_bound_chunks_per_s_two_cores"]);
    Ok(json!({
        "t_steps": opts.t_steps,
        "obs_dim": opts.obs_dim,
        "act_dim": opts.act_dim,
        "policy_hidden": opts.hidden,
        "shm": shm,
        "shm_undelivered_retries": retries,
        "grpc": grpc,
        "shm_vs_grpc_throughput_ratio": f(&shm, &["chunks_per_s"]) / f(&grpc, &["chunks_per_s"]),
        "grpc_vs_shm_latency_p50_ratio": f(&grpc, &["latency", "p50_us"]) / f(&shm, &["latency", "p50_us"]),
        "grpc_vs_shm_weights_latency_p50_ratio": f(&grpc, &["weights", "latency", "p50_us"]) / f(&shm, &["weights", "latency", "p50_us"]),
        "bound": bound,
        // How close each transport comes to the codec's limit, and the most any transport could
        // reach over this gRPC run: a ratio of 4 is out of reach where this is below 4.
        "shm_share_of_codec_bound": f(&shm, &["chunks_per_s"]) / two_cores,
        "grpc_share_of_codec_bound": f(&grpc, &["chunks_per_s"]) / two_cores,
        "codec_bound_vs_grpc_ratio": two_cores / f(&grpc, &["chunks_per_s"]),
        "load_average_1min": std::fs::read_to_string("/proc/loadavg").ok().and_then(|l| l.split_whitespace().next()?.parse::<f64>().ok()),
    }))
}
