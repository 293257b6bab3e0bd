//! Generated hostile task-silo manifests: refused with a message, never a panic.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_data::Manifest;

const BUILTIN: &str = include_str!("../../../configs/manifests/builtin.toml");

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(256), failure_persistence: None, ..ProptestConfig::with_cases(256) })]

    #[test]
    fn arbitrary_text_is_refused_or_parsed(text in "\\PC{0,200}") {
        let _ = Manifest::parse(&text, "fuzz.toml");
    }

    #[test]
    fn damaged_manifests_never_panic(
        drop_line in any::<prop::sample::Index>(),
        edit_line in any::<prop::sample::Index>(),
        replacement in "[a-z0-9_\\[\\]\" =,.-]{0,24}",
    ) {
        let mut lines: Vec<String> = BUILTIN.lines().map(str::to_string).collect();
        let i = edit_line.index(lines.len());
        lines[i] = replacement;
        let j = drop_line.index(lines.len());
        lines.remove(j);
        if let Err(e) = Manifest::parse(&lines.join("\n"), "fuzz.toml") {
            prop_assert!(e.to_string().contains("fuzz.toml"), "{}", e);
        }
    }
}
