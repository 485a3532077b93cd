//! Run specs under hostile input (property tests): any text, a real spec with bytes changed or
//! cut, and any `--set KEY=VALUE`, is either a spec that passes validation or a clear error;
//! nothing panics.

use pnp_common::runspec::RunSpec;
use proptest::prelude::*;

/// The number of cases: `300` in CI, `PNP_PROPTEST_CASES` when set (millions, outside CI).
fn cases(default: u32) -> u32 {
    std::env::var("PNP_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn default_toml() -> String {
    RunSpec::load("default").unwrap().to_toml()
}

/// Parsed and, when it parses, validated: the two steps a spec from a user goes through.
fn check(text: &str) {
    if let Ok(spec) = RunSpec::from_toml_str(text, "(property test)") {
        let _ = spec.validate();
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(300), failure_persistence: None, rng_seed: prop::test_runner::RngSeed::Fixed(0x5bec), ..ProptestConfig::default() })]

    #[test]
    fn any_text_is_a_spec_or_an_error(text in ".{0,400}") {
        check(&text);
    }

    #[test]
    fn a_spec_with_changed_or_missing_bytes_is_a_spec_or_an_error(edits in prop::collection::vec((any::<usize>(), any::<u8>()), 1..8), cut in any::<usize>()) {
        let good = default_toml().into_bytes();
        let mut bad = good.clone();
        for (i, x) in &edits {
            let n = bad.len();
            bad[i % n] ^= x.max(&1);
        }
        check(&String::from_utf8_lossy(&bad));
        check(&String::from_utf8_lossy(&good[..cut % good.len()]));
    }

    #[test]
    fn any_override_is_applied_or_refused_with_its_key(key in "[a-z_.]{0,30}", value in ".{0,30}") {
        let set = format!("{key}={value}");
        match RunSpec::load("small").unwrap().with_overrides(std::slice::from_ref(&set), "small") {
            Ok(spec) => { let _ = spec.validate(); }
            Err(e) => prop_assert!(e.to_string().contains("--set"), "the error names the overrides: {}", e),
        }
    }
}
