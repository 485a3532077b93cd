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
    /// Workcells stepped by each actor.
    pub workcells: usize,
    /// `iceoryx2` and/or `grpc`.
    pub transports: Vec<String>,
}

impl Default for BenchClusterOpts {
    fn default() -> Self {
        BenchClusterOpts { rounds: 6, actors: vec![1, 2], workcells: 1, transports: vec!["iceoryx2".into()] }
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

fn one(exe: &Path, actors: usize, workcells: usize, transport: &str, mode: &str, rounds: u64) -> anyhow::Result<Value> {
    let dir = tempfile::tempdir()?;
    let lag = if mode == "async" { "max_policy_lag = 1" } else { "" };
    let envs = (actors * workcells) as u64;
    let spec = format!(
        "name = \"bench\"\nphases = [\"demos\", \"airl-pick\"]\n[cluster]\nactors = {actors}\nworkcells_per_actor = {workcells}\ntransport = \"{transport}\"\nmode = \"{mode}\"\n{lag}\n[demos]\npick_episodes = 2\nplace_episodes = 1\n[airl]\ntotal_timesteps_pick = {}\n",
        rounds * 2048 * envs
    );
    let spec_path = dir.path().join("bench.toml");
    std::fs::write(&spec_path, spec)?;
    let runs = dir.path().join("runs");
    let cluster = start_cluster(exe, &runs, actors, transport, "human", pnp_common::DeviceName::Cpu)?;
    let c = Ctl::connect(&cluster.control_url, Some(cluster.token.clone()))?;
    let run = c.start(&spec_path.display().to_string())?;
    let last = c.watch(&run.run_id, |_| {})?;
    anyhow::ensure!(status_name(last.status) == "completed", "bench run {}: {}", status_name(last.status), last.error);
    drop(cluster);
    let s = last_scalars(&runs.join(&run.run_id).join("logs/scalars.csv"), "airl-pick")?;
    let get = |k: &str| s.get(k).copied().unwrap_or(f64::NAN);
    Ok(json!({
        "actors": actors,
        "workcells_per_actor": workcells,
        "transport": transport,
        "mode": mode,
        "env_steps": rounds * 2048 * envs,
        "env_steps_per_sec": get("env_steps_per_s"),
        "learner_busy_fraction": get("learner_busy_fraction"),
        "policy_lag_mean": get("policy_lag"),
        "update_s": get("time/update_s"),
        "wait_s": get("time/wait_s"),
        "label_s": get("time/label_s"),
        "after_update_s": get("time/after_update_s"),
    }))
}

/// The throughput model of docs/cluster.md ("A model of throughput"), fitted on one row (one
/// actor, sync: nothing overlaps there, so its times separate cleanly):
/// - `act_s`: actor seconds per env step (physics, inference, encoding): `wait_s` over the
///   steps one actor rolls out in a round;
/// - `learn_s`: learner seconds per env step (labelling, the PPO update, discriminator
///   training, publishing): the rest of the round over the round's steps.
///
/// With `n` actors of `w` workcells on `cores` cores, a round of `2048 n w` steps takes, in
/// sync mode, the rollout (`n` actors on `min(n, cores)` cores) and then the learner's work;
/// in async mode the two overlap, bounded by the slower of them and by the cores they share.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct ThroughputModel {
    pub act_s: f64,
    pub learn_s: f64,
    pub cores: f64,
}

impl ThroughputModel {
    pub fn fit(row: &Value, cores: f64) -> Option<ThroughputModel> {
        let f = |k: &str| row[k].as_f64().filter(|v| v.is_finite());
        let per_actor_steps = 2048.0 * row["workcells_per_actor"].as_f64()?;
        let steps = per_actor_steps * row["actors"].as_f64()?;
        let learner = f("label_s")? + f("update_s")? + f("after_update_s")?;
        let (act_s, learn_s) = (f("wait_s")? / per_actor_steps, learner / steps);
        // The split comes from the last round, the total from the phase's measured rate (which
        // also holds the first round's start-up): scaled so that the row predicts itself.
        let scale = match f("env_steps_per_sec") {
            Some(sps) if sps > 0.0 => 1.0 / (sps * (act_s + learn_s)),
            _ => 1.0,
        };
        Some(ThroughputModel { act_s: act_s * scale, learn_s: learn_s * scale, cores })
    }

    /// Env steps per second of `n` actors in `mode` (`sync` or `async`).
    pub fn predict(&self, n: f64, mode: &str) -> f64 {
        let (a, l, c) = (self.act_s, self.learn_s, self.cores);
        match mode {
            // Per step: the rollout, spread over the actors that have a core, then the update.
            "sync" => 1.0 / (a * (1.0 / n).max(1.0 / c) + l),
            // The actors, the learner, and all of their work on the cores they share.
            _ => (n / a).min(1.0 / l).min(c / (a + l)),
        }
    }
}

fn cores() -> f64 {
    std::thread::available_parallelism().map_or(1.0, |n| n.get() as f64)
}

pub fn bench_cluster(opts: &BenchClusterOpts) -> anyhow::Result<Value> {
    let exe = std::env::current_exe()?;
    let raw = pnp_workcell::bench::bench_env("smooth", 6000, 1).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut rows = Vec::new();
    for transport in &opts.transports {
        for &n in &opts.actors {
            for mode in ["sync", "async"] {
                rows.push(one(&exe, n, opts.workcells.max(1), transport, mode, opts.rounds)?);
            }
        }
    }
    // The model, fitted per transport on its one-actor sync row, predicts every row.
    let mut models = serde_json::Map::new();
    for transport in &opts.transports {
        let fit_row = rows.iter().find(|r| r["transport"] == transport.as_str() && r["actors"] == 1 && r["mode"] == "sync");
        let Some(model) = fit_row.and_then(|r| ThroughputModel::fit(r, cores())) else { continue };
        for r in rows.iter_mut().filter(|r| r["transport"] == transport.as_str()) {
            let predicted = model.predict(r["actors"].as_f64().unwrap_or(1.0), r["mode"].as_str().unwrap_or("sync"));
            r["model_env_steps_per_sec"] = json!(predicted);
            r["measured_vs_model"] = json!(r["env_steps_per_sec"].as_f64().map(|m| m / predicted));
        }
        models.insert(transport.clone(), json!(model));
    }
    let one_actor = |mode: &str| rows.iter().find(|r| r["actors"] == 1 && r["mode"] == mode).and_then(|r| r["env_steps_per_sec"].as_f64());
    let ratio = |mode| one_actor(mode).map(|v| v / raw.env_steps_per_sec);
    Ok(json!({
        "raw_workcell_env_steps_per_sec": raw.env_steps_per_sec,
        "cores": cores(),
        "load_average_1min": std::fs::read_to_string("/proc/loadavg").ok().and_then(|l| l.split_whitespace().next()?.parse::<f64>().ok()),
        "runs": rows,
        "model": models,
        "one_actor_sync_vs_raw": ratio("sync"),
        "one_actor_async_vs_raw": ratio("async"),
        "aim_one_actor_vs_raw": 0.8,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_fits_its_row_exactly_and_has_its_knee_at_the_core_count() {
        // One actor, one workcell, sync: 1 s of rollout and 1 s of learner work for 2048 steps.
        let row = json!({ "actors": 1, "workcells_per_actor": 1, "mode": "sync", "wait_s": 1.0, "label_s": 0.1, "update_s": 0.8, "after_update_s": 0.1 });
        let m = ThroughputModel::fit(&row, 2.0).unwrap();
        assert!((m.predict(1.0, "sync") - 1024.0).abs() < 1e-9, "the fitted row is reproduced");
        // A measured rate below the last round's (the first round's start-up) scales both
        // shares alike: the row still predicts itself, with its split kept.
        let mut slower = row.clone();
        slower["env_steps_per_sec"] = json!(800.0);
        let s = ThroughputModel::fit(&slower, 2.0).unwrap();
        assert!((s.predict(1.0, "sync") - 800.0).abs() < 1e-9);
        assert!((s.act_s / s.learn_s - m.act_s / m.learn_s).abs() < 1e-9);
        // Sync: two actors on two cores halve the rollout per step; more actors than cores do not.
        assert!(m.predict(2.0, "sync") > m.predict(1.0, "sync"));
        assert_eq!(m.predict(4.0, "sync"), m.predict(2.0, "sync"));
        // Async on two cores: bounded by the cores both sides share (2 / (act + learn) = 2048).
        assert!((m.predict(4.0, "async") - 2048.0).abs() < 1e-9);
        assert!(m.predict(1.0, "async") <= 2048.0);
    }
}
