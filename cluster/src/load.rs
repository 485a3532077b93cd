//! `pnp bench load`: many actors for minutes. An embedded cluster of processes (the
//! discriminator, the learner and `actors` actors of `workcells` cells each) trains one long
//! AIRL phase while this process asks the learner's control API for the run every 200 ms, and
//! samples every process's memory and open files. At the end the run is stopped and the chunk
//! accounts are read from the processes' Prometheus metrics: every chunk the learner took from
//! its transports was used in a round or dropped with a reason (`unaccounted` must be 0); the
//! chunks the actors sent that the learner never took were still queued when the run stopped.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use crate::ctl::Ctl;
use crate::soak::{roles_of, Sampler, Usage};

#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub exe: PathBuf,
    pub minutes: f64,
    pub actors: usize,
    pub workcells: usize,
    pub transport: String,
    pub runs_dir: PathBuf,
}

#[derive(Debug, Default, Serialize)]
pub struct LoadReport {
    pub transport: String,
    pub actors: usize,
    pub workcells_per_actor: usize,
    pub minutes: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub env_steps_per_s: f64,
    /// Chunks the actors sent (their `pnp_actor_chunks`), and what became of them.
    pub chunks_sent: u64,
    pub chunks_received: u64,
    pub chunks_used: u64,
    pub chunks_dropped: BTreeMap<String, u64>,
    /// Refused at the transport boundary (malformed, wrong layout), by kind.
    pub chunks_refused: BTreeMap<String, u64>,
    /// Received, and neither used nor counted as dropped: must be 0.
    pub unaccounted: i64,
    /// Sent and not taken by the learner when the run stopped (queued in the transports).
    pub in_flight_at_stop: i64,
    pub actors_dropped: u64,
    /// The control API (`GetRun`) while the cluster was under load.
    pub control_calls: u64,
    pub control_failures: u64,
    pub control_p50_ms: f64,
    pub control_p99_ms: f64,
    pub control_max_ms: f64,
    pub usage: Usage,
    pub wall_s: f64,
}

/// One AIRL phase longer than any load run, after two tiny demonstration sets.
fn spec(o: &LoadOptions) -> String {
    format!(
        r#"
name = "load"
phases = ["demos", "airl-pick"]
[demos]
pick_episodes = 2
place_episodes = 2
[airl]
demo_batch_size = 64
total_timesteps_pick = 1_000_000_000
[ppo]
n_steps = 256
batch_size = 512
n_epochs = 2
[cluster]
actors = {}
workcells_per_actor = {}
transport = "{}"
mode = "sync"
"#,
        o.actors, o.workcells, o.transport
    )
}

pub fn load(o: &LoadOptions) -> anyhow::Result<LoadReport> {
    std::fs::create_dir_all(&o.runs_dir).with_context(|| format!("creating {}", o.runs_dir.display()))?;
    let spec_path = o.runs_dir.join("load.toml");
    std::fs::write(&spec_path, spec(o))?;
    let (cluster, metrics) = crate::embedded::start_cluster_serving_metrics(&o.exe, &o.runs_dir, o.actors, &o.transport, "human", true, pnp_common::DeviceName::Cpu)?;
    let ctl = Ctl::connect(&cluster.control_url, Some(cluster.token.clone()))?;
    let run = ctl.start(&spec_path.display().to_string())?;
    let t0 = Instant::now();
    let deadline = t0 + Duration::from_secs_f64(o.minutes * 60.0);
    let mut latencies_ms = Vec::new();
    let mut failures = 0u64;
    let mut sampler = Sampler::default();
    let (mut next_sample, mut next_line) = (Instant::now(), Instant::now() + Duration::from_secs(30));
    while Instant::now() < deadline {
        let t = Instant::now();
        match ctl.status(&run.run_id) {
            Ok(r) => {
                latencies_ms.push(t.elapsed().as_secs_f64() * 1e3);
                let status = crate::ctl::status_name(r.status);
                if matches!(status, "failed" | "completed" | "stopped") {
                    anyhow::bail!("the load run ended early ({status}): {}; see {}", r.error, o.runs_dir.join("cluster-logs").display());
                }
            }
            Err(_) => failures += 1,
        }
        if Instant::now() >= next_sample {
            for (pid, role) in roles_of(std::process::id()) {
                sampler.sample(pid, &role);
            }
            next_sample += Duration::from_secs(5);
        }
        if Instant::now() >= next_line {
            let learner = scrape(&metrics[0].1).unwrap_or_default();
            eprintln!("load: {:.0} s, {} updates, {} chunks used", t0.elapsed().as_secs_f64(), value(&learner, "pnp_learner_updates_total", None), value(&learner, "pnp_learner_chunks_used_total", None));
            next_line += Duration::from_secs(30);
        }
        std::thread::sleep(Duration::from_millis(200).saturating_sub(t.elapsed()));
    }
    let train_s = t0.elapsed().as_secs_f64();
    let before_stop = ctl.status(&run.run_id)?;
    ctl.stop(&run.run_id)?;
    let stop_by = Instant::now() + Duration::from_secs(120);
    while crate::ctl::status_name(ctl.status(&run.run_id)?.status) != "stopped" {
        anyhow::ensure!(Instant::now() < stop_by, "the run did not stop within 2 minutes");
        std::thread::sleep(Duration::from_millis(200));
    }
    // The actors hear of the stop at their next heartbeat and mirror their counters every 0.5 s.
    std::thread::sleep(Duration::from_secs(3));
    let learner = scrape(&metrics[0].1).context("the learner's metrics")?;
    let mut sent = 0u64;
    for (role, addr) in &metrics[1..] {
        sent += value(&scrape(addr).with_context(|| format!("the metrics of {role}"))?, "pnp_actor_chunks", None) as u64;
    }
    let mut r = LoadReport { transport: o.transport.clone(), actors: o.actors, workcells_per_actor: o.workcells, minutes: o.minutes, ..Default::default() };
    r.env_steps = before_stop.phases.iter().map(|p| p.env_steps).sum();
    r.updates = value(&learner, "pnp_learner_updates_total", None) as u64;
    r.env_steps_per_s = r.env_steps as f64 / train_s;
    r.chunks_sent = sent;
    r.chunks_received = value(&learner, "pnp_learner_chunks_received_total", None) as u64;
    r.chunks_used = value(&learner, "pnp_learner_chunks_used_total", None) as u64;
    r.chunks_dropped = labelled(&learner, "pnp_learner_dropped_chunks_total", "reason");
    r.chunks_refused = labelled(&learner, "pnp_learner_refused_chunks", "kind");
    r.unaccounted = r.chunks_received as i64 - r.chunks_used as i64 - r.chunks_dropped.values().sum::<u64>() as i64;
    r.in_flight_at_stop = r.chunks_sent as i64 - r.chunks_received as i64 - r.chunks_refused.values().sum::<u64>() as i64;
    r.actors_dropped = value(&learner, "pnp_learner_dropped_actors", None) as u64;
    r.control_calls = latencies_ms.len() as u64 + failures;
    r.control_failures = failures;
    latencies_ms.sort_by(f64::total_cmp);
    let q = |p: f64| latencies_ms.get(((latencies_ms.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(f64::NAN);
    (r.control_p50_ms, r.control_p99_ms, r.control_max_ms) = (q(0.5), q(0.99), q(1.0));
    r.usage = sampler.usage();
    drop(cluster);
    r.wall_s = t0.elapsed().as_secs_f64();
    Ok(r)
}

/// `GET /metrics` over plain HTTP/1.0 (the processes serve the Prometheus text format).
fn scrape(addr: &str) -> anyhow::Result<String> {
    let mut s = std::net::TcpStream::connect(addr).with_context(|| format!("connecting to {addr}"))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(s, "GET /metrics HTTP/1.0\r\nHost: {addr}\r\n\r\n")?;
    let mut text = String::new();
    s.read_to_string(&mut text)?;
    let (head, body) = text.split_once("\r\n\r\n").context("no HTTP header")?;
    anyhow::ensure!(head.starts_with("HTTP/1.") && head.split_whitespace().nth(1) == Some("200"), "{addr}: {}", head.lines().next().unwrap_or(""));
    Ok(body.to_string())
}

/// The samples of metric `name` as (its labels, value).
fn samples<'a>(text: &'a str, name: &'a str) -> impl Iterator<Item = (&'a str, f64)> + 'a {
    text.lines().filter(|l| !l.starts_with('#')).filter_map(move |l| {
        let (series, v) = l.rsplit_once(' ')?;
        let labels = match series.strip_prefix(name)? {
            "" => "",
            rest => rest.strip_prefix('{')?.strip_suffix('}')?,
        };
        Some((labels, v.parse().ok()?))
    })
}

/// The value of `name` (summed over its series, or the one with `label`).
fn value(text: &str, name: &str, label: Option<&str>) -> f64 {
    samples(text, name).filter(|(l, _)| label.is_none_or(|want| l.contains(want))).map(|(_, v)| v).sum()
}

/// `name`'s values by the value of label `key`.
fn labelled(text: &str, name: &str, key: &str) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for (labels, v) in samples(text, name) {
        if let Some(k) = labels.split(',').find_map(|kv| kv.strip_prefix(&format!("{key}=\""))?.strip_suffix('"').map(str::to_string)) {
            if v > 0.0 {
                *out.entry(k).or_default() += v as u64;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "# HELP x\n# TYPE pnp_learner_dropped_chunks_total counter\n\
pnp_learner_dropped_chunks_total{process=\"learner\",reason=\"stale\"} 3\n\
pnp_learner_dropped_chunks_total{process=\"learner\",reason=\"run_stopped\"} 8\n\
pnp_learner_chunks_used_total{process=\"learner\"} 120\n\
pnp_learner_chunks_used_total_other 7\n";

    #[test]
    fn prometheus_text_is_read_by_name_and_label() {
        assert_eq!(value(TEXT, "pnp_learner_chunks_used_total", None), 120.0);
        assert_eq!(value(TEXT, "pnp_learner_dropped_chunks_total", None), 11.0);
        assert_eq!(value(TEXT, "pnp_learner_dropped_chunks_total", Some("reason=\"stale\"")), 3.0);
        let by = labelled(TEXT, "pnp_learner_dropped_chunks_total", "reason");
        assert_eq!(by, BTreeMap::from([("run_stopped".to_string(), 8), ("stale".to_string(), 3)]));
        assert_eq!(value(TEXT, "pnp_missing", None), 0.0);
    }
}
