//! `pnp report RUN --out DIR`: a finished run as Markdown and pictures, from what the run
//! wrote (`spec.json`, `eval/report.json`, `logs/scalars.csv`, its nets); nothing is trained,
//! and only the few episodes the trajectory picture shows are simulated again.
//!
//! - `report.md`: the results in the shape of thesis table 4.1 (each policy of the lineage, the
//!   blind and the sensing expert on the same episodes, the thesis's figures), why episodes
//!   failed, and the pictures;
//! - `curves.png`: per training phase, the success rate while sampling, the mean environment
//!   reward and (AIRL phases) the discriminator's accuracy on expert and generated samples,
//!   against environment steps;
//! - `rewards.png`: the learned rewards over the workspace (thesis fig. 4.1), when the run
//!   trained them;
//! - `trajectories.png`: the learned policy's flange paths against the expert's on the first
//!   evaluation episodes.

mod heatmaps;
mod trajectories;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use plotters::prelude::*;
use serde_json::Value;

/// The thesis's stage 2 (its table 4.1), for the reference row.
const THESIS_STAGE2: (f64, f64, f64) = (0.758, 0.753, 0.677);
/// The training phases in pipeline order, as they tag their scalars.
const TRAINING_PHASES: [&str; 3] = ["airl-pick", "airl-place", "stage2"];

/// Writes `report.md`, `curves.png` and, where the run has what they need, `rewards.png` and
/// `trajectories.png` into `out` (created if missing); returns their paths.
pub fn write_report(run: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    let read = |rel: &str| -> Result<String> { std::fs::read_to_string(run.join(rel)).with_context(|| format!("reading {}", run.join(rel).display())) };
    let spec: Value = serde_json::from_str(&read("spec.json")?).context("spec.json is not JSON")?;
    let eval: Value = serde_json::from_str(&read("eval/report.json").context("the run has no evaluation (its eval phase did not finish)")?).context("eval/report.json is not JSON")?;
    let curves = parse_scalars(&read("logs/scalars.csv")?)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let png = out.join("curves.png");
    draw_curves(&curves, &png)?;
    let mut files = vec![png];
    let mut text = markdown(run, &spec, &eval, &curves)?;
    let typed = pnp_common::runspec::RunSpec::from_path(&run.join("spec.json")).context("spec.json")?;
    let (cfg, layout) = eval_cell(&typed)?;
    let seed = typed.seeds.of(pnp_common::runspec::Phase::Eval);
    if let Some((png, captions)) = reward_heatmaps(run, &cfg, &layout, seed, out)? {
        let _ = writeln!(text, "## Learned rewards\n\n![rewards](rewards.png)\n");
        let _ = writeln!(text, "g (eq. 2.23) of each AIRL phase's reward net, which stage 2 weighs with `w_airl`, over the workspace (thesis fig. 4.1), with the inputs held fixed at a state of evaluation episode {seed}:\n");
        for c in captions {
            let _ = writeln!(text, "- {c}");
        }
        let _ = writeln!(text);
        files.push(png);
    }
    if let Some((png, labels)) = policy_trajectories(run, &cfg, seed, out)? {
        let _ = writeln!(text, "## Trajectories\n\n![trajectories](trajectories.png)\n");
        let _ = writeln!(text, "The newest learned policy (solid) and the blind expert (dashed, same colour) on the first evaluation episodes:\n");
        for l in labels {
            let _ = writeln!(text, "- {l}");
        }
        let _ = writeln!(text);
        files.push(png);
    }
    let md = out.join("report.md");
    pnp_common::atomic_file::write_atomic(&md, text.as_bytes()).with_context(|| format!("writing {}", md.display()))?;
    files.insert(0, md);
    Ok(files)
}

/// The run's evaluation cell (its scenario, layout and action mode) and observation layout.
fn eval_cell(spec: &pnp_common::runspec::RunSpec) -> Result<(pnp_workcell::WorkcellConfig, pnp_common::ObsLayout)> {
    let name = spec.layout_name();
    let layout = pnp_workcell::task::obs::layout(&name).with_context(|| format!("the run's layout `{name}`"))?;
    let mut cfg = pnp_workcell::WorkcellConfig::scenario(spec.scenario.of(pnp_common::runspec::Phase::Eval)).context("the run's evaluation scenario")?;
    cfg.task.obs_layout = name;
    cfg.motion.action_mode = spec.action_mode.into();
    Ok((cfg, layout))
}

/// `rewards.png` from the run's AIRL reward nets, if it has any.
fn reward_heatmaps(run: &Path, cfg: &pnp_workcell::WorkcellConfig, layout: &pnp_common::ObsLayout, seed: u64, out: &Path) -> Result<Option<(PathBuf, Vec<String>)>> {
    let pick = heatmaps::load_reward_net(run, "airl-pick", layout)?;
    let place = heatmaps::load_reward_net(run, "airl-place", layout)?;
    if pick.is_none() && place.is_none() {
        return Ok(None);
    }
    let (start, holding) = heatmaps::reference_states(cfg, seed)?;
    let mut panels = Vec::new();
    if let Some(net) = pick {
        panels.push(heatmaps::RewardPanel { title: "g_pick".into(), net, env: start });
    }
    if let Some(net) = place {
        panels.push(heatmaps::RewardPanel { title: "g_place".into(), net, env: holding });
    }
    let png = out.join("rewards.png");
    let captions = heatmaps::draw_heatmaps(&panels, layout, &png)?;
    Ok(Some((png, captions)))
}

/// Episodes of the expert and of the newest learned policy drawn in `trajectories.png`.
const TRAJECTORY_EPISODES: u64 = 3;

/// `trajectories.png`: the newest policy of the run against the expert, on the first
/// evaluation episodes.
fn policy_trajectories(run: &Path, cfg: &pnp_workcell::WorkcellConfig, seed: u64, out: &Path) -> Result<Option<(PathBuf, Vec<String>)>> {
    let Some(policy) = ["stage2", "airl-place", "airl-pick", "bc"].iter().map(|p| run.join(p).join("policy.pt")).find(|p| p.is_file()) else { return Ok(None) };
    let (net, layout) = crate::load_policy_file(&policy, None)?;
    let d = layout.dim() as i64;
    let who = policy.parent().and_then(|p| p.file_name()).map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let mut paths = Vec::new();
    for s in seed..seed + TRAJECTORY_EPISODES {
        let (trace, info) = pnp_workcell::trace::trace_expert_episode(cfg.clone(), s)?;
        paths.push(trajectories::Path3 { who: "expert".into(), seed: s, trace, info });
        let (trace, info) = pnp_workcell::trace::trace_episode(cfg.clone(), s, &who, |_, obs, _| crate::policy_mean(&net, obs, d))?;
        paths.push(trajectories::Path3 { who: who.clone(), seed: s, trace, info });
    }
    let png = out.join("trajectories.png");
    trajectories::draw_trajectories(&paths, &png)?;
    Ok(Some((png, paths.iter().map(trajectories::Path3::label).collect())))
}

/// `tag -> [(step, value)]`, from the run's `scalars.csv` (`wall_time_s,step,tag,value`).
type Curves = BTreeMap<String, Vec<(f64, f64)>>;

fn parse_scalars(text: &str) -> Result<Curves> {
    let mut lines = text.lines();
    match lines.next() {
        Some("wall_time_s,step,tag,value") => {}
        other => bail!("logs/scalars.csv: expected the header `wall_time_s,step,tag,value`, got {other:?}"),
    }
    let mut out = Curves::new();
    for (i, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let [_, step, tag, value] = f[..] else { bail!("logs/scalars.csv line {}: expected 4 fields, got {}", i + 2, f.len()) };
        let parse = |s: &str| s.parse::<f64>().with_context(|| format!("logs/scalars.csv line {}: `{s}` is not a number", i + 2));
        out.entry(tag.to_string()).or_default().push((parse(step)?, parse(value)?));
    }
    Ok(out)
}

fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

fn ci(v: &Value, key: &str) -> String {
    match v[key].as_array().map(|a| a.iter().filter_map(Value::as_f64).collect::<Vec<_>>()) {
        Some(a) if a.len() == 2 => format!(" [{:.1}, {:.1}]", 100.0 * a[0], 100.0 * a[1]),
        _ => String::new(),
    }
}

fn num(v: &Value, key: &str) -> Result<f64> {
    v[key].as_f64().with_context(|| format!("eval/report.json: `{key}` missing or not a number in {v}"))
}

fn markdown(run: &Path, spec: &Value, eval: &Value, curves: &Curves) -> Result<String> {
    let mut s = String::new();
    let name = spec["name"].as_str().unwrap_or("?");
    let _ = writeln!(s, "# Run {}: `{name}`\n", run.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default());
    let _ = writeln!(
        s,
        "Phases {}; layout `{}`{}; action mode `{}`; seed base {}. Evaluation: `{}`, {} episodes per policy, the same seeds for every row, deterministic (the policy's mean).\n",
        spec["phases"].as_array().map(|p| p.iter().filter_map(Value::as_str).collect::<Vec<_>>().join(", ")).unwrap_or_default(),
        spec["observation_layout"].as_str().unwrap_or("?"),
        if spec["observation_scaling"].as_bool() == Some(true) { ", scaled" } else { "" },
        spec["action_mode"].as_str().unwrap_or("absolute"),
        spec["seeds"]["base"],
        spec["scenario"]["eval"].as_str().unwrap_or("?"),
        eval["learned"]["episodes"],
    );
    // Thesis table 4.1's shape: success rates with intervals, time, safety.
    let _ = writeln!(s, "## Results\n");
    let _ = writeln!(s, "| policy | pick | place | seated | mean steps | safety violations / episode | grip failures / episode | mean flange jerk (m/s^3) |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    let mut rows: Vec<(String, &Value)> = Vec::new();
    if let Some(lineage) = eval["lineage"].as_object() {
        for phase in ["bc", "airl-pick", "airl-place", "stage2"] {
            if let Some(r) = lineage.get(phase) {
                rows.push((format!("learned: {phase}"), r));
            }
        }
    }
    if rows.is_empty() {
        rows.push(("learned".into(), &eval["learned"]));
    }
    if !eval["expert"].is_null() {
        rows.push(("blind expert".into(), &eval["expert"]));
    }
    if !eval["expert_sensing"].is_null() {
        rows.push(("sensing expert".into(), &eval["expert_sensing"]));
    }
    for (label, r) in &rows {
        let _ = writeln!(
            s,
            "| {label} | {}{} | {}{} | {}{} | {:.0} | {:.2} | {:.3} | {} |",
            pct(num(r, "pick")?),
            ci(r, "pick_ci"),
            pct(num(r, "place")?),
            ci(r, "place_ci"),
            pct(num(r, "seated")?),
            ci(r, "seated_ci"),
            num(r, "mean_steps")?,
            num(r, "safety_violations_per_episode")?,
            num(r, "grip_failures_per_episode")?,
            // Runs evaluated before the jerk was recorded have none.
            r["mean_jerk_m_s3"].as_f64().map(|j| format!("{j:.1}")).unwrap_or_default(),
        );
    }
    let (tp, tl, ts) = THESIS_STAGE2;
    let _ = writeln!(s, "| the thesis's stage 2 (table 4.1, its own cell) | {} | {} | {} | | | | |\n", pct(tp), pct(tl), pct(ts));
    // Why episodes failed, from the nested outcomes (a place needs a pick, a seat a place).
    let _ = writeln!(s, "## Why episodes failed\n");
    let _ = writeln!(s, "Shares of all episodes: not picked (missed or failed grip), picked but not placed (dropped, or released outside the place tolerance), placed but not seated (tilted, high, or off the seat).\n");
    let _ = writeln!(s, "| policy | not picked | picked, not placed | placed, not seated |");
    let _ = writeln!(s, "|---|---|---|---|");
    for (label, r) in &rows {
        let (p, l, t) = (num(r, "pick")?, num(r, "place")?, num(r, "seated")?);
        let _ = writeln!(s, "| {label} | {} | {} | {} |", pct(1.0 - p), pct((p - l).max(0.0)), pct((l - t).max(0.0)));
    }
    let _ = writeln!(s, "\n## Learning curves\n");
    let _ = writeln!(s, "![curves](curves.png)\n");
    let _ = writeln!(s, "Per training phase, against environment steps: the success rate of the phase so far while sampling (cumulative), the mean environment reward per step of each rollout, and in the AIRL phases the discriminator's accuracy on expert and on generated samples (the thesis's healthy band is 0.3-0.8).\n");
    for phase in TRAINING_PHASES {
        if let Some(v) = curves.get(&format!("{phase}/success_rate")).and_then(|v| v.last()) {
            let _ = write!(s, "- {phase}: {} updates, success while sampling {:.3} at the end", curves[&format!("{phase}/success_rate")].len(), v.1);
            for (tag, what) in [("disc/disc_acc_expert", "disc_acc_expert"), ("disc/disc_acc_gen", "disc_acc_gen")] {
                if let Some(d) = curves.get(&format!("{phase}/{tag}")).and_then(|v| v.last()) {
                    let _ = write!(s, ", last {what} {:.2}", d.1);
                }
            }
            let _ = writeln!(s);
        }
    }
    let _ = writeln!(s);
    Ok(s)
}

fn draw_curves(curves: &Curves, path: &Path) -> Result<()> {
    pnp_workcell::render::register_embedded_font().map_err(|e| anyhow::anyhow!("{e}"))?;
    let phases: Vec<&str> = TRAINING_PHASES.iter().copied().filter(|p| curves.contains_key(&format!("{p}/success_rate"))).collect();
    if phases.is_empty() {
        bail!("logs/scalars.csv has no training phase's scalars to draw");
    }
    let (w, h) = (520 * phases.len() as u32, 760);
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let cols = root.split_evenly((1, phases.len()));
        for (area, phase) in cols.iter().zip(&phases) {
            let rows = area.split_evenly((3, 1));
            let panels: [(&str, &[(&str, RGBColor)]); 3] = [
                ("success while sampling", &[("success_rate", RGBColor(44, 160, 44))]),
                ("mean env reward per step", &[("mean_env_reward", RGBColor(31, 119, 180))]),
                ("discriminator accuracy", &[("disc/disc_acc_expert", RGBColor(214, 39, 40)), ("disc/disc_acc_gen", RGBColor(148, 103, 189))]),
            ];
            for (row, (title, series)) in rows.iter().zip(panels) {
                let data: Vec<(&str, RGBColor, &Vec<(f64, f64)>)> =
                    series.iter().filter_map(|(t, c)| curves.get(&format!("{phase}/{t}")).map(|v| (*t, *c, v))).collect();
                let all = data.iter().flat_map(|(_, _, v)| v.iter());
                let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
                for &(x, y) in all.filter(|(_, y)| y.is_finite()) {
                    (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
                }
                if data.is_empty() || x0 > x1 {
                    row.titled(&format!("{phase}: {title} (none)"), ("sans-serif", 16))?;
                    continue;
                }
                if title != "mean env reward per step" {
                    (y0, y1) = (0.0, 1.0);
                } else if y1 - y0 < 1e-9 {
                    (y0, y1) = (y0 - 1.0, y1 + 1.0);
                }
                let mut chart = ChartBuilder::on(row)
                    .caption(format!("{phase}: {title}"), ("sans-serif", 16))
                    .margin(8)
                    .x_label_area_size(28)
                    .y_label_area_size(48)
                    .build_cartesian_2d(x0..x1.max(x0 + 1.0), y0..y1)?;
                chart.configure_mesh().x_desc("env steps").x_label_formatter(&|x| format!("{x:.0}")).label_style(("sans-serif", 11)).draw()?;
                for (tag, colour, v) in data {
                    let pts: Vec<(f64, f64)> = v.iter().copied().filter(|(_, y)| y.is_finite()).collect();
                    chart.draw_series(LineSeries::new(pts, colour.stroke_width(2)))?.label(tag).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2)));
                }
                chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).label_font(("sans-serif", 11)).draw()?;
            }
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))
}
