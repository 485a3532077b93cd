//! `pnp bench soak`: training runs under a nemesis. Run after run of a small pipeline goes
//! through `pnp train` (its embedded cluster as processes, supervised), while a seeded schedule
//! kills the learner, the discriminator and the actor at random (`SIGKILL` or `SIGTERM`) during
//! the PPO phases. When each run ends it is checked: it completed; each PPO phase counted
//! exactly the updates and steps of an uninterrupted run; every artifact verifies; the registry
//! and the manifest hold the same artifacts, each once. Memory and open files of every process
//! are sampled as it goes.
//!
//! Recovery of a kill is the time until the run's progress passes the point it had reached; the
//! steps redone are those a learner resumed from its checkpoint collects again.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use pnp_common::runspec::{Phase, RunSpec};
use crate::registry::{PhaseStatus, RunStatus, RunStore};
use rand::{Rng, SeedableRng};

use crate::embedded::{MAX_RESTARTS, RESTART_WINDOW};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp};
use serde::Serialize;

/// The pipeline each soak run trains: every phase of the main job, at a size where a run takes
/// two to three minutes on 2 cores, so that each run sees several kills.
pub const SOAK_SPEC: &str = r#"
name = "soak"
phases = ["demos", "bc", "airl-pick", "airl-place", "stage2", "eval"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "delta"
[demos]
pick_episodes = 2
place_episodes = 2
[bc]
gradient_steps = 200
[airl]
demo_batch_size = 64
learn_offset = true
total_timesteps_pick = 12288
total_timesteps_place = 12288
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 2
[stage2]
total_timesteps = 12288
airl_share = 0.1
[eval]
episodes = 3
"#;

pub struct SoakOptions {
    pub minutes: f64,
    pub seed: u64,
    pub runs_dir: PathBuf,
    /// Mean seconds between kills (exponential gaps, at least 3 s).
    pub mean_gap_s: f64,
    /// The `pnp` binary that trains.
    pub exe: PathBuf,
    /// Between the learner and the actor: `iceoryx2` or `grpc` (`pnp train --transport`).
    pub transport: String,
}

/// A PPO phase with no progress for this long has stalled: the run is stopped and counted as
/// not completed, with the kill before it named.
const STALL: Duration = Duration::from_secs(120);

/// What `pnp bench soak --json` prints.
#[derive(Debug, Default, Serialize)]
pub struct SoakReport {
    pub minutes: f64,
    pub seed: u64,
    pub transport: String,
    pub wall_s: f64,
    /// Training runs started, and how many of them completed.
    pub runs: u64,
    pub runs_completed: u64,
    /// Every run completed.
    pub completed: bool,
    pub kills: u64,
    pub kills_by_role: BTreeMap<String, u64>,
    pub kills_by_signal: BTreeMap<String, u64>,
    /// Restarts `pnp train`'s supervision reported.
    pub restarts: u64,
    /// Runs whose progress stopped for [`STALL`] (stopped and counted as not completed).
    pub stalls: u64,
    /// Kills skipped because every role had been killed as often as `pnp train` restarts one.
    pub kills_withheld: u64,
    /// From the actors' logs: assignments an actor ended because the newest weights never
    /// arrived (it registered again), and namespaces where it gave iceoryx2 up for gRPC.
    pub weights_missing: u64,
    pub shm_given_up: u64,
    /// Artifacts missing, damaged, or in only one of the registry and the manifest; phases
    /// short of their updates.
    pub lost: u64,
    /// Updates counted beyond an uninterrupted run's, and artifacts recorded twice.
    pub double_counted: u64,
    /// Env steps collected again after a learner resumed from its checkpoint.
    pub steps_redone: u64,
    /// Seconds from each kill until the run's progress passed where it was.
    pub recovery_s: Vec<f64>,
    pub recovery_s_mean: f64,
    pub recovery_s_max: f64,
    /// For scale: the mean time between two updates with no kill between them (recovery is
    /// measured to two updates past the kill, so about twice this is no delay at all).
    pub update_interval_s_mean: f64,
    #[serde(skip)]
    pub update_intervals_s: Vec<f64>,
    /// Resident memory and open files, the most any incarnation of each process had, and how
    /// much one grew from its first sample after warm-up to its last, with what grew.
    #[serde(flatten)]
    pub usage: Usage,
    /// What went wrong, in words (empty when all held).
    pub problems: Vec<String>,
}

/// One process as sampled: which role, memory and open files at the first sample after
/// warm-up and the last one.
struct Incarnation {
    role: String,
    first: Option<Sample>,
    last: Sample,
    seen_since: Instant,
}

/// A process's resident memory (kB), split as the kernel counts it, and its open files by what
/// each one is (`socket`, `pipe`, `anon_inode:...`, or the path).
#[derive(Clone, Default)]
struct Sample {
    rss_kb: u64,
    anon_kb: u64,
    file_kb: u64,
    shmem_kb: u64,
    files: BTreeMap<String, i64>,
}

impl Sample {
    fn open_files(&self) -> u64 {
        self.files.values().sum::<i64>() as u64
    }
}

/// An fd's target with the inode number of sockets, pipes and the like left out, so that two
/// samples count kinds, not instances.
fn file_kind(target: &str) -> String {
    match target.split_once(":[") {
        Some((kind, _)) => kind.to_string(),
        None => target.to_string(),
    }
}

/// Progress of the run as `pnp train` prints it: `  <phase>: <steps> steps, update <u>, ...`.
fn progress_line(line: &str) -> Option<(String, u64)> {
    let (phase, rest) = line.trim_start().split_once(": ")?;
    let steps = rest.split_once(" steps, update ")?.0.parse().ok()?;
    matches!(phase, "airl-pick" | "airl-place" | "stage2").then(|| (phase.to_string(), steps))
}

/// The processes of the cluster under `parent` (`pnp train`): pid and role.
pub(crate) fn roles_of(parent: u32) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else { return out };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        // The command name is in parentheses and may hold spaces: fields start after the last ')'.
        let ppid = stat.rsplit_once(')').and_then(|(_, f)| f.split_whitespace().nth(1)).and_then(|p| p.parse::<u32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let Ok(cmdline) = std::fs::read(format!("/proc/{pid}/cmdline")) else { continue };
        let args: Vec<String> = cmdline.split(|b| *b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        let role = match args.get(1).map(String::as_str) {
            Some("actor") => format!("actor {}", args.iter().position(|a| a == "--name").and_then(|i| args.get(i + 1)).map_or("", String::as_str)),
            Some(r @ ("learner" | "discriminator")) => r.to_string(),
            _ => continue,
        };
        out.push((pid, role));
    }
    out.sort();
    out
}

/// `learner`, `discriminator` or `actor` (whatever the actor's name).
fn role_kind(role: &str) -> &str {
    if role.starts_with("actor") { "actor" } else { role }
}

/// Resident memory and open files of a process.
fn usage(pid: u32) -> Option<Sample> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb = |key: &str| -> Option<u64> {
        status.lines().find_map(|l| l.strip_prefix(key))?.trim().trim_end_matches("kB").trim().parse().ok()
    };
    let mut files = BTreeMap::new();
    for fd in std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.flatten() {
        // An fd closed between the listing and the readlink is simply not counted.
        if let Ok(target) = std::fs::read_link(fd.path()) {
            *files.entry(file_kind(&target.to_string_lossy())).or_insert(0) += 1;
        }
    }
    Some(Sample { rss_kb: kb("VmRSS:")?, anon_kb: kb("RssAnon:")?, file_kb: kb("RssFile:")?, shmem_kb: kb("RssShmem:")?, files })
}

/// Samples are taken from this long after a process starts (libtorch and the cell loaded).
const WARM_UP: Duration = Duration::from_secs(20);

#[derive(Default)]
pub(crate) struct Sampler {
    procs: BTreeMap<u32, Incarnation>,
}

/// Per role (learner, discriminator, actor): the most resident memory (MB) and open files any
/// process had, and the most one grew from its first sample after [`WARM_UP`] to its last.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Usage {
    pub rss_mb_max: BTreeMap<String, f64>,
    pub rss_growth_mb_max: BTreeMap<String, f64>,
    /// The growth of the process that grew most, split into private memory (`anon`: heap and
    /// stacks), mapped files (`file`: libraries) and shared memory (`shmem`: iceoryx2's pools,
    /// whose pages become resident as they are first used).
    pub rss_growth_mb_by_kind: BTreeMap<String, BTreeMap<String, f64>>,
    pub open_files_max: BTreeMap<String, u64>,
    pub open_files_growth_max: BTreeMap<String, i64>,
    /// For the process whose open files grew most: what it held at its last sample and not at
    /// its first (positive), or the other way round (negative), by kind of file.
    pub open_files_changed: BTreeMap<String, BTreeMap<String, i64>>,
}

impl Sampler {
    pub(crate) fn sample(&mut self, pid: u32, role: &str) {
        let Some(u) = usage(pid) else { return };
        let p = self.procs.entry(pid).or_insert_with(|| Incarnation { role: role.to_string(), first: None, last: u.clone(), seen_since: Instant::now() });
        if p.first.is_none() && p.seen_since.elapsed() >= WARM_UP {
            p.first = Some(u.clone());
        }
        p.last = u;
    }

    fn report(&self, r: &mut SoakReport) {
        r.usage = self.usage();
    }

    pub(crate) fn usage(&self) -> Usage {
        let mb = |kb: u64| kb as f64 / 1024.0;
        let mut r = Usage::default();
        for p in self.procs.values() {
            let role = role_kind(&p.role).to_string();
            let rss = r.rss_mb_max.entry(role.clone()).or_default();
            *rss = rss.max(mb(p.last.rss_kb));
            let fds = r.open_files_max.entry(role.clone()).or_default();
            *fds = (*fds).max(p.last.open_files());
            let Some(first) = &p.first else { continue };
            let growth = mb(p.last.rss_kb) - mb(first.rss_kb);
            let g = r.rss_growth_mb_max.entry(role.clone()).or_insert(f64::MIN);
            if growth > *g {
                *g = growth;
                let by_kind = [("anon", p.last.anon_kb, first.anon_kb), ("file", p.last.file_kb, first.file_kb), ("shmem", p.last.shmem_kb, first.shmem_kb)];
                r.rss_growth_mb_by_kind.insert(role.clone(), by_kind.iter().map(|(k, last, first)| (k.to_string(), mb(*last) - mb(*first))).collect());
            }
            let files_growth = p.last.open_files() as i64 - first.open_files() as i64;
            let f = r.open_files_growth_max.entry(role.clone()).or_insert(i64::MIN);
            if files_growth > *f {
                *f = files_growth;
                let mut changed = BTreeMap::new();
                for kind in p.last.files.keys().chain(first.files.keys()) {
                    let d = p.last.files.get(kind).copied().unwrap_or(0) - first.files.get(kind).copied().unwrap_or(0);
                    if d != 0 {
                        changed.insert(kind.clone(), d);
                    }
                }
                r.open_files_changed.insert(role, changed);
            }
        }
        r
    }
}

/// A kill waiting for the run to pass where it was.
struct Pending {
    at: Instant,
    phase: String,
    /// The run's steps in `phase` at the kill, and the steps of its last update.
    steps: u64,
    step: u64,
    learner: bool,
    redone_counted: bool,
}

/// Runs the soak and checks it; an error only where the soak itself could not run.
pub fn soak(opts: &SoakOptions) -> anyhow::Result<SoakReport> {
    std::fs::create_dir_all(&opts.runs_dir).with_context(|| format!("creating {}", opts.runs_dir.display()))?;
    let spec_path = opts.runs_dir.join("soak.toml");
    std::fs::write(&spec_path, SOAK_SPEC)?;
    let spec = RunSpec::from_toml_str(SOAK_SPEC, "the soak spec").map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let gaps = Exp::new(1.0 / opts.mean_gap_s.max(1.0)).context("--mean-gap")?;
    let t0 = Instant::now();
    let deadline = t0 + Duration::from_secs_f64(opts.minutes * 60.0);
    let mut report = SoakReport { minutes: opts.minutes, seed: opts.seed, transport: opts.transport.clone(), ..Default::default() };
    let mut sampler = Sampler::default();
    while Instant::now() < deadline {
        report.runs += 1;
        let ok = soak_run(opts, &spec_path, &mut rng, &gaps, deadline, &mut report, &mut sampler)?;
        let run_id = latest_run(&opts.runs_dir)?;
        count_weight_misses(&opts.runs_dir.join("cluster-logs"), &mut report);
        let checked = check_run(&opts.runs_dir, &run_id, &spec, &mut report);
        if ok && checked {
            report.runs_completed += 1;
        } else if !ok {
            report.problems.push(format!("run {run_id} did not complete"));
        }
    }
    sampler.report(&mut report);
    report.completed = report.runs_completed == report.runs;
    report.wall_s = t0.elapsed().as_secs_f64();
    let n = report.recovery_s.len().max(1) as f64;
    report.recovery_s_mean = report.recovery_s.iter().sum::<f64>() / n;
    report.recovery_s_max = report.recovery_s.iter().cloned().fold(0.0, f64::max);
    report.update_interval_s_mean = report.update_intervals_s.iter().sum::<f64>() / report.update_intervals_s.len().max(1) as f64;
    Ok(report)
}

/// One `pnp train` under the nemesis until it exits; kills stop at the deadline, and the run is
/// then left to finish. Says whether it exited successfully.
fn soak_run(
    opts: &SoakOptions,
    spec_path: &Path,
    rng: &mut ChaCha8Rng,
    gaps: &Exp<f64>,
    deadline: Instant,
    report: &mut SoakReport,
    sampler: &mut Sampler,
) -> anyhow::Result<bool> {
    let log = std::fs::OpenOptions::new().create(true).append(true).open(opts.runs_dir.join("soak-train.log"))?;
    let mut child: Child = Command::new(&opts.exe)
        .arg("train")
        .arg(spec_path)
        .arg("--runs")
        .arg(&opts.runs_dir)
        .arg("--new")
        .arg("--transport")
        .arg(&opts.transport)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(log.try_clone()?)
        .process_group(0)
        .spawn()
        .context("starting pnp train")?;
    let train_pid = child.id();
    let (tx, rx) = mpsc::channel::<(Instant, String)>();
    let out = child.stdout.take().expect("piped");
    let mut echo = log;
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            use std::io::Write;
            let _ = writeln!(echo, "{line}");
            if tx.send((Instant::now(), line)).is_err() {
                break;
            }
        }
    });
    let mut next_kill = Instant::now() + next_gap(rng, gaps);
    let mut watch = Watch::default();
    let mut killed: BTreeMap<String, Vec<Instant>> = BTreeMap::new();
    let mut next_sample = Instant::now();
    // A run left to finish after the deadline gets this long.
    let finish_by = deadline.max(Instant::now()) + Duration::from_secs(15 * 60);
    loop {
        if let Some(status) = child.try_wait()? {
            // Progress printed just before the exit still counts.
            while let Ok((t, line)) = rx.try_recv() {
                watch.observe(&line, t, report);
            }
            if let Some(p) = watch.pending.take() {
                report.problems.push(format!("a kill in {} {:.0} s before the run ended was never recovered from", p.phase, p.at.elapsed().as_secs_f64()));
            }
            report.update_intervals_s.append(&mut watch.intervals);
            return Ok(status.success());
        }
        if Instant::now() > finish_by {
            let _ = Command::new("kill").arg("-TERM").arg(train_pid.to_string()).status();
            report.problems.push("a run did not finish within 15 minutes of the soak's end".into());
            let _ = child.wait();
            return Ok(false);
        }
        while let Ok((t, line)) = rx.recv_timeout(Duration::from_millis(100)) {
            watch.observe(&line, t, report);
        }
        if let Some(stalled) = watch.stalled() {
            report.stalls += 1;
            report.problems.push(stalled);
            // Stop the job in order, then for good.
            let _ = Command::new("kill").arg("-TERM").arg(train_pid.to_string()).status();
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(90) && child.try_wait()?.is_none() {
                std::thread::sleep(Duration::from_millis(200));
            }
            if child.try_wait()?.is_none() {
                let _ = Command::new("kill").arg("-KILL").arg(format!("-{train_pid}")).status();
                let _ = child.wait();
            }
            return Ok(false);
        }
        let roles = roles_of(train_pid);
        if Instant::now() >= next_sample {
            for (pid, role) in &roles {
                sampler.sample(*pid, role);
            }
            next_sample = Instant::now() + Duration::from_secs(2);
        }
        // Kill only in a PPO phase that is making progress, one kill at a time, before the
        // deadline.
        // A role is killed at most as often as `pnp train` restarts one (MAX_RESTARTS within
        // RESTART_WINDOW): past that the job gives up by design, which is not what a soak tests.
        let within_budget: Vec<(u32, String)> = roles
            .iter()
            .filter(|(_, r)| killed.get(role_kind(r)).is_none_or(|ts: &Vec<Instant>| ts.iter().filter(|t| t.elapsed() < RESTART_WINDOW).count() < MAX_RESTARTS))
            .cloned()
            .collect();
        if Instant::now() >= next_kill && Instant::now() < deadline && watch.pending.is_none() && watch.in_ppo() && within_budget.is_empty() && !roles.is_empty() {
            report.kills_withheld += 1;
            next_kill = Instant::now() + next_gap(rng, gaps);
        }
        if Instant::now() >= next_kill && Instant::now() < deadline && watch.pending.is_none() && watch.in_ppo() && !within_budget.is_empty() {
            let (pid, role) = within_budget[rng.random_range(0..within_budget.len())].clone();
            let (sig, name) = if rng.random_bool(0.5) { (libc::SIGKILL, "SIGKILL") } else { (libc::SIGTERM, "SIGTERM") };
            // SAFETY: kill(2) on a pid this process just read as its grandchild.
            if unsafe { libc::kill(pid as i32, sig) } == 0 {
                let (_, phase, steps, step) = watch.last.clone().expect("in a PPO phase");
                tracing::info!(role = %role, signal = name, phase = %phase, steps, "soak: killed");
                watch.last_kill = Some(format!("{name} of the {} in {phase} at {steps} steps", role_kind(&role)));
                report.kills += 1;
                killed.entry(role_kind(&role).to_string()).or_default().push(Instant::now());
                *report.kills_by_role.entry(role_kind(&role).into()).or_default() += 1;
                *report.kills_by_signal.entry(name.into()).or_default() += 1;
                watch.pending = Some(Pending { at: Instant::now(), phase, steps, step, learner: role == "learner", redone_counted: false });
            }
            next_kill = Instant::now() + next_gap(rng, gaps);
        }
    }
}

/// Adds the weight misses the actors' logs of the run just ended record (`pnp train` starts each
/// run's role logs afresh and appends a restarted role's to them).
fn count_weight_misses(logs: &Path, report: &mut SoakReport) {
    let Ok(dir) = std::fs::read_dir(logs) else { return };
    for entry in dir.flatten() {
        if !entry.file_name().to_string_lossy().starts_with("actor") {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(entry.path()) else { continue };
        report.weights_missing += text.matches(crate::actor::WEIGHTS_MISSING_WARNING).count() as u64;
        report.shm_given_up += text.matches(crate::actor::SHM_GIVEN_UP_WARNING).count() as u64;
    }
}

fn next_gap(rng: &mut ChaCha8Rng, gaps: &Exp<f64>) -> Duration {
    Duration::from_secs_f64(gaps.sample(rng).max(3.0))
}

/// What the soak knows of the run from `pnp train`'s output.
#[derive(Default)]
struct Watch {
    /// The newest progress line: when, phase, steps, and the steps of that update.
    last: Option<(Instant, String, u64, u64)>,
    /// The phase the run is in (its status lines), and since when.
    phase: String,
    phase_since: Option<Instant>,
    pending: Option<Pending>,
    /// Seconds between successive updates of one phase with no kill in between.
    intervals: Vec<f64>,
    /// The newest kill, in words.
    last_kill: Option<String>,
}

impl Watch {
    /// In a PPO phase that is making progress: where a kill is made.
    fn in_ppo(&self) -> bool {
        is_ppo(&self.phase) && self.last.as_ref().is_some_and(|(t, p, ..)| *p == self.phase && t.elapsed() < Duration::from_secs(10))
    }

    /// A PPO phase whose progress stopped for [`STALL`], or that has shown none for as long
    /// since it began, in words.
    fn stalled(&self) -> Option<String> {
        if !is_ppo(&self.phase) {
            return None;
        }
        let kill = self.last_kill.as_deref().unwrap_or("none");
        match self.last.as_ref() {
            Some((t, phase, steps, _)) if *phase == self.phase => (t.elapsed() > STALL)
                .then(|| format!("stalled: no progress in {phase} past {steps} steps for {} s (the newest kill: {kill})", STALL.as_secs())),
            _ => self.phase_since.filter(|t| t.elapsed() > STALL).map(|_| format!("stalled: {} made no progress in its first {} s (the newest kill: {kill})", self.phase, STALL.as_secs())),
        }
    }

    /// Reads one line: progress (which settles a pending kill), a phase change or a restart.
    fn observe(&mut self, line: &str, t: Instant, report: &mut SoakReport) {
        if line.contains("restarted it (") {
            report.restarts += 1;
            return;
        }
        let Some((phase, steps)) = progress_line(line) else {
            if let Some(now_in) = line.split_once(" running phase=").map(|(_, ph)| ph.trim().to_string()) {
                // On to a phase without progress lines (eval): past the kill too.
                if let Some(p) = self.pending.as_ref().filter(|p| now_in != "-" && now_in != p.phase && !is_ppo(&now_in)) {
                    report.recovery_s.push((t - p.at).as_secs_f64());
                    self.pending = None;
                }
                if now_in != self.phase {
                    self.phase_since = Some(t);
                }
                self.phase = now_in;
            }
            return;
        };
        let step = match &self.last {
            Some((t0, p, s, _)) if *p == phase && steps > *s => {
                if self.pending.is_none() {
                    self.intervals.push((t - *t0).as_secs_f64());
                }
                steps - *s
            }
            Some((_, p, _, d)) if *p == phase => *d,
            _ => 0,
        };
        if let Some(p) = self.pending.as_mut() {
            // A learner resumed from its checkpoint: its first update shows where it went on from.
            if p.learner && !p.redone_counted && phase == p.phase {
                report.steps_redone += p.steps.saturating_sub(steps.saturating_sub(p.step));
                p.redone_counted = true;
            }
            // Recovered: two updates past the kill (the update in flight at the kill may finish
            // just after it), or on in the next phase.
            if phase != p.phase || steps >= p.steps + 2 * p.step.max(1) {
                report.recovery_s.push((t - p.at).as_secs_f64());
                self.pending = None;
            }
        }
        self.phase = phase.clone();
        self.last = Some((t, phase, steps, step));
    }
}

fn is_ppo(phase: &str) -> bool {
    matches!(phase, "airl-pick" | "airl-place" | "stage2")
}

/// The newest run in the registry.
fn latest_run(runs_dir: &Path) -> anyhow::Result<String> {
    let store = RunStore::open(runs_dir)?;
    store.registry.list_runs()?.into_iter().max_by_key(|r| r.seq).map(|r| r.id).context("the soak's run was never created")
}

/// The end-of-run checks; counts what was lost or double-counted, and says whether the run
/// completed with everything in place.
fn check_run(runs_dir: &Path, run_id: &str, spec: &RunSpec, report: &mut SoakReport) -> bool {
    let problems_before = report.problems.len();
    let store = match RunStore::open(runs_dir) {
        Ok(s) => s,
        Err(e) => {
            report.problems.push(format!("run {run_id}: the registry does not open: {e}"));
            return false;
        }
    };
    match store.registry.run(run_id) {
        Ok(r) if r.status == RunStatus::Completed => {}
        Ok(r) => report.problems.push(format!("run {run_id} ended {} ({})", r.status, r.error.unwrap_or_default())),
        Err(e) => report.problems.push(format!("run {run_id}: {e}")),
    }
    // Each PPO phase: the updates and steps of an uninterrupted run, no more, no fewer.
    let per_update = spec.ppo.n_steps as u64 * (spec.cluster.actors * spec.cluster.workcells_per_actor) as u64;
    for rec in store.registry.phases(run_id).unwrap_or_default() {
        if rec.status != PhaseStatus::Completed {
            report.problems.push(format!("run {run_id}: phase {} is {}", rec.phase.as_str(), rec.status));
            continue;
        }
        let Some(total) = ppo_total(spec, rec.phase) else { continue };
        let want = total.div_ceil(per_update);
        let got = rec.metrics.as_ref().and_then(|m| m.get("updates")).and_then(|v| v.as_u64()).unwrap_or(0);
        let steps = rec.metrics.as_ref().and_then(|m| m.get("env_steps")).and_then(|v| v.as_u64()).unwrap_or(0);
        if got > want || steps > want * per_update {
            report.double_counted += got.saturating_sub(want).max(1);
            report.problems.push(format!("run {run_id}: phase {} counted {got} updates and {steps} steps; an uninterrupted run counts {want} and {}", rec.phase.as_str(), want * per_update));
        } else if got < want {
            report.lost += want - got;
            report.problems.push(format!("run {run_id}: phase {} has {got} of its {want} updates", rec.phase.as_str()));
        }
    }
    // Every artifact verifies, and the registry and the manifest hold the same ones, once each.
    match store.artifacts.verify(run_id) {
        Ok(entries) => {
            let manifest: BTreeMap<String, String> = entries.into_iter().map(|e| (e.name, e.sha256)).collect();
            let rows = store.registry.artifacts(run_id).unwrap_or_default();
            let mut recorded: BTreeMap<String, String> = BTreeMap::new();
            for row in rows {
                if recorded.insert(row.entry.name.clone(), row.entry.sha256.clone()).is_some() {
                    report.double_counted += 1;
                    report.problems.push(format!("run {run_id}: artifact {} recorded twice", row.entry.name));
                }
            }
            for (name, sha) in &manifest {
                if recorded.get(name) != Some(sha) {
                    report.lost += 1;
                    report.problems.push(format!("run {run_id}: artifact {name} is in the manifest but not (or not so) in the registry"));
                }
            }
            for name in recorded.keys().filter(|n| !manifest.contains_key(*n)) {
                report.lost += 1;
                report.problems.push(format!("run {run_id}: artifact {name} is in the registry but not in the manifest"));
            }
        }
        Err(e) => {
            report.lost += 1;
            report.problems.push(format!("run {run_id}: {e}"));
        }
    }
    report.problems.len() == problems_before
}

fn ppo_total(spec: &RunSpec, phase: Phase) -> Option<u64> {
    match phase {
        Phase::AirlPick | Phase::AirlPlace | Phase::Stage2 => spec.total_timesteps(phase),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_lines_are_read_and_other_lines_are_not() {
        assert_eq!(progress_line("  airl-pick: 2816 steps, update 11, policy v2000002, 467 steps/s"), Some(("airl-pick".into(), 2816)));
        assert_eq!(progress_line("  stage2: 256 steps, update 1, policy v3"), Some(("stage2".into(), 256)));
        assert_eq!(progress_line("  eval learned (stage2/policy.pt): 1/3 episodes"), None);
        assert_eq!(progress_line("000001-tiny running phase=airl-pick"), None);
    }

    #[test]
    fn a_learner_resumed_from_an_older_checkpoint_counts_its_redone_steps_and_recovers_past_the_kill() {
        let mut r = SoakReport::default();
        let t = Instant::now();
        let mut w = Watch::default();
        w.observe("000001-soak running phase=stage2", t, &mut r);
        w.observe("  stage2: 2560 steps, update 10, x", t, &mut r);
        w.observe("  stage2: 2816 steps, update 11, x", t, &mut r);
        assert!(w.in_ppo());
        assert_eq!(w.intervals.len(), 1);
        w.pending = Some(Pending { at: t, phase: "stage2".into(), steps: 2816, step: 256, learner: true, redone_counted: false });
        w.observe("learner exited (signal: 9); restarted it (1 of at most 5 in 10 minutes): ...", t, &mut r);
        assert_eq!(r.restarts, 1);
        // Back from the checkpoint of update 10: update 11 again is not past the kill.
        w.observe("  stage2: 2816 steps, update 11, x", t, &mut r);
        assert_eq!(r.steps_redone, 256, "update 11 was collected twice");
        w.observe("  stage2: 3072 steps, update 12, x", t, &mut r);
        assert!(w.pending.is_some() && r.recovery_s.is_empty(), "one update past the kill is not yet recovered");
        w.observe("  stage2: 3328 steps, update 13, x", t, &mut r);
        assert!(w.pending.is_none());
        assert_eq!((r.recovery_s.len(), r.steps_redone), (1, 256));
        assert_eq!(w.intervals.len(), 1, "updates around a kill are not normal intervals");
    }

    #[test]
    fn a_kill_late_in_a_phase_recovers_when_the_run_moves_on_and_eval_is_no_place_for_kills() {
        let mut r = SoakReport::default();
        let t = Instant::now();
        let mut w = Watch::default();
        w.observe("  stage2: 12032 steps, update 47, x", t, &mut r);
        w.pending = Some(Pending { at: t, phase: "stage2".into(), steps: 12032, step: 256, learner: false, redone_counted: false });
        w.observe("  stage2: 12288 steps, update 48, x", t, &mut r);
        w.observe("000001-soak running phase=eval", t, &mut r);
        assert!(w.pending.is_none());
        assert_eq!(r.recovery_s.len(), 1);
        assert!(!w.in_ppo());
    }

    #[test]
    fn a_ppo_phase_without_progress_for_two_minutes_has_stalled_and_names_the_kill_before_it() {
        let Some(long_ago) = Instant::now().checked_sub(STALL + Duration::from_secs(1)) else { return };
        let mut r = SoakReport::default();
        let mut w = Watch::default();
        w.observe("000001-soak running phase=airl-place", long_ago, &mut r);
        w.observe("  airl-place: 4608 steps, update 18, x", long_ago, &mut r);
        w.last_kill = Some("SIGKILL of the actor in airl-place at 4352 steps".into());
        let s = w.stalled().expect("two minutes without progress");
        assert!(s.contains("airl-place past 4608 steps") && s.contains("SIGKILL of the actor"), "{s}");
        w.observe("000001-soak running phase=eval", Instant::now(), &mut r);
        assert_eq!(w.stalled(), None, "eval prints no progress lines");
    }

    #[test]
    fn a_ppo_phase_that_never_shows_progress_has_stalled_too() {
        let Some(long_ago) = Instant::now().checked_sub(STALL + Duration::from_secs(1)) else { return };
        let mut r = SoakReport::default();
        let mut w = Watch::default();
        w.observe("000001-soak running phase=bc", long_ago, &mut r);
        assert_eq!(w.stalled(), None, "not a PPO phase");
        w.observe("000001-soak running phase=airl-pick", long_ago, &mut r);
        let s = w.stalled().expect("no progress line in two minutes");
        assert!(s.contains("airl-pick made no progress in its first"), "{s}");
        // A phase that has only just begun has not.
        w.observe("000001-soak running phase=airl-place", Instant::now(), &mut r);
        assert_eq!(w.stalled(), None);
    }

    #[test]
    fn weight_misses_are_counted_in_the_actors_logs_only() {
        let dir = tempfile::tempdir().unwrap();
        let line = |w: &str| format!("2026-12-22T10:00:00Z  WARN pnp_cluster::actor: {w} have=0 latest=1000001\n");
        let actor = [line(crate::actor::WEIGHTS_MISSING_WARNING), line(crate::actor::WEIGHTS_MISSING_WARNING), line(crate::actor::SHM_GIVEN_UP_WARNING)].concat();
        std::fs::write(dir.path().join("actor-0.log"), actor).unwrap();
        std::fs::write(dir.path().join("learner.log"), line(crate::actor::WEIGHTS_MISSING_WARNING)).unwrap();
        let mut report = SoakReport::default();
        count_weight_misses(dir.path(), &mut report);
        assert_eq!((report.weights_missing, report.shm_given_up), (2, 1));
    }

    #[test]
    fn the_process_that_grew_most_says_what_it_gained() {
        let sample = |rss_kb, shmem_kb, files: &[(&str, i64)]| Sample {
            rss_kb,
            anon_kb: rss_kb - shmem_kb,
            file_kb: 0,
            shmem_kb,
            files: files.iter().map(|(k, n)| (k.to_string(), *n)).collect(),
        };
        let mut s = Sampler::default();
        let t = Instant::now();
        let inc = |first, last| Incarnation { role: "actor a0".into(), first: Some(first), last, seen_since: t };
        s.procs.insert(1, inc(sample(1024, 0, &[("socket", 2)]), sample(2048, 0, &[("socket", 2)])));
        s.procs.insert(2, inc(sample(1024, 0, &[("socket", 2), ("/dev/null", 1)]), sample(4096, 2048, &[("socket", 5)])));
        let u = s.usage();
        assert_eq!(u.rss_growth_mb_max["actor"], 3.0);
        assert_eq!(u.rss_growth_mb_by_kind["actor"]["shmem"], 2.0);
        assert_eq!(u.rss_growth_mb_by_kind["actor"]["anon"], 1.0);
        assert_eq!(u.open_files_growth_max["actor"], 2);
        assert_eq!(u.open_files_changed["actor"], BTreeMap::from([("socket".to_string(), 3), ("/dev/null".to_string(), -1)]));
        assert_eq!(file_kind("socket:[123456]"), "socket");
        assert_eq!(file_kind("/dev/shm/iox2_abc"), "/dev/shm/iox2_abc");
    }
}
