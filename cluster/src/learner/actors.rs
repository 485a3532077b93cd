//! The learner's side of Register, Heartbeat and ClaimEpisodes: who is alive, what work is
//! handed out, and which episodes are claimed and done. Shared between the gRPC server's
//! threads and the coordinator.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pnp_common::assignment::Assignment;
use pnp_proto::v1::{self as pb};
use pnp_transport::grpc::ActorControl;
use tonic::Status;

pub const HEARTBEAT_INTERVAL_MS: u32 = 500;

/// An episode handed back this many times (its actor failed or died while running it, each
/// time) fails the phase instead of going round forever: the workcell is deterministic, so an
/// episode that fails with a workcell error fails the same way on every actor.
pub const MAX_EPISODE_ATTEMPTS: u32 = 3;

struct ActorEntry {
    name: String,
    last_seen: Instant,
    /// The epoch the actor registered for.
    epoch: u64,
    policy_version: u64,
    env_steps: u64,
}

/// Episode indices of an episode assignment: free, claimed by an actor, or done.
#[derive(Default)]
struct EpisodePool {
    free: BTreeSet<u64>,
    claimed: BTreeMap<u64, u32>,
    done: BTreeSet<u64>,
    total: u64,
    /// How often each episode was handed back unfinished.
    handed_back: BTreeMap<u64, u32>,
}

impl EpisodePool {
    /// Returns the episodes `actor` held to the free pool, counting the attempt.
    fn hand_back(&mut self, actor: u32) {
        let back: Vec<u64> = self.claimed.iter().filter(|(_, who)| **who == actor).map(|(i, _)| *i).collect();
        for i in back {
            self.claimed.remove(&i);
            self.free.insert(i);
            *self.handed_back.entry(i).or_default() += 1;
        }
    }
}

#[derive(Default)]
struct State {
    ids: BTreeMap<String, u32>,
    actors: BTreeMap<u32, ActorEntry>,
    assignment: Option<Assignment>,
    epoch: u64,
    pool: EpisodePool,
    latest_policy: u64,
    dropped: u64,
    /// An actor registered since the coordinator last published weights.
    joined: bool,
}

/// Live actors and the current assignment.
pub struct Actors {
    state: Mutex<State>,
    pub heartbeat_timeout: Duration,
    pub shm_namespace: String,
}

impl Actors {
    pub fn new(heartbeat_timeout: Duration, shm_namespace: String) -> Arc<Actors> {
        Arc::new(Actors { state: Mutex::new(State::default()), heartbeat_timeout, shm_namespace })
    }

    /// Hands out new work (a new epoch); `episodes` > 0 for episode work. Actors learn of it
    /// with their next heartbeat and register again.
    pub fn assign(&self, mut a: Assignment, episodes: u64) -> u64 {
        let mut s = self.state.lock().unwrap();
        s.epoch += 1;
        a.epoch = s.epoch;
        s.assignment = Some(a);
        s.pool = EpisodePool { free: (0..episodes).collect(), total: episodes, ..Default::default() };
        s.epoch
    }

    /// No work: actors idle (registration answers UNAVAILABLE, they retry).
    pub fn clear(&self) {
        let mut s = self.state.lock().unwrap();
        s.epoch += 1;
        s.assignment = None;
        s.pool = EpisodePool::default();
    }

    pub fn set_latest_policy(&self, v: u64) {
        self.state.lock().unwrap().latest_policy = v;
    }

    /// Marks an episode done (its chunk arrived); false if it was done already (a duplicate).
    pub fn episode_done(&self, i: u64) -> bool {
        let mut s = self.state.lock().unwrap();
        s.pool.claimed.remove(&i);
        s.pool.free.remove(&i);
        i < s.pool.total && s.pool.done.insert(i)
    }

    /// Drops actors silent for longer than the heartbeat timeout and returns their episodes
    /// to the pool. Returns the ids still alive on the current epoch.
    pub fn sweep(&self) -> Vec<u32> {
        let mut s = self.state.lock().unwrap();
        let timeout = self.heartbeat_timeout;
        let dead: Vec<u32> = s.actors.iter().filter(|(_, a)| a.last_seen.elapsed() > timeout).map(|(id, _)| *id).collect();
        for id in &dead {
            let a = s.actors.remove(id).expect("listed");
            tracing::warn!(actor_id = id, name = %a.name, "actor silent past the heartbeat timeout; dropped");
            s.dropped += 1;
            s.pool.hand_back(*id);
        }
        let epoch = s.epoch;
        s.actors.iter().filter(|(_, a)| a.epoch == epoch).map(|(id, _)| *id).collect()
    }

    /// Whether an actor registered since the last call: the coordinator then publishes the
    /// current weights again, so a newcomer is not left waiting for a publication (iceoryx2
    /// hands its history to a new subscriber only when the publisher next acts, and a
    /// synchronous round waits for that newcomer).
    pub fn take_joined(&self) -> bool {
        std::mem::take(&mut self.state.lock().unwrap().joined)
    }

    /// The first episode handed back [`MAX_EPISODE_ATTEMPTS`] times, with its count: the phase
    /// cannot complete.
    pub fn failing_episode(&self) -> Option<(u64, u32)> {
        let s = self.state.lock().unwrap();
        s.pool.handed_back.iter().find(|(i, n)| **n >= MAX_EPISODE_ATTEMPTS && !s.pool.done.contains(i)).map(|(i, n)| (*i, *n))
    }

    pub fn dropped(&self) -> u64 {
        self.state.lock().unwrap().dropped
    }

    pub fn live(&self) -> usize {
        self.state.lock().unwrap().actors.len()
    }
}

impl ActorControl for Actors {
    fn register(&self, req: pb::RegisterRequest) -> Result<pb::RegisterResponse, Status> {
        let mut s = self.state.lock().unwrap();
        let Some(a) = s.assignment.clone() else {
            return Err(Status::unavailable("no run is active on this learner; retry later"));
        };
        if !req.layout_hash.is_empty() && req.layout_hash != a.layout_hash {
            return Err(Status::failed_precondition(format!("observation layout hash {}, the run uses {}", req.layout_hash, a.layout_hash)));
        }
        if req.actor_name.is_empty() {
            return Err(Status::invalid_argument("`actor_name` is empty"));
        }
        let next = s.ids.len() as u32;
        let id = *s.ids.entry(req.actor_name.clone()).or_insert(next);
        let epoch = s.epoch;
        // A re-registration hands back what the old session held.
        s.pool.hand_back(id);
        s.actors.insert(id, ActorEntry { name: req.actor_name.clone(), last_seen: Instant::now(), epoch, policy_version: 0, env_steps: 0 });
        s.joined = true;
        tracing::info!(actor_id = id, name = %req.actor_name, epoch, "actor registered");
        let env_config_json = a.env_config.to_string();
        Ok(pb::RegisterResponse {
            actor_id: id,
            run_id: a.run_id.clone(),
            env_config_json,
            base_seed: 0,
            chunk_steps: match &a.work {
                pnp_common::assignment::Work::Train { rollout_steps, .. } => *rollout_steps,
                _ => 0,
            },
            heartbeat_interval_ms: HEARTBEAT_INTERVAL_MS,
            heartbeat_timeout_ms: self.heartbeat_timeout.as_millis() as u32,
            mode: a.work.mode().to_string(),
            assignment_json: serde_json::to_string(&a).expect("assignment serializes"),
            assignment_epoch: epoch,
            shm_namespace: self.shm_namespace.clone(),
        })
    }

    fn heartbeat(&self, req: pb::HeartbeatRequest) -> Result<pb::HeartbeatResponse, Status> {
        let mut s = self.state.lock().unwrap();
        let (epoch, latest) = (s.epoch, s.latest_policy);
        let Some(a) = s.actors.get_mut(&req.actor_id) else {
            // Dropped after a timeout (or the learner restarted): register again.
            return Ok(pb::HeartbeatResponse { keep_running: false, latest_policy_version: latest, assignment_epoch: epoch });
        };
        a.last_seen = Instant::now();
        a.policy_version = req.policy_version;
        a.env_steps = req.env_steps;
        Ok(pb::HeartbeatResponse { keep_running: true, latest_policy_version: latest, assignment_epoch: epoch })
    }

    fn claim_episodes(&self, req: pb::ClaimEpisodesRequest) -> Result<pb::ClaimEpisodesResponse, Status> {
        let mut s = self.state.lock().unwrap();
        if req.assignment_epoch != s.epoch {
            return Err(Status::failed_precondition(format!("assignment {} is over; the current one is {}", req.assignment_epoch, s.epoch)));
        }
        if !s.actors.contains_key(&req.actor_id) {
            return Err(Status::failed_precondition(format!("actor {} is not registered", req.actor_id)));
        }
        let take: Vec<u64> = s.pool.free.iter().take(req.max.max(1) as usize).copied().collect();
        for i in &take {
            s.pool.free.remove(i);
            s.pool.claimed.insert(*i, req.actor_id);
        }
        let finished = s.pool.done.len() as u64 == s.pool.total;
        Ok(pb::ClaimEpisodesResponse { episodes: take, finished })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pnp_common::assignment::Work;
    use pnp_common::DemoPhase;
    use pnp_common::runspec::Phase;

    fn expert_work(actors: &Actors, episodes: u64) -> u64 {
        let a = Assignment {
            run_id: "r".into(),
            phase: Phase::Demos,
            epoch: 0,
            layout: "thesis".into(),
            layout_hash: String::new(),
            env_config: serde_json::json!({}),
            work: Work::Expert { demo_phase: DemoPhase::Pick, seed: 1, episodes, noise: Default::default() },
        };
        actors.assign(a, episodes)
    }

    fn register(actors: &Actors, name: &str) -> u32 {
        actors.register(pb::RegisterRequest { actor_name: name.into(), ..Default::default() }).unwrap().actor_id
    }

    fn claim(actors: &Actors, id: u32, epoch: u64) -> Vec<u64> {
        actors.claim_episodes(pb::ClaimEpisodesRequest { actor_id: id, assignment_epoch: epoch, max: 1, ..Default::default() }).unwrap().episodes
    }

    #[test]
    fn an_episode_that_keeps_failing_is_reported_after_the_last_attempt() {
        let actors = Actors::new(Duration::from_secs(60), "ns".into());
        let epoch = expert_work(&actors, 2);
        let id = register(&actors, "a");
        for attempt in 1..=MAX_EPISODE_ATTEMPTS {
            assert_eq!(actors.failing_episode(), None, "before attempt {attempt}");
            assert_eq!(claim(&actors, id, epoch), vec![0], "attempt {attempt} gets episode 0 again");
            // The actor failed in episode 0 and registers again: the episode goes back.
            assert_eq!(register(&actors, "a"), id);
        }
        assert_eq!(actors.failing_episode(), Some((0, MAX_EPISODE_ATTEMPTS)));
    }

    #[test]
    fn a_finished_episode_is_not_failing_and_a_new_assignment_forgets_the_count() {
        let actors = Actors::new(Duration::from_secs(60), "ns".into());
        let epoch = expert_work(&actors, 2);
        let id = register(&actors, "a");
        for _ in 1..MAX_EPISODE_ATTEMPTS {
            claim(&actors, id, epoch);
            register(&actors, "a");
        }
        // The last attempt succeeds.
        assert_eq!(claim(&actors, id, epoch), vec![0]);
        assert!(actors.episode_done(0));
        register(&actors, "a");
        assert_eq!(actors.failing_episode(), None);
        // An actor killed twice in the same episode of one assignment, and once in the next.
        let epoch = expert_work(&actors, 1);
        for _ in 1..MAX_EPISODE_ATTEMPTS {
            claim(&actors, id, epoch);
            register(&actors, "a");
        }
        let epoch = expert_work(&actors, 1);
        claim(&actors, id, epoch);
        register(&actors, "a");
        assert_eq!(actors.failing_episode(), None);
    }
}
