//! Demonstrations from the reaching task's optimal controller.

use pnp_common::env::{episode_seed, Env};
use pnp_discriminator::transitions::Transitions;
use pnp_learner::tasks::reach::Reach;

/// `episodes` episodes of [`Reach::expert_action`], episode i seeded [`episode_seed`]`(seed, i)`,
/// as transitions (`done` only on real termination, never on the time limit).
pub fn reach_expert_demos(env: &mut Reach, episodes: usize, seed: u64) -> Transitions {
    let mut t = Transitions::new(env.obs_dim(), env.act_dim());
    let (mut obs, mut next) = (vec![0f32; env.obs_dim()], vec![0f32; env.obs_dim()]);
    for i in 0..episodes {
        let Ok(()) = env.reset(episode_seed(seed, i as u64), &mut obs);
        loop {
            let a = env.expert_action(&obs);
            let Ok(out) = env.step(&a, &mut next);
            t.push(&obs, &a, &next, out.end.terminated());
            obs.copy_from_slice(&next);
            if out.end.is_over() {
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
