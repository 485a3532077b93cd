use pnp_actor::cell::pallet::pallet_shape;
use pnp_actor::config::PalletConfig;
use rapier3d::prelude::*;

fn run(shape: SharedShape, label: &str, sleeping: bool, nf: f32) {
    let mut w = PhysicsWorld::default();
    w.integration_parameters.dt = 1.0 / 240.0;
    w.integration_parameters.normalized_allowed_linear_error = 0.0002;
    w.integration_parameters.normalized_prediction_distance = 0.004;
    w.integration_parameters.contact_softness.natural_frequency = nf;
    w.integration_parameters.contact_softness.damping_ratio = 5.0;
    w.gravity = Vector::new(0.0, 0.0, -9.81);
    let g = w.insert_body(RigidBodyBuilder::fixed());
    w.insert_collider(ColliderBuilder::cuboid(2.0, 2.0, 0.05).translation(Vector::new(0.0, 0.0, -0.05)), Some(g));
    let a = w.insert_body(RigidBodyBuilder::dynamic().sleeping(false));
    w.insert_collider(ColliderBuilder::new(shape.clone()).mass(5.0), Some(a));
    let b = w.insert_body(RigidBodyBuilder::dynamic().translation(Vector::new(0.0, 0.0, 0.1143)).sleeping(false));
    w.insert_collider(ColliderBuilder::new(shape.clone()).mass(5.0), Some(b));
    if sleeping { w.detect_collisions(&(), &()); w.bodies[a].sleep(); w.bodies[b].sleep(); }
    for _ in 0..240 { w.step(); }
    println!("{label}: a z {:.4} b z {:.4} (pitch {:.4}) pairs {}", w.bodies[a].translation().z, w.bodies[b].translation().z, w.bodies[b].translation().z - w.bodies[a].translation().z, w.narrow_phase.contact_pairs().filter(|p| p.has_any_active_contact()).count());
}

fn main() {
    let p = PalletConfig::default();
    for nf in [30.0, 60.0, 120.0, 240.0] {
        run(pallet_shape(&p, 0.1143), &format!("nf {nf}"), false, nf);
        run(pallet_shape(&p, 0.1143), &format!("nf {nf} sleep-after-detect"), true, nf);
    }
}
