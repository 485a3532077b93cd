//! Weights keep reaching actors over iceoryx2 while actors and learners are killed with
//! SIGKILL and restarted, as the soak (`pnp bench soak`) does to a real run: every process here
//! is this test binary re-run in a role, so each kill leaves a dead iceoryx2 node behind.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use pnp_proto::{ChunkMeta, LayoutHash, NetKind, RolloutChunk};
use pnp_transport::shm::ShmTransport;
use pnp_transport::{ActorEnd, LearnerEnd, StreamSpec, Transport};

const LAYOUT: LayoutHash = LayoutHash(0x5eed_0000_0000_0b5e);
const ROLE_ENV: &str = "PNP_SHM_KILLS_ROLE";

fn spec() -> StreamSpec {
    StreamSpec::new(LAYOUT, 11, 5)
}

fn blob(v: u64) -> Vec<u8> {
    pnp_proto::weights::encode(NetKind::Policy, LAYOUT, v, &vec![v as u8; 560_000]).unwrap()
}

/// Runs only as a child: `learner:<ns>:<first version>` publishes a new version every 20 ms
/// and takes chunks; `actor:<ns>` prints each new version it receives and sends a chunk.
#[test]
fn role() {
    let Ok(role) = std::env::var(ROLE_ENV) else { return };
    let mut parts = role.split(':');
    let (kind, ns) = (parts.next().unwrap(), parts.next().unwrap());
    let t = ShmTransport::new(ns, spec());
    if kind == "learner" {
        let mut learner = { t }.bind_learner().unwrap();
        let mut v: u64 = parts.next().unwrap().parse().unwrap();
        loop {
            learner.publish_weights(&blob(v)).unwrap();
            v += 1;
            let until = Instant::now() + Duration::from_millis(20);
            while let Some(left) = until.checked_duration_since(Instant::now()) {
                let _ = learner.recv_chunk(left);
            }
        }
    }
    let mut actor = t.connect_actor(1).unwrap();
    let mut have = 0;
    let mut out = std::io::stdout();
    for seq in 0.. {
        if let Some(w) = actor.wait_weights(have, Duration::from_millis(200)).unwrap() {
            have = w.version;
            writeln!(out, "v {have}").unwrap();
            out.flush().unwrap();
            let meta = ChunkMeta { layout_hash: LAYOUT, policy_version: have, reward_net_version: 0, actor_id: 1, env_index: 0, sequence: seq };
            // A learner killed meanwhile makes this time out; the loop goes on waiting.
            let _ = actor.publish_chunk(&RolloutChunk::synthetic(meta, 64, 11, 5, seq));
        }
    }
}

struct Proc {
    child: Child,
}

impl Proc {
    fn spawn(role: String, versions: Option<mpsc::Sender<u64>>) -> Proc {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "role", "--nocapture", "--test-threads=1", "--quiet"])
            .env(ROLE_ENV, role)
            .stdout(if versions.is_some() { Stdio::piped() } else { Stdio::null() })
            .spawn()
            .unwrap();
        if let Some(tx) = versions {
            let stdout = child.stdout.take().unwrap();
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                    if let Some(v) = line.strip_prefix("v ").and_then(|v| v.parse().ok()) {
                        let _ = tx.send(v);
                    }
                }
            });
        }
        Proc { child }
    }

    fn kill(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits until the actor reports a version at or above `at_least`.
fn reaches(rx: &mpsc::Receiver<u64>, at_least: u64, within: Duration, what: &str) {
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.checked_duration_since(Instant::now()).unwrap_or_else(|| panic!("{what}: no version >= {at_least} within {within:?}"));
        match rx.recv_timeout(left) {
            Ok(v) if v >= at_least => return,
            Ok(_) => {}
            Err(_) => panic!("{what}: no version >= {at_least} within {within:?}"),
        }
    }
}

#[test]
fn weights_reach_restarted_actors_and_learners_across_kills() {
    let ns = format!("test-kills-{}", std::process::id());
    let mut incarnation = 1;
    let mut learner = Some(Proc::spawn(format!("learner:{ns}:{}", incarnation * 1_000_000), None));
    let (mut tx, mut rx) = mpsc::channel();
    let mut actor = Some(Proc::spawn(format!("actor:{ns}"), Some(tx.clone())));
    reaches(&rx, 1_000_000, Duration::from_secs(20), "first start");
    // A fixed schedule: mostly actor kills, every third a learner kill (as in the soak).
    let mut state: u64 = 0x9e37_79b9_7f4a_7c15;
    for kill in 0..24 {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        std::thread::sleep(Duration::from_millis(50 + (state >> 33) % 300));
        if kill % 3 == 2 {
            learner.take().unwrap().kill();
            incarnation += 1;
            learner = Some(Proc::spawn(format!("learner:{ns}:{}", incarnation * 1_000_000), None));
            reaches(&rx, incarnation * 1_000_000, Duration::from_secs(10), &format!("kill {kill}: the running actor after a learner restart"));
        } else {
            actor.take().unwrap().kill();
            (tx, rx) = mpsc::channel();
            actor = Some(Proc::spawn(format!("actor:{ns}"), Some(tx.clone())));
            reaches(&rx, incarnation * 1_000_000, Duration::from_secs(10), &format!("kill {kill}: a restarted actor"));
        }
        // And the versions keep coming, not only the history sample.
        let now = rx.recv_timeout(Duration::from_secs(5)).unwrap_or_else(|_| panic!("kill {kill}: versions stopped"));
        reaches(&rx, now + 5, Duration::from_secs(10), &format!("kill {kill}: later versions"));
    }
    drop(tx);
}
