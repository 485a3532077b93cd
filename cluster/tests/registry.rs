//! The run registry and the artifact store: restart survival, transitions, checksums, crashes
//! mid-write (simulated and with a killed child process), concurrent readers under WAL.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use pnp_common::runspec::{thesis_run_spec, Phase, RunSpec};
use pnp_cluster::registry::{
    ArtifactError, PhaseStatus, Registry, RegistryError, RunStatus, RunStore, StoreError, SCHEMA_VERSION,
};
use serde_json::json;

/// The thesis's five phases (no `bc`).
fn spec(name: &str) -> RunSpec {
    RunSpec { name: name.into(), ..thesis_run_spec() }
}

fn tail_spec(name: &str, phases: &[Phase], from_run: &str) -> RunSpec {
    let s = RunSpec { name: name.into(), phases: phases.to_vec(), from_run: Some(from_run.into()), ..thesis_run_spec() };
    s.validate().unwrap();
    s
}

#[test]
fn registry_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let (run, phases, artifacts) = {
        let store = RunStore::open(dir.path()).unwrap();
        assert_eq!(store.registry.journal_mode().unwrap(), "wal");
        assert_eq!(store.registry.schema_version().unwrap(), SCHEMA_VERSION);
        let run = store.create_run(&spec("restart")).unwrap();
        assert_eq!(run.id, "000001-restart");
        assert_eq!(run.status, RunStatus::Queued);
        store.registry.claim_run(&run.id, "test-host:1").unwrap();
        store.registry.start_phase(&run.id, Phase::Demos).unwrap();
        store.save(&run.id, Some(Phase::Demos), "demos/pick.safetensors", b"pick demos").unwrap();
        store.registry.complete_phase(&run.id, Phase::Demos, &json!({"pick_transitions": 12000})).unwrap();
        store.registry.start_phase(&run.id, Phase::AirlPick).unwrap();
        let run = store.registry.run(&run.id).unwrap();
        let phases = store.registry.phases(&run.id).unwrap();
        let artifacts = store.registry.artifacts(&run.id).unwrap();
        (run, phases, artifacts)
    };
    // Closed; open again and find everything.
    let store = RunStore::open(dir.path()).unwrap();
    assert_eq!(store.registry.run(&run.id).unwrap(), run);
    assert_eq!(store.registry.list_runs().unwrap(), vec![run.clone()]);
    assert_eq!(store.registry.phases(&run.id).unwrap(), phases);
    assert_eq!(store.registry.artifacts(&run.id).unwrap(), artifacts);
    let demos = store.registry.phase(&run.id, Phase::Demos).unwrap();
    assert_eq!(demos.status, PhaseStatus::Completed);
    assert_eq!(demos.metrics, Some(json!({"pick_transitions": 12000})));
    assert_eq!(demos.artifacts.len(), 1);
    assert_eq!(store.load(&run.id, "demos/pick.safetensors").unwrap(), b"pick demos");
    assert_eq!(store.load_spec(&run.id).unwrap(), spec("restart"));
    assert_eq!(run.spec, spec("restart"));
    // Ids keep counting after a restart.
    assert_eq!(store.create_run(&spec("second")).unwrap().id, "000002-second");
}

#[test]
fn invalid_transitions_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let reg = Registry::open(dir.path().join("registry.sqlite")).unwrap();
    let id = reg.create_run(&spec("t")).unwrap().id;

    let err = reg.set_run_status(&id, RunStatus::Completed, None).unwrap_err();
    assert!(matches!(err, RegistryError::RunTransition { from: RunStatus::Queued, to: RunStatus::Completed, .. }), "{err}");
    assert!(err.to_string().contains("queued") && err.to_string().contains("completed"), "{err}");
    // Phases move only in a running run.
    assert!(matches!(reg.start_phase(&id, Phase::Demos), Err(RegistryError::RunNotActive { .. })));

    reg.claim_run(&id, "me").unwrap();
    // Not before the previous phase completes, and not completed before it starts.
    let err = reg.start_phase(&id, Phase::AirlPick).unwrap_err();
    assert!(matches!(err, RegistryError::PhaseOrder { before: Phase::Demos, .. }), "{err}");
    let err = reg.complete_phase(&id, Phase::Demos, &json!({})).unwrap_err();
    assert!(matches!(err, RegistryError::PhaseTransition { from: PhaseStatus::Pending, to: PhaseStatus::Completed, .. }), "{err}");
    reg.start_phase(&id, Phase::Demos).unwrap();
    reg.complete_phase(&id, Phase::Demos, &json!({"n": 1})).unwrap();
    // A phase cannot complete twice, nor start again once completed.
    let err = reg.complete_phase(&id, Phase::Demos, &json!({"n": 2})).unwrap_err();
    assert!(matches!(err, RegistryError::PhaseTransition { from: PhaseStatus::Completed, .. }), "{err}");
    assert!(err.to_string().contains("`demos`"), "{err}");
    assert!(matches!(reg.start_phase(&id, Phase::Demos), Err(RegistryError::PhaseTransition { .. })));
    assert_eq!(reg.phase(&id, Phase::Demos).unwrap().metrics, Some(json!({"n": 1})), "the first completion's metrics stay");
    // The run cannot complete with phases left.
    let err = reg.set_run_status(&id, RunStatus::Completed, None).unwrap_err();
    assert!(matches!(err, RegistryError::Incomplete { phase: Phase::AirlPick, .. }), "{err}");

    // Stop, stopped, resume.
    reg.set_run_status(&id, RunStatus::Stopping, None).unwrap();
    assert!(matches!(reg.set_run_status(&id, RunStatus::Running, None), Err(RegistryError::RunTransition { .. })));
    reg.set_run_status(&id, RunStatus::Stopped, None).unwrap();
    assert!(matches!(reg.start_phase(&id, Phase::AirlPick), Err(RegistryError::RunNotActive { .. })));
    reg.set_run_status(&id, RunStatus::Queued, None).unwrap();
    reg.claim_run(&id, "me").unwrap();
    for phase in &spec("t").phases[1..] {
        reg.start_phase(&id, *phase).unwrap();
        reg.complete_phase(&id, *phase, &json!({})).unwrap();
    }
    let done = reg.set_run_status(&id, RunStatus::Completed, None).unwrap();
    assert_eq!((done.status, done.attempts), (RunStatus::Completed, 2));
    // Final.
    for to in RunStatus::ALL {
        assert!(reg.set_run_status(&id, to, None).is_err(), "completed -> {to} must be refused");
    }
    assert!(matches!(reg.claim_run(&id, "me"), Err(RegistryError::RunTransition { .. })));

    // A run fed by another needs that run's previous phase completed.
    let err = reg.create_run(&tail_spec("orphan", &[Phase::Eval], "000099-none")).unwrap_err();
    assert!(err.to_string().contains("`from_run`") && err.to_string().contains("000099-none"), "{err}");
    let half = reg.create_run(&RunSpec { phases: vec![Phase::Demos, Phase::AirlPick], ..spec("half") }).unwrap().id;
    let err = reg.create_run(&tail_spec("early", &[Phase::AirlPlace], &half)).unwrap_err();
    assert!(err.to_string().contains("`from_run`") && err.to_string().contains("`airl-pick` is pending"), "{err}");
    // A failure keeps its error; a phase outside the run's phases is named.
    let tail = reg.create_run(&tail_spec("tail", &[Phase::Stage2, Phase::Eval], &id)).unwrap().id;
    assert_eq!(reg.phase_source(&tail, Phase::Demos).unwrap().id, id);
    assert_eq!(reg.phase_source(&tail, Phase::Stage2).unwrap().id, tail);
    reg.claim_run(&tail, "me").unwrap();
    let err = reg.start_phase(&tail, Phase::Demos).unwrap_err();
    assert!(matches!(err, RegistryError::PhaseNotInRun { .. }) && err.to_string().contains("stage2, eval"), "{err}");
    reg.start_phase(&tail, Phase::Stage2).unwrap();
    reg.fail_phase(&tail, Phase::Stage2, "NaN in the value loss").unwrap();
    let failed = reg.set_run_status(&tail, RunStatus::Failed, Some("phase stage2 failed")).unwrap();
    assert_eq!(failed.error.as_deref(), Some("phase stage2 failed"));
    assert_eq!(reg.phase(&tail, Phase::Stage2).unwrap().error.as_deref(), Some("NaN in the value loss"));

    assert!(matches!(reg.run("nope"), Err(RegistryError::UnknownRun(_))));
    // An invalid spec never enters the registry.
    let mut bad = spec("bad");
    bad.ppo.batch_size = 300;
    let err = reg.create_run(&bad).unwrap_err();
    assert!(err.to_string().contains("`ppo.batch_size`"), "{err}");
}

#[test]
fn a_stale_running_run_is_found_for_resume() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("registry.sqlite");
    let id = {
        let reg = Registry::open(&path).unwrap();
        reg.create_run(&spec("idle")).unwrap();
        let id = reg.create_run(&spec("busy")).unwrap().id;
        reg.claim_run(&id, "learner-a").unwrap();
        reg.start_phase(&id, Phase::Demos).unwrap();
        id
        // The learner "crashes": the registry is dropped with the run running.
    };
    let reg = Registry::open(&path).unwrap();
    let stale = reg.stale_runs(Duration::ZERO).unwrap();
    assert_eq!(stale.iter().map(|r| r.id.as_str()).collect::<Vec<_>>(), vec![id.as_str()]);
    assert!(reg.stale_runs(Duration::from_secs(3600)).unwrap().is_empty(), "its heartbeat is fresh");
    let resumed = reg.claim_run(&id, "learner-b").unwrap();
    assert_eq!((resumed.status, resumed.attempts, resumed.owner.as_deref()), (RunStatus::Running, 2, Some("learner-b")));
    let phase = reg.start_phase(&id, Phase::Demos).unwrap();
    assert_eq!((phase.status, phase.attempts), (PhaseStatus::Running, 2));
    reg.heartbeat(&id).unwrap();
    assert_eq!(reg.runs_with_status(&[RunStatus::Queued]).unwrap().len(), 1);
}

#[test]
fn a_newer_schema_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("registry.sqlite");
    drop(Registry::open(&path).unwrap());
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch(&format!("PRAGMA user_version = {}", SCHEMA_VERSION + 1)).unwrap();
    drop(conn);
    let err = Registry::open(&path).err().expect("refused");
    assert!(matches!(err, RegistryError::SchemaTooNew { .. }), "{err}");
    assert!(err.to_string().contains("registry.sqlite"), "{err}");
}

/// A registry written before the `bc` phase (schema 1, its phases table checked against the five
/// old names) opens migrated: its runs and phases are all there, and a run with `bc` can be
/// registered.
#[test]
fn a_schema_1_registry_is_migrated_and_takes_bc_runs() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("registry.sqlite");
    {
        let reg = Registry::open(&path).unwrap();
        reg.create_run(&spec("old")).unwrap();
    }
    // Turn the file back into schema 1: the old CHECK list, as release 1 wrote it.
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch(
        "CREATE TABLE phases_v1 (run_id TEXT NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
            phase TEXT NOT NULL CHECK (phase IN ('demos','airl-pick','airl-place','stage2','eval')),
            position INTEGER NOT NULL,
            status TEXT NOT NULL CHECK (status IN ('pending','running','completed','failed','stopped')),
            started_unix_ms INTEGER, finished_unix_ms INTEGER, attempts INTEGER NOT NULL DEFAULT 0,
            metrics_json TEXT, error TEXT, PRIMARY KEY (run_id, phase));
         INSERT INTO phases_v1 SELECT * FROM phases; DROP TABLE phases; ALTER TABLE phases_v1 RENAME TO phases;
         PRAGMA user_version = 1;",
    )
    .unwrap();
    let err = conn.execute("INSERT INTO phases (run_id, phase, position, status) VALUES ('000001-old', 'bc', 9, 'pending')", []).unwrap_err();
    assert!(err.to_string().contains("CHECK"), "{err}");
    drop(conn);
    let reg = Registry::open(&path).unwrap();
    assert_eq!(reg.schema_version().unwrap(), SCHEMA_VERSION);
    assert_eq!(reg.phases("000001-old").unwrap().len(), 5);
    let mut with_bc = spec("new");
    with_bc.phases = vec![Phase::Demos, Phase::Bc, Phase::AirlPick];
    let run = reg.create_run(&with_bc).unwrap();
    let names: Vec<Phase> = reg.phases(&run.id).unwrap().into_iter().map(|p| p.phase).collect();
    assert_eq!(names, with_bc.phases);
}

fn flip_byte(path: &Path, at: usize) {
    let mut b = std::fs::read(path).unwrap();
    b[at] ^= 0x01;
    std::fs::write(path, b).unwrap();
}

#[test]
fn damaged_or_missing_artifacts_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let store = RunStore::open(dir.path()).unwrap();
    let id = store.create_run(&spec("chk")).unwrap().id;
    let entry = store.save(&id, None, "ckpt/ppo-000001.bin", &[7u8; 4096]).unwrap();
    assert_eq!(entry.sha256, pnp_cluster::registry::sha256_hex(&[7u8; 4096]));
    let path = store.artifacts.path_of(&id, "ckpt/ppo-000001.bin");
    assert_eq!(path, dir.path().join(&id).join("ckpt").join("ppo-000001.bin"));

    flip_byte(&path, 100);
    let err = store.load(&id, "ckpt/ppo-000001.bin").unwrap_err();
    assert!(matches!(err, StoreError::Artifact(ArtifactError::Damaged { .. })), "{err}");
    assert!(err.to_string().contains("ppo-000001.bin") && err.to_string().contains("damaged"), "{err}");
    assert!(store.artifacts.verify(&id).is_err());

    std::fs::remove_file(&path).unwrap();
    let err = store.load(&id, "ckpt/ppo-000001.bin").unwrap_err();
    assert!(matches!(err, StoreError::Artifact(ArtifactError::Missing { .. })) && err.to_string().contains("ppo-000001.bin"), "{err}");

    // Replaced behind the store's back, manifest and all: the registry's record still catches it.
    let other = store.save(&id, None, "report.json", b"{\"seated\": 0.7}").unwrap();
    let mpath = dir.path().join(&id).join("manifest.json");
    let forged = std::fs::read_to_string(&mpath).unwrap().replace(&other.sha256, &pnp_cluster::registry::sha256_hex(b"{\"seated\": 0.9}"));
    std::fs::write(&mpath, forged).unwrap();
    std::fs::write(store.artifacts.path_of(&id, "report.json"), b"{\"seated\": 0.9}").unwrap();
    assert!(store.artifacts.read(&id, "report.json").is_ok(), "the forged manifest agrees with the file");
    let err = store.load(&id, "report.json").unwrap_err();
    assert!(matches!(err, StoreError::Artifact(ArtifactError::Damaged { .. })) && err.to_string().contains("report.json"), "{err}");

    // A damaged manifest is named.
    std::fs::write(&mpath, b"{ not json").unwrap();
    let err = store.load(&id, "report.json").unwrap_err();
    assert!(err.to_string().contains("manifest.json"), "{err}");
    // Names that escape the run folder are refused.
    for bad in ["../other/x", "/abs", "a//b", ".hidden", "manifest.json"] {
        assert!(matches!(store.artifacts.write(&id, bad, b"x"), Err(ArtifactError::InvalidName { .. })), "{bad}");
    }
}

/// A damaged artifact set aside leaves the manifest and the registry, keeps its bytes under a
/// `.damaged-*` name, and leaves the rest of the run verifying; its name can be written again.
#[test]
fn a_damaged_artifact_is_set_aside_and_kept() {
    let dir = tempfile::tempdir().unwrap();
    let store = RunStore::open(dir.path()).unwrap();
    let id = store.create_run(&spec("aside")).unwrap().id;
    store.save(&id, None, "ckpt/ppo-000001.bin", &[1u8; 512]).unwrap();
    store.save(&id, None, "ckpt/ppo-000002.bin", &[2u8; 512]).unwrap();
    let path = store.artifacts.path_of(&id, "ckpt/ppo-000002.bin");
    flip_byte(&path, 10);
    assert!(store.artifacts.verify(&id).is_err());
    let aside = store.set_aside(&id, "ckpt/ppo-000002.bin").unwrap().expect("the file is kept");
    assert!(aside.file_name().unwrap().to_str().unwrap().starts_with("ppo-000002.bin.damaged-"), "{}", aside.display());
    let mut damaged = [2u8; 512];
    damaged[10] ^= 0x01;
    assert_eq!(std::fs::read(&aside).unwrap(), damaged, "the damaged bytes are kept as they were");
    assert!(!path.exists());
    let rest: Vec<String> = store.artifacts.verify(&id).expect("the rest verifies").into_iter().map(|e| e.name).collect();
    assert!(rest.contains(&"ckpt/ppo-000001.bin".to_string()) && !rest.iter().any(|n| n.contains("000002")), "{rest:?}");
    assert!(store.registry.artifact(&id, "ckpt/ppo-000002.bin").unwrap().is_none());
    assert!(store.artifacts.manifest(&id).unwrap().latest("ckpt/ppo-").unwrap().name.ends_with("000001.bin"));
    assert!(matches!(store.load(&id, "ckpt/ppo-000002.bin"), Err(StoreError::Artifact(ArtifactError::NotInManifest { .. }))));
    store.save(&id, None, "ckpt/ppo-000002.bin", &[3u8; 512]).unwrap();
    assert_eq!(store.load(&id, "ckpt/ppo-000002.bin").unwrap(), vec![3u8; 512]);
    assert!(matches!(store.set_aside(&id, "ckpt/nope"), Err(StoreError::Artifact(ArtifactError::NotInManifest { .. }))));
}

#[test]
fn a_saved_artifact_is_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let store = RunStore::open(dir.path()).unwrap();
    let id = store.create_run(&spec("once")).unwrap().id;
    store.save(&id, Some(Phase::Demos), "demos/pick.safetensors", b"v1").unwrap();
    let err = store.save(&id, Some(Phase::Demos), "demos/pick.safetensors", b"v2").unwrap_err();
    assert!(matches!(err, StoreError::Artifact(ArtifactError::AlreadyExists { .. })) && err.to_string().contains("pick.safetensors"), "{err}");
    assert_eq!(store.load(&id, "demos/pick.safetensors").unwrap(), b"v1");
    // Saving the same bytes again is refused too (the registry already has it).
    assert!(store.save(&id, Some(Phase::Demos), "demos/pick.safetensors", b"v1").is_err());
}

#[test]
fn an_interrupted_write_leaves_the_saved_artifacts_intact() {
    let dir = tempfile::tempdir().unwrap();
    let store = RunStore::open(dir.path()).unwrap();
    let id = store.create_run(&spec("crash")).unwrap().id;
    store.save(&id, None, "ckpt/ppo-000001.bin", b"the saved checkpoint").unwrap();
    let manifest_before = std::fs::read(dir.path().join(&id).join("manifest.json")).unwrap();

    // 1. Died while writing the temporary file (what `write_atomic` writes before its rename),
    //    for the artifact and for the manifest.
    let ckpt_dir = dir.path().join(&id).join("ckpt");
    for folder in [ckpt_dir.clone(), dir.path().join(&id)] {
        let mut tmp = tempfile::NamedTempFile::new_in(&folder).unwrap();
        std::io::Write::write_all(&mut tmp, b"half a fi").unwrap();
        tmp.keep().unwrap();
    }
    // 2. Died after renaming a new artifact, before the manifest named it.
    std::fs::write(ckpt_dir.join("ppo-000002.bin"), b"uncommitted").unwrap();

    assert_eq!(std::fs::read(dir.path().join(&id).join("manifest.json")).unwrap(), manifest_before);
    assert_eq!(store.load(&id, "ckpt/ppo-000001.bin").unwrap(), b"the saved checkpoint");
    let err = store.load(&id, "ckpt/ppo-000002.bin").unwrap_err();
    assert!(matches!(err, StoreError::Artifact(ArtifactError::NotInManifest { .. })) && err.to_string().contains("ppo-000002.bin"), "{err}");
    assert_eq!(store.artifacts.verify(&id).unwrap().len(), 2, "spec.json and the saved checkpoint");
    // The restarted writer writes the uncommitted artifact again.
    store.save(&id, None, "ckpt/ppo-000002.bin", b"committed now").unwrap();
    assert_eq!(store.load(&id, "ckpt/ppo-000002.bin").unwrap(), b"committed now");
    assert_eq!(store.load(&id, "ckpt/ppo-000001.bin").unwrap(), b"the saved checkpoint");

    // 3. Died after the manifest's commit, before the registry heard of it.
    store.artifacts.write(&id, "ckpt/ppo-000003.bin", b"third").unwrap();
    let err = store.load(&id, "ckpt/ppo-000003.bin").unwrap_err();
    assert!(matches!(err, StoreError::Unrecorded { .. }) && err.to_string().contains("ppo-000003.bin"), "{err}");
    assert!(store.save(&id, None, "ckpt/ppo-000003.bin", b"other bytes").is_err(), "a committed name keeps its bytes");
    store.save(&id, None, "ckpt/ppo-000003.bin", b"third").unwrap();
    assert_eq!(store.load(&id, "ckpt/ppo-000003.bin").unwrap(), b"third");
    let manifest = store.artifacts.manifest(&id).unwrap();
    assert_eq!(manifest.latest("ckpt/ppo-").unwrap().name, "ckpt/ppo-000003.bin");
    assert!(manifest.latest("airl-pick/").is_none());

    // 4. The same crash, found by a restarted learner: `reconcile` records what the manifest
    // committed (bytes checked first), with its phase from the name.
    store.artifacts.write(&id, "airl-pick/ppo-000004.ckpt", b"fourth").unwrap();
    assert!(matches!(store.load(&id, "airl-pick/ppo-000004.ckpt").unwrap_err(), StoreError::Unrecorded { .. }));
    assert_eq!(store.reconcile(&id).unwrap(), vec!["airl-pick/ppo-000004.ckpt".to_string()]);
    assert_eq!(store.load(&id, "airl-pick/ppo-000004.ckpt").unwrap(), b"fourth");
    assert_eq!(store.registry.artifact(&id, "airl-pick/ppo-000004.ckpt").unwrap().unwrap().phase, Some(Phase::AirlPick));
    assert!(store.reconcile(&id).unwrap().is_empty(), "nothing left to record");
    // A committed file damaged before the reconcile is refused, not recorded.
    store.artifacts.write(&id, "airl-pick/ppo-000005.ckpt", b"fifth").unwrap();
    std::fs::write(store.artifacts.path_of(&id, "airl-pick/ppo-000005.ckpt"), b"fifty").unwrap();
    assert!(store.reconcile(&id).is_err());
    assert!(store.registry.artifact(&id, "airl-pick/ppo-000005.ckpt").unwrap().is_none());
}

const CHILD_ROOT: &str = "PNP_REGISTRY_TEST_CHILD_ROOT";

/// The child of `a_killed_writer_loses_nothing_committed`: saves checkpoints until killed.
#[test]
#[ignore = "run by a_killed_writer_loses_nothing_committed as a child process"]
fn child_writer_until_killed() {
    let Ok(root) = std::env::var(CHILD_ROOT) else { return };
    let store = RunStore::open(&root).unwrap();
    let id = store.create_run(&spec("killed")).unwrap().id;
    store.registry.claim_run(&id, "child").unwrap();
    store.registry.start_phase(&id, Phase::Demos).unwrap();
    let mut state = 0x1234_5678_9abc_def0u64;
    for step in 0.. {
        let bytes: Vec<u8> = (0..256 * 1024)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                state as u8
            })
            .collect();
        store.save(&id, Some(Phase::Demos), &format!("ckpt/step-{step:06}.bin"), &bytes).unwrap();
    }
}

#[test]
fn a_killed_writer_loses_nothing_committed() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "child_writer_until_killed", "--test-threads=1"])
        .env(CHILD_ROOT, dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let run_dir = dir.path().join("000001-killed");
    let started = Instant::now();
    loop {
        let n = std::fs::read(run_dir.join("manifest.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .map_or(0, |m| m["artifacts"].as_object().map_or(0, |a| a.len()));
        if n >= 6 {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(30), "the child wrote {n} artifacts in 30 s");
        assert!(child.try_wait().unwrap().is_none(), "the child exited early");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL, mid-write most likely
    child.wait().unwrap();

    let store = RunStore::open(dir.path()).unwrap();
    let id = "000001-killed";
    let committed = store.artifacts.verify(id).expect("every committed artifact reads back with its checksum");
    assert!(committed.len() >= 6);
    let recorded = store.registry.artifacts(id).unwrap();
    for r in &recorded {
        let m = committed.iter().find(|e| e.name == r.entry.name).expect("the registry records only committed artifacts");
        assert_eq!(m.sha256, r.entry.sha256);
        store.load(id, &r.entry.name).unwrap();
    }
    assert!(committed.len() - recorded.len() <= 1, "at most the artifact in flight is committed but unrecorded");
    // The run is left running, found for resume; the lock died with the child.
    assert_eq!(store.registry.stale_runs(Duration::ZERO).unwrap().len(), 1);
    store.registry.claim_run(id, "parent").unwrap();
    store.save(id, Some(Phase::Demos), "ckpt/after-restart.bin", b"ok").unwrap();
    assert_eq!(store.load(id, "ckpt/after-restart.bin").unwrap(), b"ok");
}

#[test]
fn readers_see_whole_commits_while_a_writer_commits() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("registry.sqlite");
    drop(Registry::open(&path).unwrap());
    const RUNS: usize = 60;
    // The most runs any reader has seen. For its first few commits the writer waits until a
    // reader has seen the one it just made, so that readers certainly run while the writer is
    // still committing (without this, a writer scheduled first on a loaded machine can finish
    // before any reader starts, and the test would depend on the scheduler).
    const HANDSHAKES: usize = 5;
    let seen = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let writer = {
        let path = path.clone();
        let seen = seen.clone();
        std::thread::spawn(move || {
            let reg = Registry::open(&path).unwrap();
            for i in 0..RUNS {
                let id = reg.create_run(&spec(&format!("c{i}"))).unwrap().id;
                reg.claim_run(&id, "w").unwrap();
                reg.start_phase(&id, Phase::Demos).unwrap();
                reg.complete_phase(&id, Phase::Demos, &json!({"i": i})).unwrap();
                if i < HANDSHAKES {
                    // (A reader that failed drops its handle; the writer then stops waiting.)
                    while seen.load(std::sync::atomic::Ordering::Acquire) <= i && std::sync::Arc::strong_count(&seen) > 2 {
                        std::thread::yield_now();
                    }
                }
            }
        })
    };
    let readers: Vec<_> = (0..3)
        .map(|_| {
            let path = path.clone();
            let seen = seen.clone();
            std::thread::spawn(move || {
                let reg = Registry::open(&path).unwrap();
                let mut last = 0;
                let mut partial_reads = 0;
                loop {
                    let runs = reg.list_runs().expect("a reader never fails (WAL: no SQLITE_BUSY for readers)");
                    assert!(runs.len() >= last, "runs never disappear");
                    last = runs.len();
                    seen.fetch_max(last, std::sync::atomic::Ordering::AcqRel);
                    for r in runs.iter().rev().take(2) {
                        // A run is created with all of its phases in one transaction.
                        assert_eq!(reg.phases(&r.id).unwrap().len(), 5, "a run seen without its phases");
                    }
                    if 0 < last && last < RUNS {
                        partial_reads += 1;
                    }
                    if last == RUNS && runs.last().unwrap().status == RunStatus::Running {
                        let p = reg.phase(&runs.last().unwrap().id, Phase::Demos).unwrap();
                        if p.status == PhaseStatus::Completed {
                            return partial_reads;
                        }
                    }
                }
            })
        })
        .collect();
    writer.join().unwrap();
    let partial: Vec<usize> = readers.into_iter().map(|r| r.join().unwrap()).collect();
    assert!(partial.iter().any(|&n| n > 0), "no reader ran while the writer was committing: {partial:?}");
}
