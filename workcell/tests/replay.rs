//! The 3-D replay (`pnp render --glb`): an expert episode written as `.glb` and read back with the
//! `gltf` crate, which validates the document. One keyframe per step on every channel, one node per
//! link, finger, pallet and target (and the palm, the stands, the force marker, the root), and the
//! poses in the file are the trace's: the palm at the recorded flange, the held pallet riding with
//! the palm, the fingers closed while engaged.

use std::collections::HashMap;

use gltf::animation::util::ReadOutputs;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use pnp_workcell::WorkcellConfig;
use pnp_workcell::glb;
use pnp_workcell::replay::{self, BodyKind, GripPhase};

/// Per node: the translations, rotations and scales of the file's animation, keyframe by keyframe.
#[derive(Default)]
struct Track {
    t: Vec<[f32; 3]>,
    r: Vec<[f32; 4]>,
    s: Vec<[f32; 3]>,
}

fn iso(t: [f32; 3], r: [f32; 4]) -> Isometry3<f64> {
    let [x, y, z, w] = r.map(f64::from);
    Isometry3::from_parts(Translation3::from(Vector3::from(t.map(f64::from))), UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)))
}

#[test]
fn an_expert_episode_replays_as_gltf_with_one_keyframe_per_step() {
    let cfg = WorkcellConfig::scenario("worn").unwrap();
    let n_pallets = cfg.layout.pallet_count as usize;
    let (trace, info) = pnp_workcell::trace::trace_expert_episode(cfg, 3).unwrap();
    let steps = trace.steps.len();
    assert!(info.placed, "the expert places in this episode");
    assert_eq!(steps, info.episode_steps as usize);
    assert_eq!(trace.replay.steps.len(), steps);

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nested/replay.glb");
    glb::write_glb(&trace, &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..4], b"glTF");
    let g = gltf::Gltf::from_slice(&bytes).expect("the gltf crate loads and validates the file");
    let blob = g.blob.as_deref();
    assert!(blob.is_some(), "a GLB with its binary chunk");

    // Nodes: the root, 7 links (base, J1..J6), the palm, 3 fingers, the pallets, 2 targets,
    // 2 stands, the force marker.
    let nodes: Vec<_> = g.nodes().collect();
    assert_eq!(nodes.len(), 1 + 7 + 1 + 3 + n_pallets + 2 + 2 + 1);
    let kind = |n: &gltf::Node| -> String {
        let v: serde_json::Value = serde_json::from_str(n.extras().as_ref().expect("every node has extras").get()).unwrap();
        v["kind"].as_str().unwrap().to_string()
    };
    let mut kinds: HashMap<String, usize> = HashMap::new();
    for n in &nodes {
        *kinds.entry(kind(n)).or_default() += 1;
    }
    assert_eq!(kinds["link"], 7);
    assert_eq!(kinds["finger"], 3);
    assert_eq!(kinds["pallet"], n_pallets);
    assert_eq!(kinds["target"], 2);
    let scene = g.default_scene().expect("a default scene");
    let roots: Vec<_> = scene.nodes().collect();
    assert_eq!(roots.len(), 1);
    assert_eq!(roots[0].children().count(), nodes.len() - 1, "every body hangs under the root");
    // The root turns the cell's z up into glTF's y up.
    let (_, r, _) = roots[0].transform().decomposed();
    let up = iso([0.0; 3], r) * Vector3::z();
    assert!((up - Vector3::y()).norm() < 1e-6, "{up}");

    // The animation: one keyframe per step on every channel, at k * dt.
    let anims: Vec<_> = g.animations().collect();
    assert_eq!(anims.len(), 1);
    let mut tracks: HashMap<String, Track> = HashMap::new();
    let mut channels = 0;
    for ch in anims[0].channels() {
        let reader = ch.reader(|_| blob);
        let times: Vec<f32> = reader.read_inputs().unwrap().collect();
        assert_eq!(times.len(), steps);
        assert!((times[steps - 1] as f64 - (steps - 1) as f64 * trace.dt_s).abs() < 1e-4);
        let tr = tracks.entry(ch.target().node().name().unwrap().to_string()).or_default();
        match reader.read_outputs().unwrap() {
            ReadOutputs::Translations(t) => tr.t = t.collect(),
            ReadOutputs::Rotations(r) => tr.r = r.into_f32().collect(),
            ReadOutputs::Scales(s) => tr.s = s.collect(),
            ReadOutputs::MorphTargetWeights(_) => panic!("no morph targets"),
        }
        channels += 1;
    }
    for (name, tr) in &tracks {
        for len in [tr.t.len(), tr.r.len(), tr.s.len()].into_iter().filter(|&l| l > 0) {
            assert_eq!(len, steps, "{name}");
        }
    }
    // Moving: J1..J6, the palm, 3 fingers, the pallets (translation + rotation), the force marker
    // (translation + scale).
    assert_eq!(channels, 2 * (6 + 1 + 3 + n_pallets + 1));

    let extras: serde_json::Value = serde_json::from_str(anims[0].extras().as_ref().unwrap().get()).unwrap();
    for key in ["stage", "grip", "gripper_closed", "contact_force_n", "joints_rad", "finger_strokes_m", "flange_m"] {
        assert_eq!(extras[key].as_array().unwrap().len(), steps, "{key}");
    }
    let grip: Vec<&str> = extras["grip"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    let engaged: Vec<usize> = (0..steps).filter(|&k| grip[k] == "engaged").collect();
    assert!(!engaged.is_empty(), "the gripper engages");
    assert!(grip[0] == "open" && grip[steps - 1] != "engaged", "open at the start, let go by the end: {} .. {}", grip[0], grip[steps - 1]);
    let event = |name: &str| trace.events.iter().find(|(_, e)| e == name).map(|&(k, _)| k).unwrap();
    let (k_grip, k_release) = (event("grip"), event("released in tolerance"));
    assert!(k_grip < k_release);

    // The poses in the file are the trace's, at the grip, at the release and in between.
    let body = |name: &str| trace.replay.bodies.iter().position(|b| b.name == name).unwrap();
    let active = trace.replay.bodies.iter().position(|b| b.kind == BodyKind::Pallet && b.extras["active"] == true).unwrap();
    let active_name = trace.replay.bodies[active].name.clone();
    let palm = &tracks["palm"];
    for k in [k_grip, (k_grip + k_release) / 2, k_release] {
        let flange = Vector3::from(trace.steps[k].flange);
        let at = iso(palm.t[k], palm.r[k]);
        assert!((at.translation.vector - flange).norm() < 1e-5, "step {k}: palm {} vs flange {flange}", at.translation.vector);
        // Tool down: the flange's z along the world's -z.
        assert!((at * Vector3::z() + Vector3::z()).norm() < 0.02, "step {k}");
        let j6 = &tracks["J6"];
        let rec = trace.replay.steps[k].poses[body("J6")];
        assert!((Vector3::from(j6.t[k].map(f64::from)) - Vector3::from(rec.translation)).norm() < 1e-5);
        assert!(iso([0.0; 3], j6.r[k]).rotation.angle_to(&rec.to_isometry().rotation) < 1e-4, "step {k}");
        let joints: Vec<f64> = extras["joints_rad"][k].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        for (a, b) in joints.iter().zip(trace.replay.steps[k].joints_rad) {
            assert!((a - b).abs() < 1e-5, "step {k}: joints {joints:?}");
        }
        assert!(((extras["contact_force_n"][k].as_f64().unwrap()) - trace.steps[k].contact_force_n).abs() <= 1e-3 * (1.0 + trace.steps[k].contact_force_n));
    }
    // While engaged the held pallet rides with the palm: its pose relative to the palm holds
    // within a millimetre.
    let held = &tracks[&active_name];
    let rel = |k: usize| iso(palm.t[k], palm.r[k]).inverse() * iso(held.t[k], held.r[k]);
    let (first, last) = (engaged[0] + 2, *engaged.last().unwrap());
    for k in (first..=last).step_by(7) {
        let d = rel(k).inverse() * rel(first);
        assert!(d.translation.vector.norm() < 1e-3, "step {k}: the held pallet slipped {} m in the palm", d.translation.vector.norm());
    }
    // It hangs below the flange by the grip height (0.2043 m to its underside).
    let hang = rel(first).translation.vector.norm();
    assert!((hang - 0.2043).abs() < 0.01, "the held pallet's underside {hang} m from the flange");
    // And it travelled from the pick to the place.
    let moved = (Vector3::from(held.t[steps - 1].map(f64::from)) - Vector3::from(held.t[0].map(f64::from))).norm();
    assert!(moved > 0.5, "the active pallet moved {moved} m");
    // The fingers close on the boss: nearer the tool axis while engaged than at the start.
    let finger_r = |k: usize| {
        let f = &tracks["finger0"];
        let local = iso(palm.t[k], palm.r[k]).inverse() * nalgebra::Point3::from(Vector3::from(f.t[k].map(f64::from)));
        local.coords.xy().norm()
    };
    assert!(finger_r(engaged[0] + 2) < finger_r(0) - 0.005, "fingers at {} m engaged, {} m open", finger_r(engaged[0] + 2), finger_r(0));
    assert_eq!(trace.replay.steps[engaged[0]].grip, GripPhase::Engaged);
    // The force marker sits at the pads and is as large as the force says.
    let marker = &tracks["contact_force"];
    for k in [0, k_grip, steps - 1] {
        let want = replay::force_marker_radius_m(trace.steps[k].contact_force_n).max(1e-4);
        assert!((marker.s[k][0] as f64 - want).abs() < 1e-6, "step {k}");
    }
}

#[test]
fn a_trace_without_a_replay_is_refused() {
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let (mut trace, _) = pnp_workcell::trace::trace_expert_episode(cfg, 1).unwrap();
    trace.replay.steps.pop();
    let e = glb::glb_bytes(&trace).unwrap_err().to_string();
    assert!(e.contains("steps"), "{e}");
    trace.replay = Default::default();
    assert!(glb::glb_bytes(&trace).is_err());
}
