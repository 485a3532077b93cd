//! AIRL learns the reaching task's reward from the optimal controller, per-phase nets stay
//! apart, and the trainer resumes exactly.

use pnp_common::ObsLayout;
use pnp_cluster::rounds::reach::{reach_airl_config, reach_expert_demos};
use pnp_discriminator::eval::pearson;
use pnp_cluster::rounds::{train_airl, RoundLog};
use pnp_discriminator::trainer::relabel_by_phase;
use pnp_discriminator::{Airl, AirlConfig, Transitions};
use pnp_common::env::Env;
use pnp_common::rng::LearnerRng;
use pnp_learner::rollout::{evaluate, Collector};
use pnp_learner::tasks::reach::{ppo_config, Reach, ReachConfig};
use pnp_learner::{Ppo, PpoConfig};

fn layout() -> ObsLayout {
    ObsLayout::new("reach", &["x", "y", "dx", "dy"])
}

/// Stated: from 100 episodes (4,000 transitions) of the optimal controller, 30 AIRL rounds
/// (61,440 generator steps, PPO on f, 16 discriminator updates per round) give a generator
/// whose deterministic success rate is at least 0.9 (200 held-out episodes), and a state-only
/// g(s) whose Pearson correlation with the true reward (minus the distance) on 1,000 held-out
/// uniformly drawn states is at least 0.9. Measured (seeds 1 to 4 of the `reach_airl` example,
/// seed 1 being this test; the tasks reset from per-episode seeds, decision 080): success 1.0,
/// 1.0, 1.0, 1.0; r 0.980, 0.969, 0.961, 0.984. (With one reset stream, before: success 1.0, 1.0,
/// 0.93, 1.0; r 0.955, 0.975, 0.978, 0.952.)
#[test]
fn airl_recovers_reach_reward_and_policy() {
    tch::set_num_threads(1);
    let mut env = Reach::new(ReachConfig::default());
    let demos = reach_expert_demos(&mut env, 100, 1001);
    assert_eq!(demos.len(), 4000);
    let cfg = ppo_config();
    let rounds = 30;
    let mut ppo = Ppo::new(cfg.clone(), 4, 2, 1, (rounds * cfg.batch_size()) as u64, tch::Device::Cpu).unwrap();
    let mut airl = Airl::new(reach_airl_config(cfg.gamma), vec![("reach".into(), demos)], 8, tch::Device::Cpu).unwrap();
    let mut col = Collector::new(vec![Reach::new(ReachConfig::default()); cfg.num_envs], 101).unwrap();
    let log = train_airl(&mut ppo, &mut col, &mut airl, "reach", rounds, |_, _, _| {}).unwrap();
    assert_eq!(ppo.counters.num_timesteps, 61_440);

    let ev = evaluate(&ppo, &mut Reach::new(ReachConfig::default()), 200, 999).unwrap();
    let mut rng = LearnerRng::seed_from_u64(4242);
    let held: Vec<Vec<f32>> = (0..1000).map(|_| env.random_obs(&mut rng)).collect();
    let flat: Vec<f32> = held.iter().flatten().copied().collect();
    let truth: Vec<f32> = held.iter().map(|o| Reach::true_reward(o)).collect();
    let r = pearson(&airl.learned_reward("reach", &flat, &[]).unwrap(), &truth);
    let last: &RoundLog = log.last().unwrap();
    println!("last round {last:?}\neval {ev:?}\npearson {r}");
    assert!(ev.success_rate >= 0.9, "generator success rate {} < 0.9 ({ev:?})", ev.success_rate);
    assert!(r >= 0.9, "Pearson r of g(s) with the true reward {r} < 0.9");
    // The discriminator did not win outright (thesis 4.1.1: training stalls above 0.9).
    assert!(last.disc.disc_acc < 0.9, "disc_acc {}", last.disc.disc_acc);
}

fn small_setup(seed: u64) -> (Ppo, Airl, Collector<Reach>) {
    small_setup_with(seed, false)
}

fn small_setup_with(seed: u64, learn_offset: bool) -> (Ppo, Airl, Collector<Reach>) {
    let cfg = PpoConfig { num_steps: 32, num_envs: 2, num_minibatches: 2, update_epochs: 2, ..ppo_config() };
    let ppo = Ppo::new(cfg.clone(), 4, 2, seed, 1000, tch::Device::Cpu).unwrap();
    let mut env = Reach::new(ReachConfig::default());
    let acfg = AirlConfig { demo_batch_size: 32, n_disc_updates_per_round: 3, gen_replay_buffer_capacity: 100, ..reach_airl_config(0.95) };
    let mut airl_cfg = acfg.clone();
    airl_cfg.reward_net.normalize_input = true;
    airl_cfg.learn_offset = learn_offset;
    let airl = Airl::new(airl_cfg, vec![("reach".into(), reach_expert_demos(&mut env, 3, 5))], seed + 1, tch::Device::Cpu).unwrap();
    let col = Collector::new(vec![Reach::new(ReachConfig::default()); 2], seed + 2).unwrap();
    (ppo, airl, col)
}

fn reward_weights(airl: &Airl) -> Vec<(String, Vec<f32>)> {
    let mut v: Vec<_> = airl.phases["reach"].vs.variables().into_iter().map(|(k, t)| (k, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// 2 rounds, save both checkpoints, load, 2 more rounds == 4 rounds uninterrupted: the same
/// reward-net weights (with input normalization), replay buffer, diagnostics. The replay
/// buffer (capacity 100 < 4 x 64 transitions) wraps around on the way.
#[test]
fn airl_checkpoint_resumes_exactly() {
    resumes_exactly(false);
}

/// The same with the learned logit offset, which the checkpoint carries with its Adam state.
#[test]
fn airl_checkpoint_resumes_exactly_with_the_logit_offset() {
    let offset = resumes_exactly(true).expect("an offset");
    assert!(offset.is_finite() && offset != 0.0, "offset {offset}");
}

fn resumes_exactly(learn_offset: bool) -> Option<f64> {
    tch::set_num_threads(1);
    let strip = |l: Vec<RoundLog>| l.into_iter().map(|r| (r.disc, r.mean_env_return, r.generator.policy_loss)).collect::<Vec<_>>();
    let (mut p1, mut a1, mut c1) = small_setup_with(3, learn_offset);
    let full = strip(train_airl(&mut p1, &mut c1, &mut a1, "reach", 4, |_, _, _| {}).unwrap());

    let (mut p2, mut a2, mut c2) = small_setup_with(3, learn_offset);
    let mut resumed = strip(train_airl(&mut p2, &mut c2, &mut a2, "reach", 2, |_, _, _| {}).unwrap());
    let dir = tempfile::tempdir().unwrap();
    p2.save_checkpoint(&dir.path().join("ppo"), &layout()).unwrap();
    a2.save_checkpoint(&dir.path().join("airl"), &layout()).unwrap();
    let demos = vec![("reach".to_string(), a2.phases["reach"].expert.clone())];
    drop((p2, a2));
    let mut p3 = Ppo::load_checkpoint(&dir.path().join("ppo"), &layout(), tch::Device::Cpu).unwrap();
    let mut a3 = Airl::load_checkpoint(&dir.path().join("airl"), &layout(), demos, tch::Device::Cpu).unwrap();
    resumed.extend(strip(train_airl(&mut p3, &mut c2, &mut a3, "reach", 2, |_, _, _| {}).unwrap()));
    assert_eq!(full, resumed, "resumed rounds differ");
    assert_eq!(reward_weights(&a1), reward_weights(&a3));
    assert_eq!(a1.phases["reach"].replay, a3.phases["reach"].replay);
    assert_eq!(a1.phases["reach"].disc_steps, 12);
    let offset = |a: &Airl| a.phases["reach"].offset.as_ref().map(|o| o.value());
    assert_eq!(offset(&a1), offset(&a3));
    offset(&a1)
}

/// The learned logit offset starts where the first batch's mean logit is zero (D = 1/2), and it
/// is in neither the generator's reward f nor the learned reward g.
#[test]
fn the_logit_offset_starts_at_one_half_and_stays_out_of_the_rewards() {
    tch::set_num_threads(1);
    let (_, mut plain, _) = small_setup_with(5, false);
    let (_, mut offset, _) = small_setup_with(5, true);
    let expert = plain.phases["reach"].expert.select(&(0..32).collect::<Vec<_>>());
    // Generator transitions: the expert's states with other actions, and a policy density far
    // from the expert's, as a narrow Gaussian policy gives (log pi of several nats).
    let mut generator = expert.clone();
    for a in generator.acts.iter_mut() {
        *a = -*a * 0.5;
    }
    let lp = |_: &[f32], acts: &[f32]| vec![6.0f32; acts.len() / 2];
    let f_before = plain.generator_rewards("reach", &generator, &lp).unwrap();
    assert_eq!(f_before, offset.generator_rewards("reach", &generator, &lp).unwrap(), "same nets, same f");
    let first = offset.train_disc_on("reach", &expert, &generator, &lp).unwrap();
    let mean = first.logits_expert_is_high.mean(tch::Kind::Float).double_value(&[]);
    assert!(mean.abs() < 1e-5, "mean logit of the first batch {mean}");
    let corner = plain.train_disc_on("reach", &expert, &generator, &lp).unwrap();
    // Without the offset, -log pi puts every sample on the generator's side.
    assert_eq!(corner.stats.disc_acc_expert, 0.0, "{:?}", corner.stats);
    assert_eq!(corner.stats.disc_acc_gen, 1.0, "{:?}", corner.stats);
    // After the update b is far from 0 (it cancels log pi = 6), and the generator's reward is
    // still f of the reward net alone.
    let b = offset.phases["reach"].offset.as_ref().unwrap().value();
    assert!(b > 5.0, "offset {b}");
    let t = |v: &[f32], rows: usize| tch::Tensor::from_slice(v).view([rows as i64, -1]);
    let n = generator.len();
    let p = offset.phases.get_mut("reach").unwrap();
    let f = p.reward_net.f(&t(&generator.obs, n), &t(&generator.acts, n), &t(&generator.next_obs, n), &tch::Tensor::from_slice(&generator.dones), false);
    let f: Vec<f32> = Vec::try_from(f).unwrap();
    assert_eq!(f, offset.generator_rewards("reach", &generator, &lp).unwrap());
}

#[test]
fn airl_checkpoint_refuses_other_demos_and_layout() {
    let (_, a, _) = small_setup(4);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("airl");
    a.save_checkpoint(&path, &layout()).unwrap();
    let mut other = a.phases["reach"].expert.clone();
    other.obs[0] += 1.0;
    let err = Airl::load_checkpoint(&path, &layout(), vec![("reach".into(), other)], tch::Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("demonstrations of phase `reach` differ"), "{err}");
    let same = vec![("reach".to_string(), a.phases["reach"].expert.clone())];
    let wrong = ObsLayout::new("thesis", &["a", "b", "c", "d"]);
    let err = format!("{:#}", Airl::load_checkpoint(&path, &wrong, same, tch::Device::Cpu).err().unwrap());
    assert!(err.contains("thesis") && err.contains("reach"), "{err}");
}

/// Pick and place keep separate reward nets; rows are relabeled by their own phase's net; an
/// unknown phase is an error that lists the known ones.
#[test]
fn phases_have_separate_reward_nets() {
    let mut env = Reach::new(ReachConfig::default());
    let demos = reach_expert_demos(&mut env, 10, 1);
    let cfg = reach_airl_config(0.95);
    let mut airl = Airl::new(cfg, vec![("pick".into(), demos.clone()), ("place".into(), demos)], 1, tch::Device::Cpu).unwrap();
    let mut rng = LearnerRng::seed_from_u64(2);
    let mut t = Transitions::new(4, 2);
    for i in 0..20 {
        let o = env.random_obs(&mut rng);
        let mut o2 = o.clone();
        o2[0] = if i % 2 == 0 { 5.0 } else { -5.0 }; // x > 0: pick, x < 0: place (for this test)
        t.push(&o2, &[0.1, -0.2], &o2, false);
    }
    let lp = |_: &[f32], a: &[f32]| vec![0.0; a.len() / 2];
    let phase_of = |o: &[f32]| if o[0] > 0.0 { "pick".to_string() } else { "place".to_string() };
    let mixed = relabel_by_phase(&mut airl, &t, &phase_of, &lp).unwrap();
    let pick = airl.generator_rewards("pick", &t, &lp).unwrap();
    let place = airl.generator_rewards("place", &t, &lp).unwrap();
    for i in 0..20 {
        let want = if i % 2 == 0 { pick[i] } else { place[i] };
        assert!((mixed[i] - want).abs() < 1e-6, "row {i}: {} vs {want}", mixed[i]);
    }
    assert_ne!(pick, place, "the two phases must have their own nets");
    let err = airl.generator_rewards("stack", &t, &lp).err().unwrap().to_string();
    assert!(err.contains("stack") && err.contains("pick") && err.contains("place"), "{err}");
    let _ = env.obs_dim();
}

/// A phase's reward net exported alone loads without knowing its architecture and gives the
/// same g; a policy exported by the learner loads the same way.
#[test]
fn exported_nets_load_from_their_headers() {
    let (ppo, airl, _) = small_setup(5);
    let dir = tempfile::tempdir().unwrap();
    airl.save_reward_net("reach", &dir.path().join("reach.reward"), &layout()).unwrap();
    let (_vs, net) = pnp_common::nets::load_reward_net(&dir.path().join("reach.reward"), &layout(), tch::Device::Cpu).unwrap();
    let obs = tch::Tensor::randn([7, 4], (tch::Kind::Float, tch::Device::Cpu));
    let acts = tch::Tensor::zeros([7, 2], (tch::Kind::Float, tch::Device::Cpu));
    let ours = tch::no_grad(|| airl.phases["reach"].reward_net.g(&obs, &acts));
    assert!(ours.equal(&tch::no_grad(|| net.g(&obs, &acts))));
    ppo.save_nets(&dir.path().join("policy"), &layout()).unwrap();
    let ac = pnp_common::nets::load_actor_critic(&dir.path().join("policy"), &layout(), tch::Device::Cpu).unwrap();
    assert!(tch::no_grad(|| ppo.policy.mean(&obs)).equal(&tch::no_grad(|| ac.policy.mean(&obs))));
    let other = ObsLayout::new("thesis", &["a", "b", "c", "d"]);
    assert!(pnp_common::nets::load_actor_critic(&dir.path().join("policy"), &other, tch::Device::Cpu).is_err());
}
