//! Parity with Stable-Baselines3 2.7 on fixed inputs: GAE advantages and returns (SB3's
//! `RolloutBuffer.compute_returns_and_advantage`), the PPO loss terms, their gradients and the
//! weights after one full update (`PPO.train`), to 1e-5. Runs the real package through
//! `scripts/parity/ppo_parity.py`; fails (never skips) when it is missing.

use std::collections::{BTreeMap, HashMap};

use pnp_common::nets::checkpoint::{encode_tensors, read_tensor_file};
use pnp_learner::parity::{require_python_modules, run_script, ParityReport};
use pnp_learner::ppo::{ppo_losses, Minibatch};
use pnp_learner::{NetConfig, Ppo, PpoConfig, RolloutBuffer};
use tch::{Kind, Tensor};

const TOL: f64 = 1e-5;
const T: usize = 16;
const E: usize = 4;
const OD: usize = 5;
const AD: usize = 3;

fn config(clip_coef_vf: Option<f64>, max_grad_norm: f64) -> PpoConfig {
    PpoConfig {
        learning_rate: pnp_learner::Schedule::Constant(1e-3),
        num_steps: T,
        num_envs: E,
        num_minibatches: 1,
        update_epochs: 1,
        gamma: 0.97,
        gae_lambda: 0.9,
        clip_coef: 0.15,
        clip_coef_vf,
        ent_coef: 0.01,
        vf_coef: 0.7,
        max_grad_norm,
        net: NetConfig { pi_hidden: vec![32, 32], vf_hidden: vec![24, 16], log_std_init: -0.3, ..Default::default() },
        ..PpoConfig::default()
    }
}

fn vec_of(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()
}

/// A rollout with random contents whose log-probs and values are near the policy's own (so
/// that some ratios clip and some do not), with terminations and truncations sprinkled in.
fn fixed_rollout(ppo: &Ppo, seed: i64) -> RolloutBuffer {
    tch::manual_seed(seed);
    let n = (T * E) as i64;
    let obs = Tensor::randn([n, OD as i64], (Kind::Float, tch::Device::Cpu));
    let actions = Tensor::randn([n, AD as i64], (Kind::Float, tch::Device::Cpu));
    let next_obs = Tensor::randn([n, OD as i64], (Kind::Float, tch::Device::Cpu));
    let rewards = Tensor::randn([n], (Kind::Float, tch::Device::Cpu));
    let u = Tensor::rand([n], (Kind::Float, tch::Device::Cpu));
    let lp_noise = Tensor::randn([n], (Kind::Float, tch::Device::Cpu)) * 0.3;
    let v_noise = Tensor::randn([n], (Kind::Float, tch::Device::Cpu)) * 0.5;
    let last_obs = Tensor::randn([E as i64, OD as i64], (Kind::Float, tch::Device::Cpu));
    let mut buf = RolloutBuffer::new(T, E, OD, AD);
    let obs_v = vec_of(&obs);
    let act_v = vec_of(&actions);
    let lp: Vec<f32> = ppo.log_prob(&obs_v, &act_v).iter().zip(vec_of(&lp_noise)).map(|(a, b)| a + b).collect();
    let v: Vec<f32> = ppo.predict_values(&obs_v).iter().zip(vec_of(&v_noise)).map(|(a, b)| a + b).collect();
    let u = vec_of(&u);
    let term: Vec<bool> = u.iter().map(|&x| x < 0.1).collect();
    let trunc: Vec<bool> = u.iter().map(|&x| (0.1..0.2).contains(&x)).collect();
    let (r, nobs) = (vec_of(&rewards), vec_of(&next_obs));
    for s in 0..T {
        let (a, b) = (s * E, (s + 1) * E);
        buf.add(&obs_v[a * OD..b * OD], &act_v[a * AD..b * AD], &lp[a..b], &v[a..b], &r[a..b], &nobs[a * OD..b * OD], &term[a..b], &trunc[a..b]);
    }
    buf.last_obs = vec_of(&last_obs);
    buf
}

fn shaped(v: &[f32], dims: &[i64]) -> Tensor {
    Tensor::from_slice(v).view(dims)
}

fn run_case(name: &str, clip_coef_vf: Option<f64>, max_grad_norm: f64) {
    run_case_with(name, config(clip_coef_vf, max_grad_norm));
}

fn run_case_with(name: &str, cfg: PpoConfig) {
    require_python_modules(&["stable_baselines3", "gymnasium", "safetensors"]).unwrap();
    tch::set_num_threads(1);
    let multi = cfg.num_minibatches > 1 || cfg.update_epochs > 1;
    let mut ppo = Ppo::new(cfg.clone(), OD, AD, 7, 1, tch::Device::Cpu).unwrap();
    let mut buf = fixed_rollout(&ppo, 11);

    // Inputs for the Python side: the weights before the update and the raw rollout.
    let mut tensors = BTreeMap::new();
    for (k, v) in ppo.vs.variables() {
        tensors.insert(format!("w/{k}"), v.detach().copy());
    }
    let (t, e, od, ad) = (T as i64, E as i64, OD as i64, AD as i64);
    let as_f = |b: &[bool]| b.iter().map(|&x| x as u8 as f32).collect::<Vec<_>>();
    tensors.insert("obs".into(), shaped(&buf.obs, &[t, e, od]));
    tensors.insert("actions".into(), shaped(&buf.actions, &[t, e, ad]));
    tensors.insert("log_probs".into(), shaped(&buf.log_probs, &[t, e]));
    tensors.insert("values".into(), shaped(&buf.values, &[t, e]));
    tensors.insert("rewards".into(), shaped(&buf.rewards, &[t, e]));
    tensors.insert("terminated".into(), shaped(&as_f(&buf.terminated), &[t, e]));
    tensors.insert("truncated".into(), shaped(&as_f(&buf.truncated), &[t, e]));
    tensors.insert("next_obs".into(), shaped(&buf.next_obs, &[t, e, od]));
    tensors.insert("last_obs".into(), shaped(&buf.last_obs, &[e, od]));
    let py_cfg = serde_json::json!({
        "learning_rate": 1e-3, "gamma": cfg.gamma, "gae_lambda": cfg.gae_lambda, "clip_coef": cfg.clip_coef,
        "clip_coef_vf": cfg.clip_coef_vf, "ent_coef": cfg.ent_coef, "vf_coef": cfg.vf_coef,
        "max_grad_norm": cfg.max_grad_norm, "pi_hidden": cfg.net.pi_hidden, "vf_hidden": cfg.net.vf_hidden,
        "batch_size": cfg.minibatch_size(), "n_epochs": cfg.update_epochs, "target_kl": cfg.target_kl,
    });
    if multi {
        // The permutations our update will draw, in SB3's env-major flat index (e * T + t for
        // our step-major t * E + e).
        let mut rng = ppo.rng.clone();
        let perms: Vec<i64> = (0..cfg.update_epochs)
            .flat_map(|_| rng.permutation(T * E))
            .map(|i| (i % E as i64) * T as i64 + i / E as i64)
            .collect();
        tensors.insert("permutations".into(), Tensor::from_slice(&perms).view([cfg.update_epochs as i64, (T * E) as i64]));
    }
    let dir = tempfile::tempdir().unwrap();
    let (inp, outp) = (dir.path().join("in.safetensors"), dir.path().join("out.safetensors"));
    std::fs::write(&inp, encode_tensors(&tensors, HashMap::from([("config".to_string(), py_cfg.to_string())]))).unwrap();
    run_script("ppo_parity.py", &[inp.to_str().unwrap(), outp.to_str().unwrap()]).unwrap();
    let (sb3, _) = read_tensor_file(&outp).unwrap();

    let mut report = ParityReport::default();
    // GAE
    ppo.compute_advantages(&mut buf);
    report.check("gae advantages", &shaped(&buf.advantages, &[t, e]), &sb3["advantages"], TOL);
    report.check("gae returns", &shaped(&buf.returns, &[t, e]), &sb3["returns"], TOL);

    if multi {
        let mut fresh = Ppo::new(cfg.clone(), OD, AD, 7, 1, tch::Device::Cpu).unwrap();
        let stats = fresh.update(&buf);
        println!("{name}: {} minibatches applied, stopped by target_kl: {}", stats.minibatches_done, stats.stopped_by_target_kl);
        report.check_scalar("update policy_loss (mean over minibatches)", stats.policy_loss, sb3["policy_loss"].double_value(&[0]), TOL);
        report.check_scalar("update value_loss", stats.value_loss, sb3["value_loss"].double_value(&[0]), TOL);
        report.check_scalar("update entropy", -stats.entropy, sb3["entropy_loss"].double_value(&[0]), TOL);
        report.check_scalar("update approx_kl", stats.approx_kl, sb3["approx_kl"].double_value(&[0]), TOL);
        report.check_scalar("update clip_fraction", stats.clip_fraction, sb3["clip_fraction"].double_value(&[0]), TOL);
        for (k, v) in fresh.vs.variables() {
            report.check(&format!("after update {k}"), &v, &sb3[&format!("after/{k}")], TOL);
        }
        report.finish(name);
        return;
    }

    // Loss terms and gradients on the whole rollout as one minibatch.
    let mb = Minibatch {
        obs: shaped(&buf.obs, &[-1, od]),
        actions: shaped(&buf.actions, &[-1, ad]),
        old_log_prob: Tensor::from_slice(&buf.log_probs),
        advantages: Tensor::from_slice(&buf.advantages),
        returns: Tensor::from_slice(&buf.returns),
        old_values: Tensor::from_slice(&buf.values),
    };
    let terms = ppo_losses(&ppo.policy, &ppo.value, &mb, &cfg);
    report.check("policy_loss", &terms.policy_loss, &sb3["policy_loss"], TOL);
    report.check("value_loss", &terms.value_loss, &sb3["value_loss"], TOL);
    report.check("entropy_loss", &terms.entropy_loss, &sb3["entropy_loss"], TOL);
    report.check("approx_kl", &terms.approx_kl, &sb3["approx_kl"], TOL);
    report.check("clip_fraction", &terms.clip_fraction, &sb3["clip_fraction"], TOL);
    report.check("loss", &terms.loss, &sb3["loss"], TOL);
    ppo.optimizer.zero_grad();
    terms.loss.backward();
    pnp_common::optim::clip_grad_norm(ppo.optimizer.params(), cfg.max_grad_norm);
    for (k, v) in ppo.vs.variables() {
        report.check(&format!("grad {k}"), &v.grad(), &sb3[&format!("grad/{k}")], TOL);
    }

    // A full update through `Ppo::update` on a fresh agent with the same weights.
    let mut fresh = Ppo::new(cfg.clone(), OD, AD, 7, 1, tch::Device::Cpu).unwrap();
    let stats = fresh.update(&buf);
    report.check_scalar("update policy_loss", stats.policy_loss, sb3["policy_loss"].double_value(&[0]), TOL);
    report.check_scalar("update entropy", -stats.entropy, sb3["entropy_loss"].double_value(&[0]), TOL);
    report.check_scalar("update explained_variance", stats.explained_variance, sb3["explained_variance"].double_value(&[0]), TOL);
    for (k, v) in fresh.vs.variables() {
        report.check(&format!("after update {k}"), &v, &sb3[&format!("after/{k}")], TOL);
    }
    report.finish(name);
}

#[test]
fn ppo_matches_sb3_raw_gradients() {
    // max_grad_norm so large that clipping leaves the gradients as they are.
    run_case("PPO vs SB3, no value clipping, unclipped gradients", None, 1e9);
}

#[test]
fn ppo_matches_sb3_with_value_and_gradient_clipping() {
    run_case("PPO vs SB3, clip_range_vf 0.2, max_grad_norm 0.5", Some(0.2), 0.5);
}

/// A whole multi-epoch update: 4 epochs of 4 minibatches, SB3 fed our minibatch order, with
/// value and gradient clipping; and the same with a target KL that stops it part-way.
#[test]
fn ppo_matches_sb3_over_epochs_and_target_kl() {
    let cfg = PpoConfig { num_minibatches: 4, update_epochs: 4, ..config(Some(0.2), 0.5) };
    run_case_with("PPO vs SB3, 4 epochs x 4 minibatches", cfg.clone());
    run_case_with("PPO vs SB3, 4 epochs x 4 minibatches, target_kl 0.06", PpoConfig { target_kl: Some(0.06), ..cfg });
}
