//! The learned rewards g_pick and g_place (eq. 2.23) as heatmaps over the workspace, as thesis
//! fig. 4.1 draws them: each net on a top view (x, y at the height of its stage's target) and on
//! a side view (x, z through the target's y), every other input held at a real state of the
//! run's evaluation cell, which the picture's caption states.

use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

use pnp_workcell::config::WorkcellConfig;
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{PnpEnv, ResetOptions};
use pnp_common::ObsLayout;
use pnp_common::nets::RewardNet;

/// Cells per axis of a heatmap.
const GRID: usize = 64;

/// One reward net and the state its other inputs are taken from.
pub struct RewardPanel {
    pub title: String,
    pub net: RewardNet,
    /// The reference state: its observation with the flange moved is what the net sees.
    pub env: PnpEnv,
}

/// The reference states: the first evaluation episode at its start (stage 0, for g_pick), and
/// the same episode under the expert at the first step it holds its pallet (stage 1, g_place).
pub fn reference_states(cfg: &WorkcellConfig, seed: u64) -> Result<(PnpEnv, PnpEnv)> {
    let mut start = PnpEnv::new(cfg.clone())?;
    start.reset(seed, ResetOptions::default())?;
    let mut drive = cfg.clone();
    pnp_workcell::eval::expert_drive(&mut drive);
    let mut holding = PnpEnv::new(drive)?;
    holding.reset(seed, ResetOptions::default())?;
    let mut expert = Expert::new(ExpertConfig::default());
    expert.reset(&holding);
    let mut obs = vec![0f32; holding.obs_dim()];
    for _ in 0..cfg.timing.horizon_steps {
        if holding.info().stage == 1 && holding.cell().grip_state() == pnp_workcell::cell::GripState::Holding {
            return Ok((start, holding));
        }
        let a = expert.act(&holding);
        let out = holding.step(&a, &mut obs)?;
        if out.terminated || out.truncated {
            break;
        }
    }
    anyhow::bail!("the expert did not grip in evaluation episode {seed}, so there is no holding state for g_place's picture")
}

/// g over a grid of flange positions: `axes` picks the two varied coordinates (0 x, 1 y, 2 z),
/// the third stays at `fixed`. Returns `[GRID][GRID]` values, row-major over (a, b).
fn grid_values(panel: &RewardPanel, layout: &ObsLayout, axes: (usize, usize), ranges: [(f64, f64); 2], fixed: [f64; 3]) -> Vec<f64> {
    let d = layout.dim();
    let mut obs = vec![0f32; GRID * GRID * d];
    for i in 0..GRID {
        for j in 0..GRID {
            let mut ee = fixed;
            ee[axes.0] = ranges[0].0 + (i as f64 + 0.5) / GRID as f64 * (ranges[0].1 - ranges[0].0);
            ee[axes.1] = ranges[1].0 + (j as f64 + 0.5) / GRID as f64 * (ranges[1].1 - ranges[1].0);
            let k = (i * GRID + j) * d;
            panel.env.observe_flange_at(ee, &mut obs[k..k + d]);
        }
    }
    let n = (GRID * GRID) as i64;
    let o = tch::Tensor::from_slice(&obs).view([n, d as i64]);
    let a = tch::Tensor::zeros([n, pnp_workcell::task::ACT_DIM as i64], (tch::Kind::Float, tch::Device::Cpu));
    let g = tch::no_grad(|| panel.net.g(&o, &a));
    Vec::<f32>::try_from(g.flatten(0, -1)).expect("f32 rewards").into_iter().map(f64::from).collect()
}

/// Draws every panel's top and side view into `path`; returns the caption's fixed inputs.
pub fn draw_heatmaps(panels: &[RewardPanel], layout: &ObsLayout, path: &Path) -> Result<Vec<String>> {
    let (w, h) = (1100, 470 * panels.len() as u32);
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    let mut captions = Vec::new();
    let mut draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let rows = root.split_evenly((panels.len(), 1));
        for (row, panel) in rows.iter().zip(panels) {
            let m = &panel.env.config().motion;
            let (pick, place) = panel.env.targets();
            let stage = panel.env.info().stage;
            let target = if stage == 0 { pick } else { place };
            let cols = row.split_evenly((1, 2));
            let views = [
                ("top view, z at the target", (0, 1), [(m.workspace_min[0], m.workspace_max[0]), (m.workspace_min[1], m.workspace_max[1])], ["x (m)", "y (m)"]),
                ("side view, y at the target", (0, 2), [(m.workspace_min[0], m.workspace_max[0]), (m.workspace_min[2], m.workspace_max[2])], ["x (m)", "z (m)"]),
            ];
            for (area, (view, axes, ranges, labels)) in cols.iter().zip(views) {
                let values = grid_values(panel, layout, axes, ranges, target.into());
                let (lo, hi) = values.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
                let span = (hi - lo).max(1e-9);
                let (plot, bar) = area.split_horizontally(area.dim_in_pixel().0 as i32 - 70);
                let mut chart = ChartBuilder::on(&plot)
                    .caption(format!("{}: {view}", panel.title), ("sans-serif", 16))
                    .margin(8)
                    .x_label_area_size(30)
                    .y_label_area_size(48)
                    .build_cartesian_2d(ranges[0].0..ranges[0].1, ranges[1].0..ranges[1].1)?;
                chart.configure_mesh().disable_mesh().x_desc(labels[0]).y_desc(labels[1]).label_style(("sans-serif", 11)).draw()?;
                let (da, db) = ((ranges[0].1 - ranges[0].0) / GRID as f64, (ranges[1].1 - ranges[1].0) / GRID as f64);
                chart.draw_series((0..GRID * GRID).map(|k| {
                    let (i, j) = (k / GRID, k % GRID);
                    let (a0, b0) = (ranges[0].0 + i as f64 * da, ranges[1].0 + j as f64 * db);
                    let c = ViridisRGB.get_color_normalized(values[k] as f32, lo as f32, (lo + span) as f32);
                    Rectangle::new([(a0, b0), (a0 + da, b0 + db)], c.filled())
                }))?;
                for (p, name, colour) in [(pick, "pick", RED), (place, "place", WHITE)] {
                    let at = (p[axes.0], p[axes.1]);
                    chart.draw_series([Cross::new(at, 6, colour.stroke_width(2))])?;
                    chart.draw_series([Text::new(name.to_string(), (at.0 + da, at.1 + db), ("sans-serif", 12).into_font().color(&colour))])?;
                }
                // The colour bar: g from low (bottom) to high (top).
                let mut scale = ChartBuilder::on(&bar).margin_top(30).margin_bottom(30).y_label_area_size(40).build_cartesian_2d(0.0..1.0, lo..lo + span)?;
                scale.configure_mesh().disable_mesh().disable_x_axis().y_labels(5).y_label_formatter(&|v| format!("{v:.2}")).label_style(("sans-serif", 10)).draw()?;
                scale.draw_series((0..50).map(|k| {
                    let (v0, v1) = (lo + span * k as f64 / 50.0, lo + span * (k + 1) as f64 / 50.0);
                    Rectangle::new([(0.0, v0), (1.0, v1)], ViridisRGB.get_color_normalized(v0 as f32, lo as f32, (lo + span) as f32).filled())
                }))?;
            }
            let s = panel.env.info();
            captions.push(format!(
                "{}: stage k = {}, pallet {}, gripped = {}, every other input as at that state; the flange's position (and the distances and setpoint errors computed from it) varies; pick target ({:.3}, {:.3}, {:.3}) m, place target ({:.3}, {:.3}, {:.3}) m",
                panel.title,
                stage,
                s.active,
                panel.env.cell().grip_state() == pnp_workcell::cell::GripState::Holding,
                pick.x,
                pick.y,
                pick.z,
                place.x,
                place.y,
                place.z
            ));
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))?;
    Ok(captions)
}

/// Loads `<run>/<phase>/reward-net.safetensors` when the run trained it.
pub fn load_reward_net(run: &Path, phase: &str, layout: &ObsLayout) -> Result<Option<RewardNet>> {
    let path = run.join(phase).join("reward-net.safetensors");
    if !path.is_file() {
        return Ok(None);
    }
    let (_vs, net) = pnp_common::nets::load_reward_net(&path, layout, tch::Device::Cpu).with_context(|| format!("loading {}", path.display()))?;
    // The var store owns the tensors the net holds shallow copies of; the net alone keeps them.
    Ok(Some(net))
}
