use pnp_actor::cell::pallet::pallet_shape;
use pnp_actor::config::PalletConfig;
use rapier3d::prelude::*;

fn run(shape: SharedShape, label: &str, drop: f32, nf: f32, iters: usize, ccd: bool) {
    let clustering = !ccd;
    let mut w = PhysicsWorld::default();
    w.integration_parameters.dt = 1.0 / 240.0;
    w.integration_parameters.normalized_allowed_linear_error = 0.0002;
    w.integration_parameters.normalized_prediction_distance = 0.004;
    w.integration_parameters.contact_softness.natural_frequency = nf;
    w.integration_parameters.contact_softness.damping_ratio = 5.0;
    w.integration_parameters.num_solver_iterations = iters;
    w.integration_parameters.contact_clustering = clustering;
    w.gravity = Vector::new(0.0, 0.0, -9.81);
    let g = w.insert_body(RigidBodyBuilder::fixed());
    w.insert_collider(ColliderBuilder::cuboid(2.0, 2.0, 0.05).translation(Vector::new(0.0, 0.0, -0.05)), Some(g));
    let mut a = w.insert_body(RigidBodyBuilder::dynamic().sleeping(false));
    w.insert_collider(ColliderBuilder::new(shape.clone()).mass(5.0), Some(a));
    for k in 1..3 {
        a = w.insert_body(RigidBodyBuilder::dynamic().translation(Vector::new(0.0, 0.0, 0.1143 * k as f32)));
        w.insert_collider(ColliderBuilder::new(shape.clone()).mass(5.0), Some(a));
    }
    for _ in 0..120 { w.step(); }
    let b = w.insert_body(RigidBodyBuilder::dynamic().translation(Vector::new(0.0, 0.0, 0.1143 * 3.0 + drop)).sleeping(false));
    w.insert_collider(ColliderBuilder::new(shape.clone()).mass(5.0), Some(b));
    for _ in 0..240 { w.step(); }
    println!("{label}: a z {:.4} b z {:.4} (pitch {:.4}) pairs {}", w.bodies[a].translation().z, w.bodies[b].translation().z, w.bodies[b].translation().z - w.bodies[a].translation().z, w.narrow_phase.contact_pairs().filter(|p| p.has_any_active_contact()).count());
}

fn main() {
    let p = PalletConfig::default();
    for (nf, it, ccd) in [(120.0, 4, false), (120.0, 4, true)] {
        for drop in [0.0, 0.028] {
            run(pallet_shape(&p, 0.1143), &format!("nf {nf} iters {it} no-clustering {ccd} drop {drop}"), drop, nf, it, ccd);
        }
    }
}
