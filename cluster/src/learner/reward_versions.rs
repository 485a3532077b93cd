//! Which reward net each transition belongs to, so that a stale label is seen and counted.
//!
//! A policy version's round has one reward net: the one in force after the discriminator
//! trained right after that policy was published (AIRL's alternation, `phases/airl.rs`). The learner
//! is the one that knows this pairing, so it stamps it into each chunk it accepts
//! (`ChunkMeta::reward_net_version`, sent on to the discriminator with the chunk). The labelling
//! answer names the net that labelled the chunk; a chunk labelled by a newer net than its own
//! round's was collected by a policy that lags behind the reward (asynchronous collection, or a
//! round answered from before a restart): its label is *stale*. A synchronous run labels every
//! transition with its own round's net, so it counts none; stage 2's frozen nets are version 0
//! throughout.

use std::collections::BTreeMap;

use pnp_proto::RolloutChunk;

/// The reward net of each recent policy version's round.
#[derive(Debug, Default)]
pub struct RewardNetLedger {
    by_policy: BTreeMap<u64, u64>,
}

impl RewardNetLedger {
    /// Policy `policy_version`'s round has reward net `reward_net_version` (the later of two
    /// records wins: the net trained after the publication).
    pub fn record(&mut self, policy_version: u64, reward_net_version: u64) {
        self.by_policy.insert(policy_version, reward_net_version);
    }

    /// Forgets the policy versions below `oldest`, which no accepted chunk can carry any more.
    pub fn forget_before(&mut self, oldest: u64) {
        self.by_policy = self.by_policy.split_off(&oldest);
    }

    /// Stamps each chunk with its round's reward net; a policy version not recorded keeps what
    /// the chunk says.
    pub fn stamp(&self, chunks: &mut [RolloutChunk]) {
        for c in chunks {
            if let Some(&r) = self.by_policy.get(&c.meta.policy_version) {
                c.meta.reward_net_version = r;
            }
        }
    }
}

/// How far behind the labelling net a round's transitions were.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Staleness {
    /// Transitions labelled by a newer reward net than their round's.
    pub stale_transitions: u64,
    /// Mean over transitions of (labelling version - the round's version).
    pub mean_lag: f64,
}

/// The staleness of `chunks` (stamped by [`RewardNetLedger::stamp`]) labelled by `labelled_by`.
pub fn staleness(chunks: &[RolloutChunk], labelled_by: u64) -> Staleness {
    let (mut stale, mut lag_sum, mut n) = (0u64, 0u64, 0u64);
    for c in chunks {
        let steps = c.rewards.len() as u64;
        let lag = labelled_by.saturating_sub(c.meta.reward_net_version);
        if lag > 0 {
            stale += steps;
        }
        lag_sum += lag * steps;
        n += steps;
    }
    Staleness { stale_transitions: stale, mean_lag: if n == 0 { 0.0 } else { lag_sum as f64 / n as f64 } }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pnp_proto::{ChunkMeta, LayoutHash};

    fn chunk(policy_version: u64, steps: usize) -> RolloutChunk {
        let meta = ChunkMeta { layout_hash: LayoutHash(1), policy_version, reward_net_version: 0, actor_id: 0, env_index: 0, sequence: 0 };
        RolloutChunk::synthetic(meta, steps, 3, 2, policy_version)
    }

    #[test]
    fn a_synchronous_round_is_labelled_by_its_own_net() {
        // Publish v1 (net 0); the discriminator trains to net 1; the round's chunks are
        // labelled by net 1.
        let mut ledger = RewardNetLedger::default();
        ledger.record(1, 0);
        ledger.record(1, 1);
        let mut chunks = vec![chunk(1, 8), chunk(1, 8)];
        ledger.stamp(&mut chunks);
        assert!(chunks.iter().all(|c| c.meta.reward_net_version == 1));
        assert_eq!(staleness(&chunks, 1), Staleness { stale_transitions: 0, mean_lag: 0.0 });
    }

    #[test]
    fn chunks_of_a_lagging_policy_are_counted_stale() {
        let mut ledger = RewardNetLedger::default();
        ledger.record(1, 1);
        ledger.record(2, 2);
        // One chunk of v1 (net 1) and one of v2 (net 2), labelled by net 2.
        let mut chunks = vec![chunk(1, 6), chunk(2, 2)];
        ledger.stamp(&mut chunks);
        let s = staleness(&chunks, 2);
        assert_eq!(s.stale_transitions, 6);
        assert!((s.mean_lag - 6.0 / 8.0).abs() < 1e-12);
    }

    #[test]
    fn forgotten_versions_keep_the_chunks_own_stamp() {
        let mut ledger = RewardNetLedger::default();
        ledger.record(1, 4);
        ledger.record(5, 7);
        ledger.forget_before(5);
        let mut chunks = vec![chunk(1, 2), chunk(5, 2)];
        ledger.stamp(&mut chunks);
        assert_eq!(chunks[0].meta.reward_net_version, 0);
        assert_eq!(chunks[1].meta.reward_net_version, 7);
    }
}
