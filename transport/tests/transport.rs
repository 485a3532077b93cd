//! The same scenarios over iceoryx2 shared memory and over gRPC on 127.0.0.1:0, with real
//! threads, and with a real second process (this test binary re-run as the actor).

use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use pnp_proto::chunk::{column_offsets, reseal};
use pnp_proto::{ChunkMeta, LayoutHash, NetKind, RolloutChunk};
use pnp_transport::grpc::GrpcTransport;
use pnp_transport::shm::ShmTransport;
use pnp_transport::{ActorEnd, LearnerEnd, StreamSpec, Transport, TransportError};

const LAYOUT: LayoutHash = LayoutHash(0x5eed_0000_0000_0b5e);
const T: Duration = Duration::from_secs(20);

fn spec() -> StreamSpec {
    StreamSpec::new(LAYOUT, 11, 5)
}

fn unique_ns(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    format!("test-{tag}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

fn shm(tag: &str) -> ShmTransport {
    ShmTransport::new(unique_ns(tag), spec())
}

fn grpc() -> GrpcTransport {
    GrpcTransport::new("127.0.0.1:0".parse().unwrap(), spec())
}

fn meta(seq: u64) -> ChunkMeta {
    ChunkMeta { layout_hash: LAYOUT, policy_version: 3, reward_net_version: 1, actor_id: 7, env_index: 0, sequence: seq }
}

/// Chunks of several sizes (1 step to 2048) survive byte for byte; returns the bytes received.
fn round_trip<X: Transport>(mut t: X) -> Vec<Vec<u8>> {
    let mut learner = t.bind_learner().unwrap();
    let mut actor = t.connect_actor(7).unwrap();
    let sizes = [1usize, 2, 17, 256, 2048, 5];
    let sent: Vec<RolloutChunk> = sizes.iter().enumerate().map(|(i, &n)| RolloutChunk::synthetic(meta(i as u64), n, 11, 5, i as u64 + 10)).collect();
    let sender = std::thread::spawn(move || {
        for c in &sent {
            actor.publish_chunk(c).unwrap();
        }
        assert!(actor.flush(T).unwrap());
        sent
    });
    let mut got = Vec::new();
    for _ in 0..sizes.len() {
        got.push(learner.recv_chunk(T).unwrap().expect("chunk arrives"));
    }
    let sent = sender.join().unwrap();
    let mut bytes = Vec::new();
    for (s, g) in sent.iter().zip(&got) {
        assert_eq!(s, g, "chunk {} differs", s.meta.sequence);
        let (a, b) = (s.encode().unwrap(), g.encode().unwrap());
        assert_eq!(a, b);
        bytes.push(b);
    }
    assert_eq!(learner.stats().chunks, sizes.len() as u64);
    assert!(learner.recv_chunk(Duration::from_millis(20)).unwrap().is_none());
    bytes
}

#[test]
fn chunks_round_trip_byte_identical_over_both_transports() {
    let over_shm = round_trip(shm("rt"));
    let over_grpc = round_trip(grpc());
    assert_eq!(over_shm, over_grpc, "the two transports carry the same bytes");
}

/// Each bad input is refused with its own error kind, and a good chunk after it still arrives.
fn bad_inputs<X: Transport>(mut t: X) {
    let mut learner = t.bind_learner().unwrap();
    let mut actor = t.connect_actor(1).unwrap();
    let good = RolloutChunk::synthetic(meta(0), 16, 11, 5, 1).encode().unwrap();
    let rewards_at = column_offsets(16, 11, 5).into_iter().find(|c| c.0 == "rewards").unwrap().1;
    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    let mut b = good.clone();
    b[0..4].copy_from_slice(b"JUNK");
    cases.push(("bad_magic", b));
    let mut b = good.clone();
    b[4..6].copy_from_slice(&9u16.to_le_bytes());
    cases.push(("protocol_version", b));
    let other_layout = RolloutChunk::synthetic(ChunkMeta { layout_hash: LayoutHash(1), ..meta(0) }, 16, 11, 5, 1).encode().unwrap();
    cases.push(("layout_hash", other_layout));
    for v in [f32::NAN, f32::INFINITY] {
        let mut b = good.clone();
        b[rewards_at..rewards_at + 4].copy_from_slice(&v.to_le_bytes());
        reseal(&mut b);
        cases.push(("non_finite", b));
    }
    cases.push(("truncated", good[..good.len() - 16].to_vec()));
    cases.push(("truncated", good[..20].to_vec()));
    let big = RolloutChunk::synthetic(meta(0), 4096, 11, 5, 1).encode().unwrap(); // 504 KiB > the 256 KiB limit below
    cases.push(("oversized", big));
    let mut b = good.clone();
    b[200] ^= 0xff;
    cases.push(("checksum", b));

    let n = cases.len();
    let kinds: Vec<&str> = cases.iter().map(|c| c.0).collect();
    let sender = std::thread::spawn(move || {
        for (_, bytes) in &cases {
            actor.publish_raw(bytes).unwrap();
            actor.publish_raw(&good).unwrap();
        }
        assert!(actor.flush(T).unwrap());
        actor
    });
    for kind in &kinds {
        match learner.recv_chunk(T) {
            Err(TransportError::Rejected(e)) => assert_eq!(e.kind(), *kind, "{e}"),
            other => panic!("expected {kind} refusal, got {other:?}"),
        }
        assert!(learner.recv_chunk(T).unwrap().is_some(), "a good chunk after a {kind} one arrives");
    }
    let actor = sender.join().unwrap();
    let s = learner.stats();
    assert_eq!((s.chunks, s.chunks_refused), (n as u64, n as u64));
    assert_eq!(s.refused_by_kind["non_finite"], 2);
    assert_eq!(s.refused_by_kind["truncated"], 2);
    if t.name() == "grpc" {
        // Refusals come back to the actor in the acks.
        assert_eq!(actor.stats().chunks_refused, n as u64);
    }
}

fn small_limit(mut s: StreamSpec) -> StreamSpec {
    s.max_chunk_bytes = 256 << 10;
    s
}

#[test]
fn bad_inputs_are_refused_with_their_error_over_shm() {
    let mut t = shm("bad");
    t.spec = small_limit(t.spec);
    bad_inputs(t);
}

#[test]
fn bad_inputs_are_refused_with_their_error_over_grpc() {
    let mut t = grpc();
    t.spec = small_limit(t.spec);
    bad_inputs(t);
}

/// A slow learner: everything arrives, in order, and the sender was held back.
fn backpressure<X: Transport>(mut t: X, chunks: u64) -> Duration {
    let mut learner = t.bind_learner().unwrap();
    let mut actor = t.connect_actor(2).unwrap();
    let sender = std::thread::spawn(move || {
        let start = Instant::now();
        let mut c = RolloutChunk::synthetic(meta(0), 2048, 11, 5, 3);
        for i in 0..chunks {
            c.meta.sequence = i;
            actor.publish_chunk(&c).unwrap();
        }
        assert!(actor.flush(T).unwrap());
        start.elapsed()
    });
    for i in 0..chunks {
        std::thread::sleep(Duration::from_millis(8));
        let c = learner.recv_chunk(T).unwrap().expect("no chunk lost");
        assert_eq!(c.meta.sequence, i, "chunks in order, none missing");
    }
    assert!(learner.recv_chunk(Duration::from_millis(50)).unwrap().is_none());
    sender.join().unwrap()
}

#[test]
fn slow_consumer_loses_nothing_over_shm() {
    let mut t = shm("bp");
    t.limits.queue_chunks = 2;
    let sent_in = backpressure(t, 40);
    // With a queue of 2 the sender cannot run ahead: it waited for the learner's 8 ms per chunk.
    assert!(sent_in >= Duration::from_millis(8 * 30), "sender not held back: {sent_in:?}");
}

#[test]
fn slow_consumer_loses_nothing_over_grpc() {
    let mut t = grpc();
    t.options.queue_chunks = 2;
    // 80 chunks of 252 KiB: more than the 8 MiB HTTP/2 windows and queues hold.
    let sent_in = backpressure(t, 80);
    assert!(sent_in >= Duration::from_millis(8 * 30), "sender not held back: {sent_in:?}");
}

fn blob(v: u64, layout: LayoutHash) -> Vec<u8> {
    pnp_proto::weights::encode(NetKind::Policy, layout, v, &vec![v as u8; 560_000]).unwrap()
}

/// Newest weights win, late joiners get them, bad blobs are refused at the publisher.
fn weights<X: Transport>(mut t: X) {
    let mut learner = t.bind_learner().unwrap();
    let mut early = t.connect_actor(0).unwrap();
    assert!(early.wait_weights(0, Duration::from_millis(50)).unwrap().is_none());
    let blobs: Vec<Vec<u8>> = (1..=3).map(|v| blob(v, LAYOUT)).collect();
    for b in &blobs {
        learner.publish_weights(b).unwrap();
    }
    let w = early.wait_weights(2, T).unwrap().expect("v3 arrives");
    assert_eq!(w.version, 3);
    assert!(w.blob.as_ref() == &blobs[2][..], "the blob arrives byte for byte");
    assert!(w.payload().iter().all(|&b| b == 3));
    let mut late = t.connect_actor(1).unwrap();
    // The late joiner waits on its own thread while the learner goes on with its loop.
    let waiter = std::thread::spawn(move || late.wait_weights(0, T).unwrap().map(|w| w.version));
    while !waiter.is_finished() {
        assert!(learner.recv_chunk(Duration::from_millis(10)).unwrap().is_none());
    }
    assert_eq!(waiter.join().unwrap(), Some(3), "a late joiner gets the newest weights");
    match learner.publish_weights(&blob(4, LayoutHash(2))) {
        Err(TransportError::BadWeights(e)) => assert_eq!(e.kind(), "layout_hash"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn weights_newest_wins_over_shm() {
    weights(shm("w"));
}

#[test]
fn weights_newest_wins_over_grpc() {
    weights(grpc());
}

// ---- a real second process ----

const CHILD_ENV: &str = "PNP_TRANSPORT_TEST_CHILD";

/// Runs only as the child: `PNP_TRANSPORT_TEST_CHILD=shm:<ns>` or `grpc:<addr>`.
#[test]
fn child_actor_process() {
    let Ok(role) = std::env::var(CHILD_ENV) else { return };
    let (kind, target) = role.split_once(':').unwrap();
    if kind == "shm-forever" {
        // Sends until killed.
        let mut a = ShmTransport::new(target, spec()).connect_actor(9).unwrap();
        for i in 0.. {
            a.publish_chunk(&RolloutChunk::synthetic(meta(i), 256, 11, 5, i)).unwrap();
        }
    }
    let mut actor: Box<dyn ActorEnd> = match kind {
        "shm" => Box::new(ShmTransport::new(target, spec()).connect_actor(5).unwrap()),
        _ => Box::new(GrpcTransport::new(target.parse().unwrap(), spec()).connect_actor(5).unwrap()),
    };
    for i in 0..30 {
        actor.publish_chunk(&RolloutChunk::synthetic(meta(i), 2048, 11, 5, i)).unwrap();
    }
    assert!(actor.flush(T).unwrap());
    let w = actor.wait_weights(0, T).unwrap().expect("weights reach the child");
    assert_eq!(w.version, 1);
}

fn with_child_process<X: Transport>(mut t: X, child_role: impl FnOnce(&X) -> String) {
    let mut learner = t.bind_learner().unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child_actor_process", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, child_role(&t))
        .spawn()
        .unwrap();
    for i in 0..30 {
        let c = learner.recv_chunk(T).unwrap().expect("chunk from the child");
        assert_eq!(c, RolloutChunk::synthetic(meta(i), 2048, 11, 5, i));
    }
    learner.publish_weights(&blob(1, LAYOUT)).unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "child failed: {status}");
}

#[test]
fn a_separate_actor_process_over_shm() {
    let t = shm("proc");
    with_child_process(t, |t| format!("shm:{}", t.namespace));
}

#[test]
fn a_separate_actor_process_over_grpc() {
    with_child_process(grpc(), |t| format!("grpc:{}", t.addr));
}

/// Stock gRPC tooling works: the health service says SERVING, reflection lists pnp.v1.
#[test]
fn grpc_serves_health_and_reflection() {
    use tokio_stream::StreamExt;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    let mut t = grpc();
    let _learner = t.bind_learner().unwrap();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", t.addr)).unwrap().connect().await.unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let r = health.check(tonic_health::pb::HealthCheckRequest { service: "pnp.v1.ActorService".into() }).await.unwrap().into_inner();
        assert_eq!(r.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);

        let mut refl = ServerReflectionClient::new(channel);
        let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
        let mut stream = refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        let resp = stream.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else { panic!("{resp:?}") };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for want in ["pnp.v1.ActorService", "pnp.v1.ControlService", "pnp.v1.DiscriminatorService", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == want), "{want} missing from {names:?}");
        }
    });
}

/// A wrong token is refused with UNAUTHENTICATED; the right one gets through.
#[test]
fn grpc_requires_the_token_when_configured() {
    let mut t = grpc();
    t.options.token = Some("s3cret".into());
    let _learner = t.bind_learner().unwrap();
    let mut wrong = t.clone();
    wrong.options.token = Some("guess".into());
    match wrong.connect_actor(0) {
        Err(TransportError::Failed { message, .. }) => assert!(message.contains("token"), "{message}"),
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a wrong token was let in"),
    }
    assert!(t.connect_actor(0).is_ok());
}

/// More actors than iceoryx2's default of 2 publishers per service, all at once, nothing lost.
fn many_actors<X: Transport>(mut t: X) {
    let mut learner = t.bind_learner().unwrap();
    let actors: Vec<_> = (0..4u32).map(|id| t.connect_actor(id).unwrap()).collect();
    let threads: Vec<_> = actors
        .into_iter()
        .enumerate()
        .map(|(id, mut a)| {
            std::thread::spawn(move || {
                for seq in 0..10 {
                    let m = ChunkMeta { actor_id: id as u32, sequence: seq, ..meta(0) };
                    a.publish_chunk(&RolloutChunk::synthetic(m, 256, 11, 5, seq)).unwrap();
                }
                assert!(a.flush(T).unwrap());
                a
            })
        })
        .collect();
    let mut next = [0u64; 4];
    for _ in 0..40 {
        let c = learner.recv_chunk(T).unwrap().expect("chunk arrives");
        let id = c.meta.actor_id as usize;
        assert_eq!(c.meta.sequence, next[id], "per-actor order kept");
        next[id] += 1;
    }
    assert_eq!(next, [10; 4]);
    for th in threads {
        th.join().unwrap();
    }
}

#[test]
fn four_actors_at_once_over_shm() {
    many_actors(shm("many"));
}

#[test]
fn four_actors_at_once_over_grpc() {
    many_actors(grpc());
}

/// An actor killed with SIGKILL mid-stream leaves shared-memory state behind; a restarted
/// learner and actor in the same namespace work, and the learner goes on meanwhile.
#[test]
fn shm_survives_an_actor_killed_mid_stream() {
    let mut t = shm("kill");
    let mut learner = t.bind_learner().unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child_actor_process", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, format!("shm-forever:{}", t.namespace))
        .spawn()
        .unwrap();
    for _ in 0..5 {
        assert!(learner.recv_chunk(T).unwrap().is_some());
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // Drain what the dead actor left queued; then the learner simply sees no more chunks.
    while learner.recv_chunk(Duration::from_millis(100)).unwrap().is_some() {}
    // A new actor joins the running learner.
    let mut a = t.connect_actor(10).unwrap();
    a.publish_chunk(&RolloutChunk::synthetic(meta(100), 16, 11, 5, 0)).unwrap();
    assert_eq!(learner.recv_chunk(T).unwrap().expect("new actor's chunk").meta.sequence, 100);
    drop(a);
    drop(learner);
    // A restarted learner and actor in the same namespace.
    let mut learner = t.bind_learner().unwrap();
    let mut a = t.connect_actor(11).unwrap();
    a.publish_chunk(&RolloutChunk::synthetic(meta(200), 16, 11, 5, 0)).unwrap();
    assert_eq!(learner.recv_chunk(T).unwrap().expect("after restart").meta.sequence, 200);
}
