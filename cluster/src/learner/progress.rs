//! Progress reports of the active run, for `WatchRun` and the logs: the newest report is kept
//! (a slow watcher gets the newest, never a backlog).

use std::collections::BTreeMap;
use std::sync::Mutex;

use pnp_common::runspec::Phase;
use pnp_proto::v1 as pb;
use tokio::sync::watch;

pub struct Progress {
    tx: watch::Sender<Option<(String, pb::Progress)>>,
    run: Mutex<String>,
}

impl Default for Progress {
    fn default() -> Self {
        Progress { tx: watch::channel(None).0, run: Mutex::new(String::new()) }
    }
}

impl Progress {
    pub fn set_run(&self, run_id: &str) {
        *self.run.lock().unwrap() = run_id.to_string();
    }

    /// The newest progress report, if it belongs to `run_id`.
    pub fn latest(&self, run_id: &str) -> Option<pb::Progress> {
        self.tx.borrow().as_ref().filter(|(r, _)| r == run_id).map(|(_, p)| p.clone())
    }

    pub fn subscribe(&self) -> watch::Receiver<Option<(String, pb::Progress)>> {
        self.tx.subscribe()
    }

    fn send(&self, p: pb::Progress) {
        let run = self.run.lock().unwrap().clone();
        self.tx.send_replace(Some((run, p)));
    }

    pub fn episodes(&self, what: &str, done: u64, total: u64) {
        let mut metrics = BTreeMap::new();
        metrics.insert("episodes_done".to_string(), done as f64);
        metrics.insert("episodes_total".to_string(), total as f64);
        self.send(pb::Progress { phase: what.to_string(), metrics: metrics.into_iter().collect(), ..Default::default() });
    }

    #[allow(clippy::too_many_arguments)]
    pub fn update(&self, phase: Phase, env_steps: u64, updates: u64, policy_version: u64, sps: f64, lag: f64, diag: &[(String, f64)]) {
        let reward_net_version = diag.iter().find(|(k, _)| k == "reward_net_version").map_or(0, |(_, v)| *v as u64);
        tracing::info!(phase = phase.as_str(), env_steps, updates, policy_version, env_steps_per_s = format!("{sps:.0}"), "update");
        self.send(pb::Progress {
            phase: phase.as_str().to_string(),
            env_steps,
            updates,
            policy_version,
            reward_net_version,
            env_steps_per_s: sps,
            policy_lag_mean: lag,
            metrics: diag.iter().filter(|(_, v)| v.is_finite()).cloned().collect(),
        });
    }
}
