//! Parity with imitation 1.0.1 (and its Stable-Baselines3 PPO generator) on fixed inputs: the
//! generator rewards (`reward_train.predict_processed`), the discriminator logits
//! (`logits_expert_is_high`), the loss and all statistics of `train_disc`, the gradients and
//! weights after its Adam step, and `reward_test` (g) on held-out states, to 1e-5. Two reward
//! nets: `shaped` with state-only g and running input normalization, and `basic` g(s, a).
//! Runs the real package through `scripts/parity/airl_parity.py`; fails when it is missing.

use std::collections::{BTreeMap, HashMap};

use pnp_common::nets::checkpoint::{encode_tensors, read_tensor_file};
use pnp_common::nets::{RewardNetArch, RewardNetKind};
use pnp_discriminator::{Airl, AirlConfig, GeneratorReward, Transitions};
use pnp_learner::parity::{require_python_modules, run_script, ParityReport};
use pnp_learner::{NetConfig, Ppo, PpoConfig};
use tch::{Kind, Tensor};

const TOL: f64 = 1e-5;
const OD: usize = 4;
const AD: usize = 2;
const N: usize = 64;

fn random_transitions(n: usize) -> Transitions {
    let v = |t: Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
    let opts = (Kind::Float, tch::Device::Cpu);
    Transitions {
        obs_dim: OD,
        act_dim: AD,
        obs: v(Tensor::randn([n as i64, OD as i64], opts) * 1.5 + 0.3),
        acts: v(Tensor::rand([n as i64, AD as i64], opts) * 2.0 - 1.0),
        next_obs: v(Tensor::randn([n as i64, OD as i64], opts) * 1.5 + 0.3),
        dones: v(Tensor::rand([n as i64], opts).lt(0.15).to_kind(Kind::Float)),
    }
}

struct Case {
    name: &'static str,
    arch: RewardNetArch,
}

fn cases() -> Vec<Case> {
    vec![
        Case {
            name: "shaped_norm",
            arch: RewardNetArch {
                kind: RewardNetKind::Shaped,
                obs_dim: OD as i64,
                act_dim: AD as i64,
                use_action: false,
                reward_hidden: vec![16],
                potential_hidden: vec![16, 16],
                activation: pnp_common::nets::Activation::Relu,
                gamma: 0.95,
                normalize_input: true,
            },
        },
        Case { name: "basic", arch: RewardNetArch { reward_hidden: vec![32, 32], ..RewardNetArch::basic(OD as i64, AD as i64) } },
    ]
}

#[test]
fn airl_matches_imitation() {
    require_python_modules(&["imitation", "stable_baselines3", "gymnasium", "safetensors"]).unwrap();
    tch::set_num_threads(1);
    let ppo_cfg = PpoConfig {
        num_steps: 64,
        num_minibatches: 1,
        net: NetConfig { pi_hidden: vec![16, 16], vf_hidden: vec![16], log_std_init: -0.4, ..Default::default() },
        ..PpoConfig::default()
    };
    let policy = Ppo::new(ppo_cfg.clone(), OD, AD, 3, 1, tch::Device::Cpu).unwrap();
    let lp = |o: &[f32], a: &[f32]| policy.log_prob(o, a);

    let mut tensors = BTreeMap::new();
    let mut case_meta = Vec::new();
    let mut ours: Vec<(Airl, Transitions, Transitions, Transitions)> = Vec::new();
    for (ci, case) in cases().iter().enumerate() {
        tch::manual_seed(100 + ci as i64);
        let expert = random_transitions(N);
        let generator = random_transitions(N);
        let heldout = random_transitions(50);
        let cfg = AirlConfig {
            demo_batch_size: N,
            n_disc_updates_per_round: 1,
            gen_replay_buffer_capacity: 1000,
            disc_learning_rate: 3e-3,
            reward_net: case.arch.clone(),
            generator_reward: GeneratorReward::F,
            learn_offset: false,
        };
        let airl = Airl::new(cfg, vec![("pick".into(), expert.clone())], 20 + ci as u64, tch::Device::Cpu).unwrap();
        let c = case.name;
        for (k, v) in policy.vs.variables() {
            tensors.insert(format!("{c}/w_policy/{k}"), v.detach().copy());
        }
        for (k, v) in airl.phases["pick"].vs.variables() {
            tensors.insert(format!("{c}/w_reward/{k}"), v.detach().copy());
        }
        for (which, t) in [("expert", &expert), ("gen", &generator), ("heldout", &heldout)] {
            let n = t.len() as i64;
            tensors.insert(format!("{c}/{which}/obs"), Tensor::from_slice(&t.obs).view([n, OD as i64]));
            tensors.insert(format!("{c}/{which}/acts"), Tensor::from_slice(&t.acts).view([n, AD as i64]));
            tensors.insert(format!("{c}/{which}/next_obs"), Tensor::from_slice(&t.next_obs).view([n, OD as i64]));
            tensors.insert(format!("{c}/{which}/dones"), Tensor::from_slice(&t.dones));
        }
        let a = &case.arch;
        case_meta.push(serde_json::json!({
            "name": c, "obs_dim": OD, "act_dim": AD,
            "kind": match a.kind { RewardNetKind::Shaped => "shaped", RewardNetKind::Basic => "basic" },
            "use_action": a.use_action, "reward_hidden": a.reward_hidden, "potential_hidden": a.potential_hidden,
            "gamma": a.gamma, "normalize_input": a.normalize_input, "disc_learning_rate": 3e-3,
            "pi_hidden": ppo_cfg.net.pi_hidden, "vf_hidden": ppo_cfg.net.vf_hidden,
        }));
        ours.push((airl, expert, generator, heldout));
    }
    let dir = tempfile::tempdir().unwrap();
    let (inp, outp) = (dir.path().join("in.safetensors"), dir.path().join("out.safetensors"));
    let meta = HashMap::from([("cases".to_string(), serde_json::Value::Array(case_meta).to_string())]);
    std::fs::write(&inp, encode_tensors(&tensors, meta)).unwrap();
    run_script("airl_parity.py", &[inp.to_str().unwrap(), outp.to_str().unwrap()]).unwrap();
    let (imit, _) = read_tensor_file(&outp).unwrap();

    let mut report = ParityReport::default();
    for (case, (airl, expert, generator, heldout)) in cases().iter().zip(ours.iter_mut()) {
        let c = case.name;
        let r_before = airl.generator_rewards("pick", generator, &lp).unwrap();
        report.check(&format!("{c} generator reward before"), &Tensor::from_slice(&r_before), &imit[&format!("{c}/gen_reward_before")], TOL);
        let upd = airl.train_disc_on("pick", expert, generator, &lp).unwrap();
        report.check(&format!("{c} logits_expert_is_high"), &upd.logits_expert_is_high, &imit[&format!("{c}/logits")], TOL);
        let s = &upd.stats;
        for (k, v) in [
            ("disc_loss", s.disc_loss),
            ("disc_acc", s.disc_acc),
            ("disc_acc_expert", s.disc_acc_expert),
            ("disc_acc_gen", s.disc_acc_gen),
            ("disc_entropy", s.disc_entropy),
            ("disc_proportion_expert_pred", s.disc_proportion_expert_pred),
            ("disc_proportion_expert_true", s.disc_proportion_expert_true),
        ] {
            report.check_scalar(&format!("{c} {k}"), v, imit[&format!("{c}/stats/{k}")].double_value(&[0]), TOL);
        }
        for (k, v) in airl.phases["pick"].vs.variables() {
            if v.requires_grad() {
                report.check(&format!("{c} grad {k}"), &v.grad(), &imit[&format!("{c}/grad/{k}")], TOL);
            }
            report.check(&format!("{c} after step {k}"), &v, &imit[&format!("{c}/after/{k}")], TOL);
        }
        let r_after = airl.generator_rewards("pick", generator, &lp).unwrap();
        report.check(&format!("{c} generator reward after"), &Tensor::from_slice(&r_after), &imit[&format!("{c}/gen_reward_after")], TOL);
        let g = airl.learned_reward("pick", &heldout.obs, &heldout.acts).unwrap();
        report.check(&format!("{c} reward_test g on held-out"), &Tensor::from_slice(&g), &imit[&format!("{c}/g_heldout")], TOL);
    }
    report.finish("AIRL vs imitation");
}
