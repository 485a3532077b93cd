//! Demonstrations from the reaching task's optimal controller.

use pnp_discriminator::transitions::Transitions;
use pnp_learner::env::Env;
use pnp_common::rng::LearnerRng;
use pnp_learner::tasks::reach::Reach;

/// `episodes` episodes of [`Reach::expert_action`], as transitions (`done` only on real
/// termination, never on the time limit).
pub fn reach_expert_demos(env: &mut Reach, episodes: usize, seed: u64) -> Transitions {
    let mut rng = LearnerRng::seed_from_u64(seed);
    let mut t = Transitions::new(env.obs_dim(), env.act_dim());
    for _ in 0..episodes {
        let mut obs = env.reset(&mut rng);
        loop {
            let a = env.expert_action(&obs);
            let out = env.step(&a);
            t.push(&obs, &a, &out.obs, out.terminated);
            obs = out.obs;
            if out.terminated || out.truncated {
                break;
            }
        }
    }
    t
}

/// The AIRL settings of the reaching tests: shaped reward net with state-only g, imitation's
/// sizes, gamma of the generator.
pub fn reach_airl_config(gamma: f64) -> pnp_discriminator::AirlConfig {
    pnp_discriminator::AirlConfig {
        demo_batch_size: 256,
        n_disc_updates_per_round: 16,
        gen_replay_buffer_capacity: 8192,
        disc_learning_rate: 3e-3,
        reward_net: pnp_common::nets::RewardNetArch::shaped_state_only(4, 2, gamma),
        generator_reward: pnp_discriminator::GeneratorReward::F,
        learn_offset: false,
    }
}
