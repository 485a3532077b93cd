//! The learned policy's flange paths against the expert's on the same evaluation episodes: a
//! top view of the whole episode and the height over time near the place, where the two differ.

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;

use pnp_workcell::render::RenderTrace;
use pnp_workcell::task::StepInfo;

/// One episode of one policy.
pub struct Path3 {
    pub who: String,
    pub seed: u64,
    pub trace: RenderTrace,
    pub info: StepInfo,
}

impl Path3 {
    fn outcome(&self) -> &'static str {
        match (self.info.picked, self.info.placed, self.info.seated) {
            (_, _, Some(true)) => "seated",
            (_, true, _) => "placed, not seated",
            (true, false, _) => "picked, not placed",
            _ => "not picked",
        }
    }

    pub fn label(&self) -> String {
        format!("{} · seed {} · {} in {} steps", self.who, self.seed, self.outcome(), self.info.episode_steps)
    }
}

const COLOURS: [RGBColor; 6] = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(255, 127, 14), RGBColor(148, 103, 189), RGBColor(140, 86, 75)];

/// Draws `paths` (pairs of expert and learned per seed, expert dashed) into `path`.
pub fn draw_trajectories(paths: &[Path3], path: &Path) -> Result<()> {
    let root = BitMapBackend::new(path, (1200, 560)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(540);
        let all = paths.iter().flat_map(|p| p.trace.steps.iter().map(|s| s.flange));
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for f in all {
            (x0, x1, y0, y1) = (x0.min(f[0]), x1.max(f[0]), y0.min(f[1]), y1.max(f[1]));
        }
        let pad = 0.05;
        let mut top = ChartBuilder::on(&left)
            .caption("flange, top view", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(48)
            .build_cartesian_2d(x0 - pad..x1 + pad, y0 - pad..y1 + pad)?;
        top.configure_mesh().x_desc("x (m)").y_desc("y (m)").label_style(("sans-serif", 11)).draw()?;
        // Height against time from 2 s before the release to the episode's end: the place.
        let window: Vec<(usize, usize)> = paths
            .iter()
            .map(|p| {
                let n = p.trace.steps.len();
                let release = p.trace.steps.iter().rposition(|s| s.gripper_closed).unwrap_or(n.saturating_sub(1));
                let back = (2.0 / p.trace.dt_s) as usize;
                (release.saturating_sub(back), n)
            })
            .collect();
        let (mut z0, mut z1, mut t1) = (f64::MAX, f64::MIN, 0.0f64);
        for (p, &(a, b)) in paths.iter().zip(&window) {
            for s in &p.trace.steps[a..b] {
                (z0, z1) = (z0.min(s.flange[2]), z1.max(s.flange[2]));
            }
            t1 = t1.max((b - a) as f64 * p.trace.dt_s);
        }
        let mut side = ChartBuilder::on(&right)
            .caption("flange height near the place (from 2 s before the release)", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..t1.max(0.1), z0 - 0.01..z1 + 0.01)?;
        side.configure_mesh().x_desc("t (s)").y_desc("z (m)").y_label_formatter(&|z| format!("{z:.3}")).label_style(("sans-serif", 11)).draw()?;
        for (k, (p, &(a, b))) in paths.iter().zip(&window).enumerate() {
            let colour = COLOURS[(k / 2) % COLOURS.len()];
            let expert = p.who == "expert";
            let style = if expert { colour.mix(0.55).stroke_width(2) } else { colour.stroke_width(2) };
            let xy: Vec<(f64, f64)> = p.trace.steps.iter().map(|s| (s.flange[0], s.flange[1])).collect();
            let tz: Vec<(f64, f64)> = p.trace.steps[a..b].iter().enumerate().map(|(i, s)| (i as f64 * p.trace.dt_s, s.flange[2])).collect();
            if expert {
                top.draw_series(DashedLineSeries::new(xy, 6, 4, style))?;
                side.draw_series(DashedLineSeries::new(tz, 6, 4, style))?.label(p.label()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
            } else {
                top.draw_series(LineSeries::new(xy, style))?;
                side.draw_series(LineSeries::new(tz, style))?.label(p.label()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
            }
            for at in [p.trace.active_pick, p.trace.active_place] {
                top.draw_series([Cross::new((at[0], at[1]), 5, BLACK.stroke_width(1))])?;
            }
        }
        side.configure_series_labels().position(SeriesLabelPosition::UpperRight).background_style(WHITE.mix(0.85)).border_style(BLACK).label_font(("sans-serif", 11)).draw()?;
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))
}
