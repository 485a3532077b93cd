//! Records an expert episode as a [`RenderTrace`] for `pnp render`.

use crate::CellError;
use crate::cell::{GripState, layout};
use crate::config::{EpisodeMode, WorkcellConfig};
use crate::expert::{Expert, ExpertConfig};
use crate::render::{RenderTrace, RobotBase, Slot, TraceStep};
use crate::task::{PnpEnv, ResetOptions, StepInfo};

/// Runs one expert episode with `seed` and records what the pictures need.
pub fn trace_expert_episode(mut cfg: WorkcellConfig, seed: u64) -> Result<(RenderTrace, StepInfo), CellError> {
    crate::eval::expert_drive(&mut cfg);
    let mut expert = Expert::new(ExpertConfig::default());
    trace_episode(cfg, seed, "expert", |env, _, first| {
        if first {
            expert.reset(env);
        }
        expert.act(env).to_vec()
    })
}

/// One whole-task episode of any policy, named `who` in the pictures' title: `act(env, obs,
/// first_step)` gives the normalised action (a learned policy's mean, for one); the same reset
/// as evaluation's episode `seed`.
pub fn trace_episode(mut cfg: WorkcellConfig, seed: u64, who: &str, mut act: impl FnMut(&PnpEnv, &[f32], bool) -> Vec<f32>) -> Result<(RenderTrace, StepInfo), CellError> {
    cfg.task.episode_mode = EpisodeMode::TerminateOnSuccess;
    let mut env = PnpEnv::new(cfg.clone())?;
    env.reset(seed, ResetOptions::default())?;
    let mut obs = vec![0f32; env.obs_dim()];
    env.observe(&mut obs);
    let mut first = true;
    let (pick, place) = env.targets();
    let active = env.info().active;
    let mut steps = Vec::new();
    let mut events = Vec::new();
    let mut last = *env.info();
    loop {
        let a: Vec<f32> = act(&env, &obs, first).iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        first = false;
        let out = env.step(&a, &mut obs)?;
        let i = out.info;
        let f = env.cell().flange_pose().translation.vector;
        let (t, _) = env.cell().target();
        steps.push(TraceStep {
            flange: f.into(),
            target: t.into(),
            stage: i.stage,
            e_pick: (f - pick).norm(),
            e_place: (f - place).norm(),
            gripper_closed: env.cell().grip_state().fingers_closing() || env.cell().grip_state() == GripState::Holding,
            contact_force_n: i.contact_force_n,
        });
        let k = steps.len() - 1;
        if i.stage == 1 && last.stage == 0 {
            events.push((k, "grip".to_string()));
        }
        if i.grip_failures > last.grip_failures {
            events.push((k, "grip failed".to_string()));
        }
        if i.picked && !last.picked {
            events.push((k, "lifted clear".to_string()));
        }
        if i.stage == 2 && last.stage == 1 {
            events.push((k, "released in tolerance".to_string()));
        }
        if let (Some(s), None) = (i.seated, last.seated) {
            events.push((k, if s { "seated" } else { "not seated" }.to_string()));
        }
        if i.safety_violations > last.safety_violations {
            events.push((k, "safety violation".to_string()));
        }
        last = i;
        if out.terminated || out.truncated {
            break;
        }
    }
    let p = &cfg.pallet;
    let half = [p.footprint_m[0] / 2.0, p.footprint_m[1] / 2.0];
    let height = p.wall_top_m(cfg.layout.nesting_pitch_m);
    let placed = layout::pallets_already_placed(&cfg.layout, active);
    let slot = |seat: nalgebra::Vector3<f64>, occupied: bool| Slot {
        centre_xy: [seat.x, seat.y],
        half_extents_xy: half,
        z_bottom: seat.z,
        z_top: seat.z + height,
        occupied,
    };
    let n = cfg.layout.pallet_count;
    let pick_slots = (0..n).map(|j| slot(layout::pick_seat(&cfg.layout, j), !placed[j as usize])).collect();
    let place_slots = (0..n).map(|j| slot(layout::place_seat(&cfg.layout, j), placed[j as usize])).collect();
    let (ped_h, ped_r) = env.cell().arm().pedestal_height_radius_m();
    let trace = RenderTrace {
        title: format!("{who} · {} · seed {seed} · pallet {active}", cfg.scenario),
        dt_s: cfg.timing.env_dt_s(),
        steps,
        pick_slots,
        place_slots,
        active_pick: pick.into(),
        active_place: place.into(),
        events,
        robot_base: RobotBase { centre_xy: [0.0, 0.0], radius_m: ped_r, height_m: ped_h },
    };
    Ok((trace, last))
}
