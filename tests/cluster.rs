//! The distributed service end to end, with real processes: the learner, the discriminator and
//! actors are `pnp` child processes talking over real sockets and real iceoryx2 shared memory.
//! Runs are started and stopped through the control API; faults are provoked with SIGKILL.
//! Tiny run specs (a few PPO rounds of 256 steps) keep each test to tens of seconds; the tests
//! take turns (a lock), since each cluster wants the machine's cores.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use pnp_cluster::ctl::{status_name, Ctl};
use pnp_proto::v1 as pb;

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A cluster's processes and their settings; every process is killed on drop.
struct Cluster {
    dir: tempfile::TempDir,
    control: u16,
    actor_port: u16,
    disc: u16,
    metrics: u16,
    token: String,
    shm: Option<String>,
    learner: Option<Child>,
    discriminator: Option<Child>,
    actors: Vec<Child>,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if std::env::var_os("PNP_TEST_KEEP").is_some() {
            eprintln!("keeping {}", self.dir.path().display());
            let _ = std::fs::create_dir_all("/tmp/pnp-test-keep");
            for e in std::fs::read_dir(self.dir.path()).unwrap().flatten() {
                if e.path().extension().is_some_and(|x| x == "log") {
                    let _ = std::fs::copy(e.path(), std::path::Path::new("/tmp/pnp-test-keep").join(e.file_name()));
                }
            }
        }
        let all = self.learner.iter_mut().chain(self.discriminator.iter_mut()).chain(self.actors.iter_mut());
        for c in all {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Cluster {
    fn new(transport: &str) -> Cluster {
        let dir = tempfile::tempdir().unwrap();
        let token = format!("test-token-{}", std::process::id());
        std::fs::write(dir.path().join("token"), &token).unwrap();
        let shm = (transport == "iceoryx2").then(|| format!("pnp-test-{}-{}", std::process::id(), free_port()));
        Cluster { dir, control: free_port(), actor_port: free_port(), disc: free_port(), metrics: free_port(), token, shm, learner: None, discriminator: None, actors: Vec::new() }
    }

    fn runs(&self) -> PathBuf {
        self.dir.path().join("runs")
    }

    fn spawn(&self, name: &str, args: &[String]) -> Child {
        let log = std::fs::OpenOptions::new().create(true).append(true).open(self.dir.path().join(format!("{name}.log"))).unwrap();
        Command::new(env!("CARGO_BIN_EXE_pnp"))
            .args(args)
            .arg("--token-file")
            .arg(self.dir.path().join("token"))
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .expect("start pnp")
    }

    fn start_discriminator(&mut self) {
        let args = ["discriminator", "--state", &self.dir.path().join("disc").display().to_string(), "--listen", &format!("127.0.0.1:{}", self.disc)].map(String::from);
        self.discriminator = Some(self.spawn("discriminator", &args));
    }

    fn start_learner(&mut self) {
        let mut args: Vec<String> = [
            "learner",
            "--runs",
            &self.runs().display().to_string(),
            "--listen",
            &format!("127.0.0.1:{}", self.control),
            "--actor-listen",
            &format!("127.0.0.1:{}", self.actor_port),
            "--discriminator",
            &format!("http://127.0.0.1:{}", self.disc),
            "--heartbeat-timeout-s",
            "1.5",
            "--checkpoint-every",
            "2",
            "--metrics-listen",
            &format!("127.0.0.1:{}", self.metrics),
        ]
        .map(String::from)
        .to_vec();
        if let Some(ns) = &self.shm {
            args.extend(["--shm-namespace".into(), ns.clone()]);
        }
        self.learner = Some(self.spawn("learner", &args));
        let t0 = Instant::now();
        while self.ctl_opt().and_then(|c| c.health().ok()).is_none() {
            assert!(t0.elapsed() < Duration::from_secs(60), "the learner did not come up:\n{}", self.log("learner"));
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn start_actor(&mut self, name: &str) {
        let transport = if self.shm.is_some() { "iceoryx2" } else { "grpc" };
        let args = ["actor", "--learner", &format!("http://127.0.0.1:{}", self.actor_port), "--name", name, "--transport", transport].map(String::from);
        let child = self.spawn(&format!("actor-{name}"), &args);
        self.actors.push(child);
    }

    fn start_all(&mut self) {
        self.start_discriminator();
        self.start_learner();
        self.start_actor("a0");
    }

    fn ctl_opt(&self) -> Option<Ctl> {
        Ctl::connect(&format!("http://127.0.0.1:{}", self.control), Some(self.token.clone())).ok()
    }

    fn ctl(&self) -> Ctl {
        self.ctl_opt().expect("control API")
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("{name}.log"))).unwrap_or_default()
    }

    fn logs(&self) -> String {
        let mut s = String::new();
        for e in std::fs::read_dir(self.dir.path()).unwrap().flatten() {
            if e.path().extension().is_some_and(|x| x == "log") {
                let text = std::fs::read_to_string(e.path()).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(30).collect();
                s.push_str(&format!("==== {}\n{}\n", e.path().display(), tail.into_iter().rev().collect::<Vec<_>>().join("\n")));
            }
        }
        s
    }

    fn write_spec(&self, name: &str, text: &str) -> String {
        let p = self.dir.path().join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    }

    /// Polls the run until `pred` holds (or panics with the logs after `secs`).
    fn wait_for(&self, run: &str, secs: u64, what: &str, pred: impl Fn(&pb::Run) -> bool) -> pb::Run {
        let t0 = Instant::now();
        loop {
            if let Some(r) = self.ctl_opt().and_then(|c| c.status(run).ok()) {
                if pred(&r) {
                    return r;
                }
                assert!(!matches!(status_name(r.status), "failed"), "run failed: {}\n{}", r.error, self.logs());
            }
            assert!(t0.elapsed() < Duration::from_secs(secs), "timed out waiting for {what}\n{}", self.logs());
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn updates(&self, run: &str) -> u64 {
        // Updates so far: the newest PPO checkpoint's number in the manifest.
        let m = std::fs::read_to_string(self.runs().join(run).join("manifest.json")).unwrap_or_default();
        let v: serde_json::Value = serde_json::from_str(&m).unwrap_or_default();
        v["artifacts"].as_object().map_or(0, |a| a.keys().filter_map(|k| k.split("ppo-").nth(1)?.trim_end_matches(".ckpt").parse::<u64>().ok()).max().unwrap_or(0))
    }
}

fn http_get(port: u16, path: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

fn kill9(c: &mut Child) {
    Command::new("kill").arg("-KILL").arg(c.id().to_string()).status().unwrap();
    let _ = c.wait();
}

/// The whole pipeline, tiny: 2+2 demonstrations, a short behaviour cloning, 2 AIRL rounds per
/// phase, 2 stage 2 rounds, 3 evaluation episodes each for the policy and the expert; the main
/// job's layout, scaling and action mode.
const TINY: &str = r#"
name = "tiny"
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
total_timesteps_pick = 512
total_timesteps_place = 512
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 2
[stage2]
total_timesteps = 512
airl_share = 0.1
[eval]
episodes = 3
sensing_expert = true
"#;

/// Demonstrations and a longer AIRL pick phase: long enough to be interrupted.
fn long_pick(rounds: u64) -> String {
    format!(
        r#"
name = "long"
phases = ["demos", "airl-pick"]
[demos]
pick_episodes = 2
place_episodes = 1
[airl]
demo_batch_size = 64
total_timesteps_pick = {}
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 1
"#,
        rounds * 256
    )
}

fn is_final(r: &pb::Run) -> bool {
    matches!(status_name(r.status), "completed" | "stopped" | "failed")
}

fn phase<'a>(r: &'a pb::Run, name: &str) -> &'a pb::PhaseState {
    r.phases.iter().find(|p| p.name == name).unwrap_or_else(|| panic!("no phase {name} in {r:?}"))
}

/// Every committed artifact's file matches its manifest checksum and, unless a process was
/// just killed (which may leave the last one committed but not yet in the registry), the
/// registry's record too.
fn verify_artifacts(runs: &Path, run: &str) -> Vec<(String, String)> {
    verify(runs, run, true)
}

fn verify(runs: &Path, run: &str, registry_too: bool) -> Vec<(String, String)> {
    let store = pnp_cluster::registry::RunStore::open(runs).unwrap();
    let entries = store.artifacts.verify(run).expect("every artifact verifies");
    if registry_too {
        for e in &entries {
            store.load(run, &e.name).unwrap_or_else(|err| panic!("{}: {err}", e.name));
        }
    }
    entries.into_iter().map(|e| (e.name, e.sha256)).collect()
}

fn end_to_end(transport: &str) {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new(transport);
    c.start_all();
    // Started through the CLI, as a person would, with an override; an unknown key is refused
    // before anything starts.
    let spec = c.write_spec("tiny", TINY);
    let ctl_start = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_pnp"))
            .args(["ctl", "--addr", &format!("http://127.0.0.1:{}", c.control), "--token-file"])
            .arg(c.dir.path().join("token"))
            .args(["start", &spec])
            .args(extra)
            .output()
            .unwrap()
    };
    let refused = ctl_start(&["--set", "ppo.lr=1"]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("--set ppo.lr=1") && err.contains("unknown field `lr`"), "{err}");
    let out = ctl_start(&["--set", "seeds.base=11"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run_id = String::from_utf8_lossy(&out.stdout).trim().to_string();
    let stored: serde_json::Value = serde_json::from_slice(&std::fs::read(c.runs().join(&run_id).join("spec.json")).unwrap()).unwrap();
    assert_eq!(stored["seeds"]["base"], 11, "the run stores the overridden spec: {stored}");
    let mut events = 0;
    let last = c.ctl().watch(&run_id, |_| events += 1).unwrap();
    assert_eq!(status_name(last.status), "completed", "{}\n{}", last.error, c.logs());
    assert!(events >= 5, "watch streamed {events} events");
    let r = c.ctl().status(&run_id).unwrap();
    for p in ["demos", "bc", "airl-pick", "airl-place", "stage2", "eval"] {
        assert_eq!(status_name(phase(&r, p).status), "completed", "{p}");
    }
    assert_eq!(phase(&r, "airl-pick").env_steps, 512);
    assert_eq!(phase(&r, "stage2").updates, 2);
    // A synchronous run labels every transition with its own round's reward net.
    let csv = std::fs::read_to_string(c.runs().join(&run_id).join("logs/scalars.csv")).unwrap();
    for p in ["airl-pick", "airl-place", "stage2"] {
        let stale = scalar_series(&csv, &format!("{p}/stale_labelled_transitions"));
        assert!(!stale.is_empty() && stale.iter().all(|s| *s == 0.0), "{p}: {stale:?}");
    }
    let names: Vec<String> = verify_artifacts(&c.runs(), &run_id).into_iter().map(|(n, _)| n).collect();
    for want in ["demos/pick.safetensors", "demos/place.safetensors", "bc/policy.pt", "airl-pick/policy.pt", "airl-pick/reward-net.safetensors", "airl-place/reward-net.safetensors", "stage2/policy.pt", "stage2/calibration.json", "eval/report.json"] {
        assert!(names.iter().any(|n| n == want), "{want} missing from {names:?}");
    }
    // The calibration measured both terms and weighed g to a tenth of the env term's spread.
    let cal: serde_json::Value = serde_json::from_slice(&std::fs::read(c.runs().join(&run_id).join("stage2/calibration.json")).unwrap()).unwrap();
    assert_eq!(cal["airl_share"], 0.1);
    assert_eq!(cal["env"]["steps"], 256, "{cal}");
    for k in ["pick", "place"] {
        let (w, std) = (cal[k]["weight"].as_f64().unwrap(), cal[k]["std"].as_f64().unwrap());
        if cal[k]["steps"].as_u64().unwrap() > 0 && std > 1e-9 {
            assert!((w * std - 0.1 * cal["env"]["std"].as_f64().unwrap()).abs() < 1e-9, "{cal}");
        }
    }
    // The demonstrations are a valid dataset of the run's layout.
    let data = pnp_common::DemoDataset::read(&c.runs().join(&run_id).join("demos/pick.safetensors"), None).unwrap();
    assert_eq!((data.len(), data.horizon()), (2, 600));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(c.runs().join(&run_id).join("eval/report.json")).unwrap()).unwrap();
    assert_eq!(report["learned"]["episodes"], 3);
    // With a clone in the lineage, every policy of it is evaluated on the same seeds.
    for p in ["bc", "airl-pick", "airl-place", "stage2"] {
        assert_eq!(report["lineage"][p]["episodes"], 3, "{p} in {report}");
    }
    assert_eq!(report["learned"], report["lineage"]["stage2"]);
    assert_eq!(report["expert"]["episodes"], 3);
    assert_eq!(report["expert_sensing"]["episodes"], 3);
    // The flange jerk, from the observed path of every episode (a moving arm has some).
    for who in [&report["learned"], &report["expert"]] {
        assert!(who["mean_jerk_m_s3"].as_f64().is_some_and(|j| j > 0.0 && j.is_finite()), "{who}");
    }
    let csv = std::fs::read_to_string(c.runs().join(&run_id).join("logs/scalars.csv")).unwrap();
    assert!(csv.contains("airl-pick/disc/disc_loss") && csv.contains("stage2/approx_kl"), "{csv}");
    // `pnp report` renders the finished run: the results table holds every policy of the
    // lineage and the expert, and the curves picture is a PNG.
    let report_dir = c.dir.path().join("report");
    let out = Command::new(env!("CARGO_BIN_EXE_pnp")).arg("report").arg(c.runs().join(&run_id)).arg("--out").arg(&report_dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let md = std::fs::read_to_string(report_dir.join("report.md")).unwrap();
    for want in ["| learned: bc |", "| learned: stage2 |", "| blind expert |", "| sensing expert |", "## Why episodes failed", "mean flange jerk (m/s^3)", "curves.png", "rewards.png", "g_pick", "g_place", "trajectories.png", "expert · seed"] {
        assert!(md.contains(want), "`{want}` missing from report.md:\n{md}");
    }
    for png in ["curves.png", "rewards.png", "trajectories.png"] {
        assert!(std::fs::read(report_dir.join(png)).unwrap().starts_with(b"\x89PNG"), "{png}");
    }
    // A policy file taken out of its run still evaluates in the run's action mode (`delta`),
    // which its header records.
    let copy = c.dir.path().join("copied-policy.pt");
    std::fs::copy(c.runs().join(&run_id).join("stage2/policy.pt"), &copy).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_pnp")).args(["eval", "--episodes", "1", "--json", "--policy"]).arg(&copy).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("action mode `delta` from the header of"), "{said}");
    // The learner's Prometheus endpoint counted the six updates (2 per training phase).
    let metrics = http_get(c.metrics, "/metrics");
    assert!(metrics.lines().any(|l| l.starts_with("pnp_learner_updates_total{") && l.ends_with(" 6")), "{metrics}");
    assert!(metrics.contains("pnp_learner_update{") && metrics.contains("name=\"approx_kl\""), "{metrics}");

    // A second run, stopped through the control API mid-phase: the update in hand finishes,
    // a checkpoint is written, the run is `stopped`.
    let long = c.write_spec("long", &long_pick(200));
    let run = c.ctl().start(&long).unwrap();
    c.wait_for(&run.run_id, 120, "two updates", |_| c.updates(&run.run_id) >= 2);
    c.ctl().stop(&run.run_id).unwrap();
    let r = c.wait_for(&run.run_id, 60, "the stop", is_final);
    assert_eq!(status_name(r.status), "stopped", "{}", c.logs());
    assert_eq!(status_name(phase(&r, "airl-pick").status), "stopped");
    verify_artifacts(&c.runs(), &run.run_id);
    assert!(c.updates(&run.run_id) >= 2);
}

#[test]
fn a_short_run_end_to_end_over_iceoryx2() {
    end_to_end("iceoryx2");
}

#[test]
fn a_short_run_end_to_end_over_grpc() {
    end_to_end("grpc");
}

#[test]
fn a_killed_actor_is_dropped_and_a_restarted_one_rejoins() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("iceoryx2");
    c.start_all();
    let rounds = 16;
    let run = c.ctl().start(&c.write_spec("long", &long_pick(rounds))).unwrap();
    c.wait_for(&run.run_id, 120, "two updates", |_| c.updates(&run.run_id) >= 2);
    // The running phase's counters are live in GetRun.
    let live = c.ctl().status(&run.run_id).unwrap();
    assert!(phase(&live, "airl-pick").env_steps >= 512 && phase(&live, "airl-pick").updates >= 2, "{live:?}");
    kill9(&mut c.actors[0]);
    // The learner drops the silent actor after its heartbeat timeout (it looks between
    // updates); with no actor the run waits, it does not fail.
    let t0 = Instant::now();
    while !c.log("learner").contains("dropped") {
        assert!(t0.elapsed() < Duration::from_secs(60), "the learner never dropped the dead actor:\n{}", c.logs());
        std::thread::sleep(Duration::from_millis(100));
    }
    let r = c.ctl().status(&run.run_id).unwrap();
    assert_eq!(status_name(r.status), "running", "{}", c.logs());
    c.start_actor("a0");
    let r = c.wait_for(&run.run_id, 240, "completion", is_final);
    assert_eq!(status_name(r.status), "completed", "{}", c.logs());
    assert_eq!(phase(&r, "airl-pick").env_steps, rounds * 256, "counters continue across the actor's restart");
    assert_eq!(phase(&r, "airl-pick").updates, rounds);
    verify_artifacts(&c.runs(), &run.run_id);
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_loses_nothing() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("iceoryx2");
    c.start_all();
    let rounds = 16;
    let run = c.ctl().start(&c.write_spec("long", &long_pick(rounds))).unwrap();
    c.wait_for(&run.run_id, 120, "four updates", |_| c.updates(&run.run_id) >= 4);
    kill9(c.learner.as_mut().unwrap());
    let saved = verify(&c.runs(), &run.run_id, false);
    let at_kill = c.updates(&run.run_id);
    c.start_learner();
    let r = c.wait_for(&run.run_id, 240, "completion", is_final);
    assert_eq!(status_name(r.status), "completed", "{}", c.logs());
    assert_eq!(phase(&r, "airl-pick").env_steps, rounds * 256, "the step counter continues from the checkpoint");
    assert_eq!(phase(&r, "airl-pick").updates, rounds);
    let after = verify_artifacts(&c.runs(), &run.run_id);
    for (name, sha) in &saved {
        assert!(after.iter().any(|(n, s)| n == name && s == sha), "{name} changed or vanished after the resume");
    }
    assert!(c.log("learner").contains("resuming from checkpoint"), "{}", c.logs());
    let store = pnp_cluster::registry::RunStore::open(c.runs()).unwrap();
    assert_eq!(store.registry.run(&run.run_id).unwrap().attempts, 2);
    assert!(at_kill >= 4);
}

/// A learner killed, then its newest checkpoint damaged on disk: the restarted learner sets
/// that checkpoint aside (kept, renamed, logged), resumes from the one before it, and the run
/// completes with every remaining artifact intact.
#[test]
fn a_damaged_newest_checkpoint_is_set_aside_and_the_run_resumes_from_the_one_before() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("iceoryx2");
    c.start_all();
    let rounds = 12;
    let run = c.ctl().start(&c.write_spec("long", &long_pick(rounds))).unwrap();
    // Checkpoints every 2 updates: at 6, there are at least two.
    c.wait_for(&run.run_id, 120, "six updates", |_| c.updates(&run.run_id) >= 6);
    kill9(c.learner.as_mut().unwrap());
    let store = pnp_cluster::registry::RunStore::open(c.runs()).unwrap();
    let manifest = store.artifacts.manifest(&run.run_id).unwrap();
    let ckpts: Vec<String> = manifest.entries().into_iter().map(|e| e.name).filter(|n| n.starts_with("airl-pick/ppo-")).collect();
    assert!(ckpts.len() >= 2, "{ckpts:?}");
    let newest = ckpts.last().unwrap().clone();
    let path = store.artifacts.path_of(&run.run_id, &newest);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x20;
    bytes[mid + 1] ^= 0x20;
    std::fs::write(&path, bytes).unwrap();
    c.start_learner();
    let r = c.wait_for(&run.run_id, 240, "completion", is_final);
    assert_eq!(status_name(r.status), "completed", "{}", c.logs());
    assert_eq!(phase(&r, "airl-pick").updates, rounds);
    let log = c.log("learner");
    assert!(log.contains("a damaged checkpoint was set aside") && log.contains(&newest), "{log}");
    let previous = &ckpts[ckpts.len() - 2];
    let resumed = log.lines().find(|l| l.contains("resuming from checkpoint")).unwrap_or_else(|| panic!("no resume in\n{log}"));
    assert!(resumed.contains(previous.as_str()), "resumed from the wrong checkpoint: {resumed}");
    let kept: Vec<_> = std::fs::read_dir(path.parent().unwrap()).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n.contains(".damaged-")).collect();
    assert_eq!(kept.len(), 1, "the damaged file is kept: {kept:?}");
    verify_artifacts(&c.runs(), &run.run_id);
}

#[test]
fn a_killed_discriminator_resumes_and_the_run_goes_on() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("iceoryx2");
    c.start_all();
    let rounds = 12;
    let run = c.ctl().start(&c.write_spec("long", &long_pick(rounds))).unwrap();
    c.wait_for(&run.run_id, 120, "three updates", |_| c.updates(&run.run_id) >= 3);
    kill9(c.discriminator.as_mut().unwrap());
    std::thread::sleep(Duration::from_millis(500));
    c.start_discriminator();
    let r = c.wait_for(&run.run_id, 240, "completion", is_final);
    assert_eq!(status_name(r.status), "completed", "{}", c.logs());
    assert_eq!(phase(&r, "airl-pick").updates, rounds);
    assert!(c.log("learner").contains("reopening"), "the learner never reopened the phase:\n{}", c.logs());
    // The reward net's version kept counting from the discriminator's checkpoint, one per
    // round, also when the kill fell between a training's checkpoint and its answer: the
    // retried round is in the checkpoint, so it is answered, not trained again.
    assert_eq!(r.reward_net_version, rounds, "{r:?}");
}

#[test]
fn bad_input_is_refused_with_a_clear_error_and_nothing_saved_is_touched() {
    use pnp_proto::v1::actor_service_client::ActorServiceClient;
    use pnp_proto::v1::control_service_client::ControlServiceClient;
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("grpc");
    c.start_discriminator();
    c.start_learner();
    // A run that waits for actors (none are started), so the actor service is up.
    let run = c.ctl().start(&c.write_spec("waiting", "name = \"waiting\"\nphases = [\"demos\"]\n[demos]\npick_episodes = 3\nplace_episodes = 3\n")).unwrap();
    c.wait_for(&run.run_id, 30, "running", |r| status_name(r.status) == "running");
    let saved = verify_artifacts(&c.runs(), &run.run_id);

    // A malformed spec: the field is named.
    let bad = c.write_spec("bad", "name = \"bad\"\n[ppo]\nnum_minibatches = 4\n");
    let e = c.ctl().start(&bad).unwrap_err().to_string();
    assert!(e.contains("`ppo.num_minibatches`") && e.contains("unknown field") && e.contains("InvalidArgument"), "{e}");
    // An unknown run.
    let e = c.ctl().status("000999-nope").unwrap_err().to_string();
    assert!(e.contains("unknown run `000999-nope`") && e.contains("NotFound"), "{e}");
    // A wrong token.
    let wrong = Ctl::connect(&format!("http://127.0.0.1:{}", c.control), Some("not-the-token".into())).unwrap();
    let e = wrong.list().unwrap_err().to_string();
    assert!(e.contains("Unauthenticated") && e.contains("token"), "{e}");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    fn authed<T>(token: &str, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        r.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
        r
    }
    // Another protocol version, on the control API and on the actor service.
    let status = rt.block_on(async {
        let mut cl = ControlServiceClient::connect(format!("http://127.0.0.1:{}", c.control)).await.unwrap();
        cl.list_runs(authed(&c.token, pb::ListRunsRequest { protocol_version: 7, limit: 0 })).await.unwrap_err()
    });
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    assert!(status.message().contains("protocol version 7"), "{}", status.message());
    // A mismatched observation-layout hash at registration.
    let status = rt.block_on(async {
        let mut cl = ActorServiceClient::connect(format!("http://127.0.0.1:{}", c.actor_port)).await.unwrap();
        cl.register(authed(&c.token, pb::RegisterRequest { protocol_version: 1, actor_name: "x".into(), layout_hash: "0123456789abcdef".into(), num_envs: 1 })).await.unwrap_err()
    });
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    assert!(status.message().contains("0123456789abcdef"), "{}", status.message());

    // NaN, another layout and an oversized message in chunks: each refused with its kind.
    let layout = pnp_workcell::task::obs::layout("thesis+target").unwrap();
    let hash = pnp_proto::LayoutHash::from_hex(&layout.hash()).unwrap();
    let spec = pnp_transport::StreamSpec::new(hash, layout.dim() as u16, 5);
    let opts = pnp_transport::grpc::GrpcOptions { token: Some(c.token.clone()), ..Default::default() };
    let mut end = pnp_transport::grpc::GrpcActor::connect(&format!("http://127.0.0.1:{}", c.actor_port), 0, spec, opts).unwrap();
    use pnp_transport::ActorEnd;
    let d = layout.dim();
    let mut chunk = pnp_proto::RolloutChunk {
        meta: pnp_proto::ChunkMeta { layout_hash: hash, sequence: 999, ..Default::default() },
        obs_dim: d as u16,
        act_dim: 5,
        obs: vec![0.0; d],
        next_obs: vec![0.0; d],
        actions: vec![0.0; 5],
        log_probs: vec![0.0],
        rewards: vec![0.0],
        contact_force_n: vec![0.0],
        gripper_force_n: vec![0.0],
        stage: vec![0],
        flags: vec![0],
    };
    let good = chunk.encode().unwrap();
    let mut nan = good.clone();
    let at = pnp_proto::CHUNK_HEADER_LEN;
    nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    end.publish_raw(&nan).unwrap();
    chunk.meta.layout_hash = pnp_proto::LayoutHash(hash.0 ^ 1);
    end.publish_raw(&chunk.encode().unwrap()).unwrap();
    let mut huge = good.clone();
    huge[48..52].copy_from_slice(&u32::MAX.to_le_bytes());
    end.publish_raw(&huge).unwrap();
    assert!(end.flush(Duration::from_secs(10)).unwrap());
    let stats = end.stats();
    assert_eq!(stats.chunks_refused, 3, "{stats:?}");
    for kind in ["layout_hash", "oversized"] {
        assert_eq!(stats.refused_by_kind.get(kind), Some(&1), "{kind}: {stats:?}");
    }
    assert!(stats.refused_by_kind.contains_key("checksum") || stats.refused_by_kind.contains_key("non_finite"), "{stats:?}");
    drop(end);

    // The run and what it had saved are untouched.
    let r = c.ctl().status(&run.run_id).unwrap();
    assert_eq!(status_name(r.status), "running");
    assert_eq!(verify_artifacts(&c.runs(), &run.run_id), saved);
    c.ctl().stop(&run.run_id).unwrap();
    let r = c.wait_for(&run.run_id, 30, "the stop", is_final);
    assert_eq!(status_name(r.status), "stopped");
}

/// One tag's values from a run's `scalars.csv`, in order.
fn scalar_series(csv: &str, tag: &str) -> Vec<f64> {
    csv.lines().filter(|l| l.contains(&format!(",{tag},"))).map(|l| l.rsplit(',').next().unwrap().parse().unwrap()).collect()
}

#[test]
fn an_async_run_with_two_actors_keeps_the_policy_lag_bounded() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("iceoryx2");
    c.start_all();
    c.start_actor("a1");
    let rounds = 6;
    let spec = long_pick(rounds).replace(&format!("total_timesteps_pick = {}", rounds * 256), &format!("total_timesteps_pick = {}", rounds * 256 * 2))
        + "[cluster]\nactors = 2\nmode = \"async\"\nmax_policy_lag = 1\n";
    let run = c.ctl().start(&c.write_spec("async", &spec)).unwrap();
    let r = c.wait_for(&run.run_id, 240, "completion", is_final);
    assert_eq!(status_name(r.status), "completed", "{}", c.logs());
    assert_eq!(phase(&r, "airl-pick").env_steps, rounds * 256 * 2);
    let csv = std::fs::read_to_string(c.runs().join(&run.run_id).join("logs/scalars.csv")).unwrap();
    let lags = scalar_series(&csv, "airl-pick/policy_lag");
    assert_eq!(lags.len() as u64, rounds, "{csv}");
    assert!(lags.iter().all(|l| (0.0..=1.0).contains(l)), "policy lag out of bounds: {lags:?}");
    // Exactly the transitions of lagging chunks were labelled by a newer reward net than their
    // round's, and counted so (reward_versions.rs): per round, stale = lag x 512 steps.
    let stale = scalar_series(&csv, "airl-pick/stale_labelled_transitions");
    assert_eq!(stale.len(), lags.len(), "{csv}");
    for (s, l) in stale.iter().zip(&lags) {
        assert_eq!(*s, (l * 512.0).round(), "stale {stale:?} against lags {lags:?}");
    }
    // Both actors' workcells made it into the rounds.
    assert!(c.log("learner").matches("actor registered").count() >= 2);
}

#[test]
fn every_service_serves_tls_to_clients_that_trust_its_certificate() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("grpc");
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert, key) = (c.dir.path().join("cert.pem"), c.dir.path().join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
    // The discriminator serves TLS as well, and the learner talks to it over TLS.
    let disc = ["discriminator", "--state", &c.dir.path().join("disc").display().to_string(), "--listen", &format!("127.0.0.1:{}", c.disc), "--tls-cert", &cert.display().to_string(), "--tls-key", &key.display().to_string()].map(String::from);
    c.discriminator = Some(c.spawn("discriminator", &disc));
    let args = [
        "learner",
        "--runs",
        &c.runs().display().to_string(),
        "--listen",
        &format!("127.0.0.1:{}", c.control),
        "--actor-listen",
        &format!("127.0.0.1:{}", c.actor_port),
        "--discriminator",
        &format!("https://localhost:{}", c.disc),
        "--discriminator-ca",
        &cert.display().to_string(),
        "--tls-cert",
        &cert.display().to_string(),
        "--tls-key",
        &key.display().to_string(),
    ]
    .map(String::from);
    c.learner = Some(c.spawn("learner", &args));
    let url = format!("https://localhost:{}", c.control);
    let t0 = Instant::now();
    let ctl = loop {
        if let Ok(ctl) = Ctl::connect_tls(&url, Some(c.token.clone()), Some(&cert)) {
            if ctl.health().is_ok() {
                break ctl;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no TLS control API:\n{}", c.logs());
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(ctl.list().unwrap().is_empty());
    // Plain text and an untrusted certificate are both refused.
    let plain = Ctl::connect(&format!("http://127.0.0.1:{}", c.control), Some(c.token.clone())).and_then(|p| p.list().map(|_| ()));
    assert!(plain.is_err(), "a plain-text client got through");
    let other = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let other_ca = c.dir.path().join("other.pem");
    std::fs::write(&other_ca, other.cert.pem()).unwrap();
    let untrusted = Ctl::connect_tls(&url, Some(c.token.clone()), Some(&other_ca)).and_then(|p| p.list().map(|_| ()));
    assert!(untrusted.is_err(), "a client trusting another CA got through");

    // A plain-text client of the discriminator is refused.
    // (Without the token: over TLS the service answers UNAUTHENTICATED; in plain text it does
    // not answer at all.)
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let ask = |url: String, tls: bool| {
        rt.block_on(async {
            let mut ep = tonic::transport::Endpoint::from_shared(url).unwrap().timeout(Duration::from_secs(5));
            if tls {
                let ca = tonic::transport::Certificate::from_pem(std::fs::read(&cert).unwrap());
                ep = ep.tls_config(tonic::transport::ClientTlsConfig::new().ca_certificate(ca).domain_name("localhost")).unwrap();
            }
            let req = pnp_proto::v1::GetRewardNetRequest { protocol_version: pnp_proto::PROTOCOL_VERSION, run_id: "000001-none".into(), ..Default::default() };
            pnp_proto::v1::discriminator_service_client::DiscriminatorServiceClient::new(ep.connect_lazy()).get_reward_net(req).await.unwrap_err().code()
        })
    };
    let t0 = Instant::now();
    while ask(format!("https://localhost:{}", c.disc), true) != tonic::Code::Unauthenticated {
        assert!(t0.elapsed() < Duration::from_secs(60), "the discriminator never answered over TLS:\n{}", c.logs());
        std::thread::sleep(Duration::from_millis(100));
    }
    let plain = ask(format!("http://127.0.0.1:{}", c.disc), false);
    assert_ne!(plain, tonic::Code::Unauthenticated, "a plain-text client of the discriminator got an answer");

    // The actor service serves TLS too: an actor that trusts the certificate does the work of a
    // demonstrations run and two AIRL rounds over it, the learner's rounds with the
    // discriminator over TLS.
    let actor = [
        "actor",
        "--learner",
        &format!("https://localhost:{}", c.actor_port),
        "--name",
        "tls",
        "--transport",
        "grpc",
        "--tls-ca",
        &cert.display().to_string(),
    ]
    .map(String::from);
    let a = c.spawn("actor-tls", &actor);
    c.actors.push(a);
    let spec = c.write_spec("long", &long_pick(2));
    let run = ctl.start(&spec).unwrap();
    let last = ctl.watch(&run.run_id, |_| {}).unwrap();
    assert_eq!(status_name(last.status), "completed", "{}\n{}", last.error, c.logs());
    assert!(c.log("actor-tls").contains("assignment"), "{}", c.logs());
    assert_eq!(last.reward_net_version, 2, "two discriminator trainings over TLS: {last:?}");
}
