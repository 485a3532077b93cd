//! The rule-based expert: the production cell's state machine over Cartesian waypoints, tool down
//! (WORKCELL.md "The expert"). It is blind like the real one: it goes to the nominal pick and
//! place targets, so pose noise shows up as grip misalignment. It drives the same normalised
//! action interface as the policy, and its dwells are in simulated time.

use crate::cell::Workcell;
use crate::cell::layout::within_reach_z;
use crate::config::WorkcellConfig;
use pnp_common::action::ACT_DIM;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// What the expert reads of its episode, and nothing more: the cell (flange, grip, clock, arm)
/// and its config, the task's stage, the nominal targets the agent is told, and the sensors'
/// readings. It commands through the policy's normalised action. `PnpEnv` implements it.
pub trait ExpertView {
    fn cell(&self) -> &Workcell;
    fn config(&self) -> &WorkcellConfig;
    /// The task's stage: 0 before the pick, 1 once picked, 2 once placed.
    fn stage(&self) -> u8;
    /// Nominal pick and place targets of the flange this episode.
    fn targets(&self) -> (Vector3<f64>, Vector3<f64>);
    /// The held pallet's offset from a centred grip, as the `sensing` layout's sensor reads it.
    fn sensed_held_offset(&self) -> [f64; 3];
    /// The stack camera's reading of the pick column's offset (x, y).
    fn sensed_pick_offset(&self) -> [f64; 2];
    /// The normalised action that commands `target`, `phi` and the grip (eq. 3.5).
    fn normalize(&self, target: &Vector3<f64>, phi: f64, close: bool) -> [f32; ACT_DIM];
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExpertConfig {
    /// Approach offsets above the grip and the place points.
    pub pick_approach_m: f64,
    pub place_approach_m: f64,
    /// Position tolerances: tight at grip and place, loose at pass-through points.
    pub grip_tolerance_m: f64,
    pub approach_tolerance_m: f64,
    pub via_tolerance_m: f64,
    pub pass_through_tolerance_m: f64,
    /// Dwells in simulated seconds (the original's 1.2 s after closing, 1.5 s after release).
    pub close_dwell_s: f64,
    pub release_dwell_s: f64,
    /// Tries at the grip before giving up.
    pub grip_attempts: u32,
    /// The sensing expert: it reads the held pallet's offset from a centred grip (the `sensing`
    /// layout's sensor, noise included) and shifts its place waypoints by it, so that the pallet,
    /// not the flange, lands on the seat. Off: the blind production expert.
    pub sensing: bool,
    /// The expert with the stack camera (the `vision` layout's sensor): it shifts its grip
    /// waypoints by the camera's reading of the pick column's offset, so that pose noise no
    /// longer misaligns the grip. Off: the pick goes to the nominal target.
    pub camera: bool,
}

impl ExpertConfig {
    /// The sensing expert: the held-offset sensor, and the stack camera where the cell has one.
    pub fn sensing(camera: bool) -> Self {
        Self { sensing: true, camera, ..Self::default() }
    }

    /// The sensing expert for a layout: it reads what the layout's sensors read (the camera only
    /// in `vision`), so that it is the rule a policy of that layout is measured against.
    pub fn sensing_for_layout(layout: &str) -> Self {
        let camera = crate::task::obs::features(layout).is_some_and(|f| f.list.contains(&crate::task::obs::Feature::PickDx));
        Self::sensing(camera)
    }
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            pick_approach_m: 0.112,
            place_approach_m: 0.11,
            grip_tolerance_m: 0.002,
            approach_tolerance_m: 0.005,
            via_tolerance_m: 0.05,
            pass_through_tolerance_m: 0.1,
            close_dwell_s: 1.2,
            release_dwell_s: 1.5,
            grip_attempts: 2,
            sensing: false,
            camera: false,
        }
    }
}

/// The state machine's states, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Waypoint {
    AbovePick,
    ApproachPick,
    GripHeight,
    Close,
    LiftToApproach,
    LiftAbovePick,
    PassThrough,
    ApproachPlace,
    AbovePlace,
    Place,
    Release,
    Retreat,
    Done,
}

impl Waypoint {
    /// The pick phase ends once the pallet is lifted above the pick.
    pub fn in_pick_phase(self) -> bool {
        (self as u8) <= Waypoint::LiftAbovePick as u8
    }
}

pub struct Expert {
    pub cfg: ExpertConfig,
    /// The high waypoints, lowered where the arm cannot reach them tool-down (the far corner
    /// column of each stack tops out below 2.0 m): above the pick, approach to the place.
    above_pick_z_m: f64,
    approach_place_z_m: f64,
    state: Waypoint,
    entered_s: f64,
    attempts: u32,
    /// Extra dwell added at the pick-to-place transition (demonstration noise, thesis 4.1.1).
    pub extra_close_dwell_s: f64,
    /// The sensing expert's running estimate of the held pallet's offset (xy).
    held_offset: [f64; 2],
    /// Offsets of the pass-through waypoints (demonstration noise, set per episode): the expert
    /// then corrects from there to the exact grip and place points, which shows a cloned policy
    /// how to recover from its own errors on the way in (thesis 4.1.1, "perturbed" paths).
    pub via_offsets: ViaOffsets,
    /// Where the flange was actually sent, relative to the waypoint (residual mode: the
    /// policy's correction of the last step). A waypoint counts as reached when the flange is
    /// at the corrected point, so that a correction does not stall the state machine.
    pub reach_shift: Vector3<f64>,
}

/// Offsets (m) added to the expert's intermediate waypoints; the grip and place points
/// themselves are never moved.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ViaOffsets {
    pub above_pick: [f64; 3],
    pub approach_pick: [f64; 3],
    pub approach_place: [f64; 3],
    pub above_place: [f64; 3],
}

impl Expert {
    pub fn new(cfg: ExpertConfig) -> Self {
        let layout = crate::cell::layout::LayoutConfig::default();
        Self { above_pick_z_m: layout.above_pick_z_m, approach_place_z_m: layout.place_approach_z_m, cfg, state: Waypoint::AbovePick, entered_s: 0.0, attempts: 0, extra_close_dwell_s: 0.0, held_offset: [0.0; 2], via_offsets: ViaOffsets::default(), reach_shift: Vector3::zeros() }
    }

    /// Starts an episode: from home, or (holding) from above the pick.
    pub fn reset(&mut self, env: &impl ExpertView) {
        self.state = if env.stage() >= 1 { Waypoint::PassThrough } else { Waypoint::AbovePick };
        self.entered_s = env.cell().time_s();
        self.attempts = 0;
        self.held_offset = [0.0; 2];
        self.reach_shift = Vector3::zeros();
        let (pick, place) = env.targets();
        let (arm, layout) = (env.cell().arm(), &env.config().layout);
        let reach = |p: Vector3<f64>, z: f64| within_reach_z(arm, p.x, p.y, p.z, z);
        self.above_pick_z_m = reach(pick, layout.above_pick_z_m);
        self.approach_place_z_m = reach(place, layout.place_approach_z_m);
    }

    pub fn state(&self) -> Waypoint {
        self.state
    }

    fn enter(&mut self, s: Waypoint, now: f64) {
        self.state = s;
        self.entered_s = now;
    }

    /// The waypoint's flange target and the grip command.
    pub fn waypoint(&self, env: &impl ExpertView, w: Waypoint) -> (Vector3<f64>, bool) {
        let (mut pick, mut place) = env.targets();
        if self.cfg.camera {
            let [dx, dy] = env.sensed_pick_offset();
            pick.x += dx;
            pick.y += dy;
        }
        if self.cfg.sensing {
            place.x -= self.held_offset[0];
            place.y -= self.held_offset[1];
        }
        let c = &self.cfg;
        let up = |p: Vector3<f64>, dz: f64| Vector3::new(p.x, p.y, p.z + dz);
        let at_z = |p: Vector3<f64>, z: f64| Vector3::new(p.x, p.y, z);
        let o = &self.via_offsets;
        let off = |p: Vector3<f64>, d: [f64; 3]| p + Vector3::from(d);
        match w {
            Waypoint::AbovePick => (off(at_z(pick, self.above_pick_z_m), o.above_pick), false),
            Waypoint::ApproachPick => (off(up(pick, c.pick_approach_m), o.approach_pick), false),
            Waypoint::GripHeight => (pick, false),
            Waypoint::Close => (pick, true),
            Waypoint::LiftToApproach => (up(pick, c.pick_approach_m), true),
            Waypoint::LiftAbovePick => (at_z(pick, self.above_pick_z_m), true),
            Waypoint::PassThrough => (Vector3::from(env.config().layout.pass_through_m), true),
            Waypoint::ApproachPlace => (off(at_z(place, self.approach_place_z_m), o.approach_place), true),
            Waypoint::AbovePlace => (off(up(place, c.place_approach_m), o.above_place), true),
            Waypoint::Place => (place, true),
            Waypoint::Release => (place, false),
            Waypoint::Retreat | Waypoint::Done => (up(place, c.place_approach_m), false),
        }
    }

    fn tolerance(&self, w: Waypoint) -> f64 {
        let c = &self.cfg;
        match w {
            Waypoint::GripHeight | Waypoint::Place => c.grip_tolerance_m,
            Waypoint::ApproachPick | Waypoint::AbovePlace | Waypoint::LiftToApproach => c.approach_tolerance_m,
            Waypoint::PassThrough => c.pass_through_tolerance_m,
            _ => c.via_tolerance_m,
        }
    }

    /// Sets the state machine to the waypoint the cell's state calls for, whatever path led
    /// there (DAgger's labeller: a learner that skipped a waypoint, or came at a point from
    /// another side, gets the expert's action from where it is, not a demand to go back to a
    /// waypoint it never reached). A dwell in progress (closing, releasing) is kept.
    pub fn sync_to_state(&mut self, env: &impl ExpertView) {
        let now = env.cell().time_s();
        let ee = env.cell().flange_pose().translation.vector;
        let stage = env.stage();
        let holding = env.cell().grip_state() == crate::cell::GripState::Holding;
        let (pick, place) = env.targets();
        let c = &self.cfg;
        let xy = |p: Vector3<f64>| (ee.xy() - p.xy()).norm();
        let want = if stage >= 2 || (stage == 1 && !holding && self.state >= Waypoint::Release) {
            if self.state == Waypoint::Release { Waypoint::Release } else { Waypoint::Retreat }
        } else if !holding && stage == 0 {
            let at_pick = (ee - pick).norm() <= c.grip_tolerance_m;
            let over_pick = xy(pick) <= c.via_tolerance_m;
            if env.cell().grip_state() == crate::cell::GripState::Failed {
                Waypoint::ApproachPick
            } else if self.state == Waypoint::Close || at_pick {
                Waypoint::Close
            } else if over_pick && xy(pick) <= 0.02 && ee.z <= pick.z + c.pick_approach_m + c.approach_tolerance_m {
                Waypoint::GripHeight
            } else if over_pick && ee.z <= self.above_pick_z_m + c.via_tolerance_m {
                Waypoint::ApproachPick
            } else {
                Waypoint::AbovePick
            }
        } else if holding {
            let (pass, _) = self.waypoint(env, Waypoint::PassThrough);
            let near_pick = xy(pick) <= c.via_tolerance_m;
            if self.state == Waypoint::Close && (ee - pick).norm() <= 0.01 {
                Waypoint::Close
            } else if near_pick && ee.z < self.above_pick_z_m - c.via_tolerance_m {
                if ee.z < pick.z + c.pick_approach_m - c.approach_tolerance_m { Waypoint::LiftToApproach } else { Waypoint::LiftAbovePick }
            } else if xy(place) > (pass.xy() - place.xy()).norm() + c.pass_through_tolerance_m {
                Waypoint::PassThrough
            } else if xy(place) > c.via_tolerance_m {
                Waypoint::ApproachPlace
            } else {
                let (above, _) = self.waypoint(env, Waypoint::AbovePlace);
                let (at, _) = self.waypoint(env, Waypoint::Place);
                if self.state == Waypoint::Release || (ee - at).norm() <= c.grip_tolerance_m {
                    Waypoint::Release
                } else if ee.z <= above.z + c.approach_tolerance_m && (ee.xy() - at.xy()).norm() <= 0.01 {
                    Waypoint::Place
                } else {
                    Waypoint::AbovePlace
                }
            }
        } else {
            // Stage 1 without a grip: the pallet was dropped; nothing left to do.
            Waypoint::Done
        };
        if want != self.state {
            self.enter(want, now);
        }
    }

    /// Advances the state machine on the current state of `env` and returns the action for the
    /// next step, normalised like the policy's.
    pub fn act(&mut self, env: &impl ExpertView) -> [f32; ACT_DIM] {
        let (target, phi, close) = self.plan(env);
        env.normalize(&target, phi, close)
    }

    /// [`Expert::act`] in the cell's units: the flange target (m), phi (rad) and the grip.
    pub fn plan(&mut self, env: &impl ExpertView) -> (Vector3<f64>, f64, bool) {
        if self.cfg.sensing && env.cell().grip_state() == crate::cell::GripState::Holding {
            // A running mean of the noisy readings while carrying (about 10 steps).
            let o = env.sensed_held_offset();
            for (e, x) in self.held_offset.iter_mut().zip(o) {
                *e += 0.1 * (x - *e);
            }
        }
        let now = env.cell().time_s();
        let ee = env.cell().flange_pose().translation.vector;
        let stage = env.stage();
        loop {
            let (target, _) = self.waypoint(env, self.state);
            let reached = (ee - target - self.reach_shift).norm() <= self.tolerance(self.state);
            let dwelt = now - self.entered_s;
            let next = match self.state {
                Waypoint::Close if dwelt >= self.cfg.close_dwell_s + self.extra_close_dwell_s => {
                    if stage >= 1 {
                        Some(Waypoint::LiftToApproach)
                    } else {
                        self.attempts += 1;
                        // A failed grip: open, back off, and try again (or give up).
                        Some(if self.attempts < self.cfg.grip_attempts { Waypoint::ApproachPick } else { Waypoint::Done })
                    }
                }
                Waypoint::Release if dwelt >= self.cfg.release_dwell_s => Some(Waypoint::Retreat),
                Waypoint::Close | Waypoint::Release | Waypoint::Done => None,
                Waypoint::Retreat if reached => Some(Waypoint::Done),
                s if reached => Some(match s {
                    Waypoint::AbovePick => Waypoint::ApproachPick,
                    Waypoint::ApproachPick => Waypoint::GripHeight,
                    Waypoint::GripHeight => Waypoint::Close,
                    Waypoint::LiftToApproach => Waypoint::LiftAbovePick,
                    Waypoint::LiftAbovePick => Waypoint::PassThrough,
                    Waypoint::PassThrough => Waypoint::ApproachPlace,
                    Waypoint::ApproachPlace => Waypoint::AbovePlace,
                    Waypoint::AbovePlace => Waypoint::Place,
                    Waypoint::Place => Waypoint::Release,
                    other => other,
                }),
                _ => None,
            };
            match next {
                Some(n) if n != self.state => self.enter(n, now),
                _ => break,
            }
        }
        let (target, close) = self.waypoint(env, self.state);
        (target, 0.0, close)
    }
}
