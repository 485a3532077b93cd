//! Pictures of one episode: the cell from above and from the side with the flange's path
//! (like the thesis's figure 4.2), a timeline of the stage flag, the errors and the contact
//! force, and the steps as CSV.
//!
//! Self-contained on purpose: the input is plain data ([`RenderTrace`]) that the caller fills in
//! from whatever ran the episode, so this file depends on plotters and nothing of the workcell.
//!
//! Conventions: world frame, metres, z up, the robot's first axis at the origin. Both map views
//! look at the cell as a person standing in front of it, facing the robot (looking along -x):
//! +y, the pick stack, is on the right, -y, the place stack, on the left. In the top view the
//! robot is at the top of the picture and x grows downwards.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};

/// One episode, as the renderer needs it.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderTrace {
    /// The pictures' title, for example `expert · worn · seed 7 · pallet 13`.
    pub title: String,
    /// The control step in seconds (1/24 s by default).
    pub dt_s: f64,
    /// One entry per control step, in order.
    pub steps: Vec<TraceStep>,
    /// The pallet positions of the pick stack (20 of them: 5 layers of 2 x 2), occupied or not.
    pub pick_slots: Vec<Slot>,
    /// The pallet positions of the place stack.
    pub place_slots: Vec<Slot>,
    /// The flange's gripping target at the pick and at the place (m).
    pub active_pick: [f64; 3],
    pub active_place: [f64; 3],
    /// Things that happened, by step index: `grip`, `release`, `grip failed`, ...
    pub events: Vec<(usize, String)>,
    /// The robot's pedestal, drawn for orientation.
    pub robot_base: RobotBase,
    /// The cell's bodies and their poses at every step, for the 3-D replay
    /// ([`crate::glb::write_glb`]); empty when not recorded (the pictures do not use it).
    pub replay: crate::replay::Replay,
}

/// The state of one control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceStep {
    /// Flange position (m).
    pub flange: [f64; 3],
    /// The Cartesian controller's current target (m).
    pub target: [f64; 3],
    /// Stage flag k: 0 approaching the pick, 1 pallet gripped, 2 pallet placed.
    pub stage: u8,
    /// Distance from the flange to the pick target and to the place target (m).
    pub e_pick: f64,
    pub e_place: f64,
    pub gripper_closed: bool,
    /// Summed normal force of the contacts the reward penalizes (N).
    pub contact_force_n: f64,
}

/// One pallet position on a stack: its footprint and its height range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slot {
    /// Centre of the footprint (m).
    pub centre_xy: [f64; 2],
    /// Half the footprint's size along x and y (m).
    pub half_extents_xy: [f64; 2],
    /// Heights of the pallet's underside and top when it sits in this slot (m).
    pub z_bottom: f64,
    pub z_top: f64,
    /// A pallet is there at the start of the episode.
    pub occupied: bool,
}

/// The robot's pedestal: a cylinder standing on the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotBase {
    pub centre_xy: [f64; 2],
    pub radius_m: f64,
    pub height_m: f64,
}

impl Default for RobotBase {
    /// A pedestal of radius 0.3 m and the M-20iD/25's 0.7747 m under J1, at the origin.
    fn default() -> Self {
        Self { centre_xy: [0.0, 0.0], radius_m: 0.3, height_m: 0.7747 }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("nothing to render: the trace has no steps")]
    EmptyTrace,
    #[error("invalid trace: {0}")]
    InvalidTrace(String),
    #[error("writing {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("drawing {}: {detail}", path.display())]
    Plot { path: PathBuf, detail: String },
    #[error("the embedded font could not be loaded")]
    Font,
}

/// File names, in the order [`render_episode`] returns them.
pub const TOP_PNG: &str = "top.png";
pub const SIDE_PNG: &str = "side.png";
pub const TIMELINE_PNG: &str = "timeline.png";
pub const TRACE_CSV: &str = "trace.csv";

const TOP_SIZE: (u32, u32) = (1600, 900);
const SIDE_SIZE: (u32, u32) = (1600, 900);
const TIMELINE_SIZE: (u32, u32) = (1600, 1100);

/// Writes `top.png`, `side.png`, `timeline.png` and `trace.csv` into `out_dir` (created if
/// needed) and returns their paths in that order.
pub fn render_episode(trace: &RenderTrace, out_dir: &Path) -> Result<Vec<PathBuf>, RenderError> {
    validate(trace)?;
    register_embedded_font()?;
    std::fs::create_dir_all(out_dir).map_err(|source| RenderError::Io { path: out_dir.to_path_buf(), source })?;

    let top = out_dir.join(TOP_PNG);
    let side = out_dir.join(SIDE_PNG);
    let timeline = out_dir.join(TIMELINE_PNG);
    let csv = out_dir.join(TRACE_CSV);
    let plot_err = |path: &Path| {
        let path = path.to_path_buf();
        move |e: Box<dyn std::error::Error>| RenderError::Plot { path, detail: e.to_string() }
    };

    draw_map(&BitMapBackend::new(&top, TOP_SIZE).into_drawing_area(), trace, View::Top).map_err(plot_err(&top))?;
    draw_map(&BitMapBackend::new(&side, SIDE_SIZE).into_drawing_area(), trace, View::Side).map_err(plot_err(&side))?;
    draw_timeline(&BitMapBackend::new(&timeline, TIMELINE_SIZE).into_drawing_area(), trace)
        .map_err(plot_err(&timeline))?;
    std::fs::write(&csv, trace_csv(trace)).map_err(|source| RenderError::Io { path: csv.clone(), source })?;
    Ok(vec![top, side, timeline, csv])
}

/// The steps as CSV, one row per step, with the events of that step (`;`-separated).
pub fn trace_csv(trace: &RenderTrace) -> String {
    let mut out = String::from(
        "step,t_s,flange_x_m,flange_y_m,flange_z_m,target_x_m,target_y_m,target_z_m,stage,e_pick_m,e_place_m,gripper_closed,contact_force_n,events\n",
    );
    for (i, s) in trace.steps.iter().enumerate() {
        let events: Vec<&str> = trace.events.iter().filter(|(k, _)| *k == i).map(|(_, l)| l.as_str()).collect();
        let events = events.join(";");
        let events =
            if events.contains([',', '"', '\n']) { format!("\"{}\"", events.replace('"', "\"\"")) } else { events };
        let [fx, fy, fz] = s.flange;
        let [tx, ty, tz] = s.target;
        let _ = writeln!(
            out,
            "{i},{:.4},{fx:.6},{fy:.6},{fz:.6},{tx:.6},{ty:.6},{tz:.6},{},{:.6},{:.6},{},{:.3},{events}",
            i as f64 * trace.dt_s,
            s.stage,
            s.e_pick,
            s.e_place,
            u8::from(s.gripper_closed),
            s.contact_force_n,
        );
    }
    out
}

fn validate(trace: &RenderTrace) -> Result<(), RenderError> {
    if trace.steps.is_empty() {
        return Err(RenderError::EmptyTrace);
    }
    let bad = |what: String| Err(RenderError::InvalidTrace(what));
    if !(trace.dt_s.is_finite() && trace.dt_s > 0.0) {
        return bad(format!("dt_s must be positive, got {}", trace.dt_s));
    }
    for (i, s) in trace.steps.iter().enumerate() {
        let finite =
            s.flange.iter().chain(&s.target).chain([&s.e_pick, &s.e_place, &s.contact_force_n]).all(|v| v.is_finite());
        if !finite {
            return bad(format!("step {i} holds a non-finite value: {s:?}"));
        }
    }
    let n = trace.steps.len();
    if let Some((k, label)) = trace.events.iter().find(|(k, _)| *k >= n) {
        return bad(format!("event `{label}` at step {k}, but the trace has {n} steps"));
    }
    let finite3 = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
    if !finite3(&trace.active_pick) || !finite3(&trace.active_place) {
        return bad("the pick or place target is not finite".into());
    }
    Ok(())
}

/// Registers the bundled DejaVu Sans as plotters' "sans-serif" (once; also for `pnp report`).
pub fn register_embedded_font() -> Result<(), RenderError> {
    static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| register_font("sans-serif", FontStyle::Normal, FONT).is_ok());
    if ok { Ok(()) } else { Err(RenderError::Font) }
}

// ---------------------------------------------------------------------------------------------
// Style

const STAGE_COLOURS: [RGBColor; 3] = [RGBColor(31, 119, 180), RGBColor(255, 127, 14), RGBColor(44, 160, 44)];
const STAGE_NAMES: [&str; 3] = ["stage 0: to the pick", "stage 1: pallet gripped", "stage 2: placed"];
const PICK_COLOUR: RGBColor = RGBColor(214, 39, 40);
const PLACE_COLOUR: RGBColor = RGBColor(148, 103, 189);
const FORCE_COLOUR: RGBColor = RGBColor(60, 60, 60);
const EVENT_COLOUR: RGBColor = RGBColor(0, 0, 0);
const TARGET_COLOUR: RGBColor = RGBColor(120, 120, 120);
const PALLET_FILL: RGBColor = RGBColor(205, 170, 125);
/// PALLET_FILL as it looks at the typical stacking depth.
const PALLET_SWATCH: RGBColor = RGBColor(222, 200, 170);
const PALLET_EDGE: RGBColor = RGBColor(130, 95, 55);
const STAND_FILL: RGBColor = RGBColor(190, 190, 190);
const BASE_FILL: RGBColor = RGBColor(250, 210, 40);

fn font(size: u32) -> TextStyle<'static> {
    ("sans-serif", size).into_font().into()
}

fn stage_colour(stage: u8) -> RGBColor {
    STAGE_COLOURS[usize::from(stage.min(2))]
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

// ---------------------------------------------------------------------------------------------
// The two map views

#[derive(Clone, Copy, PartialEq)]
enum View {
    /// Horizontal: y; vertical: x, growing downwards.
    Top,
    /// Horizontal: y; vertical: z.
    Side,
}

impl View {
    /// World point to plot coordinates (horizontal, vertical).
    fn project(self, p: [f64; 3]) -> (f64, f64) {
        match self {
            View::Top => (p[1], -p[0]),
            View::Side => (p[1], p[2]),
        }
    }
}

/// A box in plot coordinates.
#[derive(Clone, Copy)]
struct Bounds {
    h0: f64,
    h1: f64,
    v0: f64,
    v1: f64,
}

impl Bounds {
    fn empty() -> Self {
        Self { h0: f64::INFINITY, h1: f64::NEG_INFINITY, v0: f64::INFINITY, v1: f64::NEG_INFINITY }
    }
    fn add(&mut self, (h, v): (f64, f64)) {
        self.h0 = self.h0.min(h);
        self.h1 = self.h1.max(h);
        self.v0 = self.v0.min(v);
        self.v1 = self.v1.max(v);
    }
    /// Grown by `margin` on every side, then widened in one direction so that one metre is as
    /// long horizontally as vertically on a plotting area of `w` x `h` pixels.
    fn equal_aspect(mut self, margin: f64, (w, h): (u32, u32)) -> Self {
        self.h0 -= margin;
        self.h1 += margin;
        self.v0 -= margin;
        self.v1 += margin;
        let (dh, dv) = (self.h1 - self.h0, self.v1 - self.v0);
        let want = f64::from(w) / f64::from(h.max(1));
        if dh / dv < want {
            let grow = (dv * want - dh) / 2.0;
            self.h0 -= grow;
            self.h1 += grow;
        } else {
            let grow = (dh / want - dv) / 2.0;
            self.v0 -= grow;
            self.v1 += grow;
        }
        self
    }
}

/// Slot rectangle in plot coordinates.
fn slot_rect(view: View, s: &Slot) -> [(f64, f64); 2] {
    let [cx, cy] = s.centre_xy;
    let [hx, hy] = s.half_extents_xy;
    match view {
        View::Top => [(cy - hy, -(cx - hx)), (cy + hy, -(cx + hx))],
        View::Side => [(cy - hy, s.z_bottom), (cy + hy, s.z_top)],
    }
}

/// Index of the slot that holds the pallet gripped at `target`: the one under it, highest first.
fn slot_under(slots: &[Slot], target: [f64; 3]) -> Option<usize> {
    slots
        .iter()
        .enumerate()
        .filter(|(_, s)| {
            (target[0] - s.centre_xy[0]).abs() <= s.half_extents_xy[0]
                && (target[1] - s.centre_xy[1]).abs() <= s.half_extents_xy[1]
                && s.z_top <= target[2] + 1e-6
        })
        .max_by(|a, b| a.1.z_top.total_cmp(&b.1.z_top))
        .map(|(i, _)| i)
}

const MARGIN_PX: u32 = 20;
const X_LABEL_AREA_PX: u32 = 60;
const Y_LABEL_AREA_PX: u32 = 80;
/// Width of the legend column to the right of every plot.
const LEGEND_PX: u32 = 330;

/// How a legend entry is drawn.
#[derive(Clone, Copy)]
enum Swatch {
    Line(RGBColor, u32),
    Dashed(RGBColor),
    Fill(RGBColor),
    Ring(RGBColor),
    Dot(RGBColor),
    Triangle(RGBColor),
    Cross(RGBColor),
    Square(RGBColor),
    /// No mark: a note.
    Blank,
}

/// A legend in its own column, so that it never hides data.
fn draw_legend(area: &DrawingArea<BitMapBackend<'_>, Shift>, top_px: i32, entries: &[(String, Swatch)]) -> DrawResult {
    if entries.is_empty() {
        return Ok(());
    }
    let row = 26;
    let (x0, y0) = (12, top_px);
    let (w, _) = area.dim_in_pixel();
    let mut text_w = 0;
    for (label, _) in entries {
        text_w = text_w.max(area.estimate_text_size(label, &font(17))?.0 as i32);
    }
    let x1 = (x0 + 52 + text_w + 12).min(w as i32 - 2);
    let h = row * entries.len() as i32 + 14;
    area.draw(&Rectangle::new([(x0, y0), (x1, y0 + h)], WHITE.filled()))?;
    area.draw(&Rectangle::new([(x0, y0), (x1, y0 + h)], BLACK.mix(0.5).stroke_width(1)))?;
    for (i, (label, swatch)) in entries.iter().enumerate() {
        let (x, y) = (x0 + 14, y0 + 7 + row * i as i32 + row / 2);
        match *swatch {
            Swatch::Line(c, width) => area.draw(&PathElement::new(vec![(x, y), (x + 26, y)], c.stroke_width(width)))?,
            Swatch::Dashed(c) => {
                area.draw(&PathElement::new(vec![(x, y), (x + 9, y)], c.stroke_width(2)))?;
                area.draw(&PathElement::new(vec![(x + 17, y), (x + 26, y)], c.stroke_width(2)))?;
            }
            Swatch::Fill(c) => {
                area.draw(&Rectangle::new([(x, y - 8), (x + 26, y + 8)], c.filled()))?;
                area.draw(&Rectangle::new([(x, y - 8), (x + 26, y + 8)], BLACK.mix(0.4).stroke_width(1)))?;
            }
            Swatch::Ring(c) => area.draw(&Circle::new((x + 13, y), 6, c.stroke_width(2)))?,
            Swatch::Dot(c) => area.draw(&Circle::new((x + 13, y), 7, c.filled()))?,
            Swatch::Triangle(c) => area.draw(&TriangleMarker::new((x + 13, y), 9, c.filled()))?,
            Swatch::Cross(c) => area.draw(&Cross::new((x + 13, y), 6, c.stroke_width(2)))?,
            Swatch::Square(c) => {
                area.draw(&Rectangle::new([(x + 7, y - 6), (x + 19, y + 6)], WHITE.filled()))?;
                area.draw(&Rectangle::new([(x + 7, y - 6), (x + 19, y + 6)], c.stroke_width(2)))?;
            }
            Swatch::Blank => {}
        }
        area.draw(&Text::new(label.clone(), (x + 38, y - 9), font(17)))?;
    }
    Ok(())
}

fn stage_entries(trace: &RenderTrace, width: u32) -> Vec<(String, Swatch)> {
    let mut stages: Vec<u8> = trace.steps.iter().map(|s| s.stage).collect();
    stages.sort_unstable();
    stages.dedup();
    stages
        .into_iter()
        .map(|k| (STAGE_NAMES[usize::from(k.min(2))].to_string(), Swatch::Line(stage_colour(k), width)))
        .collect()
}

fn draw_map(root: &DrawingArea<BitMapBackend<'_>, Shift>, trace: &RenderTrace, view: View) -> DrawResult {
    root.fill(&WHITE)?;
    let subtitle = match view {
        View::Top => "top view: the cell from above, the flange's path coloured by stage",
        View::Side => "side view from the front (y-z): the flange's path from the pick over to the place",
    };
    let area = root.titled(&trace.title, font(30))?;
    let area = area.titled(subtitle, font(20).color(&RGBColor(90, 90, 90)))?;
    let (w, h) = area.dim_in_pixel();
    let (area, legend_area) = area.split_horizontally(w - LEGEND_PX);
    let mut legend: Vec<(String, Swatch)> = Vec::new();

    // What must be in the picture.
    let mut bounds = Bounds::empty();
    for s in trace.pick_slots.iter().chain(&trace.place_slots) {
        let [a, b] = slot_rect(view, s);
        bounds.add(a);
        bounds.add(b);
    }
    for s in &trace.steps {
        bounds.add(view.project(s.flange));
        bounds.add(view.project(s.target));
    }
    bounds.add(view.project(trace.active_pick));
    bounds.add(view.project(trace.active_place));
    let base = trace.robot_base;
    let [bx, by] = base.centre_xy;
    match view {
        View::Top => {
            bounds.add((by - base.radius_m, -(bx - base.radius_m)));
            bounds.add((by + base.radius_m, -(bx + base.radius_m)));
        }
        View::Side => {
            bounds.add((by - base.radius_m, 0.0));
            bounds.add((by + base.radius_m, base.height_m));
        }
    }
    let plot_px = (w - LEGEND_PX - 2 * MARGIN_PX - Y_LABEL_AREA_PX, h - 2 * MARGIN_PX - X_LABEL_AREA_PX);
    let b = bounds.equal_aspect(0.12, plot_px);

    let mut chart = ChartBuilder::on(&area)
        .margin(MARGIN_PX)
        .margin_right(0)
        .x_label_area_size(X_LABEL_AREA_PX)
        .y_label_area_size(Y_LABEL_AREA_PX)
        .build_cartesian_2d(b.h0..b.h1, b.v0..b.v1)?;
    let flip = |v: &f64| format!("{:.1}", -v + 0.0);
    let plain = |v: &f64| format!("{v:.1}");
    let mut mesh = chart.configure_mesh();
    mesh.x_desc("y (m)      ← place stack  ·  pick stack →")
        .label_style(font(18))
        .axis_desc_style(font(20))
        .max_light_lines(1)
        .light_line_style(RGBColor(245, 245, 245))
        .bold_line_style(RGBColor(222, 222, 222))
        .x_label_formatter(&plain);
    match view {
        View::Top => mesh.y_desc("x (m), away from the robot ↓").y_label_formatter(&flip),
        View::Side => mesh.y_desc("z (m)").y_label_formatter(&plain),
    };
    mesh.draw()?;

    // Stands and pallets.
    let sides = [
        (&trace.pick_slots, slot_under(&trace.pick_slots, trace.active_pick), PICK_COLOUR, "pick"),
        (&trace.place_slots, slot_under(&trace.place_slots, trace.active_place), PLACE_COLOUR, "place"),
    ];
    for (slots, _, _, name) in &sides {
        if slots.is_empty() {
            continue;
        }
        let lowest = slots.iter().map(|s| s.z_bottom).fold(f64::INFINITY, f64::min);
        let (mut lo, mut hi) = ((f64::INFINITY, f64::INFINITY), (f64::NEG_INFINITY, f64::NEG_INFINITY));
        for s in slots.iter() {
            for (ph, pv) in slot_rect(view, s) {
                lo = (lo.0.min(ph), lo.1.min(pv));
                hi = (hi.0.max(ph), hi.1.max(pv));
            }
        }
        let count = slots.iter().filter(|s| s.occupied).count();
        let label = format!("{name} stack: {count} pallet{}", if count == 1 { "" } else { "s" });
        match view {
            View::Side if lowest > 0.0 => {
                let r = [(lo.0, 0.0), (hi.0, lowest)];
                chart.draw_series([
                    Rectangle::new(r, STAND_FILL.filled()),
                    Rectangle::new(r, BLACK.mix(0.4).stroke_width(1)),
                ])?;
                let centre = ((lo.0 + hi.0) / 2.0, lowest / 2.0);
                chart.draw_series([EmptyElement::at(centre)
                    + Text::new(
                        format!("{name} stand"),
                        (0, 0),
                        font(18).pos(Pos::new(HPos::Center, VPos::Center)),
                    )])?;
            }
            View::Side => {}
            View::Top => {
                // Above the stack (towards the robot).
                let at = ((lo.0 + hi.0) / 2.0, hi.1);
                chart.draw_series([EmptyElement::at(at)
                    + Text::new(label, (0, -6), font(18).pos(Pos::new(HPos::Center, VPos::Bottom)))])?;
            }
        }
    }
    if view == View::Side && trace.pick_slots.iter().chain(&trace.place_slots).any(|s| s.z_bottom > 0.0) {
        legend.push(("stand".into(), Swatch::Fill(STAND_FILL)));
    }
    // In the top view the pallets of a column overlap: the fill darkens with each one, and the
    // column is labelled with its count.
    let fill_alpha = if view == View::Top { 0.2 } else { 0.5 };
    let (mut any_full, mut any_empty) = (false, false);
    for (slots, _, _, _) in &sides {
        for s in slots.iter() {
            let r = slot_rect(view, s);
            if s.occupied {
                any_full = true;
                chart.draw_series([
                    Rectangle::new(r, PALLET_FILL.mix(fill_alpha).filled()),
                    Rectangle::new(r, PALLET_EDGE.stroke_width(1)),
                ])?;
            } else {
                any_empty = true;
                chart.draw_series(DashedLineSeries::new(
                    rect_outline(r),
                    6,
                    5,
                    PALLET_EDGE.mix(0.5).stroke_width(1),
                ))?;
            }
        }
        if view == View::Top {
            for (corner, count) in column_counts(slots) {
                chart.draw_series([EmptyElement::at(corner)
                    + Text::new(
                        format!("×{count}"),
                        (6, -4),
                        font(16).color(&PALLET_EDGE).pos(Pos::new(HPos::Left, VPos::Bottom)),
                    )])?;
            }
        }
    }
    if any_full {
        let what = if view == View::Top { "pallet (darker: more stacked)" } else { "pallet" };
        legend.push((what.into(), Swatch::Fill(PALLET_SWATCH)));
    }
    if any_empty {
        legend.push(("empty slot".into(), Swatch::Dashed(PALLET_EDGE)));
    }
    for (slots, index, colour, name) in &sides {
        if let Some(i) = index {
            chart.draw_series([Rectangle::new(slot_rect(view, &slots[*i]), colour.stroke_width(3))])?;
            legend.push((format!("active {name} slot"), Swatch::Line(*colour, 3)));
        }
    }

    // The robot's pedestal.
    match view {
        View::Top => {
            let n = 48;
            let circle: Vec<(f64, f64)> = (0..=n)
                .map(|k| {
                    let a = std::f64::consts::TAU * f64::from(k) / f64::from(n);
                    (by + base.radius_m * a.cos(), -(bx + base.radius_m * a.sin()))
                })
                .collect();
            chart.draw_series([Polygon::new(circle.clone(), BASE_FILL.filled())])?;
            chart.draw_series([PathElement::new(circle, BLACK.stroke_width(1))])?;
            chart.draw_series([EmptyElement::at((by, -bx))
                + Text::new("robot", (0, 0), font(18).pos(Pos::new(HPos::Center, VPos::Center)))])?;
        }
        View::Side => {
            let r = [(by - base.radius_m, 0.0), (by + base.radius_m, base.height_m)];
            chart.draw_series([Rectangle::new(r, BASE_FILL.filled()), Rectangle::new(r, BLACK.stroke_width(1))])?;
            chart.draw_series([EmptyElement::at((by, base.height_m / 2.0))
                + Text::new("robot pedestal", (0, 0), font(18).pos(Pos::new(HPos::Center, VPos::Center)))])?;
        }
    }
    legend.push(("robot base (J1 at the origin)".into(), Swatch::Fill(BASE_FILL)));

    // The controller's targets (waypoints), then the flange's path by stage.
    let mut waypoints: Vec<(f64, f64)> = Vec::new();
    for s in &trace.steps {
        let p = view.project(s.target);
        if waypoints.last().is_none_or(|q| (q.0 - p.0).hypot(q.1 - p.1) > 0.01) {
            waypoints.push(p);
        }
    }
    chart.draw_series(waypoints.iter().map(|&p| Cross::new(p, 5, TARGET_COLOUR.stroke_width(2))))?;
    legend.push(("controller target".into(), Swatch::Cross(TARGET_COLOUR)));
    for (stage, runs) in stage_runs(trace, |s| view.project(s.flange)) {
        for run in runs {
            chart.draw_series(LineSeries::new(run, stage_colour(stage).stroke_width(3)))?;
        }
    }
    legend.extend(stage_entries(trace, 3));

    // Events, then start and end and the gripping targets on top.
    for (n, (k, label)) in trace.events.iter().enumerate() {
        let p = view.project(trace.steps[*k].flange);
        chart.draw_series([EmptyElement::at(p) + Circle::new((0, 0), 8, EVENT_COLOUR.stroke_width(2))])?;
        // Labels of events at the same place stack downwards instead of overwriting each other.
        let row = trace.events[..n]
            .iter()
            .filter(|(j, _)| {
                let q = view.project(trace.steps[*j].flange);
                (q.0 - p.0).hypot(q.1 - p.1) < 0.08
            })
            .count() as i32;
        // Near the right edge the label goes to the left of the mark, so that it is not cut off.
        let text = format!("{label} (t = {:.1} s)", *k as f64 * trace.dt_s);
        let (tw, th) = root.estimate_text_size(&text, &font(17))?;
        let (tw, th, y) = (tw as i32, th as i32, 20 * row);
        let (x0, anchor_x, hpos) =
            if p.0 > b.h0 + 0.72 * (b.h1 - b.h0) { (-12 - tw, -12, HPos::Right) } else { (12, 12, HPos::Left) };
        // A light box under the text keeps it readable over pallets and paths.
        let backing =
            Rectangle::new([(x0 - 3, y - th / 2 - 2), (x0 + tw + 3, y + th / 2 + 2)], WHITE.mix(0.75).filled());
        let label = Text::new(text, (anchor_x, y), font(17).pos(Pos::new(hpos, VPos::Center)));
        chart.draw_series([EmptyElement::at(p) + backing + label])?;
    }
    if !trace.events.is_empty() {
        legend.push(("event (flange position)".into(), Swatch::Ring(EVENT_COLOUR)));
    }
    let first = view.project(trace.steps[0].flange);
    let last = view.project(trace.steps[trace.steps.len() - 1].flange);
    chart.draw_series([
        EmptyElement::at(first) + Rectangle::new([(-6, -6), (6, 6)], WHITE.filled()),
        EmptyElement::at(first) + Rectangle::new([(-6, -6), (6, 6)], BLACK.stroke_width(2)),
    ])?;
    chart.draw_series([Circle::new(last, 5, BLACK.filled())])?;
    legend.push(("start".into(), Swatch::Square(BLACK)));
    legend.push(("end".into(), Swatch::Dot(BLACK)));
    for (target, colour, name) in
        [(trace.active_pick, PICK_COLOUR, "pick target"), (trace.active_place, PLACE_COLOUR, "place target")]
    {
        chart.draw_series([TriangleMarker::new(view.project(target), 9, colour.filled())])?;
        legend.push((format!("{name} (gripping height)"), Swatch::Triangle(colour)));
    }

    draw_legend(&legend_area, MARGIN_PX as i32, &legend)?;
    root.present()?;
    Ok(())
}

/// Each footprint column of a stack (slots at the same xy) with its number of occupied slots,
/// at the corner of the footprint nearest the robot and to the left (top view coordinates).
fn column_counts(slots: &[Slot]) -> Vec<((f64, f64), usize)> {
    let mut columns: Vec<([f64; 2], [f64; 2], usize)> = Vec::new();
    for s in slots {
        let occupied = usize::from(s.occupied);
        match columns.iter_mut().find(|(c, _, _)| (c[0] - s.centre_xy[0]).hypot(c[1] - s.centre_xy[1]) < 0.02) {
            Some(col) => col.2 += occupied,
            None => columns.push((s.centre_xy, s.half_extents_xy, occupied)),
        }
    }
    columns.into_iter().map(|(c, he, n)| ((c[1] - he[1], -(c[0] + he[0])), n)).collect()
}

fn rect_outline([(a, b), (c, d)]: [(f64, f64); 2]) -> Vec<(f64, f64)> {
    vec![(a, b), (c, b), (c, d), (a, d), (a, b)]
}

type Polyline = Vec<(f64, f64)>;
type StageRuns = Vec<(u8, Vec<Polyline>)>;

/// The path split into runs of one stage each; a run starts at the last point of the one before,
/// so that the line has no gaps. Grouped by stage, in stage order.
fn stage_runs(trace: &RenderTrace, point: impl Fn(&TraceStep) -> (f64, f64)) -> StageRuns {
    let mut by_stage: StageRuns = Vec::new();
    let mut current: Vec<(f64, f64)> = Vec::new();
    let mut stage = trace.steps[0].stage;
    for s in &trace.steps {
        if s.stage != stage {
            let joint = *current.last().expect("a run has a point");
            push_run(&mut by_stage, stage, std::mem::replace(&mut current, vec![joint]));
            stage = s.stage;
        }
        current.push(point(s));
    }
    push_run(&mut by_stage, stage, current);
    by_stage.sort_by_key(|(s, _)| *s);
    by_stage
}

fn push_run(by_stage: &mut StageRuns, stage: u8, run: Polyline) {
    match by_stage.iter_mut().find(|(s, _)| *s == stage) {
        Some((_, runs)) => runs.push(run),
        None => by_stage.push((stage, vec![run])),
    }
}

// ---------------------------------------------------------------------------------------------
// The timeline

/// Smallest error drawn on the log axis (m): 0.1 mm.
const ERROR_FLOOR_M: f64 = 1e-4;

fn draw_timeline(root: &DrawingArea<BitMapBackend<'_>, Shift>, trace: &RenderTrace) -> DrawResult {
    root.fill(&WHITE)?;
    let area = root.titled(&trace.title, font(30))?;
    let area = area.titled(
        "timeline: stage flag, distance to the pick and place targets, contact force",
        font(20).color(&RGBColor(90, 90, 90)),
    )?;
    let (w, h) = area.dim_in_pixel();
    let (area, legend_area) = area.split_horizontally(w - LEGEND_PX);
    let panels = area.split_by_breakpoints::<u32, u32, _, _>([], [h * 27 / 100, h * 64 / 100]);
    let legend_top = [MARGIN_PX as i32, (h * 27 / 100) as i32 + 5, (h * 64 / 100) as i32 + 5];
    let dt = trace.dt_s;
    let n = trace.steps.len();
    let t_end = ((n.max(2) - 1) as f64 * dt).max(dt);
    let time = |k: usize| k as f64 * dt;
    let seconds = |v: &f64| if t_end >= 5.0 { format!("{v:.0}") } else { format!("{v:.1}") };
    const GREY: RGBColor = RGBColor(120, 120, 120);
    let closed_fill = GREY.mix(0.15).filled();

    // Spans where the gripper is closed, in seconds.
    let mut closed: Vec<(f64, f64)> = Vec::new();
    let mut start = None;
    for (k, s) in trace.steps.iter().enumerate() {
        match (s.gripper_closed, start) {
            (true, None) => start = Some(k),
            (false, Some(a)) => {
                closed.push((time(a), time(k)));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(a) = start {
        closed.push((time(a), time(n - 1).max(time(a) + dt)));
    }
    let closed_entry = || {
        if closed.is_empty() {
            None
        } else {
            Some(("gripper closed".to_string(), Swatch::Fill(RGBColor(225, 225, 225))))
        }
    };
    let event_entry =
        || if trace.events.is_empty() { None } else { Some(("event".to_string(), Swatch::Dashed(EVENT_COLOUR))) };

    let label_px = 100;
    // 1: stage flag and gripper.
    {
        let (y0, y1) = (-0.3, 3.0);
        let mut chart = ChartBuilder::on(&panels[0])
            .margin(MARGIN_PX)
            .margin_right(0)
            .margin_bottom(5)
            .x_label_area_size(35)
            .y_label_area_size(label_px)
            .build_cartesian_2d(0.0..t_end, y0..y1)?;
        chart
            .configure_mesh()
            .y_desc("stage flag k")
            .y_labels(4)
            .y_label_formatter(&|v: &f64| {
                if (v - v.round()).abs() < 1e-9 && *v >= 0.0 && *v <= 2.0 { format!("{v:.0}") } else { String::new() }
            })
            .x_label_formatter(&seconds)
            .label_style(font(17))
            .axis_desc_style(font(19))
            .max_light_lines(1)
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(225, 225, 225))
            .draw()?;
        chart.draw_series(closed.iter().map(|&(a, b)| Rectangle::new([(a, y0), (b, y1)], closed_fill)))?;
        draw_event_lines(&mut chart, trace, y0, y1)?;
        // A step plot coloured by stage: one level segment per run of equal k, each starting
        // with its riser from the level before.
        let mut k0 = 0;
        while k0 < n {
            let stage = trace.steps[k0].stage;
            let k1 = (k0..n).find(|&k| trace.steps[k].stage != stage).unwrap_or(n);
            let v = f64::from(stage);
            let mut points = Vec::with_capacity(3);
            if k0 > 0 {
                points.push((time(k0), f64::from(trace.steps[k0 - 1].stage)));
            }
            points.push((time(k0), v));
            points.push((if k1 < n { time(k1) } else { t_end }, v));
            chart.draw_series([PathElement::new(points, stage_colour(stage).stroke_width(4))])?;
            k0 = k1;
        }
        for (i, (k, label)) in trace.events.iter().enumerate() {
            // Three rows of labels, so that events close in time do not overwrite each other.
            let y = 2.9 - 0.28 * (i % 3) as f64;
            chart.draw_series([EmptyElement::at((time(*k), y)) + Text::new(label.clone(), (4, -2), font(16))])?;
        }
        let mut legend = stage_entries(trace, 4);
        legend.extend(closed_entry());
        legend.extend(event_entry());
        draw_legend(&legend_area, legend_top[0], &legend)?;
    }

    // 2: errors, log scale.
    {
        let max_e = trace.steps.iter().map(|s| s.e_pick.max(s.e_place)).fold(0.0, f64::max);
        let top = (max_e * 2.0).max(ERROR_FLOOR_M * 100.0);
        let mut chart = ChartBuilder::on(&panels[1])
            .margin(MARGIN_PX)
            .margin_right(0)
            .margin_top(5)
            .margin_bottom(5)
            .x_label_area_size(35)
            .y_label_area_size(label_px)
            .build_cartesian_2d(0.0..t_end, (ERROR_FLOOR_M..top).log_scale())?;
        chart
            .configure_mesh()
            .y_desc("distance to target (log)")
            .y_label_formatter(&|v: &f64| {
                if *v >= 1.0 {
                    format!("{v:.0} m")
                } else if *v >= 0.01 {
                    format!("{:.0} cm", v * 100.0)
                } else if *v >= 0.001 {
                    format!("{:.0} mm", v * 1000.0)
                } else {
                    format!("{:.1} mm", v * 1000.0)
                }
            })
            .x_label_formatter(&seconds)
            .label_style(font(17))
            .axis_desc_style(font(19))
            .max_light_lines(1)
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(222, 222, 222))
            .draw()?;
        chart.draw_series(closed.iter().map(|&(a, b)| Rectangle::new([(a, ERROR_FLOOR_M), (b, top)], closed_fill)))?;
        draw_event_lines(&mut chart, trace, ERROR_FLOOR_M, top)?;
        type Series = (&'static str, RGBColor, fn(&TraceStep) -> f64);
        let series: [Series; 2] = [
            ("e_pick: flange to pick target", PICK_COLOUR, |s| s.e_pick),
            ("e_place: flange to place target", PLACE_COLOUR, |s| s.e_place),
        ];
        for (_, colour, get) in series {
            chart.draw_series(LineSeries::new(
                trace.steps.iter().enumerate().map(|(k, s)| (time(k), get(s).max(ERROR_FLOOR_M))),
                colour.stroke_width(2),
            ))?;
        }
        let mut legend: Vec<(String, Swatch)> =
            series.iter().map(|(name, c, _)| (name.to_string(), Swatch::Line(*c, 2))).collect();
        legend.push((format!("(under {:.1} mm: on the axis)", ERROR_FLOOR_M * 1e3), Swatch::Blank));
        legend.extend(closed_entry());
        draw_legend(&legend_area, legend_top[1], &legend)?;
    }

    // 3: contact force.
    {
        let max_f = trace.steps.iter().map(|s| s.contact_force_n).fold(0.0, f64::max);
        let top = (max_f * 1.15).max(1.0);
        let mut chart = ChartBuilder::on(&panels[2])
            .margin(MARGIN_PX)
            .margin_right(0)
            .margin_top(5)
            .x_label_area_size(X_LABEL_AREA_PX)
            .y_label_area_size(label_px)
            .build_cartesian_2d(0.0..t_end, 0.0..top)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc("contact force (N)")
            .x_label_formatter(&seconds)
            .y_label_formatter(&|v: &f64| if top >= 10.0 { format!("{v:.0}") } else { format!("{v:.1}") })
            .label_style(font(17))
            .axis_desc_style(font(19))
            .max_light_lines(1)
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(222, 222, 222))
            .draw()?;
        chart.draw_series(closed.iter().map(|&(a, b)| Rectangle::new([(a, 0.0), (b, top)], closed_fill)))?;
        draw_event_lines(&mut chart, trace, 0.0, top)?;
        chart.draw_series(LineSeries::new(
            trace.steps.iter().enumerate().map(|(k, s)| (time(k), s.contact_force_n)),
            FORCE_COLOUR.stroke_width(2),
        ))?;
        let mut legend = vec![("penalized contact normal force".to_string(), Swatch::Line(FORCE_COLOUR, 2))];
        legend.extend(closed_entry());
        draw_legend(&legend_area, legend_top[2], &legend)?;
    }
    root.present()?;
    Ok(())
}

/// Dashed vertical lines at the events, from `y0` to `y1`.
fn draw_event_lines<Y: Ranged<ValueType = f64>>(
    chart: &mut ChartContext<'_, BitMapBackend<'_>, Cartesian2d<RangedCoordf64, Y>>,
    trace: &RenderTrace,
    y0: f64,
    y1: f64,
) -> DrawResult {
    for (k, _) in &trace.events {
        let t = *k as f64 * trace.dt_s;
        chart.draw_series(DashedLineSeries::new([(t, y0), (t, y1)], 5, 4, EVENT_COLOUR.mix(0.6).stroke_width(1)))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const PITCH_M: f64 = 0.1143;

    /// The 20 slots of one stack in the layout of WORKCELL.md; `place` mirrors the layers.
    fn slots(place: bool, occupied: impl Fn(usize) -> bool) -> Vec<Slot> {
        (0..20)
            .map(|i| {
                let (layer, c, r) = (i / 4, i % 2, (i / 2) % 2);
                let (x, y) = if place {
                    (0.27623 + 0.59055 * c as f64, -0.875 - 0.6223 * r as f64)
                } else {
                    (0.276225 + 0.59055 * c as f64, 0.803275 + 0.6223 * r as f64)
                };
                let z_bottom = 0.53 + PITCH_M * layer as f64;
                Slot {
                    centre_xy: [x, y],
                    half_extents_xy: [0.56515 / 2.0, 0.60325 / 2.0],
                    z_bottom,
                    z_top: z_bottom + 0.14,
                    occupied: occupied(i),
                }
            })
            .collect()
    }

    /// An expert-like episode: pallet 13 (layer 3) from the pick stack to place layer 1, with a
    /// flange that moves toward each waypoint at 1 m/s and dwells at the grip and the release.
    fn synthetic_trace() -> RenderTrace {
        let dt_s: f64 = 1.0 / 24.0;
        let pick = [0.866775, 0.803275, 0.7343 + PITCH_M * 3.0];
        let place = [0.86678, -0.875, 0.7624 + PITCH_M];
        let up = |p: [f64; 3], dz: f64| [p[0], p[1], p[2] + dz];
        // (waypoint, dwell steps after reaching it, event on arrival)
        let plan: Vec<([f64; 3], usize, Option<&str>)> = vec![
            (up(pick, 0.4), 0, None),
            (up(pick, 0.112), 0, None),
            (pick, 29, Some("grip")),
            (up(pick, 0.112), 0, Some("lifted clear")),
            (up(pick, 0.4), 0, None),
            ([1.0, 0.0, 2.03], 0, None),
            ([place[0], place[1], 2.0], 0, None),
            (up(place, 0.11), 0, None),
            (place, 36, Some("release")),
            (up(place, 0.3), 0, Some("seated")),
        ];
        let mut flange = [0.9, 0.0, 1.6];
        let mut steps = Vec::new();
        let mut events = Vec::new();
        let mut stage = 0u8;
        let mut closed = false;
        for (target, dwell, event) in plan {
            loop {
                let d = [target[0] - flange[0], target[1] - flange[1], target[2] - flange[2]];
                let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let stepm = (1.0 * dt_s).min(dist);
                if dist > 1e-9 {
                    for a in 0..3 {
                        flange[a] += d[a] / dist * stepm;
                    }
                }
                let err = |t: [f64; 3]| {
                    ((t[0] - flange[0]).powi(2) + (t[1] - flange[1]).powi(2) + (t[2] - flange[2]).powi(2)).sqrt()
                };
                let near = err(pick) < 0.2 && stage == 1 || err(place) < 0.2 && closed;
                steps.push(TraceStep {
                    flange,
                    target,
                    stage,
                    e_pick: if stage == 0 { err(pick) } else { 0.0012 },
                    e_place: if stage == 2 { 0.0031 } else { err(place) },
                    gripper_closed: closed,
                    contact_force_n: if near { 40.0 + 25.0 * (steps.len() as f64 * 0.7).sin() } else { 0.0 },
                });
                if dist < 1e-9 {
                    break;
                }
            }
            if let Some(e) = event {
                events.push((steps.len() - 1, e.to_string()));
                match e {
                    "grip" => closed = true,
                    "release" => closed = false,
                    _ => {}
                }
            }
            for _ in 0..dwell {
                let mut s = *steps.last().unwrap();
                s.gripper_closed = closed;
                steps.push(s);
            }
            if event == Some("grip") {
                stage = 1;
            }
            if event == Some("release") {
                stage = 2;
            }
        }
        while steps.len() < 600 {
            steps.push(*steps.last().unwrap());
        }
        // Visiting order within a layer: 0, 2, 3, 1; layer 4 is done, 12, 14, 15 are done.
        let picked = |i: usize| i >= 16 || [12, 14, 15].contains(&i);
        RenderTrace {
            title: "expert · worn · seed 7 · pallet 13".into(),
            dt_s,
            steps,
            pick_slots: slots(false, |i| !picked(i)),
            // Place layer M receives pick layer 4 - M: layer 0 is full, layer 1 holds 12, 14, 15.
            place_slots: slots(true, |i| i / 4 == 0 || (i / 4 == 1 && [0, 2, 3].contains(&(i % 4)))),
            active_pick: pick,
            active_place: place,
            events,
            robot_base: RobotBase::default(),
            replay: Default::default(),
        }
    }

    fn png_size(bytes: &[u8]) -> (u32, u32) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert_eq!(&bytes[12..16], b"IHDR");
        assert!(bytes.ends_with(&[0x49, 0x45, 0x4e, 0x44, 0xae, 0x42, 0x60, 0x82]), "IEND at the end");
        let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
        (be(16), be(20))
    }

    #[test]
    fn renders_three_pictures_and_a_csv() {
        let trace = synthetic_trace();
        let dir = std::env::var_os("PNP_RENDER_TEST_OUT")
            .map(PathBuf::from)
            .unwrap_or_else(|| std::env::temp_dir().join(format!("pnp-render-test-{}", std::process::id())));
        let files = render_episode(&trace, &dir).unwrap();
        let names: Vec<_> = files.iter().map(|p| p.file_name().unwrap().to_str().unwrap().to_string()).collect();
        assert_eq!(names, [TOP_PNG, SIDE_PNG, TIMELINE_PNG, TRACE_CSV]);
        for (path, size) in files.iter().zip([TOP_SIZE, SIDE_SIZE, TIMELINE_SIZE]) {
            let bytes = std::fs::read(path).unwrap();
            assert_eq!(png_size(&bytes), size, "{}", path.display());
            // A blank picture of this size compresses to a few kB; a plot with text is far more.
            assert!(bytes.len() > 30_000, "{} is only {} bytes", path.display(), bytes.len());
        }
        let csv = std::fs::read_to_string(&files[3]).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 1 + trace.steps.len());
        assert!(lines[0].starts_with("step,t_s,flange_x_m"));
        let cols = lines[0].split(',').count();
        assert!(lines.iter().all(|l| l.split(',').count() == cols), "every row has {cols} columns");
        let (grip_step, _) = trace.events.iter().find(|(_, l)| l == "grip").unwrap();
        assert!(lines[1 + grip_step].ends_with(",grip"), "{}", lines[1 + grip_step]);
        if std::env::var_os("PNP_RENDER_TEST_OUT").is_none() {
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }

    #[test]
    fn draws_into_memory_with_ink_in_every_view() {
        register_embedded_font().unwrap();
        let trace = synthetic_trace();
        let (w, h) = (800u32, 500u32);
        for view in [View::Top, View::Side] {
            let mut buf = vec![0u8; (w * h * 3) as usize];
            draw_map(&BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area(), &trace, view).unwrap();
            let white = buf.chunks(3).filter(|p| p == &[255, 255, 255]).count();
            let coloured = buf.chunks(3).filter(|p| p[0].abs_diff(p[1]) > 60 || p[1].abs_diff(p[2]) > 60).count();
            assert!(white > (w * h / 3) as usize, "mostly background");
            assert!(coloured > 1000, "the path and stacks are drawn in colour ({coloured} pixels)");
        }
    }

    #[test]
    fn odd_traces_render_or_are_refused_clearly() {
        let mut t = synthetic_trace();
        let dir = std::env::temp_dir().join(format!("pnp-render-odd-{}", std::process::id()));
        // One step, no slots, no events, no force.
        t.steps.truncate(1);
        t.events.clear();
        t.pick_slots.clear();
        t.place_slots.clear();
        render_episode(&t, &dir).unwrap();

        t.events.push((5, "grip failed".into()));
        let err = render_episode(&t, &dir).unwrap_err().to_string();
        assert!(err.contains("grip failed") && err.contains("1 steps"), "{err}");
        t.events.clear();
        t.steps[0].e_pick = f64::NAN;
        assert!(matches!(render_episode(&t, &dir), Err(RenderError::InvalidTrace(_))));
        t.steps.clear();
        assert!(matches!(render_episode(&t, &dir), Err(RenderError::EmptyTrace)));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
