//! Generated hostile input for the model's readers: model TOML files, and the InternVLA-A1
//! readers' checkpoint directories (shards, index), PEFT directories and parity inputs.
//! None may panic; each is refused with an error naming its file.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_adapters::AdapterKind;
use robofl_model::config::{MAX_BASE_PARAMS, MAX_SAMPLE_TOKENS};
use robofl_model::internvla::{checkpoint, parity, peft, InternVlaA1};
use robofl_model::ModelConfig;

const PRESETS: [&str; 2] = [
    include_str!("../../../configs/models/tiny.toml"),
    include_str!("../../../configs/models/internvla-a1-3b.toml"),
];

/// A size no model needs, one at a bound, or any at all.
fn size() -> impl Strategy<Value = u64> {
    prop_oneof![
        Just(0u64),
        Just(1 << 20),
        Just((1 << 20) + 1),
        Just(1 << 62),
        Just(u64::MAX),
        any::<u64>(),
        0u64..4096
    ]
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

fn config() -> ModelConfig {
    ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap()
}

/// The fixture's bytes with `cut` bytes kept and `flips` bytes overwritten.
fn mangled(file: &Path, cut: usize, flips: &[(usize, u8)]) -> Vec<u8> {
    let mut bytes = std::fs::read(file).unwrap();
    for &(at, value) in flips {
        let n = bytes.len();
        bytes[at % n] = value;
    }
    bytes.truncate(cut.min(bytes.len()));
    bytes
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(19), failure_persistence: None, ..ProptestConfig::with_cases(512) })]

    /// Every integer of a preset replaced by another: refused by file and field, or
    /// accepted with what it would allocate per sample and in all bounded.
    #[test]
    fn model_files_with_any_sizes_are_refused_by_field_or_bounded(
        preset in 0usize..2,
        edits in proptest::collection::vec((any::<prop::sample::Index>(), size()), 1..3),
    ) {
        let mut lines: Vec<String> = PRESETS[preset].lines().map(str::to_string).collect();
        let sizes: Vec<usize> = (0..lines.len())
            .filter(|&i| lines[i].split_once(" = ").is_some_and(|(_, v)| v.parse::<u64>().is_ok()))
            .collect();
        for (at, value) in edits {
            let i = sizes[at.index(sizes.len())];
            let key = lines[i].split(" = ").next().unwrap_or_default().to_string();
            lines[i] = format!("{key} = {value}");
        }
        match ModelConfig::parse(&lines.join("\n"), "fuzz.toml") {
            Err(e) => prop_assert!(e.to_string().starts_with("fuzz.toml: "), "{}", e),
            Ok(c) => {
                prop_assert!(c.und_tokens() + c.gen_tokens() + 1 + c.chunk_size <= MAX_SAMPLE_TOKENS);
                prop_assert!(c.base_params() <= MAX_BASE_PARAMS);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(14), failure_persistence: None, ..ProptestConfig::with_cases(48) })]

    #[test]
    fn mangled_checkpoints_are_refused_by_file(cut in 0usize..4096, flips in proptest::collection::vec((0usize..4096, any::<u8>()), 0..6)) {
        let dir = tempfile::tempdir().unwrap();
        let bytes = mangled(&fixture().join("checkpoint/model.safetensors"), cut, &flips);
        std::fs::write(dir.path().join(checkpoint::SINGLE_FILE), bytes).unwrap();
        let model = InternVlaA1::new(&config(), &AdapterKind::None, 0, &robofl_model::default_device()).unwrap();
        let err = checkpoint::load(model, dir.path()).map(|_| ()).unwrap_err();
        prop_assert!(err.to_string().contains("model.safetensors") || err.to_string().contains(&dir.path().display().to_string()));
    }

    #[test]
    fn arbitrary_indexes_are_refused_or_name_their_shards(text in "\\PC{0,120}", shard in "[a-z./]{0,16}") {
        let dir = tempfile::tempdir().unwrap();
        let index = format!("{{\"weight_map\": {{\"model.state_proj.weight\": {shard:?}}}}}{text}");
        std::fs::write(dir.path().join(checkpoint::INDEX_FILE), index).unwrap();
        prop_assert!(checkpoint::check(&config(), dir.path()).is_err());
    }

    #[test]
    fn arbitrary_peft_configs_never_panic(text in "\\PC{0,200}", r in -3i64..40, alpha in "[0-9.e-]{0,6}") {
        let dir = tempfile::tempdir().unwrap();
        std::fs::copy(fixture().join("peft_adapter").join(peft::WEIGHTS_FILE), dir.path().join(peft::WEIGHTS_FILE)).unwrap();
        for body in [text.clone(), format!("{{\"peft_type\": \"LORA\", \"r\": {r}, \"lora_alpha\": \"{alpha}\"}}"),
                     format!("{{\"peft_type\": \"LORA\", \"r\": {r}, \"lora_alpha\": 8}}")] {
            std::fs::write(dir.path().join(peft::CONFIG_FILE), body).unwrap();
            if let Err(e) = peft::read(dir.path(), &config()) {
                prop_assert!(e.to_string().contains("adapter_"), "{}", e);
            }
        }
    }

    #[test]
    fn mangled_parity_inputs_are_refused_by_file(cut in 0usize..2048, flips in proptest::collection::vec((0usize..2048, any::<u8>()), 0..6)) {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("inputs.safetensors");
        std::fs::write(&file, mangled(&fixture().join("inputs.safetensors"), cut, &flips)).unwrap();
        let err = parity::read_inputs(&file, &robofl_model::default_device()).map(|_| ()).unwrap_err();
        prop_assert!(err.to_string().contains("inputs.safetensors"), "{}", err);
    }
}
