//! Generated hostile input for the InternVLA-A1 readers: checkpoint directories (shards,
//! index), PEFT directories and parity inputs. None may panic; each is refused with an
//! error naming its file.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_adapters::AdapterKind;
use robofl_model::internvla::{checkpoint, parity, peft, InternVlaA1};
use robofl_model::ModelConfig;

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
