use pnp_workcell::WorkcellConfig;
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{PnpEnv, ResetOptions};

fn main() {
    let scenario = std::env::args().nth(1).unwrap_or("smooth".into());
    let seed: u64 = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(1);
    let verbose = std::env::args().nth(3).is_some();
    let cfg = WorkcellConfig::scenario(&scenario).unwrap();
    let mut env = PnpEnv::new(cfg).unwrap();
    let t0 = std::time::Instant::now();
    let mut steps = 0;
    for s in seed..seed + if verbose { 1 } else { 10 } {
        env.reset(s, ResetOptions::default()).unwrap();
        let mut ex = Expert::new(ExpertConfig::default());
        ex.reset(&env);
        let mut obs = vec![0f32; env.obs_dim()];
        let mut last_state = ex.state();
        loop {
            let a = ex.act(&env);
            if verbose && ex.state() != last_state {
                let p = env.cell().pallet_pose(env.info().active).translation.vector;
                println!("t={:.2} {:?} -> {:?} ee={:?} pallet={:.4?} stage={}", env.cell().time_s(), last_state, ex.state(), env.cell().flange_pose().translation.vector.as_slice().iter().map(|x| (x*1000.0).round()/1000.0).collect::<Vec<_>>(), p.as_slice(), env.info().stage);
                last_state = ex.state();
            }
            let out = env.step(&a, &mut obs).unwrap();
            if verbose && env.cell().time_s() > 8.5 {
                let st = env.cell().finger_strokes();
                let p = env.cell().pallet_pose(env.info().active).translation.vector;
                let f = env.cell().flange_pose().translation.vector;
                println!("   t={:.2} strokes {:.4?} grip {:?} pallet z {:.4} flange z {:.4} tilt {:.4}", env.cell().time_s(), st, env.cell().grip_state(), p.z, f.z, pnp_workcell::robot::tool_tilt_rad(&env.cell().flange_pose()));
            }
            steps += 1;
            if out.terminated || out.truncated {
                let i = out.info;
                let p = env.cell().pallet_pose(i.active);
                if verbose {
                    for c in env.cell().debug_contacts(i.active) { println!("  {c}"); }
                    println!("  fingers {:.4?} flange {:.4?}", env.cell().finger_positions(), env.cell().flange_pose().translation.vector.as_slice());
                    for j in 0..20u32 {
                        let pp = env.cell().pallet_pose(j);
                        let st = env.cell().pallet_start_pose(j).translation.vector;
                        let up = pp.rotation * nalgebra::Vector3::z();
                        println!("  pallet {j}: d=({:+.1},{:+.1},{:+.1}) mm tilt {:.2} deg", (pp.translation.x-st.x)*1e3, (pp.translation.y-st.y)*1e3, (pp.translation.z-st.z)*1e3, up.z.acos().to_degrees());
                    }
                }
                println!("seed {s} pallet {} steps {} picked {} placed {} seated {:?} grip_fail {} safety {} expert {:?} pallet_end {:.4?}", i.active, i.episode_steps, i.picked, i.placed, i.seated, i.grip_failures, i.safety_violations, ex.state(), p.translation.vector.as_slice());
                break;
            }
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    println!("{steps} steps in {dt:.2}s: {:.0} steps/s", steps as f64 / dt);
}
