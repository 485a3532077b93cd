//! The gymnasium-style environment: `reset(seed)` and `step(action)` returning the observation,
//! the reward, `terminated`, `truncated` and an info struct, on top of one [`Workcell`].
//!
//! The action is [x, y, z, phi, g] in [-1, 1] (eq. 3.4, normalised with eq. 3.5): an absolute
//! flange target (or, in delta mode, a bounded increment of the current target) and a grip
//! command, g > 0 closes. The stage flag k is 0 while approaching the pick, 1 once the grip has
//! engaged, 2 once the pallet is released within tolerance of its place target.

use super::filter::ActionFilter;
use super::obs::{self, Features, Signals};
use super::reward::{self, RewardTerms};
use crate::CellError;
use crate::expert::ExpertView;
use crate::cell::{GripState, ResetSpec, StartState, Workcell, layout, pallet};
use crate::config::{ActionMode, ActivePallet, EpisodeMode, WorkcellConfig};
use nalgebra::{Isometry3, Vector3};
use pnp_common::ObsLayout;
pub use pnp_common::action::ACT_DIM;
pub use pnp_common::env::EpisodeEnd;
use pnp_common::action::{self, AxisMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};


/// How an episode starts.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum EpisodeStart {
    /// At home with the gripper open: the whole task (and pick-phase demonstrations).
    #[default]
    Home,
    /// The active pallet already held above the pick: place-phase episodes.
    Holding,
}

/// Options of one reset.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ResetOptions {
    pub start: EpisodeStart,
    /// Overrides the active pallet of the config.
    pub active: Option<u32>,
    /// Offset of the start flange position (perturbed initial conditions, thesis 4.1.1).
    pub start_offset_m: [f64; 3],
}

/// What an episode has achieved so far, and what happened on this step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepInfo {
    pub stage: u8,
    pub picked: bool,
    pub placed: bool,
    /// Known once the seat has been checked after the release.
    pub seated: Option<bool>,
    pub grip_failures: u32,
    pub safety_violations: u32,
    /// N_t of eq. 3.9 on this step.
    pub contact_force_n: f64,
    pub gripper_force_n: f64,
    pub reward: RewardTerms,
    pub episode_steps: u32,
    pub active: u32,
    /// Sum over the episode's steps of the flange's jerk magnitude (m/s^3, the third finite
    /// difference of its control-step positions, `filter::jerk`) and the number of terms: how
    /// smooth the arm moved, reported with and without the action filter (thesis ch. 3).
    pub jerk_sum_m_s3: f64,
    pub jerk_terms: u32,
}

/// One step's outcome (the observation is written into the caller's buffer). At most one of
/// `terminated` and `truncated` is set; [`StepOutcome::end`] says which as one value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

impl StepOutcome {
    pub fn end(&self) -> EpisodeEnd {
        EpisodeEnd::from_flags(self.terminated, self.truncated)
    }
}

#[derive(Debug, Clone, Default)]
struct Episode {
    info: StepInfo,
    pick_target: Vector3<f64>,
    place_target: Vector3<f64>,
    /// Inactive errors are held at these values (eq. 3.1 and 3.2-3.3).
    held_e_pick: f64,
    held_e_place: f64,
    /// The active pallet's position relative to the flange in a centred grip (the seat below
    /// the place target), which the held-offset sensor reads against.
    held_nominal: Vector3<f64>,
    prev_ee: Vector3<f64>,
    /// The flange's last three control-step positions, oldest first (for the jerk).
    ee_path: [Vector3<f64>; 3],
    /// How many of `ee_path` are filled (the episode's first steps have no third difference).
    ee_path_len: u8,
    target: Vector3<f64>,
    target_phi: f64,
    release_time_s: Option<f64>,
    robot_in_contact: bool,
    displaced: Vec<bool>,
    /// Ring of recent active-pallet positions for the `contact` layout.
    recent_pallet: Vec<Vector3<f64>>,
    /// What the sensors of the `sensing` layout read this step (noise included).
    sensed: Sensed,
    /// Residual mode: the base expert's command for the next step (target, phi, grip).
    base_plan: (Vector3<f64>, f64, bool),
    /// The stack camera's reading of the active pallet's pick column offset (x, y; noise
    /// included), taken once at the reset.
    sensed_pick_offset: [f64; 2],
    /// The grip command in effect (what `motion.grip_hysteresis` holds between thresholds).
    grip_cmd: bool,
    done: bool,
}

/// One step's sensor readings (WORKCELL.md "Observation and action"; `task.sensor_noise`).
#[derive(Debug, Clone, Copy, Default)]
struct Sensed {
    gripped: bool,
    held_offset: [f64; 3],
    gripper_force_n: f64,
    contact_force_n: f64,
}

pub struct PnpEnv {
    /// A copy of the cell's config, so it can be read while the cell is stepped.
    cfg: WorkcellConfig,
    cell: Workcell,
    layout: ObsLayout,
    features: Features,
    ep: Episode,
    seed: u64,
    /// The sensors' noise, its own stream per episode (seeded from the episode's seed), so that
    /// the cell's randomisation does not depend on the layout.
    sensor_rng: ChaCha8Rng,
    /// The action filter (thesis ch. 3), reset with the episode; a clipped pass-through when
    /// disabled.
    filter: ActionFilter,
    /// Residual mode: the blind expert whose command the policy corrects.
    base: Option<Box<crate::expert::Expert>>,
}

/// What the expert reads of its episode: the env's own accessors.
impl ExpertView for PnpEnv {
    fn cell(&self) -> &Workcell {
        PnpEnv::cell(self)
    }
    fn config(&self) -> &WorkcellConfig {
        PnpEnv::config(self)
    }
    fn stage(&self) -> u8 {
        self.ep.info.stage
    }
    fn targets(&self) -> (Vector3<f64>, Vector3<f64>) {
        PnpEnv::targets(self)
    }
    fn sensed_held_offset(&self) -> [f64; 3] {
        PnpEnv::sensed_held_offset(self)
    }
    fn sensed_pick_offset(&self) -> [f64; 2] {
        PnpEnv::sensed_pick_offset(self)
    }
    fn normalize(&self, target: &Vector3<f64>, phi: f64, close: bool) -> [f32; ACT_DIM] {
        PnpEnv::normalize(self, target, phi, close)
    }
}

impl PnpEnv {
    pub fn new(cfg: WorkcellConfig) -> Result<Self, CellError> {
        let features = obs::features(&cfg.task.obs_layout).expect("validated layout");
        let layout = obs::layout(&cfg.task.obs_layout).expect("validated layout");
        let cell = Workcell::new(cfg.clone())?;
        let control_dt_s = cfg.timing.env_dt_s();
        let filter = ActionFilter::new(cfg.motion.filter.clone(), control_dt_s);
        let base_cfg = match cfg.motion.residual_base {
            crate::config::ResidualBase::Blind => crate::expert::ExpertConfig::default(),
            crate::config::ResidualBase::Sensing => crate::expert::ExpertConfig::sensing(true),
        };
        let base = (cfg.motion.action_mode == ActionMode::Residual).then(|| Box::new(crate::expert::Expert::new(base_cfg)));
        let mut env =
            Self { cfg, cell, layout, features, ep: Episode::default(), seed: 0, sensor_rng: ChaCha8Rng::seed_from_u64(0), filter, base };
        env.reset(0, ResetOptions::default())?;
        Ok(env)
    }

    pub fn config(&self) -> &WorkcellConfig {
        &self.cfg
    }
    pub fn obs_layout(&self) -> &ObsLayout {
        &self.layout
    }
    pub fn obs_dim(&self) -> usize {
        self.features.len()
    }
    pub fn cell(&self) -> &Workcell {
        &self.cell
    }
    pub fn cell_mut(&mut self) -> &mut Workcell {
        &mut self.cell
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn filter(&self) -> &ActionFilter {
        &self.filter
    }
    pub fn info(&self) -> &StepInfo {
        &self.ep.info
    }
    /// Nominal pick and place targets of the flange this episode (what the agent is told).
    pub fn targets(&self) -> (Vector3<f64>, Vector3<f64>) {
        (self.ep.pick_target, self.ep.place_target)
    }

    /// Draws the episode's randomisation from `seed` and rebuilds the cell. Writes nothing;
    /// call [`PnpEnv::observe`] for the first observation.
    pub fn reset(&mut self, seed: u64, opts: ResetOptions) -> Result<(), CellError> {
        let cfg = &self.cfg;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = cfg.layout.pallet_count;
        let active = match (opts.active, cfg.task.active_pallet) {
            (Some(a), _) => a,
            (None, ActivePallet::Fixed(a)) => a,
            (None, ActivePallet::Random) => rng.random_range(0..n),
        };
        if active >= n {
            return Err(CellError::BadReset(format!("active pallet {active} does not exist (count {n})")));
        }
        let w = &cfg.wear;
        let mut sym = |a: f64| if a > 0.0 { rng.random_range(-a..=a) } else { 0.0 };
        let mut column_offsets = [[0.0; 3]; 4];
        for c in &mut column_offsets {
            *c = [sym(w.pose_noise_xy_m), sym(w.pose_noise_xy_m), sym(w.pose_noise_yaw_rad)];
        }
        let frictions = (0..n)
            .map(|_| {
                let [lo, hi] = w.friction_range;
                if hi > lo { rng.random_range(lo..hi) } else { lo }
            })
            .collect();
        let spheres = pallet::sample_nest_spheres(&cfg.pallet, w, &mut rng);
        let pick_target = layout::pick_target(&cfg.layout, active);
        let place_target = layout::place_target(&cfg.layout, active);
        let o = Vector3::from(opts.start_offset_m);
        let start = match opts.start {
            EpisodeStart::Home => {
                let h = Vector3::from(cfg.layout.home_m) + o;
                StartState::Free { flange: h.into(), phi: 0.0 }
            }
            EpisodeStart::Holding => {
                // Where the expert lifts a held pallet to, kept within the arm's reach as its
                // high waypoints are.
                let mut f = Vector3::new(pick_target.x, pick_target.y, cfg.layout.above_pick_z_m) + o;
                f.z = layout::within_reach_z(self.cell.arm(), f.x, f.y, pick_target.z, f.z);
                StartState::Holding { flange: f.into(), phi: 0.0 }
            }
        };
        // The camera's noise has its own stream, so that the other sensors read as they did
        // before it existed.
        let sigma = cfg.task.sensor_noise.pick_offset_sigma_m;
        let mut cam = ChaCha8Rng::seed_from_u64(seed ^ 0xCA3E_2A00);
        let (_, c, r) = crate::cell::layout::slot_indices(active);
        let col = column_offsets[(c + 2 * r) as usize];
        let sensed_pick_offset = std::array::from_fn(|i| {
            let z: f64 = StandardNormal.sample(&mut cam);
            col[i] + sigma * z
        });
        self.cell.reset(&ResetSpec { active, column_offsets, frictions, spheres, start })?;
        let ee = self.cell.flange_pose().translation.vector;
        let holding = opts.start == EpisodeStart::Holding;
        let stage = if holding { 1 } else { 0 };
        self.ep = Episode {
            info: StepInfo { stage, picked: holding, active, ..Default::default() },
            pick_target,
            place_target,
            held_e_pick: if holding { 0.0 } else { (ee - pick_target).norm() },
            held_e_place: (pick_target - place_target).norm(),
            held_nominal: layout::place_seat(&cfg.layout, active) - place_target,
            prev_ee: ee,
            ee_path: [ee; 3],
            ee_path_len: 1,
            target: ee,
            target_phi: 0.0,
            displaced: vec![false; n as usize],
            recent_pallet: vec![self.cell.pallet_pose(active).translation.vector; cfg.task.displacement_window_steps.max(1) as usize],
            sensed_pick_offset,
            grip_cmd: holding,
            ..Default::default()
        };
        self.seed = seed;
        self.sensor_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5E45_0A15);
        self.filter.reset();
        self.sense(0.0, 0.0);
        if let Some(mut base) = self.base.take() {
            base.reset(self);
            self.base = Some(base);
            self.replan_base(Vector3::zeros());
        }
        Ok(())
    }

    /// Residual mode: advances the base expert on the cell's state, the policy's last
    /// correction `shift` (m) counting as where its waypoint is reached.
    fn replan_base(&mut self, shift: Vector3<f64>) {
        if let Some(mut base) = self.base.take() {
            base.reach_shift = shift;
            self.ep.base_plan = base.plan(self);
            self.base = Some(base);
        }
    }

    /// Residual mode: the base expert's command for the next step (target, phi, grip).
    pub fn base_plan(&self) -> Option<(Vector3<f64>, f64, bool)> {
        self.base.as_ref().map(|_| self.ep.base_plan)
    }

    /// The held pallet's offset from a centred grip: its position relative to the flange, less
    /// the nominal offset (the seat below the place target), zero while nothing is held.
    pub fn held_offset(&self) -> [f64; 3] {
        if self.cell.grip_state() != GripState::Holding {
            return [0.0; 3];
        }
        let rel = self.cell.pallet_pose(self.ep.info.active).translation.vector - self.cell.flange_pose().translation.vector;
        (rel - self.ep.held_nominal).into()
    }

    /// The sensed values, drawn once per step so that `observe` stays a pure read.
    pub fn sensed_held_offset(&self) -> [f64; 3] {
        self.ep.sensed.held_offset
    }

    /// The stack camera's reading of the active pallet's pick column offset from nominal (x, y,
    /// m), noise included; one reading per episode.
    pub fn sensed_pick_offset(&self) -> [f64; 2] {
        self.ep.sensed_pick_offset
    }

    fn sense(&mut self, gripper_force_n: f64, contact_force_n: f64) {
        let gripped = self.cell.grip_state() == GripState::Holding;
        let true_off = self.held_offset();
        let n = &self.cfg.task.sensor_noise;
        let rng = &mut self.sensor_rng;
        let mut g = || -> f64 { StandardNormal.sample(&mut *rng) };
        let mut held_offset = [0.0; 3];
        if gripped {
            for (o, t) in held_offset.iter_mut().zip(true_off) {
                *o = t + n.held_offset_sigma_m * g();
            }
        }
        let force = |f: f64, z: f64| (f * (1.0 + n.force_relative_sigma * z)).max(0.0);
        let (z1, z2, z3, z4) = (g(), g(), g(), g());
        self.ep.sensed = Sensed {
            gripped,
            held_offset,
            gripper_force_n: force(gripper_force_n, z1) + n.force_sigma_n * z2.abs(),
            contact_force_n: force(contact_force_n, z3) + n.force_sigma_n * z4.abs(),
        };
    }

    /// The current observation.
    pub fn observe(&self, out: &mut [f32]) {
        obs::write(&self.features, &self.signals(), out);
    }

    /// The observation this state would give with the flange at `ee` (m) and commanded there:
    /// the position and the distances and errors computed from it move, everything else
    /// (stage, grip, forces, the held pallet) stays this step's. For pictures of a learned
    /// reward over the workspace (thesis fig. 4.1).
    pub fn observe_flange_at(&self, ee: [f64; 3], out: &mut [f32]) {
        let mut s = self.signals();
        let at = Vector3::from(ee);
        if s.stage == 0 {
            s.e_pick = (at - self.ep.pick_target).norm();
        } else {
            s.e_place = (at - self.ep.place_target).norm();
        }
        s.ee = ee;
        s.command = ee;
        obs::write(&self.features, &s, out);
    }

    fn signals(&self) -> Signals {
        let ee = self.cell.flange_pose().translation.vector;
        let k = self.ep.info.stage;
        let e_pick = if k == 0 { (ee - self.ep.pick_target).norm() } else { self.ep.held_e_pick };
        let e_place = if k >= 1 { (ee - self.ep.place_target).norm() } else { self.ep.held_e_place };
        let setpoint = if k == 0 { self.ep.pick_target } else { self.ep.place_target };
        let now = self.cell.pallet_pose(self.ep.info.active).translation.vector;
        let oldest = self.ep.recent_pallet[0];
        Signals {
            ee: ee.into(),
            phi: self.cell.flange_phi(),
            stage: k,
            e_pick,
            e_place,
            active: self.ep.info.active,
            setpoint: setpoint.into(),
            gripped: self.ep.sensed.gripped,
            pallet_displacement: (now - oldest).into(),
            gripper_force_n: self.ep.sensed.gripper_force_n,
            held_offset: self.ep.sensed.held_offset,
            contact_force_n: self.ep.sensed.contact_force_n,
            command: self.ep.target.into(),
            pick_offset: self.ep.sensed_pick_offset,
        }
    }

    /// Maps a normalised action to a flange target, phi and grip command (inverse of eq. 3.5,
    /// saturated to the workspace).
    pub fn denormalize(&self, action: &[f32]) -> Result<(Vector3<f64>, f64, bool), CellError> {
        if action.len() != ACT_DIM {
            return Err(CellError::BadAction(format!("expected {ACT_DIM} values, got {}", action.len())));
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(CellError::BadAction(format!("value {i} is not finite ({})", action[i])));
        }
        let m = &self.cfg.motion;
        let mut out = [0.0; 4];
        let ignored = self.correction_ignored();
        for i in 0..4 {
            let a = if ignored { 0.0 } else { action::clip_unit(action[i] as f64) };
            out[i] = self.axis_map(i).denormalize(a).clamp(m.workspace_min[i], m.workspace_max[i]);
        }
        let g = action[4] as f64;
        let h = m.grip_hysteresis;
        let close = match m.action_mode {
            ActionMode::Residual => self.ep.base_plan.2,
            _ if h == 0.0 => g > 0.0,
            _ if g > h => true,
            _ if g < -h => false,
            _ => self.ep.grip_cmd,
        };
        Ok((Vector3::new(out[0], out[1], out[2]), out[3], close))
    }

    /// Residual mode with `residual_while_holding`: the policy's correction counts only once the
    /// grip holds the pallet.
    fn correction_ignored(&self) -> bool {
        let m = &self.cfg.motion;
        m.action_mode == ActionMode::Residual && m.residual_while_holding && self.cell.grip_state() != GripState::Holding
    }

    /// The normalised x and y that command the flange's own position in this action mode (the
    /// action filter's hold in a grasp phase).
    fn action_xy_at_flange(&self) -> [f64; 2] {
        let ee = self.cell.flange_pose().translation.vector;
        std::array::from_fn(|i| self.axis_map(i).normalize(ee[i]))
    }

    /// How commanded axis `i` (x, y, z, phi) maps to its action value in this action mode: the
    /// workspace's interval (eq. 3.5), or a bound around the last target (delta) or the base
    /// expert's plan (residual).
    fn axis_map(&self, i: usize) -> AxisMap {
        let m = &self.cfg.motion;
        match m.action_mode {
            ActionMode::Absolute => AxisMap::Range { lo: m.workspace_min[i], hi: m.workspace_max[i] },
            ActionMode::Delta => {
                AxisMap::Around { origin: if i < 3 { self.ep.target[i] } else { self.ep.target_phi }, bound: m.delta_max[i] }
            }
            ActionMode::Residual => {
                let (t, phi, _) = self.ep.base_plan;
                AxisMap::Around { origin: if i < 3 { t[i] } else { phi }, bound: m.residual_max[i] }
            }
        }
    }

    /// The normalised action that commands `target`, `phi` and the grip (eq. 3.5), for the
    /// expert, which plans in metres.
    pub fn normalize(&self, target: &Vector3<f64>, phi: f64, close: bool) -> [f32; ACT_DIM] {
        let mut a = [0.0f32; ACT_DIM];
        let vals = [target.x, target.y, target.z, phi];
        for i in 0..4 {
            a[i] = action::clip_unit(self.axis_map(i).normalize(vals[i])) as f32;
        }
        a[4] = if close { 1.0 } else { -1.0 };
        a
    }

    /// Applies `action` for one control step and writes the next observation into `obs_out`.
    pub fn step(&mut self, action: &[f32], obs_out: &mut [f32]) -> Result<StepOutcome, CellError> {
        // The action filter sees only well-formed actions; `denormalize` reports the others.
        let (target, phi, close) = match <&[f32; ACT_DIM]>::try_from(action) {
            Ok(a) if a.iter().all(|v| v.is_finite()) => {
                let mut a = *a;
                if self.correction_ignored() {
                    // The filter's state is the correction applied, which is none yet.
                    a[..4].fill(0.0);
                }
                let grasping = matches!(self.cell.grip_state(), GripState::Closing { .. } | GripState::Opening);
                let hold_xy = (grasping && self.filter.config().enabled).then(|| self.action_xy_at_flange());
                let filtered = self.filter.apply(&a, hold_xy);
                self.denormalize(&filtered)?
            }
            _ => self.denormalize(action)?,
        };
        let cfg = &self.cfg;
        let (n_phys, horizon) = (cfg.timing.physics_steps_per_env_step, cfg.timing.horizon_steps);
        let (task, reward_cfg) = (&cfg.task, &cfg.reward);
        let mode = cfg.task.episode_mode;
        let residual_shift = target - self.ep.base_plan.0;
        self.ep.grip_cmd = close;
        self.ep.target = target;
        self.ep.target_phi = phi;
        // After the episode has been decided (fixed-horizon mode), the robot still moves but the
        // outcome no longer changes.
        self.cell.command(target, phi, close);
        let contacts = self.cell.step(n_phys);
        let active = self.ep.info.active;
        let stage_before = self.ep.info.stage;
        let info = &mut self.ep.info;
        info.episode_steps += 1;
        info.contact_force_n = contacts.forbidden_force_n;
        info.gripper_force_n = contacts.gripper_force_n;

        // Stage transitions and outcomes.
        let pallet_pose = self.cell.pallet_pose(active);
        let pallet_now = pallet_pose.translation.vector;
        let ee = self.cell.flange_pose().translation.vector;
        if contacts.grip_engaged && info.stage == 0 {
            info.stage = 1;
            self.ep.held_e_pick = (ee - self.ep.pick_target).norm();
        }
        if contacts.grip_failed {
            info.grip_failures += 1;
        }
        let start = self.cell.pallet_start_pose(active).translation.vector;
        if info.stage == 1 && !info.picked && self.cell.grip_state() == GripState::Holding && pallet_now.z > start.z + task.lift_clear_m {
            info.picked = true;
        }
        let mut placed_now = false;
        if contacts.released && self.ep.release_time_s.is_none() && info.stage == 1 {
            self.ep.release_time_s = Some(self.cell.time_s());
            let seat = layout::place_seat(&cfg.layout, active);
            if (pallet_now.xy() - seat.xy()).norm() <= task.place_tolerance_m && info.picked {
                info.stage = 2;
                info.placed = true;
                placed_now = true;
            }
        }
        let mut seated_now = false;
        if let (Some(t), None) = (self.ep.release_time_s, info.seated) {
            if self.cell.time_s() - t >= task.seat_delay_s - 1e-9 {
                let seat = layout::place_seat(&cfg.layout, active);
                let ok = info.placed && is_seated(&pallet_pose, &seat, task);
                info.seated = Some(ok);
                seated_now = ok;
            }
        }

        // Safety: robot contacts with anything but the active pallet (counted once per
        // contact episode), and other pallets displaced.
        if contacts.robot_collision && !self.ep.robot_in_contact {
            info.safety_violations += 1;
        }
        self.ep.robot_in_contact = contacts.robot_collision;
        for i in 0..self.ep.displaced.len() as u32 {
            if i == active || self.ep.displaced[i as usize] || self.cell.pallet_is_sleeping(i) {
                continue;
            }
            let moved = (self.cell.pallet_pose(i).translation.vector - self.cell.pallet_start_pose(i).translation.vector).norm();
            if moved > task.displaced_tolerance_m {
                self.ep.displaced[i as usize] = true;
                info.safety_violations += 1;
            }
        }

        // Reward (eqs. 3.7-3.9) against the setpoint of the stage the step ends in.
        let setpoint = self.reward_setpoint(stage_before.max(self.ep.info.stage), &ee);
        let r = reward::env_reward(reward_cfg, self.ep.info.stage, &self.ep.prev_ee, &ee, &setpoint, contacts.forbidden_force_n, placed_now, seated_now);
        self.ep.info.reward = r;
        self.ep.prev_ee = ee;
        self.track_jerk(ee);
        self.ep.recent_pallet.rotate_left(1);
        *self.ep.recent_pallet.last_mut().expect("window of at least one") = pallet_now;

        self.sense(contacts.gripper_force_n, contacts.forbidden_force_n);
        let decided = self.ep.info.seated.is_some();
        let terminated = mode == EpisodeMode::TerminateOnSuccess && decided;
        let truncated = !terminated && self.ep.info.episode_steps >= horizon;
        self.ep.done = terminated || truncated;
        self.replan_base(residual_shift);
        self.observe(obs_out);
        Ok(StepOutcome { reward: r.total, terminated, truncated, info: self.ep.info })
    }

    /// Adds this step's flange position to the episode's jerk (once three earlier ones exist).
    fn track_jerk(&mut self, ee: Vector3<f64>) {
        let ep = &mut self.ep;
        if ep.ee_path_len == 3 {
            let dt = self.cfg.timing.env_dt_s();
            let p = |v: &Vector3<f64>| [v.x, v.y, v.z];
            ep.info.jerk_sum_m_s3 += super::filter::jerk(&[p(&ep.ee_path[0]), p(&ep.ee_path[1]), p(&ep.ee_path[2]), p(&ee)], dt);
            ep.info.jerk_terms += 1;
            ep.ee_path.rotate_left(1);
            ep.ee_path[2] = ee;
        } else {
            ep.ee_path[ep.ee_path_len as usize] = ee;
            ep.ee_path_len += 1;
        }
    }

    /// The setpoint the progress reward measures against: the pick target while approaching;
    /// when carrying, the carry height over the place until the xy is reached, then the place.
    fn reward_setpoint(&self, stage: u8, ee: &Vector3<f64>) -> Vector3<f64> {
        if stage == 0 {
            return self.ep.pick_target;
        }
        let p = self.ep.place_target;
        let near = (ee.xy() - p.xy()).norm() <= self.cfg.reward.xy_near_m;
        if stage == 1 && !near { Vector3::new(p.x, p.y, self.cfg.layout.place_approach_z_m) } else { p }
    }

    /// True once the episode has terminated or been truncated.
    pub fn done(&self) -> bool {
        self.ep.done
    }
}

/// Seated: square (tilt and yaw within tolerance) and nested at the nominal height.
pub fn is_seated(pose: &Isometry3<f64>, seat: &Vector3<f64>, task: &crate::config::TaskConfig) -> bool {
    let up = pose.rotation * Vector3::z();
    let tilt = up.z.clamp(-1.0, 1.0).acos();
    let x = pose.rotation * Vector3::x();
    let yaw = x.y.atan2(x.x).abs();
    let height = (pose.translation.z - seat.z).abs();
    let xy = (pose.translation.vector.xy() - seat.xy()).norm();
    tilt <= task.seat_tilt_tolerance_rad
        && yaw <= task.seat_yaw_tolerance_rad
        && height <= task.seat_height_tolerance_m
        && xy <= task.place_tolerance_m
}
