//! The binary decoders under damaged and hostile input (property tests): a chunk or a weight
//! blob with any byte changed, cut short or lengthened is refused, never accepted; arbitrary
//! bytes, also behind a valid magic, never panic (a header's claimed shape is checked against
//! the limit before anything is allocated).

use pnp_proto::weights::{self, NetKind, WeightBlobView, WeightExpect};
use pnp_proto::{ChunkExpect, ChunkMeta, LayoutHash, RolloutChunk, CHUNK_MAGIC, WEIGHT_MAGIC};
use proptest::prelude::*;

/// The number of cases: `400` in CI, `PNP_PROPTEST_CASES` when set (millions, outside CI).
fn cases(default: u32) -> u32 {
    std::env::var("PNP_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

const L: LayoutHash = LayoutHash(0x0bad_cafe_f00d_0001);
const OBS: u16 = 23;
const ACT: u16 = 5;

fn chunk_bytes(t: usize, seed: u64) -> Vec<u8> {
    let meta = ChunkMeta { layout_hash: L, policy_version: 3, reward_net_version: 1, actor_id: 1, env_index: 0, sequence: seed };
    RolloutChunk::synthetic(meta, t, OBS, ACT, seed).encode().unwrap()
}

fn expect() -> ChunkExpect {
    ChunkExpect { max_bytes: 1 << 20, ..ChunkExpect::new(L, OBS, ACT) }
}

fn blob(len: usize, seed: u8) -> Vec<u8> {
    let payload: Vec<u8> = (0..len).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)).collect();
    weights::encode(NetKind::Policy, L, 9, &payload).unwrap()
}

/// `bytes` with each `(index, xor)` applied at `index % len` (a zero xor counts as 1, so each
/// edit changes its byte; two edits of one byte may still cancel, which the tests skip).
fn damaged(mut bytes: Vec<u8>, edits: &[(usize, u8)]) -> Vec<u8> {
    let n = bytes.len();
    for &(i, x) in edits {
        bytes[i % n] ^= x.max(1);
    }
    bytes
}

proptest! {
    // A fixed seed: the same cases on every run (a failure reproduces as it is).
    #![proptest_config(ProptestConfig { cases: cases(400), failure_persistence: None, rng_seed: prop::test_runner::RngSeed::Fixed(0x5eed_da7a), ..ProptestConfig::default() })]

    #[test]
    fn a_chunk_with_changed_bytes_is_refused(t in 1usize..40, seed in any::<u64>(), edits in prop::collection::vec((any::<usize>(), any::<u8>()), 1..6)) {
        let good = chunk_bytes(t, seed);
        prop_assert!(RolloutChunk::decode(&good, &expect()).is_ok());
        let bad = damaged(good.clone(), &edits);
        prop_assume!(bad != good);
        prop_assert!(RolloutChunk::decode(&bad, &expect()).is_err(), "accepted a chunk with changed bytes: {:?}", edits);
    }

    #[test]
    fn a_chunk_cut_short_or_lengthened_is_refused(t in 1usize..40, seed in any::<u64>(), cut in any::<usize>(), tail in prop::collection::vec(any::<u8>(), 1..64)) {
        let good = chunk_bytes(t, seed);
        prop_assert!(RolloutChunk::decode(&good[..cut % good.len()], &expect()).is_err());
        let mut long = good.clone();
        long.extend_from_slice(&tail);
        prop_assert!(RolloutChunk::decode(&long, &expect()).is_err());
    }

    #[test]
    fn arbitrary_bytes_are_not_a_chunk(mut bytes in prop::collection::vec(any::<u8>(), 0..4096), magic in any::<bool>()) {
        if magic && bytes.len() >= 4 {
            // Past the first check, so that the header's fields are read.
            bytes[..4].copy_from_slice(&CHUNK_MAGIC);
        }
        prop_assert!(RolloutChunk::decode(&bytes, &expect()).is_err());
    }

    #[test]
    fn a_weight_blob_with_changed_bytes_or_length_is_refused(len in 0usize..3000, seed in any::<u8>(), edits in prop::collection::vec((any::<usize>(), any::<u8>()), 1..6), cut in any::<usize>()) {
        let good = blob(len, seed);
        let want = WeightExpect::new(NetKind::Policy, L);
        prop_assert!(WeightBlobView::decode(&good, &want).is_ok());
        let bad = damaged(good.clone(), &edits);
        if bad != good {
            prop_assert!(WeightBlobView::decode(&bad, &want).is_err(), "accepted a blob with changed bytes: {:?}", edits);
        }
        prop_assert!(WeightBlobView::decode(&good[..cut % good.len()], &want).is_err());
        let mut long = good.clone();
        long.push(seed);
        prop_assert!(WeightBlobView::decode(&long, &want).is_err());
    }

    #[test]
    fn arbitrary_bytes_are_not_weights(mut bytes in prop::collection::vec(any::<u8>(), 0..4096), magic in any::<bool>()) {
        if magic && bytes.len() >= 4 {
            bytes[..4].copy_from_slice(&WEIGHT_MAGIC);
        }
        prop_assert!(WeightBlobView::decode(&bytes, &WeightExpect::new(NetKind::Policy, L)).is_err());
    }
}
