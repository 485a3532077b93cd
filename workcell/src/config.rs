//! The workcell's configuration: every parameter a named field with the defaults of
//! `WORKCELL.md`, and the scenario presets (`smooth`, `worn`, `harsh`) as data in `assets/`.
//!
//! A preset file holds only what differs from the defaults; unknown fields are refused with
//! the path of the field in the message.

pub use crate::cell::layout::LayoutConfig;
use serde::{Deserialize, Serialize};

/// Everything that defines one workcell and its task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorkcellConfig {
    /// Preset name, recorded in every artifact.
    pub scenario: String,
    pub timing: TimingConfig,
    pub layout: LayoutConfig,
    pub pallet: PalletConfig,
    pub gripper: GripperConfig,
    pub motion: MotionConfig,
    pub wear: WearConfig,
    pub task: TaskConfig,
    pub reward: RewardConfig,
    pub solver: SolverConfig,
}

impl Default for WorkcellConfig {
    fn default() -> Self {
        Self {
            scenario: "smooth".into(),
            timing: TimingConfig::default(),
            layout: LayoutConfig::default(),
            pallet: PalletConfig::default(),
            gripper: GripperConfig::default(),
            motion: MotionConfig::default(),
            wear: WearConfig::default(),
            task: TaskConfig::default(),
            reward: RewardConfig::default(),
            solver: SolverConfig::default(),
        }
    }
}

/// Simulation and control rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TimingConfig {
    /// Physics rate. 240 Hz as in the original.
    pub physics_hz: f64,
    /// Physics steps per environment (control) step: 10 gives 24 Hz control.
    pub physics_steps_per_env_step: u32,
    /// Fixed horizon of an AIRL episode and the time limit of a stage 2 episode.
    pub horizon_steps: u32,
}

impl Default for TimingConfig {
    fn default() -> Self {
        Self { physics_hz: 240.0, physics_steps_per_env_step: 10, horizon_steps: 600 }
    }
}

impl TimingConfig {
    pub fn physics_dt_s(&self) -> f64 {
        1.0 / self.physics_hz
    }
    pub fn env_dt_s(&self) -> f64 {
        self.physics_steps_per_env_step as f64 / self.physics_hz
    }
}

/// Pallet geometry and material (WORKCELL.md "Pallets and wear").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PalletConfig {
    /// Outer footprint x, y (22.25 x 23.75 in).
    pub footprint_m: [f64; 2],
    pub wall_thickness_m: f64,
    pub base_plate_thickness_m: f64,
    /// Height of the lower band that enters the nest of the pallet below.
    pub band_height_m: f64,
    pub band_thickness_m: f64,
    /// Clearance per side between the band and the nest it enters.
    pub band_clearance_m: f64,
    /// Extra inset of the band's lower edge: a lead-in chamfer that guides the band into the
    /// nest, over the band's lowest `band_taper_height_m`; above it the band is straight.
    pub band_taper_m: f64,
    pub band_taper_height_m: f64,
    /// How far each band wall's outer face stops short of the band's outer corners on the
    /// stacked pallets (moulded pallets' corners are rounded; the active pallet keeps square
    /// corners, `cell::pallet::active_pallet_shape`). Above the contact prediction distance less
    /// the clearance (3 mm), a band wall no longer meets the nest walls beside the one it faces:
    /// 0.006 gave about 5% more env steps/s in `pnp bench env` (docs/workcell.md, "Speed,
    /// session 16"). Off (0) by default: it changes the stacks every episode picks from.
    pub band_corner_relief_m: f64,
    pub boss_diameter_m: f64,
    pub boss_height_m: f64,
    pub mass_kg: f64,
    pub friction: f64,
    /// Flange height above the pallet's underside when the pads are on the boss. Derived from the
    /// layout facts: 0.7343 m grip target over a 0.53 m tray.
    pub grip_height_above_bottom_m: f64,
}

impl Default for PalletConfig {
    fn default() -> Self {
        Self {
            footprint_m: [0.56515, 0.60325],
            wall_thickness_m: 0.017,
            base_plate_thickness_m: 0.015,
            band_height_m: 0.025,
            band_thickness_m: 0.015,
            band_clearance_m: 0.001,
            band_taper_m: 0.008,
            band_taper_height_m: 0.010,
            band_corner_relief_m: 0.0,
            boss_diameter_m: 0.050,
            boss_height_m: 0.065,
            mass_kg: 5.0,
            friction: 0.5,
            grip_height_above_bottom_m: 0.2043,
        }
    }
}

impl PalletConfig {
    /// Height of the wall tops above the pallet's underside: the next pallet's base plate rests
    /// on them, so it equals the nesting pitch plus the band height.
    pub fn wall_top_m(&self, nesting_pitch_m: f64) -> f64 {
        nesting_pitch_m + self.band_height_m
    }
}

/// The three-finger centric gripper (WORKCELL.md "Gripper").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GripperConfig {
    /// Radial distance of a pad's face from the axis when open: closes on cylinders of up to
    /// 82 mm diameter.
    pub open_radius_m: f64,
    /// Stroke per finger (1 in).
    pub stroke_m: f64,
    pub grip_force_n: f64,
    pub finger_speed_m_s: f64,
    pub finger_mass_kg: f64,
    /// Pads span this band below the flange.
    pub pad_top_below_flange_m: f64,
    pub pad_bottom_below_flange_m: f64,
    pub pad_width_m: f64,
    pub pad_thickness_m: f64,
    /// The grip engages only with the flange this close to the grip height.
    pub grip_height_tolerance_m: f64,
    /// A closing that has not engaged after this long has failed.
    pub close_timeout_s: f64,
    /// Pad friction (hard pads on a plastic boss). Above tan(30 deg) = 0.58 (after rapier's
    /// averaging with the pallet's) two pads meeting an off-centre boss together wedge it instead
    /// of sliding it to the axis.
    pub friction: f64,
}

impl Default for GripperConfig {
    fn default() -> Self {
        Self {
            open_radius_m: 0.041,
            stroke_m: 0.0254,
            grip_force_n: 500.0,
            finger_speed_m_s: 0.1,
            finger_mass_kg: 1.5,
            pad_top_below_flange_m: 0.11,
            pad_bottom_below_flange_m: 0.15,
            pad_width_m: 0.024,
            pad_thickness_m: 0.012,
            grip_height_tolerance_m: 0.006,
            close_timeout_s: 0.6,
            friction: 0.3,
        }
    }
}

/// The Cartesian controller and the action's workspace (WORKCELL.md "Robot", "Observation and
/// action").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionConfig {
    pub max_speed_m_s: f64,
    pub max_accel_m_s2: f64,
    pub max_phi_rate_rad_s: f64,
    /// Action normalisation bounds (eq. 3.5): x, y, z, phi.
    pub workspace_min: [f64; 4],
    pub workspace_max: [f64; 4],
    /// `absolute` (eq. 3.4), `delta` (bounded increments of the current target) or `residual`
    /// (a bounded correction to the blind expert's command).
    pub action_mode: ActionMode,
    /// Largest increment per step in delta mode, per axis (m, m, m, rad).
    pub delta_max: [f64; 4],
    /// Largest correction of the expert's target in residual mode, per axis (m, m, m, rad).
    pub residual_max: [f64; 4],
    /// Residual mode: correct the expert only while the gripper holds the pallet (the carry, the
    /// place and the seat; the pick stays the expert's, which picks every pallet). A residual
    /// on the insertion phase only, as in residual RL for industrial insertion: exploration
    /// noise at the pick would cost grips and teach nothing the seat needs.
    pub residual_while_holding: bool,
    /// Residual mode: the rule the policy corrects. `blind` is the production expert; `sensing`
    /// reads the held-offset sensor and the stack camera (`sensor_noise`) and shifts its grip
    /// and place points by them, so that the policy's correction is learned on top of the best
    /// rule the cell's sensors allow (docs/results.md, "In harsh").
    pub residual_base: ResidualBase,
    /// The grip command's hysteresis h on g in [-1, 1] (absolute and delta modes): g > h
    /// closes, g < -h opens, in between the last command holds. 0 is the thesis's raw g (closed
    /// while g > 0), under which a policy exploring g lets go of a carried pallet whenever its
    /// noise crosses zero.
    pub grip_hysteresis: f64,
    /// Smoothing of the policy's command before the controller (thesis ch. 3, action filter).
    pub filter: crate::task::filter::ActionFilterConfig,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            max_speed_m_s: 1.0,
            max_accel_m_s2: 4.0,
            max_phi_rate_rad_s: 2.0,
            workspace_min: [0.0, -1.7, 0.6, -std::f64::consts::PI],
            workspace_max: [1.2, 1.7, 2.1, std::f64::consts::PI],
            action_mode: ActionMode::Absolute,
            delta_max: [0.05, 0.05, 0.05, 0.1],
            residual_max: [0.02, 0.02, 0.03, 0.05],
            residual_while_holding: true,
            residual_base: ResidualBase::Blind,
            grip_hysteresis: 0.0,
            filter: crate::task::filter::ActionFilterConfig::default(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    Absolute,
    Delta,
    /// Residual reinforcement learning (as used for industrial insertion): the blind expert
    /// runs inside the environment, and x, y, z, phi in [-1, 1] shift its target by up to
    /// `residual_max`; the grip stays the expert's (g is ignored). A zero action is the expert.
    Residual,
}

/// The rule a residual policy corrects (`motion.residual_base`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResidualBase {
    #[default]
    Blind,
    Sensing,
}

impl From<pnp_common::runspec::ActionModeName> for ActionMode {
    fn from(m: pnp_common::runspec::ActionModeName) -> Self {
        use pnp_common::runspec::ActionModeName as N;
        match m {
            N::Absolute => ActionMode::Absolute,
            N::Delta => ActionMode::Delta,
            N::Residual => ActionMode::Residual,
        }
    }
}

/// Wear and randomisation (stage 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WearConfig {
    /// Nesting-noise spheres on the active pallet's band (0 disables).
    pub sphere_count: u32,
    pub sphere_radius_m: [f64; 2],
    pub sphere_protrusion_m: [f64; 2],
    pub sphere_edge_margin_m: f64,
    /// Pose noise of the pick columns, never shown to the agent: x, y uniform in +-this.
    pub pose_noise_xy_m: f64,
    pub pose_noise_yaw_rad: f64,
    /// Per-pallet friction, uniform in this range (equal bounds: no randomisation).
    pub friction_range: [f64; 2],
}

impl Default for WearConfig {
    fn default() -> Self {
        Self {
            sphere_count: 0,
            sphere_radius_m: [0.002, 0.006],
            sphere_protrusion_m: [0.0, 0.001],
            sphere_edge_margin_m: 0.010,
            pose_noise_xy_m: 0.0,
            pose_noise_yaw_rad: 0.0,
            friction_range: [0.5, 0.5],
        }
    }
}

/// The task layer: observation, episode mode and success tolerances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskConfig {
    /// `thesis`, `thesis+target`, `contact` or `sensing`, optionally with `:scaled`.
    pub obs_layout: String,
    /// `fixed_horizon` (AIRL: always the full horizon) or `terminate_on_success` (stage 2).
    pub episode_mode: EpisodeMode,
    /// Pallet centre within this of its place target at release (xy).
    pub place_tolerance_m: f64,
    /// Seated check, this long after release.
    pub seat_delay_s: f64,
    pub seat_tilt_tolerance_rad: f64,
    pub seat_yaw_tolerance_rad: f64,
    pub seat_height_tolerance_m: f64,
    /// Lifted clear: the active pallet's underside this far above its pick pose.
    pub lift_clear_m: f64,
    /// Another pallet moved more than this: a safety violation.
    pub displaced_tolerance_m: f64,
    /// The `contact` layout reports the active pallet's displacement over this many steps.
    pub displacement_window_steps: u32,
    /// Which pallet is active: `random` per episode, or a fixed index.
    pub active_pallet: ActivePallet,
    /// The noise of the sensed values of the `sensing` layout.
    pub sensor_noise: SensorNoise,
}

/// A real cell's sensors (the `sensing` layout): the held pallet's offset read from the centric
/// fingers' encoders or a wrist camera (about a millimetre), and force from the servo currents
/// or a wrist force sensor (a few per cent plus a floor). The `vision` layout adds a camera over
/// the pick stack that locates the active pallet's column once per episode, before the approach
/// (a 2D camera calibrated to the cell: a couple of millimetres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorNoise {
    /// Gaussian noise on each axis of the held pallet's offset.
    pub held_offset_sigma_m: f64,
    /// Gaussian noise relative to the force.
    pub force_relative_sigma: f64,
    /// A half-normal floor added to each force reading.
    pub force_sigma_n: f64,
    /// Gaussian noise on each axis (x, y) of the stack camera's reading of the pick column's
    /// offset from nominal; one reading per episode.
    pub pick_offset_sigma_m: f64,
}

impl Default for SensorNoise {
    fn default() -> Self {
        Self { held_offset_sigma_m: 0.001, force_relative_sigma: 0.02, force_sigma_n: 5.0, pick_offset_sigma_m: 0.002 }
    }
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            obs_layout: "thesis+target".into(),
            episode_mode: EpisodeMode::TerminateOnSuccess,
            place_tolerance_m: 0.005,
            seat_delay_s: 0.5,
            seat_tilt_tolerance_rad: 1.0_f64.to_radians(),
            seat_yaw_tolerance_rad: 1.0_f64.to_radians(),
            seat_height_tolerance_m: 0.002,
            lift_clear_m: 0.03,
            displaced_tolerance_m: 0.005,
            displacement_window_steps: 5,
            active_pallet: ActivePallet::Random,
            sensor_noise: SensorNoise::default(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeMode {
    FixedHorizon,
    TerminateOnSuccess,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActivePallet {
    Random,
    Fixed(u32),
}

/// The stage 2 environment reward (thesis eqs. 3.7-3.9), weights indexed by the stage flag k.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// w_xy(k), per metre of planar progress.
    pub w_xy: [f64; 3],
    /// w_z(k) while far from the setpoint in xy, and once within `xy_near_m` (the curriculum on
    /// w_z: low until the xy is reached, then raised; flipped when leaving the pick).
    pub w_z_far: [f64; 3],
    pub w_z_near: [f64; 3],
    pub xy_near_m: f64,
    /// b(k): per-step bonus (after the pick, so that avoiding the pick area does not pay).
    pub bonus: [f64; 3],
    /// w_c, per newton of forbidden contact force (eq. 3.9).
    pub w_contact_per_n: f64,
    /// Paid once when the pallet is seated (ends a stage 2 episode); offsets the per-step bonus
    /// that would otherwise make finishing early a loss.
    pub seated_bonus: f64,
    pub placed_bonus: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            w_xy: [10.0, 10.0, 0.0],
            w_z_far: [2.0, 10.0, 0.0],
            w_z_near: [10.0, 2.0, 0.0],
            xy_near_m: 0.02,
            bonus: [0.0, 0.01, 0.0],
            w_contact_per_n: 0.002,
            seated_bonus: 10.0,
            placed_bonus: 5.0,
        }
    }
}

/// Rapier solver settings that matter for millimetre seating (STACK.md: the default contact
/// softness lets a stack of 5 settle ~9 mm low).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverConfig {
    pub num_solver_iterations: u32,
    pub allowed_linear_error_m: f64,
    pub prediction_distance_m: f64,
    pub contact_natural_frequency_hz: f64,
    pub contact_damping_ratio: f64,
    /// Let bodies at rest sleep (large speed-up; off only for debugging).
    pub allow_sleep: bool,
    /// Reuse a pair's contacts while the bodies moved less than `contact_recycle_distance_m`
    /// since the pair's last full update. rapier's default distance (5 cm) is far too coarse for
    /// this scene: a pallet falling onto a stack passed 5 mm into the walls it landed on, because
    /// its base plate's contact with them was never generated.
    pub contact_recycling: bool,
    pub contact_recycle_distance_m: f64,
    /// How long a pallet must be at rest before it sleeps (rapier's default is 2 s; the stacks
    /// start at rest, so a short spell lets them sleep almost at once).
    pub time_until_sleep_s: f64,
}

impl Default for SolverConfig {
    fn default() -> Self {
        Self {
            num_solver_iterations: 4,
            allowed_linear_error_m: 0.0002,
            prediction_distance_m: 0.004,
            contact_natural_frequency_hz: 120.0,
            contact_damping_ratio: 5.0,
            allow_sleep: true,
            contact_recycling: true,
            contact_recycle_distance_m: 0.0002,
            time_until_sleep_s: 0.5,
        }
    }
}

/// A configuration error, naming the field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown scenario `{0}` (known: smooth, worn, harsh, or a path to a .toml preset)")]
    UnknownScenario(String),
    #[error("reading scenario file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("scenario `{name}`: {source}")]
    Parse { name: String, source: toml::de::Error },
    #[error("`{field}` {problem}")]
    Invalid { field: &'static str, problem: String },
}

const PRESETS: [(&str, &str); 3] = [
    ("smooth", include_str!("../../assets/scenarios/smooth.toml")),
    ("worn", include_str!("../../assets/scenarios/worn.toml")),
    ("harsh", include_str!("../../assets/scenarios/harsh.toml")),
];

impl WorkcellConfig {
    /// A preset by name (`smooth`, `worn`, `harsh`) or a path to a preset file.
    pub fn scenario(name: &str) -> Result<Self, ConfigError> {
        let (label, text) = match PRESETS.iter().find(|(n, _)| *n == name) {
            Some((n, t)) => (n.to_string(), t.to_string()),
            None if name.ends_with(".toml") => {
                let t = std::fs::read_to_string(name)
                    .map_err(|source| ConfigError::Io { path: name.into(), source })?;
                (name.to_string(), t)
            }
            None => return Err(ConfigError::UnknownScenario(name.into())),
        };
        Self::from_toml(&label, &text)
    }

    pub fn from_toml(name: &str, text: &str) -> Result<Self, ConfigError> {
        let cfg: WorkcellConfig =
            toml::from_str(text).map_err(|source| ConfigError::Parse { name: name.into(), source })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        fn bad(field: &'static str, problem: String) -> Result<(), ConfigError> {
            Err(ConfigError::Invalid { field, problem })
        }
        if !(self.timing.physics_hz > 0.0) {
            return bad("timing.physics_hz", format!("must be positive, got {}", self.timing.physics_hz));
        }
        if self.timing.physics_steps_per_env_step == 0 {
            return bad("timing.physics_steps_per_env_step", "must be at least 1".into());
        }
        if self.timing.horizon_steps == 0 {
            return bad("timing.horizon_steps", "must be at least 1".into());
        }
        if self.layout.pallet_count == 0 || self.layout.pallet_count > 20 || self.layout.pallet_count % 4 != 0 {
            return bad("layout.pallet_count", format!("must be 4, 8, .., 20, got {}", self.layout.pallet_count));
        }
        let mut order = self.layout.layer_order;
        order.sort();
        if order != [0, 1, 2, 3] {
            return bad("layout.layer_order", format!("must be a permutation of 0..4, got {:?}", self.layout.layer_order));
        }
        for i in 0..4 {
            if !(self.motion.workspace_min[i] < self.motion.workspace_max[i]) {
                return bad("motion.workspace_min", format!("axis {i}: min {} must be below max {}", self.motion.workspace_min[i], self.motion.workspace_max[i]));
            }
        }
        // Every pick and place target must be inside the action workspace, or the policy could
        // never command them.
        for i in 0..self.layout.pallet_count {
            for (what, t) in [("pick", crate::cell::layout::pick_target(&self.layout, i)), ("place", crate::cell::layout::place_target(&self.layout, i))] {
                for (axis, v) in t.iter().enumerate() {
                    if *v < self.motion.workspace_min[axis] || *v > self.motion.workspace_max[axis] {
                        return bad("motion.workspace_min", format!("the {what} target of pallet {i} ({:.3}, {:.3}, {:.3}) lies outside motion.workspace_min/max", t.x, t.y, t.z));
                    }
                }
            }
        }
        let h = self.motion.grip_hysteresis;
        if !(0.0..1.0).contains(&h) {
            return bad("motion.grip_hysteresis", format!("must be in [0, 1), got {h}"));
        }
        for (field, v) in [("motion.delta_max", self.motion.delta_max), ("motion.residual_max", self.motion.residual_max)] {
            if v.iter().any(|x| !(*x > 0.0)) {
                return bad(field, format!("every bound must be positive, got {v:?}"));
            }
        }
        if !(self.motion.max_speed_m_s > 0.0) || !(self.motion.max_accel_m_s2 > 0.0) {
            return bad("motion.max_speed_m_s", "speed and acceleration limits must be positive".into());
        }
        let g = &self.gripper;
        if g.open_radius_m - g.stroke_m <= 0.0 {
            return bad("gripper.stroke_m", format!("stroke {} closes past the axis (open radius {})", g.stroke_m, g.open_radius_m));
        }
        let boss_r = self.pallet.boss_diameter_m / 2.0;
        if boss_r >= g.open_radius_m || boss_r <= g.open_radius_m - g.stroke_m {
            return bad("pallet.boss_diameter_m", format!("{} m is outside the pads' range {:.4}-{:.4} m", self.pallet.boss_diameter_m, 2.0 * (g.open_radius_m - g.stroke_m), 2.0 * g.open_radius_m));
        }
        let p = &self.pallet;
        if !(0.0..p.band_thickness_m).contains(&p.band_corner_relief_m) {
            return bad("pallet.band_corner_relief_m", format!("must be in [0, band_thickness_m = {}), got {}", p.band_thickness_m, p.band_corner_relief_m));
        }
        let w = &self.wear;
        if w.sphere_radius_m[0] > w.sphere_radius_m[1] || w.sphere_radius_m[0] <= 0.0 {
            return bad("wear.sphere_radius_m", format!("must be 0 < lo <= hi, got {:?}", w.sphere_radius_m));
        }
        if w.sphere_protrusion_m[0] > w.sphere_protrusion_m[1] || w.sphere_protrusion_m[1] > w.sphere_radius_m[0] {
            return bad("wear.sphere_protrusion_m", format!("must be lo <= hi <= the smallest radius, got {:?}", w.sphere_protrusion_m));
        }
        if w.pose_noise_xy_m < 0.0 || w.pose_noise_yaw_rad < 0.0 {
            return bad("wear.pose_noise_xy_m", "noise amplitudes must not be negative".into());
        }
        if w.friction_range[0] > w.friction_range[1] || w.friction_range[0] < 0.0 {
            return bad("wear.friction_range", format!("must be 0 <= lo <= hi, got {:?}", w.friction_range));
        }
        let n = &self.task.sensor_noise;
        for (field, v) in [
            ("task.sensor_noise.held_offset_sigma_m", n.held_offset_sigma_m),
            ("task.sensor_noise.force_relative_sigma", n.force_relative_sigma),
            ("task.sensor_noise.force_sigma_n", n.force_sigma_n),
            ("task.sensor_noise.pick_offset_sigma_m", n.pick_offset_sigma_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, format!("a noise level must be finite and not negative, got {v}"));
            }
        }
        if !crate::task::obs::is_known(&self.task.obs_layout) {
            return bad("task.obs_layout", format!("unknown layout `{}` (known: {:?})", self.task.obs_layout, crate::task::obs::LAYOUT_NAMES));
        }
        if let ActivePallet::Fixed(i) = self.task.active_pallet {
            if i >= self.layout.pallet_count {
                return bad("task.active_pallet", format!("pallet {i} does not exist (count {})", self.layout.pallet_count));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn release_is_a_short_drop() {
        // The layout's release point over the pallet's grip height: a 28 mm drop into the nest.
        let d = crate::cell::layout::place_drop_m(&LayoutConfig::default(), PalletConfig::default().grip_height_above_bottom_m);
        assert!((d - 0.0281).abs() < 1e-9, "{d}");
    }

    #[test]
    fn presets_parse_and_differ() {
        let s = WorkcellConfig::scenario("smooth").unwrap();
        let w = WorkcellConfig::scenario("worn").unwrap();
        let h = WorkcellConfig::scenario("harsh").unwrap();
        assert_eq!(s.wear.sphere_count, 0);
        assert!(w.wear.sphere_count > 0 && w.wear.pose_noise_xy_m > 0.0);
        assert!(h.wear.pose_noise_xy_m > w.wear.pose_noise_xy_m);
        assert_eq!(w.scenario, "worn");
    }

    #[test]
    fn unknown_field_is_named() {
        let err = WorkcellConfig::from_toml("t", "[wear]\nsphere_cnt = 3\n").unwrap_err().to_string();
        assert!(err.contains("sphere_cnt"), "{err}");
    }

    #[test]
    fn unknown_scenario_is_refused() {
        let err = WorkcellConfig::scenario("muddy").unwrap_err().to_string();
        assert!(err.contains("muddy"), "{err}");
    }

    #[test]
    fn invalid_value_names_field() {
        let err = WorkcellConfig::from_toml("t", "[motion]\nworkspace_min = [2.0, -1.7, 0.6, -3.0]\n").unwrap_err().to_string();
        assert!(err.contains("motion.workspace_min"), "{err}");
    }

    #[test]
    fn a_corner_relief_that_would_open_the_band_is_refused() {
        // As wide as the band is thick, the walls would no longer meet inside the corner.
        let err = WorkcellConfig::from_toml("t", "[pallet]\nband_corner_relief_m = 0.015\n").unwrap_err().to_string();
        assert!(err.contains("pallet.band_corner_relief_m"), "{err}");
        assert!(WorkcellConfig::from_toml("t", "[pallet]\nband_corner_relief_m = 0.0\n").is_ok());
    }
}
