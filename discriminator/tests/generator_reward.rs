//! The generator's reward in its two forms (decision 060): `LogitD` is the discriminator's own
//! logit, log D - log(1 - D) = f + b - log pi (eq. 2.21, with the learned offset b), the number
//! its training classifies by; `F` is f(s, a, s') alone, with neither the policy term nor b.

use pnp_common::nets::RewardNetArch;
use pnp_common::rng::LearnerRng;
use pnp_discriminator::{Airl, AirlConfig, GeneratorReward, Transitions};
use tch::Device;

const OD: usize = 4;
const AD: usize = 2;

/// `n` random transitions whose actions are shifted by `shift` (the expert's differ from the
/// generator's, so the discriminator has something to learn); every tenth one terminal.
fn transitions(n: usize, shift: f32, rng: &mut LearnerRng) -> Transitions {
    let mut t = Transitions::new(OD, AD);
    for i in 0..n {
        let a: Vec<f32> = rng.normals(AD).iter().map(|x| x + shift).collect();
        t.push(&rng.normals(OD), &a, &rng.normals(OD), i % 10 == 9);
    }
    t
}

/// A fixed stand-in for the generator's log pi(a|s): a Gaussian log-density's shape, so it
/// differs from sample to sample.
fn log_pi(_obs: &[f32], acts: &[f32]) -> Vec<f32> {
    acts.chunks(AD).map(|a| -0.5 * a.iter().map(|x| x * x).sum::<f32>() - 1.8).collect()
}

/// A discriminator trained for 20 updates, with the generator's reward `LogitD`.
fn trained(learn_offset: bool, rng: &mut LearnerRng) -> Airl {
    let config = AirlConfig {
        demo_batch_size: 32,
        n_disc_updates_per_round: 1,
        gen_replay_buffer_capacity: 256,
        disc_learning_rate: 1e-2,
        reward_net: RewardNetArch::shaped_state_only(OD as i64, AD as i64, 0.9),
        generator_reward: GeneratorReward::LogitD,
        learn_offset,
    };
    let mut airl = Airl::new(config, vec![("pick".into(), transitions(128, 1.0, rng))], 0, Device::Cpu).unwrap();
    airl.store_gen("pick", &transitions(256, 0.0, rng)).unwrap();
    for _ in 0..20 {
        airl.train_disc("pick", &log_pi).unwrap();
    }
    airl
}

fn concat(a: &Transitions, b: &Transitions) -> Transitions {
    let mut t = a.clone();
    for i in 0..b.len() {
        t.push(&b.obs[i * OD..(i + 1) * OD], &b.acts[i * AD..(i + 1) * AD], &b.next_obs[i * OD..(i + 1) * OD], b.dones[i] > 0.5);
    }
    t
}

fn offset(airl: &Airl) -> Option<f32> {
    airl.phase("pick").unwrap().offset.as_ref().map(|o| o.value() as f32)
}

#[test]
fn logit_d_is_the_logit_the_discriminator_classifies_by() {
    let mut rng = LearnerRng::seed_from_u64(5);
    for learn_offset in [false, true] {
        let mut airl = trained(learn_offset, &mut rng);
        let (expert, generator) = (transitions(32, 1.0, &mut rng), transitions(32, 0.0, &mut rng));
        let reward = airl.generator_rewards("pick", &concat(&expert, &generator), &log_pi).unwrap();
        // The update's logits are those of the batch before its step, expert rows first.
        let update = airl.train_disc_on("pick", &expert, &generator, &log_pi).unwrap();
        let logits = Vec::<f32>::try_from(update.logits_expert_is_high).unwrap();
        assert_eq!(reward.len(), logits.len());
        for (i, (r, l)) in reward.iter().zip(&logits).enumerate() {
            assert!((r - l).abs() < 1e-5, "learn_offset {learn_offset}, sample {i}: reward {r}, logit {l}");
        }
        if learn_offset {
            let b = offset(&airl).expect("a learned offset");
            assert!(b.abs() > 0.1, "the offset is {b}: too small for the check to see it");
        }
    }
}

#[test]
fn f_leaves_out_the_policy_term_and_the_offset() {
    let mut rng = LearnerRng::seed_from_u64(6);
    let mut airl = trained(true, &mut rng);
    let t = transitions(64, 0.5, &mut rng);
    let logit_d = airl.generator_rewards("pick", &t, &log_pi).unwrap();
    airl.config.generator_reward = GeneratorReward::F;
    let f = airl.generator_rewards("pick", &t, &log_pi).unwrap();
    let b = offset(&airl).expect("a learned offset");
    let lp = log_pi(&t.obs, &t.acts);
    for i in 0..t.len() {
        let want = f[i] + b - lp[i];
        assert!((logit_d[i] - want).abs() < 1e-5, "sample {i}: logit D {}, f + b - log pi {want}", logit_d[i]);
    }
}
