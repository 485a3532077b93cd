//! `pnp`: the one command-line front end. Each subcommand validates its arguments into a
//! config, runs, and prints either a readable table or (with `--json`) one JSON object.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use pnp_workcell::WorkcellConfig;
use pnp_workcell::eval::{EvalReport, Tally};
use pnp_common::dataset::DemoPhase;
use std::path::PathBuf;

mod onnx;
mod report;
mod roles;

#[derive(Parser)]
#[command(name = "pnp", version, about = "Learning robust pallet pick-and-place from demonstrations")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a whole pipeline on an embedded single-host cluster (discriminator, learner and
    /// actors as processes, iceoryx2 between them) and wait for its end.
    Train(roles::TrainArgs),
    /// The learner role: control API, run registry, PPO, coordination of the phases.
    Learner(roles::LearnerArgs),
    /// The discriminator role: the AIRL service.
    Discriminator(roles::DiscArgs),
    /// The rollout-actor role: steps workcells for the learner.
    Actor(roles::ActorArgs),
    /// Talk to a running cluster's control API.
    Ctl(roles::CtlArgs),
    /// Evaluate a policy: success rates with 95% intervals, episode length, safety violations.
    Eval {
        /// `expert` (the blind production expert), `expert-sensing` (the expert that reads the
        /// held pallet's offset), `expert-vision` (that, plus the stack camera's reading of the
        /// pick column's offset), `zero` (in residual mode, the base rule alone), or a saved
        /// policy file (`runs/<run>/bc/policy.pt`, ...): its
        /// mean action, deterministic, on the expert's seeds and randomisation.
        #[arg(long, default_value = "expert")]
        policy: String,
        /// The observation layout to feed a policy file (default: the one it was trained on); a
        /// file of another layout is refused, naming both.
        #[arg(long)]
        layout: Option<String>,
        /// `absolute`, `delta` or `residual`: what the policy's actions mean. Default: the mode
        /// recorded in the policy file; for an older file inside a run folder
        /// (`runs/<run>/<phase>/policy.pt`), the run spec's `action_mode`; otherwise the
        /// scenario's (absolute in the presets).
        #[arg(long)]
        action_mode: Option<String>,
        /// `smooth`, `worn`, `harsh`, or a path to a scenario .toml.
        #[arg(long, default_value = "smooth")]
        scenario: String,
        #[arg(long, default_value_t = 200, allow_negative_numbers = true)]
        episodes: i64,
        #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
        seed: i128,
        #[arg(long)]
        json: bool,
        /// Also write each episode's outcome to this file, one JSON object a line (`seed`,
        /// `picked`, `placed`, `seated`, `steps`): for comparing two policies seed by seed.
        #[arg(long)]
        episodes_out: Option<PathBuf>,
    },
    /// Record expert demonstrations (pick or place episodes of exactly the horizon).
    Demos {
        #[arg(long, value_enum)]
        phase: Phase,
        #[arg(long, default_value = "smooth")]
        scenario: String,
        #[arg(long, default_value_t = 100, allow_negative_numbers = true)]
        episodes: i64,
        #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
        seed: i128,
        /// The observation layout to record (`thesis`, `thesis+target`, `contact`, `sensing`,
        /// each optionally with `:scaled`); default: the scenario's.
        #[arg(long)]
        layout: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Behaviour cloning from demonstration files into a policy file (what the `bc` phase does,
    /// in one process): one policy for every dataset given.
    Bc {
        /// Demonstration files (`pnp demos` output), all of one layout.
        #[arg(long = "demos", required = true, num_args = 1..)]
        demos: Vec<PathBuf>,
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// DAgger rounds after the first fit (the clone drives, the expert labels), in the
        /// scenario the demonstrations were recorded in.
        #[arg(long, default_value_t = 0)]
        dagger_rounds: usize,
        #[arg(long, default_value_t = 20)]
        dagger_episodes: u64,
        #[arg(long, default_value_t = 10_000)]
        dagger_steps: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmarks (they print figures; tests never time things).
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Pictures of one episode: the cell from above and from the side with the flange's path, and
    /// the stage flag and errors over time (`--out DIR`); and its 3-D replay as glTF 2.0 binary
    /// (`--glb FILE`, docs/replays.md).
    Render {
        /// `expert`, or a saved policy file, `.pt` or `.onnx` (its mean action).
        #[arg(long, default_value = "expert")]
        policy: String,
        #[arg(long, default_value = "smooth")]
        scenario: String,
        #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
        seed: i128,
        /// `absolute` or `delta` (as for `pnp eval`, whose default it shares).
        #[arg(long)]
        action_mode: Option<String>,
        /// Folder for top.png, side.png, timeline.png and trace.csv.
        #[arg(long)]
        out: Option<PathBuf>,
        /// The 3-D replay: links, gripper, pallets, targets, one keyframe per step, gripper state,
        /// contact force and joint angles per step in its extras.
        #[arg(long)]
        glb: Option<PathBuf>,
    },
    /// Write a saved policy in a format other tools run.
    Export {
        #[command(subcommand)]
        what: ExportWhat,
    },
    /// A finished run as Markdown and pictures: the results table (thesis table 4.1's shape),
    /// why episodes failed, the learning curves, the learned rewards over the workspace and
    /// the policy's paths against the expert's; from the run's own files, nothing re-run.
    Report {
        /// The run's folder (`runs/<run-id>`).
        run: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum ExportWhat {
    /// The policy's deterministic action as an ONNX graph (opset 17): raw observations in, the
    /// action in [-1, 1] out, the observation scaling folded in; metadata with the layout's
    /// features and hash and the cell's action settings (docs/export.md).
    Onnx {
        /// A saved policy file (`runs/<run>/stage2/policy.pt`, ...).
        #[arg(long)]
        policy: PathBuf,
        /// The scenario whose action settings (workspace, residual bounds, filter) the metadata
        /// records: `smooth`, `worn`, `harsh`, or a scenario .toml.
        #[arg(long, default_value = "worn")]
        scenario: String,
        #[arg(long)]
        out: PathBuf,
        /// Also write a reference set to check another runtime against: observations from
        /// rollouts of the checkpoint in the scenario, with pnp's own action for each
        /// (safetensors: `obs`, `action`).
        #[arg(long)]
        samples: Option<PathBuf>,
        /// How many observations the reference set holds.
        #[arg(long, default_value_t = 10_000)]
        sample_steps: usize,
        /// The first episode's seed of the reference rollouts.
        #[arg(long, default_value_t = 0)]
        sample_seed: u64,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Environment and physics steps per second (one core; `worn`, random actions).
    Env {
        #[arg(long, default_value = "worn")]
        scenario: String,
        #[arg(long, default_value_t = 20_000, allow_negative_numbers = true)]
        steps: i64,
        /// Size of the vector of workcells.
        #[arg(long, default_value_t = 8, allow_negative_numbers = true)]
        k: i64,
        #[arg(long)]
        json: bool,
    },
    /// End-to-end training speed of the embedded cluster with 1 and 2 actors, sync and async,
    /// against one workcell's raw speed; learner busy fraction, policy lag.
    Cluster {
        /// PPO rounds of 2048 steps per workcell for each configuration.
        #[arg(long, default_value_t = 6)]
        rounds: u64,
        /// Actor processes, a configuration each (sync and async): `--actors 1,2,4`.
        #[arg(long, value_delimiter = ',', default_values_t = [1, 2])]
        actors: Vec<usize>,
        /// Workcells stepped by each actor.
        #[arg(long, default_value_t = 1)]
        workcells: usize,
        /// `iceoryx2`, `grpc`, or both: `--transport iceoryx2,grpc`.
        #[arg(long, value_delimiter = ',', default_value = "iceoryx2")]
        transport: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Training runs under a nemesis: the learner, the discriminator and the actor killed at
    /// random (seeded; SIGKILL and SIGTERM), each run checked for lost or double-counted work,
    /// memory and open files sampled (docs/cluster.md).
    Soak {
        #[arg(long, default_value_t = 10.0)]
        minutes: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Mean seconds between kills.
        #[arg(long, default_value_t = 20.0)]
        mean_gap: f64,
        /// Where the runs go (default: a temporary folder, removed afterwards).
        #[arg(long)]
        runs: Option<std::path::PathBuf>,
        /// Between the learner and the actor: iceoryx2 or grpc.
        #[arg(long, default_value = "iceoryx2")]
        transport: String,
        #[arg(long)]
        json: bool,
    },
    /// Many actors for minutes: chunk accounts (every chunk used or dropped with a reason),
    /// memory and open files of every process, and the control API's latency under the load
    /// (docs/cluster.md).
    Load {
        #[arg(long, default_value_t = 10.0)]
        minutes: f64,
        #[arg(long, default_value_t = 8)]
        actors: usize,
        /// Workcells per actor.
        #[arg(long, default_value_t = 4)]
        workcells: usize,
        /// Between the learner and the actors: iceoryx2 or grpc.
        #[arg(long, default_value = "iceoryx2")]
        transport: String,
        /// Where the run goes (default: a temporary folder, removed afterwards).
        #[arg(long)]
        runs: Option<std::path::PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Rollout-chunk throughput and latency over iceoryx2 and gRPC, and weight-broadcast latency.
    Transport {
        #[arg(long)]
        json: bool,
    },
    /// PPO update and AIRL discriminator throughput, with Stable-Baselines3 and imitation
    /// measured in the same run and the ratios.
    Learner {
        /// libtorch threads for both sides.
        #[arg(long, default_value_t = 2)]
        threads: i32,
        /// Skip the Python reference measurements.
        #[arg(long)]
        no_reference: bool,
        /// Where pnp's update runs: `cpu`, `cuda` or `cuda:N` (the references stay on CPU).
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum Phase {
    Pick,
    Place,
}

fn positive(name: &str, v: i64) -> Result<u64> {
    if v <= 0 {
        bail!("--{name} must be a positive number, got {v}");
    }
    Ok(v as u64)
}

/// A seed: any u64, so that a run's own evaluation seeds (`eval/report.json`) can be given back.
fn seed_arg(v: i128) -> Result<u64> {
    if v < 0 {
        bail!("--seed must not be negative, got {v}");
    }
    u64::try_from(v).map_err(|_| anyhow::anyhow!("--seed must be at most {}, got {v}", u64::MAX))
}

fn scenario(name: &str) -> Result<WorkcellConfig> {
    WorkcellConfig::scenario(name).with_context(|| format!("--scenario {name}"))
}

/// `pnp eval --policy FILE`: the saved actor-critic's mean action, on one libtorch thread.
fn evaluate_policy_file(path: &std::path::Path, layout: Option<&str>, mut cfg: WorkcellConfig, episodes: u64, seed: u64, progress: impl FnMut(u64, &Tally)) -> Result<EvalReport> {
    let (net, obs_layout) = load_policy_file(path, layout)?;
    cfg.task.obs_layout = obs_layout.name.clone();
    cfg.validate().context("the evaluation's workcell config")?;
    let d = obs_layout.dim() as i64;
    Ok(pnp_workcell::eval::evaluate_policy(cfg, &path.display().to_string(), episodes, seed, |obs| policy_mean(&net, obs, d), progress)?)
}

/// A saved actor-critic and the layout it is fed: `layout`, or the one it was trained on.
/// Inference runs on one libtorch thread (one observation at a time).
fn load_policy_file(path: &std::path::Path, layout: Option<&str>) -> Result<(pnp_common::nets::LoadedActorCritic, pnp_common::ObsLayout)> {
    let bytes = policy_net_bytes(path)?;
    let (header, _) = pnp_common::nets::checkpoint::decode_net(path, &bytes, pnp_common::nets::NET_ACTOR_CRITIC)?;
    let name = layout.unwrap_or(&header.layout_name).to_string();
    let obs_layout = pnp_workcell::task::obs::layout(&name).with_context(|| format!("--layout: unknown observation layout `{name}` (known: {:?}, each optionally with `:scaled`)", pnp_workcell::task::obs::LAYOUT_NAMES))?;
    let net = pnp_common::nets::load_actor_critic_bytes(path, &bytes, &obs_layout, tch::Device::Cpu)?;
    tch::set_num_threads(1);
    Ok((net, obs_layout))
}

/// The actor-critic net file of a policy: the file itself, or for a learner's PPO checkpoint
/// (`<run>/<phase>/ppo-000010.ckpt`, written every 10 updates) its policy and value nets, so that
/// any point of a run's training can be evaluated. The checkpoint is verified as at a resume.
fn policy_net_bytes(path: &std::path::Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading the policy {}", path.display()))?;
    let Ok((_, meta)) = pnp_common::nets::checkpoint::decode_tensors(path, &bytes) else { return Ok(bytes) };
    if meta.get("format").map(String::as_str) != Some("pnp-ppo-checkpoint") {
        return Ok(bytes);
    }
    let state: serde_json::Value = serde_json::from_str(meta.get("state").map_or("", String::as_str))
        .with_context(|| format!("{}: the PPO checkpoint's state does not parse", path.display()))?;
    let name = state["layout_name"].as_str().with_context(|| format!("{}: the PPO checkpoint names no layout", path.display()))?;
    let layout = pnp_workcell::task::obs::layout(name).with_context(|| format!("{}: unknown observation layout `{name}`", path.display()))?;
    let ppo = pnp_learner::Ppo::load_checkpoint_bytes(path, &bytes, &layout, tch::Device::Cpu)?;
    ppo.encode_nets(&layout)
}

fn policy_mean(net: &pnp_common::nets::LoadedActorCritic, obs: &[f32], d: i64) -> Vec<f32> {
    tch::no_grad(|| {
        let o = tch::Tensor::from_slice(obs).view([1, d]);
        Vec::<f32>::try_from(net.policy.mean(&o).flatten(0, -1)).expect("f32 action")
    })
}

/// The action mode a policy file was trained in, and where that was read: the file's own
/// header, or for an older file inside a run folder (`<run>/<phase>/policy.pt`) the run's
/// `spec.json` two levels up.
fn stored_action_mode(policy: &std::path::Path) -> Result<Option<(String, String)>> {
    let bytes = policy_net_bytes(policy)?;
    let (header, _) = pnp_common::nets::checkpoint::decode_net(policy, &bytes, pnp_common::nets::NET_ACTOR_CRITIC)?;
    if let Some(mode) = header.action_mode {
        return Ok(Some((mode, format!("the header of {}", policy.display()))));
    }
    let Some(spec_path) = policy.parent().and_then(|p| p.parent()).map(|r| r.join("spec.json")) else { return Ok(None) };
    if !spec_path.is_file() {
        return Ok(None);
    }
    let spec = pnp_common::runspec::RunSpec::from_path(&spec_path).with_context(|| format!("the run spec of {}", policy.display()))?;
    Ok(Some((spec.action_mode.as_str().to_string(), format!("the run spec next to {}", policy.display()))))
}

fn set_action_mode(cfg: &mut WorkcellConfig, mode: Option<&str>) -> Result<()> {
    let Some(mode) = mode else { return Ok(()) };
    let Some(m) = pnp_common::runspec::ActionModeName::parse(mode) else {
        let known: Vec<_> = pnp_common::runspec::ActionModeName::ALL.iter().map(|m| m.as_str()).collect();
        bail!("--action-mode must be one of {known:?}, got `{mode}`");
    };
    cfg.motion.action_mode = m.into();
    Ok(())
}

fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

fn print_eval_table(r: &EvalReport) {
    let pct = |x: f64| 100.0 * x;
    println!("policy {} · scenario {} · {} episodes · seed {}", r.policy, r.scenario, r.episodes, r.seed);
    println!("{:<10} {:>8} {:>18}", "metric", "rate", "95% interval");
    for (name, v, ci) in [("pick", r.pick, r.pick_ci), ("place", r.place, r.place_ci), ("seated", r.seated, r.seated_ci)] {
        println!("{:<10} {:>7.1}% {:>8.1}% - {:>5.1}%", name, pct(v), pct(ci[0]), pct(ci[1]));
    }
    println!("mean episode length: {:.1} steps", r.mean_steps);
    if let Some(s) = r.mean_steps_seated {
        println!("mean length when seated: {s:.1} steps");
    }
    println!("safety violations per episode: {:.3}", r.safety_violations_per_episode);
    println!("grip failures per episode: {:.3}", r.grip_failures_per_episode);
    if let Some(j) = r.mean_jerk_m_s3 {
        println!("mean flange jerk: {j:.2} m/s^3");
    }
    println!("{} env steps in {:.1} s ({:.0} steps/s)", r.env_steps, r.wall_s, r.env_steps as f64 / r.wall_s.max(1e-9));
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(a) => roles::train(a)?,
        Command::Learner(a) => roles::learner(a)?,
        Command::Discriminator(a) => roles::discriminator(a)?,
        Command::Actor(a) => roles::actor(a)?,
        Command::Ctl(a) => roles::ctl(a)?,
        Command::Eval { policy, layout, action_mode, scenario: s, episodes, seed, json, episodes_out } => {
            let episodes = positive("episodes", episodes)?;
            let seed = seed_arg(seed)?;
            let mut cfg = scenario(&s)?;
            set_action_mode(&mut cfg, action_mode.as_deref())?;
            let bar = progress_bar(episodes, &format!("eval {policy} {s}"));
            let mut outcomes = Vec::new();
            let mut progress = |done: u64, t: &Tally| {
                bar.set_position(done);
                outcomes.extend(t.outcomes.last().copied());
            };
            let report = match policy.as_str() {
                "expert" | "expert-sensing" | "expert-vision" => {
                    let expert = match policy.as_str() {
                        "expert" => pnp_workcell::expert::ExpertConfig::default(),
                        p => pnp_workcell::expert::ExpertConfig::sensing(p == "expert-vision"),
                    };
                    pnp_workcell::eval::evaluate_expert_with(cfg, expert, episodes, seed, &mut progress)?
                }
                // The zero action: in residual mode, the base expert alone (the residual's
                // starting point).
                "zero" => pnp_workcell::eval::evaluate_policy(cfg, "zero", episodes, seed, |_| vec![0.0; pnp_workcell::task::ACT_DIM], &mut progress)?,
                file if onnx::is_onnx(std::path::Path::new(file)) => {
                    let mut p = onnx::OnnxPolicy::load(std::path::Path::new(file))?;
                    if let Some(l) = &layout
                        && *l != p.layout
                    {
                        bail!("--layout {l}: {file} takes `{}` (an ONNX policy is fed the layout it was exported for)", p.layout);
                    }
                    if action_mode.is_none() {
                        eprintln!("eval: action mode `{}` from the metadata of {file}", p.action_mode);
                        set_action_mode(&mut cfg, Some(&p.action_mode))?;
                    }
                    cfg.task.obs_layout = p.layout.clone();
                    cfg.validate().context("the evaluation's workcell config")?;
                    let mut failed = None;
                    let report = pnp_workcell::eval::evaluate_policy(
                        cfg,
                        file,
                        episodes,
                        seed,
                        |obs| {
                            p.act(obs).unwrap_or_else(|e| {
                                failed.get_or_insert(e);
                                vec![0.0; pnp_workcell::task::ACT_DIM]
                            })
                        },
                        &mut progress,
                    )?;
                    if let Some(e) = failed {
                        return Err(e.context(format!("running {file}")));
                    }
                    report
                }
                file => {
                    let path = std::path::Path::new(file);
                    if action_mode.is_none()
                        && let Some((mode, from)) = stored_action_mode(path)?
                    {
                        eprintln!("eval: action mode `{mode}` from {from}");
                        set_action_mode(&mut cfg, Some(&mode))?;
                    }
                    evaluate_policy_file(path, layout.as_deref(), cfg, episodes, seed, &mut progress)?
                }
            };
            bar.finish_and_clear();
            if let Some(out) = episodes_out {
                let mut lines = String::new();
                for (i, o) in outcomes.iter().enumerate() {
                    let mut v = serde_json::to_value(o)?;
                    v["seed"] = pnp_common::env::episode_seed(seed, i as u64).into();
                    lines.push_str(&serde_json::to_string(&v)?);
                    lines.push('\n');
                }
                pnp_common::atomic_file::write_atomic(&out, lines.as_bytes()).with_context(|| format!("--episodes-out {}", out.display()))?;
            }
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                print_eval_table(&report);
            }
        }
        Command::Export { what: ExportWhat::Onnx { policy, scenario: s, out, samples, sample_steps, sample_seed, json } } => {
            let cell = scenario(&s)?;
            let done = onnx::export(&policy, &cell, &out)?;
            if let Some(path) = samples {
                let bytes = onnx::record_samples(&policy, &cell, positive("sample-steps", sample_steps as i64)? as usize, sample_seed)?;
                pnp_common::atomic_file::write_atomic(&path, &bytes).with_context(|| format!("--samples {}", path.display()))?;
                eprintln!("wrote {} observations with pnp's actions to {}", sample_steps, path.display());
            }
            if json {
                println!("{}", serde_json::to_string(&done)?);
            } else {
                println!(
                    "wrote {} ({} bytes): {} raw `{}` features in (trained on `{}`), hidden {:?}, action mode {}",
                    done.out, done.bytes, done.obs_dim, done.input_layout, done.trained_layout, done.hidden, done.action_mode
                );
            }
        }
        Command::Demos { phase, scenario: s, episodes, seed, layout, out } => {
            let episodes = positive("episodes", episodes)?;
            let seed = seed_arg(seed)?;
            let mut cfg = scenario(&s)?;
            if let Some(l) = layout {
                cfg.task.obs_layout = l;
                cfg.validate().context("--layout")?;
            }
            let phase = match phase {
                Phase::Pick => DemoPhase::Pick,
                Phase::Place => DemoPhase::Place,
            };
            let bar = progress_bar(episodes, &format!("demos {} {s}", phase.as_str()));
            let noise = pnp_workcell::demos::DemoNoise::default();
            let data = pnp_workcell::demos::record(cfg, phase, episodes, seed, &noise, |d| bar.set_position(d))?;
            bar.finish_and_clear();
            data.write(&out)?;
            let n = data.len();
            let succeeded = (0..n)
                .filter(|&i| {
                    let o = data.outcome(i);
                    match phase {
                        DemoPhase::Pick => o.picked,
                        DemoPhase::Place => o.placed,
                    }
                })
                .count();
            println!(
                "wrote {} ({n} {} episodes of {} steps, layout {} {}, {succeeded} successful)",
                out.display(),
                phase.as_str(),
                data.horizon(),
                data.meta().layout.name,
                data.meta().layout.hash()
            );
        }
        Command::Bc { demos, steps, dagger_rounds, dagger_episodes, dagger_steps, seed, out } => {
            let mut data = pnp_learner::bc::BcData::default();
            let mut first: Option<pnp_common::dataset::DemoMeta> = None;
            for f in &demos {
                let ds = pnp_common::dataset::DemoDataset::read(f, first.as_ref().map(|m| &m.layout))?;
                first.get_or_insert_with(|| ds.meta().clone());
                data.add(&ds);
            }
            let meta = first.expect("at least one dataset");
            let layout = meta.layout.clone();
            let env: WorkcellConfig = serde_json::from_value(meta.scenario_config.clone()).context("the demonstrations' workcell config")?;
            let spec = pnp_common::runspec::small_run_spec();
            let mut ppo = pnp_learner::Ppo::new(pnp_learner::spec::ppo_config(&spec), layout.dim(), pnp_workcell::task::ACT_DIM, seed, 0, tch::Device::Cpu)?;
            let bc = pnp_common::runspec::Bc { gradient_steps: steps, dagger_rounds, dagger_episodes, dagger_gradient_steps: dagger_steps, ..Default::default() };
            let t0 = std::time::Instant::now();
            let report = pnp_cluster::bc::clone_with_dagger(&mut ppo, data, &bc, &env, seed, |r| eprintln!("bc: fit {r} done after {:.0} s", t0.elapsed().as_secs_f64()))?;
            ppo.save_nets(&out, &layout)?;
            println!("{}", serde_json::to_string(&serde_json::json!({ "out": out, "layout": layout.name, "wall_s": t0.elapsed().as_secs_f64(), "report": report }))?);
        }
        Command::Bench { what: BenchWhat::Env { scenario: s, steps, k, json } } => {
            let steps = positive("steps", steps)?;
            let k = positive("k", k)? as usize;
            let r = pnp_workcell::bench::bench_env(&s, steps, k)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("scenario {} · {} env steps", r.scenario, r.env_steps);
                println!("one workcell: {:.0} env steps/s, {:.0} physics steps/s, {:.1} us per env step", r.env_steps_per_sec, r.physics_steps_per_sec, r.us_per_env_step);
                println!("reset: {:.0} us; mean awake pallets: {:.2}", r.us_per_reset, r.mean_awake_pallets);
                for c in &r.states {
                    println!("  {:<8} {:5.1}% of steps, {:6.1} us each", c.state, c.share_of_steps * 100.0, c.us_per_env_step);
                }
                println!("contact steps by pallets awake: awake, steps, us each, share of the contact time");
                for a in &r.contact_by_awake {
                    println!("  {:>2} {:6} {:7.0} {:5.1}%", a.awake_pallets, a.steps, a.us_per_env_step, a.share_of_contact_time * 100.0);
                }
                println!("solved per contact step: pairs, manifolds, solver contacts");
                for c in &r.contact_pairs {
                    println!("  {:<14} {:6.2} {:7.2} {:7.2}", c.kinds, c.pairs, c.manifolds, c.solver_contacts);
                }
                println!("idle floor (arm still, nothing awake): {:.0} env steps/s", r.idle_env_steps_per_sec);
                println!("expert episodes: {:.0} env steps/s", r.expert_env_steps_per_sec);
                println!("vector of {}: {:.0} env steps/s, {:.0} physics steps/s", r.vec_k, r.vec_env_steps_per_sec, r.vec_physics_steps_per_sec);
            }
        }
        Command::Bench { what: BenchWhat::Cluster { rounds, actors, workcells, transport, json } } => {
            if let Some(t) = transport.iter().find(|t| !matches!(t.as_str(), "iceoryx2" | "grpc")) {
                bail!("--transport must be iceoryx2 or grpc, got `{t}`");
            }
            if actors.is_empty() || actors.contains(&0) || workcells == 0 {
                bail!("--actors and --workcells must be at least 1");
            }
            let opts = pnp_cluster::bench::BenchClusterOpts { rounds: rounds.max(1), actors, workcells, transports: transport };
            let v = pnp_cluster::bench::bench_cluster(&opts)?;
            println!("{}", if json { serde_json::to_string(&v)? } else { serde_json::to_string_pretty(&v)? });
        }
        Command::Bench { what: BenchWhat::Soak { minutes, seed, mean_gap, runs, transport, json } } => {
            if !matches!(transport.as_str(), "iceoryx2" | "grpc") {
                bail!("--transport must be iceoryx2 or grpc, got `{transport}`");
            }
            if !(minutes > 0.0 && minutes.is_finite()) {
                bail!("--minutes must be a positive number, got {minutes}");
            }
            if !(mean_gap >= 1.0 && mean_gap.is_finite()) {
                bail!("--mean-gap must be at least 1 (seconds), got {mean_gap}");
            }
            let tmp = tempfile::tempdir()?;
            let runs_dir = runs.unwrap_or_else(|| tmp.path().join("runs"));
            let opts = pnp_cluster::soak::SoakOptions { minutes, seed, runs_dir, mean_gap_s: mean_gap, exe: std::env::current_exe()?, transport };
            let r = pnp_cluster::soak::soak(&opts)?;
            println!("{}", if json { serde_json::to_string(&r)? } else { serde_json::to_string_pretty(&r)? });
            if !r.completed || r.lost > 0 || r.double_counted > 0 {
                bail!("the soak found problems: {}", r.problems.join("; "));
            }
        }
        Command::Bench { what: BenchWhat::Load { minutes, actors, workcells, transport, runs, json } } => {
            if !matches!(transport.as_str(), "iceoryx2" | "grpc") {
                bail!("--transport must be iceoryx2 or grpc, got `{transport}`");
            }
            if !(minutes > 0.0 && minutes.is_finite()) {
                bail!("--minutes must be a positive number, got {minutes}");
            }
            if !(1..=16).contains(&actors) || !(1..=64).contains(&workcells) {
                bail!("--actors must be 1 to 16 and --workcells 1 to 64, got {actors} and {workcells}");
            }
            let tmp = tempfile::tempdir()?;
            let runs_dir = runs.unwrap_or_else(|| tmp.path().join("runs"));
            let opts = pnp_cluster::load::LoadOptions { exe: std::env::current_exe()?, minutes, actors, workcells, transport, runs_dir };
            let r = pnp_cluster::load::load(&opts)?;
            println!("{}", if json { serde_json::to_string(&r)? } else { serde_json::to_string_pretty(&r)? });
            if r.unaccounted != 0 {
                bail!("{} chunks were received and neither used nor counted as dropped", r.unaccounted);
            }
        }
        Command::Bench { what: BenchWhat::Transport { json } } => {
            let v = pnp_transport::bench_transport(&Default::default())?;
            println!("{}", if json { serde_json::to_string(&v)? } else { serde_json::to_string_pretty(&v)? });
        }
        Command::Bench { what: BenchWhat::Learner { threads, no_reference, device, json } } => {
            let opts = pnp_learner::bench::BenchOpts { threads: Some(threads), with_reference: !no_reference, device, ..Default::default() };
            let v = pnp_cluster::bench_learner::bench_learner(&opts)?;
            if json {
                println!("{}", serde_json::to_string(&v)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&v)?);
            }
        }
        Command::Report { run, out } => {
            for f in report::write_report(&run, &out)? {
                println!("wrote {}", f.display());
            }
        }
        Command::Render { policy, scenario: s, seed, action_mode, out, glb } => {
            if out.is_none() && glb.is_none() {
                bail!("nothing to write: give --out DIR (the pictures) and/or --glb FILE (the 3-D replay)");
            }
            let seed = seed_arg(seed)?;
            let mut cfg = scenario(&s)?;
            set_action_mode(&mut cfg, action_mode.as_deref())?;
            let (trace, info) = if policy == "expert" {
                pnp_workcell::trace::trace_expert_episode(cfg, seed)?
            } else if onnx::is_onnx(std::path::Path::new(&policy)) {
                let mut p = onnx::OnnxPolicy::load(std::path::Path::new(&policy))?;
                if action_mode.is_none() {
                    set_action_mode(&mut cfg, Some(&p.action_mode))?;
                }
                cfg.task.obs_layout = p.layout.clone();
                let mut failed = None;
                let traced = pnp_workcell::trace::trace_episode(cfg, seed, &policy, |_, obs, _| {
                    p.act(obs).unwrap_or_else(|e| {
                        failed.get_or_insert(e);
                        vec![0.0; pnp_workcell::task::ACT_DIM]
                    })
                })?;
                if let Some(e) = failed {
                    return Err(e.context(format!("running {policy}")));
                }
                traced
            } else {
                let path = std::path::Path::new(&policy);
                if action_mode.is_none()
                    && let Some((mode, _)) = stored_action_mode(path)?
                {
                    set_action_mode(&mut cfg, Some(&mode))?;
                }
                let (net, layout) = load_policy_file(path, None)?;
                cfg.task.obs_layout = layout.name.clone();
                let d = layout.dim() as i64;
                pnp_workcell::trace::trace_episode(cfg, seed, &policy, |_, obs, _| policy_mean(&net, obs, d))?
            };
            let mut files = match &out {
                Some(dir) => pnp_workcell::render::render_episode(&trace, dir)?,
                None => Vec::new(),
            };
            if let Some(f) = glb {
                pnp_workcell::glb::write_glb(&trace, &f)?;
                files.push(f);
            }
            for f in &files {
                println!("{}", f.display());
            }
            println!(
                "pallet {}: picked {} placed {} seated {} in {} steps",
                info.active,
                info.picked,
                info.placed,
                info.seated.map_or("-".to_string(), |s| s.to_string()),
                info.episode_steps
            );
        }
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    // The roles choose their log format; the tools log only what RUST_LOG asks for.
    if !matches!(cli.command, Command::Train(_) | Command::Learner(_) | Command::Discriminator(_) | Command::Actor(_)) {
        tracing_subscriber::fmt().with_writer(std::io::stderr).with_env_filter(tracing_subscriber::EnvFilter::from_default_env()).init();
    }
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
