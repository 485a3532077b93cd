use pnp_actor::WorkcellConfig;
use pnp_actor::task::{PnpEnv, ResetOptions};

fn main() {
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let mut env = PnpEnv::new(cfg).unwrap();
    env.reset(1, ResetOptions { active: Some(19), ..Default::default() }).unwrap();
    let home = env.cell().flange_pose().translation.vector;
    let a = env.normalize(&home, 0.0, false);
    let mut obs = vec![0f32; env.obs_dim()];
    for step in 0..48 {
        let o = env.step(&a, &mut obs).unwrap();
        if step % 12 == 0 || step == 47 {
            print!("step {step} awake {} force {:.1} coll {}: ", env.cell().awake_pallets(), o.info.contact_force_n, o.info.safety_violations);
            for i in [0u32, 4, 8, 12, 16, 19] {
                let p = env.cell().pallet_pose(i).translation.vector;
                let s = env.cell().pallet_start_pose(i).translation.vector;
                print!("{i}:{:+.1}/{:+.1}/{:+.1} ", (p.x - s.x) * 1000.0, (p.y - s.y) * 1000.0, (p.z - s.z) * 1000.0);
            }
            println!();
        }
    }
}
