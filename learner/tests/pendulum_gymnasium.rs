//! The Pendulum transcription against gymnasium's `Pendulum-v1`, step by step: 8 random starts,
//! 100 random torques each (some beyond the +-2 N m limit), observations and rewards to 1e-5.

use std::collections::{BTreeMap, HashMap};

use pnp_common::nets::checkpoint::{encode_tensors, read_tensor_file};
use pnp_learner::parity::{require_python_modules, run_script, ParityReport};
use pnp_learner::tasks::pendulum::Pendulum;
use tch::{Kind, Tensor};

#[test]
fn pendulum_matches_gymnasium() {
    require_python_modules(&["gymnasium", "safetensors"]).unwrap();
    let (k, s) = (8i64, 100i64);
    tch::manual_seed(0);
    let states = (Tensor::rand([k, 2], (Kind::Double, tch::Device::Cpu)) * 2.0 - 1.0) * Tensor::from_slice(&[std::f64::consts::PI, 6.0]);
    let torques = Tensor::randn([k, s], (Kind::Float, tch::Device::Cpu)) * 1.5;
    let dir = tempfile::tempdir().unwrap();
    let (inp, outp) = (dir.path().join("in"), dir.path().join("out"));
    let tensors = BTreeMap::from([("states".to_string(), states.shallow_clone()), ("torques".to_string(), torques.shallow_clone())]);
    std::fs::write(&inp, encode_tensors(&tensors, HashMap::new())).unwrap();
    run_script("pendulum_dynamics.py", &[inp.to_str().unwrap(), outp.to_str().unwrap()]).unwrap();
    let (gym, _) = read_tensor_file(&outp).unwrap();
    let mut obs = Vec::new();
    let mut rew = Vec::new();
    for i in 0..k {
        let mut p = Pendulum { theta: states.double_value(&[i, 0]), theta_dot: states.double_value(&[i, 1]), ..Default::default() };
        for j in 0..s {
            rew.push(p.step_torque(torques.double_value(&[i, j]) as f32));
            obs.extend(p.observe());
        }
    }
    let mut report = ParityReport::default();
    report.check("observations", &Tensor::from_slice(&obs), &gym["obs"].flatten(0, -1), 1e-5);
    report.check("rewards", &Tensor::from_slice(&rew), &gym["rewards"].flatten(0, -1), 1e-5);
    report.finish("Pendulum vs gymnasium");
}
