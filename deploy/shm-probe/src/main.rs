//! iceoryx2 between containers: a learner or an actor over `pnp_transport::shm::ShmTransport`,
//! to be run in separate containers that share (or do not share) /dev/shm and /tmp/iceoryx2.
//!
//!   pnp-shm-probe learner NS N        receive N chunks (in order per actor), publish weights
//!   pnp-shm-probe learner-wait4 NS N  receive from anyone until actor 4 has sent N chunks
//!   pnp-shm-probe actor NS N ID       send N chunks of 2048 steps, flush, wait for the weights
//!
//! Exit 0 on success; a panic (exit 101) names what failed.

use std::collections::HashMap;
use std::time::Duration;

use pnp_proto::{ChunkMeta, LayoutHash, NetKind, RolloutChunk};
use pnp_transport::shm::ShmTransport;
use pnp_transport::{ActorEnd, LearnerEnd, StreamSpec, Transport};

const LAYOUT: LayoutHash = LayoutHash(0x5eed_0000_0000_0b5e);
const T: Duration = Duration::from_secs(30);

fn meta(seq: u64, actor_id: u32) -> ChunkMeta {
    ChunkMeta { layout_hash: LAYOUT, policy_version: 3, reward_net_version: 1, actor_id, env_index: 0, sequence: seq }
}

fn chunk(seq: u64, actor_id: u32) -> RolloutChunk {
    RolloutChunk::synthetic(meta(seq, actor_id), 2048, 11, 5, seq)
}

fn weights() -> Vec<u8> {
    pnp_proto::weights::encode(NetKind::Policy, LAYOUT, 1, &vec![1u8; 560_000]).unwrap()
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 4 {
        eprintln!("usage: pnp-shm-probe learner|learner-wait4 NS N | actor NS N ID");
        std::process::exit(2);
    }
    let (role, ns, n) = (a[1].as_str(), a[2].clone(), a[3].parse::<u64>().unwrap());
    let mut t = ShmTransport::new(ns, StreamSpec::new(LAYOUT, 11, 5));
    match role {
        "learner" => {
            let mut l = t.bind_learner().unwrap();
            println!("learner bound");
            let mut next = HashMap::<u32, u64>::new();
            for _ in 0..n {
                let c = l.recv_chunk(T).unwrap().expect("a chunk within 30 s");
                let i = next.entry(c.meta.actor_id).or_insert(0);
                assert_eq!(c, chunk(*i, c.meta.actor_id), "chunk {} of actor {} differs", *i, c.meta.actor_id);
                *i += 1;
            }
            println!("learner: {n} chunks intact and in order, per actor {next:?}; publishing weights");
            l.publish_weights(&weights()).unwrap();
            std::thread::sleep(Duration::from_secs(3));
        }
        "learner-wait4" => {
            let mut l = t.bind_learner().unwrap();
            println!("learner bound");
            let (mut from4, mut others) = (0u64, 0u64);
            while from4 < n {
                match l.recv_chunk(Duration::from_secs(120)).unwrap() {
                    Some(c) if c.meta.actor_id == 4 => from4 += 1,
                    Some(_) => others += 1,
                    None => panic!("nothing for 120 s"),
                }
            }
            println!("learner: {others} chunks from others, {from4} from actor 4; publishing weights");
            l.publish_weights(&weights()).unwrap();
            std::thread::sleep(Duration::from_secs(3));
        }
        "actor" => {
            let id: u32 = a[4].parse().unwrap();
            let mut act = t.connect_actor(id).unwrap();
            for i in 0..n {
                act.publish_chunk(&chunk(i, id)).unwrap();
            }
            assert!(act.flush(T).unwrap(), "flush");
            let w = act.wait_weights(0, T).unwrap().expect("weights within 30 s");
            println!("actor {id}: sent {n} chunks, got weights v{}", w.version);
        }
        other => panic!("unknown role {other}"),
    }
}
