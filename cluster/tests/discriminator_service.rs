//! The discriminator service end to end: a real server on 127.0.0.1:0, real tonic clients, real
//! files in a temporary folder; tiny nets and synthetic data, so each test takes seconds.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use pnp_common::dataset::{DemoDataset, DemoMeta, Episode, Outcome};
use pnp_common::nets::checkpoint::copy_into_var_store;
use pnp_common::nets::{decode_net, encode_net, Activation, ActorCriticArch, GaussianPolicy, InitRng, RewardNet, RewardNetArch, ValueNet, NET_ACTOR_CRITIC, NET_REWARD};
use pnp_common::runspec;
use pnp_common::{DemoPhase, ObsLayout};
use pnp_cluster::discriminator::state::{airl_config_from_spec, disc_stats_map};
use pnp_cluster::discriminator::{DiscClient, DiscClientError, DiscServer, DiscServerOptions};
use pnp_discriminator::{Airl, Transitions};
use pnp_common::rng::LearnerRng;
use pnp_proto::chunk::{column_offsets, reseal};
use pnp_proto::v1::discriminator_service_client::DiscriminatorServiceClient;
use pnp_proto::v1::{self as pb};
use pnp_proto::{weights, ChunkExpect, ChunkMeta, LayoutHash, NetKind, RolloutChunk, StepFlags, WeightBlobView, WeightExpect, PROTOCOL_VERSION};
use rand::Rng;
use tch::{nn, Device, Tensor};

const OBS: usize = 4;
const ACT: usize = 2;
const HORIZON: usize = 16;
const T: usize = 24;
const GAMMA: f64 = 0.95;
const SEED: u64 = 7;
const RUN: &str = "000001-test";

fn layout() -> ObsLayout {
    ObsLayout::new("test", &["x", "y", "vx", "vy"])
}

fn layout_hash() -> LayoutHash {
    LayoutHash::from_hex(&layout().hash()).unwrap()
}

fn spec() -> runspec::Airl {
    runspec::Airl {
        demo_batch_size: 16,
        n_disc_updates_per_round: 3,
        gen_replay_buffer_capacity: 60,
        disc_learning_rate: 3e-3,
        reward_hidden: vec![8],
        potential_hidden: vec![8, 8],
        use_action: false,
        ..runspec::Airl::default()
    }
}

/// 4 episodes of 16 steps moving toward the origin; the first one terminates.
fn demos_file(phase: DemoPhase) -> Vec<u8> {
    let meta = DemoMeta {
        phase,
        scenario: "smooth".into(),
        layout: layout(),
        act_dim: ACT,
        horizon: HORIZON,
        seed: 1,
        created_by: "service test".into(),
        scenario_config: serde_json::json!({}),
        extra: BTreeMap::new(),
    };
    let mut d = DemoDataset::new(meta).unwrap();
    let mut rng = LearnerRng::seed_from_u64(11);
    for ep in 0..4 {
        let mut obs = Vec::new();
        let mut acts = Vec::new();
        let mut s: Vec<f32> = (0..OBS).map(|_| rng.0.random_range(-1.0..1.0)).collect();
        for _ in 0..HORIZON {
            obs.extend_from_slice(&s);
            let a = [(-s[0]).clamp(-1.0, 1.0) * 0.5, (-s[1]).clamp(-1.0, 1.0) * 0.5];
            acts.extend_from_slice(&a);
            s = vec![s[0] + 0.3 * a[0], s[1] + 0.3 * a[1], a[0], a[1]];
        }
        obs.extend_from_slice(&s);
        d.push_episode(Episode {
            seed: ep,
            obs: &obs,
            acts: &acts,
            rewards: &[0.0; HORIZON],
            stage: &[0; HORIZON + 1],
            terminated: ep == 0,
            outcome: Outcome::default(),
        })
        .unwrap();
    }
    d.to_bytes()
}

/// A small generator policy and its weight blob (kind POLICY, payload an actor-critic net file).
struct Policy {
    _vs: nn::VarStore,
    pi: GaussianPolicy,
    blob: Vec<u8>,
}

fn policy(seed: u64, version: u64) -> Policy {
    let arch = ActorCriticArch { obs_dim: OBS as i64, act_dim: ACT as i64, pi_hidden: vec![8], vf_hidden: vec![8], activation: Activation::Tanh, log_std_init: 0.0, ortho_init: true };
    let vs = nn::VarStore::new(Device::Cpu);
    let mut init = InitRng::seed_from_u64(seed);
    let pi = GaussianPolicy::new(&(vs.root() / "pi"), &arch, &mut init);
    let _vf = ValueNet::new(&(vs.root() / "vf"), &arch, &mut init);
    let payload = encode_net(NET_ACTOR_CRITIC, &arch, &layout(), &vs);
    let blob = weights::encode(NetKind::Policy, layout_hash(), version, &payload).unwrap();
    Policy { _vs: vs, pi, blob }
}

impl Policy {
    fn log_prob(&self, obs: &[f32], acts: &[f32]) -> Vec<f32> {
        let n = obs.len() / OBS;
        tch::no_grad(|| {
            let (lp, _) = self.pi.evaluate_actions(&Tensor::from_slice(obs).view([n as i64, -1]), &Tensor::from_slice(acts).view([n as i64, -1]));
            Vec::<f32>::try_from(lp).unwrap()
        })
    }
}

/// A chunk of T steps sampled from the policy (wide noise, so some actions leave [-1, 1]), with
/// a termination and a time-limit cut.
fn chunk(p: &Policy, seq: u64) -> RolloutChunk {
    let meta = ChunkMeta { layout_hash: layout_hash(), policy_version: 1, sequence: seq, ..Default::default() };
    let mut c = RolloutChunk::zeros(meta, T, OBS as u16, ACT as u16);
    let mut rng = LearnerRng::seed_from_u64(100 + seq);
    c.obs.iter_mut().for_each(|v| *v = rng.0.random_range(-1.0..1.0));
    c.next_obs.iter_mut().for_each(|v| *v = rng.0.random_range(-1.0..1.0));
    let noise: Vec<f32> = rng.normals(T * ACT).into_iter().map(|x| 2.0 * x).collect();
    let (a, lp) = tch::no_grad(|| p.pi.sample_with_noise(&Tensor::from_slice(&c.obs).view([T as i64, -1]), &Tensor::from_slice(&noise).view([T as i64, -1])));
    c.actions = Vec::<f32>::try_from(a.flatten(0, -1)).unwrap();
    c.log_probs = Vec::<f32>::try_from(lp).unwrap();
    c.flags[5] = StepFlags::TERMINATED;
    c.flags[11] = StepFlags::TRUNCATED;
    c.flags[T - 1] = StepFlags::TRUNCATED;
    assert!(c.actions.iter().any(|a| a.abs() > 1.0), "the test wants actions outside [-1, 1]");
    c
}

/// The transitions the discriminator must see, built here independently of the service:
/// actions clipped, done only on termination.
fn expected_transitions(c: &RolloutChunk) -> Transitions {
    let mut t = Transitions::new(OBS, ACT);
    for i in 0..c.t_steps() {
        let a: Vec<f32> = c.actions[i * ACT..(i + 1) * ACT].iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        t.push(&c.obs[i * OBS..(i + 1) * OBS], &a, &c.next_obs[i * OBS..(i + 1) * OBS], c.flags[i] & StepFlags::TERMINATED != 0);
    }
    t
}

/// The in-process trainer the service must match.
fn in_process_airl() -> Airl {
    let d = DemoDataset::from_bytes(&demos_file(DemoPhase::Pick), Path::new("demos"), None).unwrap();
    let mut expert = Transitions::new(OBS, ACT);
    for tr in d.transitions() {
        expert.push(tr.obs, tr.act, tr.next_obs, tr.done);
    }
    let cfg = airl_config_from_spec(&spec(), OBS, ACT, GAMMA).unwrap();
    Airl::new(cfg, vec![("pick".into(), expert)], SEED, Device::Cpu).unwrap()
}

fn start(dir: &Path, token: Option<&str>) -> DiscServer {
    tch::set_num_threads(1);
    DiscServer::start(DiscServerOptions { listen: "127.0.0.1:0".parse().unwrap(), state_dir: dir.to_path_buf(), token: token.map(String::from), device: Device::Cpu, tls: None }).unwrap()
}

fn client(s: &DiscServer, token: Option<&str>) -> DiscClient {
    DiscClient::connect(&format!("http://{}", s.local_addr()), token.map(String::from)).unwrap()
}

fn open(c: &mut DiscClient, run: &str) -> pnp_cluster::discriminator::OpenPhaseInfo {
    c.open_phase(run, DemoPhase::Pick, layout_hash(), &spec(), GAMMA, SEED, &demos_file(DemoPhase::Pick)).unwrap()
}

fn code_of(e: &anyhow::Error) -> tonic::Code {
    e.downcast_ref::<DiscClientError>().unwrap_or_else(|| panic!("not a service error: {e:#}")).code
}

/// Whether the refusal says "open the phase again" (by its marker, not its text).
fn phase_not_open(e: &anyhow::Error) -> bool {
    e.downcast_ref::<DiscClientError>().unwrap_or_else(|| panic!("not a service error: {e:#}")).phase_not_open
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn phase_files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir).unwrap().map(|e| e.unwrap()).map(|e| (e.file_name().into_string().unwrap(), std::fs::read(e.path()).unwrap())).collect()
}

fn ckpt_names(dir: &Path) -> Vec<String> {
    phase_files(dir).into_keys().filter(|n| n.ends_with(".ckpt")).collect()
}

/// A raw tonic client (for what the blocking client does not send: other protocol versions,
/// other phases, the watch stream) on its own runtime.
fn raw(addr: std::net::SocketAddr) -> (tokio::runtime::Runtime, DiscriminatorServiceClient<tonic::transport::Channel>) {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let c = rt.block_on(DiscriminatorServiceClient::connect(format!("http://{addr}"))).unwrap();
    (rt, c)
}

/// Open, push, train, fetch: the service's rewards are the in-process `Airl`'s bit for bit, its
/// training gives the same stats, and its reward net is the same net.
#[test]
fn push_train_and_fetch_match_the_in_process_trainer() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path(), None);
    let mut c = client(&server, None);
    let info = open(&mut c, RUN);
    assert_eq!((info.resumed, info.reward_net_version, info.replay_size, info.expert_transitions), (false, 0, 0, 64));
    assert_eq!(open(&mut c, RUN), info, "a reopen is a no-op");
    assert!(c.reward_net(RUN, DemoPhase::Pick).unwrap().is_none(), "no reward net before the first training");

    let p = policy(3, 1);
    let chunks: Vec<RolloutChunk> = (0..3).map(|i| chunk(&p, i)).collect();
    let encoded: Vec<Vec<u8>> = chunks.iter().map(|c| c.encode().unwrap()).collect();
    let pushed = c.push_samples(RUN, DemoPhase::Pick, &p.blob, &encoded, 0).unwrap();
    assert_eq!((pushed.chunks_accepted, pushed.transitions_accepted, pushed.refused, pushed.replay_size, pushed.reward_net_version), (3, 3 * T as u64, 0, 60, 0), "72 pushed into a replay of capacity 60");
    assert_eq!(pushed.rewards.len(), 3 * T);

    let mut airl = in_process_airl();
    let lp = |o: &[f32], a: &[f32]| p.log_prob(o, a);
    let mut want = Vec::new();
    for ch in &chunks {
        let t = expected_transitions(ch);
        want.extend(airl.generator_rewards("pick", &t, &lp).unwrap());
        airl.store_gen("pick", &t).unwrap();
    }
    assert_eq!(bits(&pushed.rewards), bits(&want), "rewards differ from the in-process trainer");

    // The generator after its update: another policy for the discriminator's log pi.
    let p2 = policy(4, 2);
    let trained = c.train(RUN, DemoPhase::Pick, &p2.blob, 0).unwrap();
    assert_eq!((trained.version, trained.replay_size), (1, 60));
    let lp2 = |o: &[f32], a: &[f32]| p2.log_prob(o, a);
    let mut stats = Default::default();
    for _ in 0..3 {
        stats = airl.train_disc("pick", &lp2).unwrap();
    }
    let want_stats = disc_stats_map(&stats);
    assert_eq!(trained.stats.keys().collect::<Vec<_>>(), want_stats.keys().collect::<Vec<_>>());
    for (k, v) in &want_stats {
        assert_eq!(trained.stats[k].to_bits(), v.to_bits(), "stat {k}: service {} in-process {v}", trained.stats[k]);
    }
    assert!(trained.stats["disc_loss"].is_finite());

    // The reward net: a REWARD_PICK blob of version 1 holding the in-process net's tensors.
    let (version, blob) = c.reward_net(RUN, DemoPhase::Pick).unwrap().unwrap();
    assert_eq!(version, 1);
    let view = WeightBlobView::decode(&blob, &WeightExpect::new(NetKind::RewardPick, layout_hash())).unwrap();
    assert_eq!(view.version, 1);
    let (header, tensors) = decode_net(Path::new("blob"), view.payload, NET_REWARD).unwrap();
    assert_eq!(header.layout_hash, layout().hash());
    let arch: RewardNetArch = serde_json::from_value(header.arch).unwrap();
    let ours = &airl.phase("pick").unwrap().vs;
    let mut vs = nn::VarStore::new(Device::Cpu);
    let net = RewardNet::new(&(vs.root() / "reward"), arch.clone(), &mut InitRng::seed_from_u64(0));
    copy_into_var_store(Path::new("blob"), &tensors, &mut vs).unwrap();
    assert_eq!(arch, airl.phase("pick").unwrap().reward_net.arch);
    for (name, t) in ours.variables() {
        assert!(t.equal(&vs.variables()[&name]), "tensor {name} differs");
    }
    // What save_reward_net writes is the same net.
    let file = dir.path().join("reward.net");
    airl.save_reward_net("pick", &file, &layout()).unwrap();
    let (_, from_file) = pnp_common::nets::read_net_file(&file, NET_REWARD).unwrap();
    assert_eq!(from_file.keys().collect::<Vec<_>>(), tensors.keys().collect::<Vec<_>>());
    for (k, t) in &from_file {
        assert!(t.equal(&tensors[k]), "tensor {k} differs from save_reward_net's");
    }

    // ScoreTransitions: f is the generator reward (GeneratorReward::F) under the trained net.
    let (versions, scores) = c.score(RUN, DemoPhase::Pick, &encoded[0]).unwrap();
    assert_eq!((versions.reward_net_version, versions.policy_version, versions.layout_hash.as_str()), (1, 1, layout().hash().as_str()));
    let t0 = expected_transitions(&chunks[0]);
    assert_eq!(bits(&scores.f), bits(&airl.generator_rewards("pick", &t0, &lp).unwrap()));
    assert_eq!(bits(&scores.g), bits(&airl.learned_reward("pick", &t0.obs, &t0.acts).unwrap()));
    let obs_t = Tensor::from_slice(&t0.obs).view([T as i64, -1]);
    let h: Vec<f32> = Vec::try_from(tch::no_grad(|| net.h(&obs_t))).unwrap();
    assert_eq!(bits(&scores.h), bits(&h));
    assert_eq!((scores.g.len(), scores.h_next.len()), (T, T));

    // WatchRewardNet: the newest first, then the next one.
    let (rt, mut raw_client) = raw(server.local_addr());
    let req = pb::WatchRewardNetRequest { protocol_version: PROTOCOL_VERSION, run_id: RUN.into(), phase: pb::AirlPhase::Pick as i32, layout_hash: layout().hash(), have_version: 0 };
    let mut stream = rt.block_on(raw_client.watch_reward_net(req)).unwrap().into_inner();
    let first = rt.block_on(async { tokio::time::timeout(Duration::from_secs(10), stream.message()).await }).unwrap().unwrap().unwrap();
    assert_eq!((first.version, first.kind), (1, pb::NetKind::RewardPick as i32));
    assert_eq!(c.train(RUN, DemoPhase::Pick, &p2.blob, 0).unwrap().version, 2);
    let second = rt.block_on(async { tokio::time::timeout(Duration::from_secs(10), stream.message()).await }).unwrap().unwrap().unwrap();
    assert_eq!(second.version, 2);
    assert_eq!(c.reward_net(RUN, DemoPhase::Pick).unwrap().unwrap().0, 2);

    let phase_dir = dir.path().join(RUN).join("pick");
    assert_eq!(ckpt_names(&phase_dir), ["airl-000001.ckpt", "airl-000002.ckpt"]);
    assert_eq!(std::fs::read(phase_dir.join("demos.safetensors")).unwrap(), demos_file(DemoPhase::Pick));
    let st = server.stats();
    assert_eq!((st.pushes, st.chunks_accepted, st.transitions_accepted, st.trainings, st.updates, st.chunks_refused_total()), (1, 3, 3 * T as u64, 2, 6, 0));
    // A client runtime that is not running cannot answer the server's GOAWAY: drop it first, or
    // the graceful shutdown waits for it.
    drop((stream, raw_client, rt));
    server.shutdown();
}

/// Runs open, push, train, push, train on `dir`; the rounds' chunks and policies are fixed.
fn two_rounds(c: &mut DiscClient, run: &str) -> Vec<BTreeMap<String, f64>> {
    let mut stats = Vec::new();
    for round in 0..2u64 {
        let p = policy(10 + round, round + 1);
        let chunks: Vec<Vec<u8>> = (0..2).map(|i| chunk(&p, 10 * round + i).encode().unwrap()).collect();
        let pushed = c.push_samples(run, DemoPhase::Pick, &p.blob, &chunks, 0).unwrap();
        assert_eq!(pushed.refused, 0);
        let trained = c.train(run, DemoPhase::Pick, &policy(20 + round, round + 1).blob, 0).unwrap();
        assert_eq!(trained.version, round + 1);
        stats.push(trained.stats);
    }
    stats
}

fn third_train(c: &mut DiscClient, run: &str) -> (u64, BTreeMap<String, f64>) {
    let t = c.train(run, DemoPhase::Pick, &policy(30, 3).blob, 0).unwrap();
    (t.version, t.stats)
}

fn same_stats(a: &BTreeMap<String, f64>, b: &BTreeMap<String, f64>) {
    assert_eq!(a.len(), b.len());
    for (k, v) in a {
        assert_eq!(v.to_bits(), b[k].to_bits(), "stat {k}: {v} vs {}", b[k]);
    }
}

/// A round retried because its answer was lost is done once: a repeated push adds nothing and
/// gets the same rewards, a repeated training trains nothing and gets the same answer, also
/// from a restarted service (the round is in the checkpoint); the next round goes on as in an
/// uninterrupted run.
#[test]
fn a_retried_round_is_done_once() {
    // Reference: two rounds and a third training, each call once.
    let dir_a = tempfile::tempdir().unwrap();
    let server = start(dir_a.path(), None);
    let mut c = client(&server, None);
    open(&mut c, RUN);
    let rounds = two_rounds(&mut c, RUN);
    let (_, stats3) = third_train(&mut c, RUN);
    drop(c);
    server.shutdown();

    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path(), None);
    let mut c = client(&server, None);
    open(&mut c, RUN);
    for round in 0..2u64 {
        let p = policy(10 + round, round + 1);
        let chunks: Vec<Vec<u8>> = (0..2).map(|i| chunk(&p, 10 * round + i).encode().unwrap()).collect();
        let pushed = c.push_samples(RUN, DemoPhase::Pick, &p.blob, &chunks, 100 + round).unwrap();
        let again = c.push_samples(RUN, DemoPhase::Pick, &p.blob, &chunks, 100 + round).unwrap();
        assert_eq!(again.replay_size, pushed.replay_size, "a repeated push adds nothing");
        assert_eq!(bits(&again.rewards), bits(&pushed.rewards));
        let next = policy(20 + round, round + 1);
        let trained = c.train(RUN, DemoPhase::Pick, &next.blob, 200 + round).unwrap();
        let again = c.train(RUN, DemoPhase::Pick, &next.blob, 200 + round).unwrap();
        assert_eq!((trained.version, again.version), (round + 1, round + 1), "a repeated training trains nothing");
        same_stats(&trained.stats, &again.stats);
        same_stats(&trained.stats, &rounds[round as usize]);
    }
    assert_eq!(ckpt_names(&dir.path().join(RUN).join("pick")), ["airl-000001.ckpt", "airl-000002.ckpt"]);
    drop(c);
    server.shutdown();

    // The service restarted after round 2's training; the learner, not having its answer, asks again.
    let server = start(dir.path(), None);
    let mut c = client(&server, None);
    open(&mut c, RUN);
    let again = c.train(RUN, DemoPhase::Pick, &policy(21, 2).blob, 201).unwrap();
    assert_eq!(again.version, 2, "the checkpoint holds round 201: nothing trained");
    assert!(again.stats.is_empty(), "the stats of a training before the restart are not kept");
    let t = c.train(RUN, DemoPhase::Pick, &policy(30, 3).blob, 202).unwrap();
    assert_eq!(t.version, 3);
    same_stats(&t.stats, &stats3);
    drop(c);
    server.shutdown();
}

/// A restarted service resumes a phase exactly: version, replay buffer, optimizer and random
/// numbers; a damaged newest checkpoint falls back to the one before it.
#[test]
fn restart_resumes_exactly_and_survives_a_damaged_checkpoint() {
    // Uninterrupted.
    let dir_a = tempfile::tempdir().unwrap();
    let server = start(dir_a.path(), None);
    let mut c = client(&server, None);
    open(&mut c, RUN);
    let rounds_a = two_rounds(&mut c, RUN);
    let (v3, stats3) = third_train(&mut c, RUN);
    assert_eq!(v3, 3);
    server.shutdown();
    assert_eq!(ckpt_names(&dir_a.path().join(RUN).join("pick")), ["airl-000002.ckpt", "airl-000003.ckpt"], "the newest two are kept");

    // Interrupted after two rounds.
    let dir_b = tempfile::tempdir().unwrap();
    let server = start(dir_b.path(), None);
    let mut c = client(&server, None);
    open(&mut c, RUN);
    let rounds_b = two_rounds(&mut c, RUN);
    for (a, b) in rounds_a.iter().zip(&rounds_b) {
        same_stats(a, b);
    }
    drop(c);
    server.shutdown();

    let server = start(dir_b.path(), None);
    let mut c = client(&server, None);
    assert!(c.train(RUN, DemoPhase::Pick, &policy(30, 3).blob, 0).is_err(), "a phase must be opened after a restart");
    let info = open(&mut c, RUN);
    assert_eq!((info.resumed, info.reward_net_version, info.replay_size), (true, 2, 60), "the replay buffer (capacity 60) of the last training");
    assert_eq!(c.reward_net(RUN, DemoPhase::Pick).unwrap().unwrap().0, 2, "the resumed reward net is published");
    let (v, stats) = third_train(&mut c, RUN);
    assert_eq!(v, 3);
    same_stats(&stats3, &stats);
    drop(c);
    server.shutdown();

    // Damage the newest checkpoint: the service reports it and resumes from the one before.
    let phase_dir = dir_b.path().join(RUN).join("pick");
    let newest = phase_dir.join("airl-000003.ckpt");
    let mut bytes = std::fs::read(&newest).unwrap();
    let mid = bytes.len() - 100;
    bytes[mid] ^= 0x40;
    std::fs::write(&newest, &bytes).unwrap();
    let server = start(dir_b.path(), None);
    let mut c = client(&server, None);
    let info = open(&mut c, RUN);
    assert_eq!((info.resumed, info.reward_net_version), (true, 2));
    let (v, stats) = third_train(&mut c, RUN);
    assert_eq!(v, 3, "version 3 is trained again from version 2");
    same_stats(&stats3, &stats);
    let names: Vec<String> = phase_files(&phase_dir).into_keys().collect();
    assert!(names.iter().any(|n| n.starts_with("airl-000003.ckpt.unusable-")), "the damaged file is kept aside: {names:?}");
    server.shutdown();
}

/// Each bad input gets its own clear error, and the checkpoint on disk stays as it was.
#[test]
fn bad_input_is_refused_and_leaves_the_checkpoint_alone() {
    let dir = tempfile::tempdir().unwrap();
    let token = Some("s3cret");
    let server = start(dir.path(), token);
    let mut c = client(&server, token);
    open(&mut c, RUN);
    let p = policy(3, 1);
    let good: Vec<Vec<u8>> = (0..2).map(|i| chunk(&p, i).encode().unwrap()).collect();
    c.push_samples(RUN, DemoPhase::Pick, &p.blob, &good, 0).unwrap();
    c.train(RUN, DemoPhase::Pick, &p.blob, 0).unwrap();
    let phase_dir = dir.path().join(RUN).join("pick");
    let before = phase_files(&phase_dir);
    assert_eq!(before.keys().collect::<Vec<_>>(), ["airl-000001.ckpt", "demos.safetensors"]);

    // Wrong token, no token.
    for t in [Some("guess"), None] {
        let mut bad = client(&server, t);
        let e = bad.open_phase(RUN, DemoPhase::Pick, layout_hash(), &spec(), GAMMA, SEED, &demos_file(DemoPhase::Pick)).unwrap_err();
        assert_eq!(code_of(&e), tonic::Code::Unauthenticated, "{e:#}");
        assert!(e.to_string().contains("token"), "{e:#}");
    }

    // Wrong protocol version.
    let (rt, mut raw_client) = raw(server.local_addr());
    let with_token = |msg| {
        let mut r = tonic::Request::new(msg);
        r.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
        r
    };
    let msg = pb::OpenPhaseRequest {
        protocol_version: 2,
        run_id: RUN.into(),
        phase: pb::AirlPhase::Pick as i32,
        layout_hash: layout().hash(),
        airl_json: serde_json::to_string(&spec()).unwrap(),
        gamma: GAMMA,
        seed: SEED,
        demos: demos_file(DemoPhase::Pick).into(),
    };
    let s = rt.block_on(raw_client.open_phase(with_token(msg.clone()))).unwrap_err();
    assert_eq!(s.code(), tonic::Code::FailedPrecondition);
    assert!(s.message().contains("protocol version 2") && s.message().contains("speaks 1"), "{}", s.message());
    // An unspecified phase.
    let s = rt.block_on(raw_client.open_phase(with_token(pb::OpenPhaseRequest { protocol_version: 1, phase: 0, ..msg.clone() }))).unwrap_err();
    assert_eq!(s.code(), tonic::Code::InvalidArgument, "{}", s.message());
    // A malformed [airl] section.
    let s = rt.block_on(raw_client.open_phase(with_token(pb::OpenPhaseRequest { protocol_version: 1, run_id: "other".into(), airl_json: r#"{"demo_batch_size": 0}"#.into(), ..msg.clone() }))).unwrap_err();
    assert_eq!(s.code(), tonic::Code::InvalidArgument, "{}", s.message());
    assert!(s.message().contains("demo_batch_size"), "{}", s.message());

    // Wrong layout hash: on the open phase and on a new one; both hashes named.
    let other = LayoutHash(0x0123_4567_89ab_cdef);
    for run in [RUN, "000002-other"] {
        let e = c.open_phase(run, DemoPhase::Pick, other, &spec(), GAMMA, SEED, &demos_file(DemoPhase::Pick)).unwrap_err();
        assert_eq!(code_of(&e), tonic::Code::FailedPrecondition, "{e:#}");
        let m = e.to_string();
        assert!(m.contains(&other.to_string()) && m.contains(&layout().hash()), "{m}");
    }
    // Other AIRL settings than the open phase's.
    let e = c.open_phase(RUN, DemoPhase::Pick, layout_hash(), &runspec::Airl { disc_learning_rate: 1e-2, ..spec() }, GAMMA, SEED, &demos_file(DemoPhase::Pick)).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::FailedPrecondition, "{e:#}");

    // A truncated demonstrations file; demonstrations of the other phase.
    let demos = demos_file(DemoPhase::Pick);
    let e = c.open_phase("000003-trunc", DemoPhase::Pick, layout_hash(), &spec(), GAMMA, SEED, &demos[..demos.len() / 2]).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::InvalidArgument, "{e:#}");
    assert!(e.to_string().contains("truncated"), "{e:#}");
    let e = c.open_phase("000003-trunc", DemoPhase::Pick, layout_hash(), &spec(), GAMMA, SEED, &demos_file(DemoPhase::Place)).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::InvalidArgument, "{e:#}");
    assert!(e.to_string().contains("`place`"), "{e:#}");
    // A run id that is no folder name.
    let e = c.open_phase("../escape", DemoPhase::Pick, layout_hash(), &spec(), GAMMA, SEED, &demos).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::InvalidArgument, "{e:#}");

    // Unknown run, phase not open.
    for (run, phase) in [("000009-nobody", DemoPhase::Pick), (RUN, DemoPhase::Place)] {
        let e = c.train(run, phase, &p.blob, 0).unwrap_err();
        assert_eq!(code_of(&e), tonic::Code::FailedPrecondition, "{e:#}");
        assert!(e.to_string().contains("not open"), "{e:#}");
        assert!(phase_not_open(&e), "{e:#}");
        let e = c.push_samples(run, phase, &p.blob, &good, 0).unwrap_err();
        assert_eq!(code_of(&e), tonic::Code::FailedPrecondition, "{e:#}");
        assert!(phase_not_open(&e), "{e:#}");
        let e = c.reward_net(run, phase).unwrap_err();
        assert_eq!(code_of(&e), tonic::Code::FailedPrecondition, "{e:#}");
        assert!(phase_not_open(&e), "{e:#}");
    }
    // Too few generator samples to train; no reward net yet.
    let run_d = "000004-fresh";
    open(&mut c, run_d);
    let e = c.train(run_d, DemoPhase::Pick, &p.blob, 0).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::FailedPrecondition, "{e:#}");
    assert!(e.to_string().contains("fewer than"), "{e:#}");
    assert!(!phase_not_open(&e), "the same code, another refusal: {e:#}");
    assert!(c.reward_net(run_d, DemoPhase::Pick).unwrap().is_none());

    // A policy blob for another layout.
    let wrong_policy = {
        let v = WeightBlobView::decode(&p.blob, &WeightExpect::new(NetKind::Policy, layout_hash())).unwrap();
        weights::encode(NetKind::Policy, other, 1, v.payload).unwrap()
    };
    let e = c.push_samples(RUN, DemoPhase::Pick, &wrong_policy, &good, 0).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::FailedPrecondition, "{e:#}");
    let e = c.train(RUN, DemoPhase::Pick, &b"not a blob"[..], 0).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::InvalidArgument, "{e:#}");

    // NaN chunks: one with its checksum left alone (refused by the checksum), one resealed
    // (refused by the finite check); the good chunks around them are taken.
    let (_, obs_at, _) = column_offsets(T, OBS as u16, ACT as u16)[0];
    let mut nan = good[0].clone();
    nan[obs_at + 8..obs_at + 12].copy_from_slice(&f32::NAN.to_le_bytes());
    let mut nan_sealed = nan.clone();
    reseal(&mut nan_sealed);
    assert!(RolloutChunk::decode(&nan_sealed, &ChunkExpect::new(layout_hash(), OBS as u16, ACT as u16)).is_err());
    let replay_before = c.open_phase(RUN, DemoPhase::Pick, layout_hash(), &spec(), GAMMA, SEED, &demos).unwrap().replay_size;
    let r = c.push_samples(RUN, DemoPhase::Pick, &p.blob, &[good[0].clone(), nan, nan_sealed, good[1].clone()], 0).unwrap();
    assert_eq!((r.chunks_accepted, r.refused, r.rewards.len()), (2, 2, 2 * T));
    assert!(r.first_error.contains("message 1") && r.first_error.contains("checksum"), "{}", r.first_error);
    assert_eq!(r.replay_size, (replay_before + 2 * T as u64).min(60));
    let st = server.stats();
    assert_eq!(st.chunks_refused, BTreeMap::from([("checksum".to_string(), 1), ("non_finite".to_string(), 1)]));
    // ScoreTransitions refuses a bad chunk too.
    let e = c.score(RUN, DemoPhase::Pick, &good[0][..100]).unwrap_err();
    assert_eq!(code_of(&e), tonic::Code::InvalidArgument, "{e:#}");

    assert_eq!(phase_files(&phase_dir), before, "the checkpoint and demos on disk are untouched");
    assert!(!dir.path().join("000003-trunc").join("pick").join("airl-000001.ckpt").exists());
    drop((raw_client, rt));
    server.shutdown();
}

/// Stock gRPC tooling works: health says SERVING, reflection lists the service.
#[test]
fn serves_health_and_reflection() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path(), None);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.local_addr())).unwrap().connect().await.unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let r = health.check(tonic_health::pb::HealthCheckRequest { service: "pnp.v1.DiscriminatorService".into() }).await.unwrap().into_inner();
        assert_eq!(r.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);

        let mut refl = ServerReflectionClient::new(channel);
        let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
        let mut stream = refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        let resp = stream.message().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else { panic!("{resp:?}") };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for want in ["pnp.v1.DiscriminatorService", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == want), "{want} missing from {names:?}");
        }
    });
    drop(rt);
    server.shutdown();
}
