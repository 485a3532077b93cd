//! Net files under damage (property tests): a policy file with a tensor byte changed is refused
//! by its SHA-256; cut short or lengthened it is refused; with any bytes changed anywhere, the
//! loader never panics, and what it still loads has the original weights.

use pnp_common::nets::{checkpoint, load_actor_critic_bytes, ActorCriticArch, GaussianPolicy, InitRng, ValueNet, NET_ACTOR_CRITIC};
use pnp_common::ObsLayout;
use proptest::prelude::*;
use std::path::Path;

/// The number of cases: 200 in CI, `PNP_PROPTEST_CASES` when set (millions, outside CI).
fn cases(default: u32) -> u32 {
    std::env::var("PNP_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn layout() -> ObsLayout {
    ObsLayout::new("tiny", &["a", "b", "c"])
}

/// A small actor-critic file, and where its tensor bytes start.
fn policy_file() -> (Vec<u8>, usize) {
    let arch = ActorCriticArch { pi_hidden: vec![8], vf_hidden: vec![8], ..ActorCriticArch::thesis(3, 2) };
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let mut rng = InitRng::seed_from_u64(3);
    let _pi = GaussianPolicy::new(&(vs.root() / "pi"), &arch, &mut rng);
    let _vf = ValueNet::new(&(vs.root() / "vf"), &arch, &mut rng);
    let bytes = checkpoint::encode_net(NET_ACTOR_CRITIC, &arch, &layout(), &vs);
    let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (bytes, 8 + header)
}

fn weights(bytes: &[u8]) -> Option<Vec<f32>> {
    let net = load_actor_critic_bytes(Path::new("(test)"), bytes, &layout(), tch::Device::Cpu).ok()?;
    // By name: the var store's map has no fixed order.
    let vars: std::collections::BTreeMap<String, tch::Tensor> = net.vs.variables().into_iter().collect();
    Some(vars.values().flat_map(|t| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()).collect())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(200), failure_persistence: None, rng_seed: prop::test_runner::RngSeed::Fixed(0x0e7f), ..ProptestConfig::default() })]

    #[test]
    fn a_changed_tensor_byte_is_refused(at in any::<usize>(), x in 1u8..=255) {
        let (good, data) = policy_file();
        let mut bad = good.clone();
        let i = data + at % (good.len() - data);
        bad[i] ^= x;
        prop_assert!(checkpoint::decode_net(Path::new("(test)"), &bad, NET_ACTOR_CRITIC).is_err(), "tensor byte {} ^ {:#x} went undetected", i, x);
    }

    #[test]
    fn a_cut_or_lengthened_file_is_refused(cut in any::<usize>(), tail in prop::collection::vec(any::<u8>(), 1..32)) {
        let (good, _) = policy_file();
        prop_assert!(weights(&good[..cut % good.len()]).is_none());
        let mut long = good.clone();
        long.extend_from_slice(&tail);
        prop_assert!(weights(&long).is_none());
    }

    #[test]
    fn changed_bytes_anywhere_never_load_other_weights(edits in prop::collection::vec((any::<usize>(), 1u8..=255), 1..4)) {
        let (good, _) = policy_file();
        let want = weights(&good).unwrap();
        let mut bad = good.clone();
        let n = bad.len();
        for (i, x) in &edits {
            bad[i % n] ^= x;
        }
        // A change in the header may leave a loadable file (a digit of an unused initial
        // value, say); its weights must still be the file's own.
        if let Some(got) = weights(&bad) {
            prop_assert_eq!(got, want);
        }
    }
}
