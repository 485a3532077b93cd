//! `pnp bench cluster`: end-to-end training speed of the embedded cluster (real processes,
//! iceoryx2) against the raw speed of one workcell, measured in the same run.
//!
//! Each configuration trains the `airl-pick` phase (the heaviest round: rollout, discriminator
//! labelling, PPO update, discriminator training) for a few rounds of 2048 steps per workcell and
//! reads the phase's own scalars: env steps per second over the phase, the learner's busy
//! fraction (labelling, update, publishing, discriminator training), and the mean policy lag.

use std::path::Path;

use anyhow::Context;
use serde_json::{json, Value};

use crate::ctl::{status_name, Ctl};
use crate::embedded::start_cluster;

pub struct BenchClusterOpts {
    /// PPO rounds per configuration.
    pub rounds: u64,
    pub actors: Vec<usize>,
}

impl Default for BenchClusterOpts {
    fn default() -> Self {
        BenchClusterOpts { rounds: 6, actors: vec![1, 2] }
    }
}

/// The last value of each scalar of `phase` in a run's `scalars.csv`.
fn last_scalars(csv_path: &Path, phase: &str) -> anyhow::Result<std::collections::BTreeMap<String, f64>> {
    let mut out = std::collections::BTreeMap::new();
    let mut r = csv::Reader::from_path(csv_path).with_context(|| format!("reading {}", csv_path.display()))?;
    for row in r.records() {
        let row = row?;
        if let (Some(tag), Some(v)) = (row.get(2), row.get(3)) {
            if let Some(name) = tag.strip_prefix(&format!("{phase}/")) {
                out.insert(name.to_string(), v.parse::<f64>().unwrap_or(f64::NAN));
            }
        }
    }
    Ok(out)
}

fn one(exe: &Path, actors: usize, mode: &str, rounds: u64) -> anyhow::Result<Value> {
    let dir = tempfile::tempdir()?;
    let lag = if mode == "async" { "max_policy_lag = 1" } else { "" };
    let spec = format!(
        "name = \"bench\"\nphases = [\"demos\", \"airl-pick\"]\n[cluster]\nactors = {actors}\nmode = \"{mode}\"\n{lag}\n[demos]\npick_episodes = 2\nplace_episodes = 1\n[airl]\ntotal_timesteps_pick = {}\n",
        rounds * 2048 * actors as u64
    );
    let spec_path = dir.path().join("bench.toml");
    std::fs::write(&spec_path, spec)?;
    let runs = dir.path().join("runs");
    let cluster = start_cluster(exe, &runs, actors, "iceoryx2", "human")?;
    let c = Ctl::connect(&cluster.control_url, Some(cluster.token.clone()))?;
    let run = c.start(&spec_path.display().to_string())?;
    let last = c.watch(&run.run_id, |_| {})?;
    anyhow::ensure!(status_name(last.status) == "completed", "bench run {}: {}", status_name(last.status), last.error);
    drop(cluster);
    let s = last_scalars(&runs.join(&run.run_id).join("logs/scalars.csv"), "airl-pick")?;
    let get = |k: &str| s.get(k).copied().unwrap_or(f64::NAN);
    Ok(json!({
        "actors": actors,
        "mode": mode,
        "env_steps": rounds * 2048 * actors as u64,
        "env_steps_per_sec": get("env_steps_per_s"),
        "learner_busy_fraction": get("learner_busy_fraction"),
        "policy_lag_mean": get("policy_lag"),
        "update_s": get("time/update_s"),
        "wait_s": get("time/wait_s"),
    }))
}

pub fn bench_cluster(opts: &BenchClusterOpts) -> anyhow::Result<Value> {
    let exe = std::env::current_exe()?;
    let raw = pnp_actor::bench::bench_env("smooth", 6000, 1).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut rows = Vec::new();
    for &n in &opts.actors {
        for mode in ["sync", "async"] {
            rows.push(one(&exe, n, mode, opts.rounds)?);
        }
    }
    let one_actor = |mode: &str| rows.iter().find(|r| r["actors"] == 1 && r["mode"] == mode).and_then(|r| r["env_steps_per_sec"].as_f64());
    let ratio = |mode| one_actor(mode).map(|v| v / raw.env_steps_per_sec);
    Ok(json!({
        "raw_workcell_env_steps_per_sec": raw.env_steps_per_sec,
        "runs": rows,
        "one_actor_sync_vs_raw": ratio("sync"),
        "one_actor_async_vs_raw": ratio("async"),
        "aim_one_actor_vs_raw": 0.8,
    }))
}
