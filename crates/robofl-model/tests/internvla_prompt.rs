//! The prefix prompt: Qwen-layout tokenizer.json read by the `tokenizers` crate gives the
//! ids transformers gives (tests/reference/internvla/make_tokenizer_fixture.py), and the
//! image blocks follow upstream's layout.

use std::path::{Path, PathBuf};

use robofl_model::internvla::prompt::{PromptError, PromptTokenizer};
use robofl_model::ModelConfig;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

#[test]
fn task_texts_tokenize_as_transformers_does() {
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture().join("tokenizer_expected.json")).unwrap())
            .unwrap();
    let max_length = expected["max_length"].as_u64().unwrap() as usize;
    let tokenizer = PromptTokenizer::from_file(&fixture().join("tokenizer.json"), max_length).unwrap();
    let texts = expected["texts"].as_array().unwrap();
    for (i, text) in texts.iter().enumerate() {
        let (ids, mask) = tokenizer.text(text.as_str().unwrap()).unwrap();
        let want_ids: Vec<i64> =
            expected["input_ids"][i].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
        let want_mask: Vec<bool> =
            expected["attention_mask"][i].as_array().unwrap().iter().map(|v| v.as_i64() == Some(1)).collect();
        assert_eq!(ids, want_ids, "{text}");
        assert_eq!(mask, want_mask, "{text}");
    }
}

#[test]
fn the_prompt_puts_one_image_block_per_view_before_the_text() {
    let config = ModelConfig::preset("internvla-a1-3b").unwrap();
    let backbone = config.backbone.unwrap();
    let tokenizer = PromptTokenizer::from_file(&fixture().join("tokenizer.json"), 48).unwrap();
    let (ids, mask) = tokenizer.prompt(&backbone, &[true, false, true], 64, "pick up the red block").unwrap();
    assert_eq!(ids.len(), 3 * 66 + 48);
    assert_eq!((ids[0], ids[1], ids[65]), (151652, 151655, 151653));
    assert!(
        mask[..66].iter().all(|&m| m)
            && mask[66..132].iter().all(|&m| !m)
            && mask[132..198].iter().all(|&m| m)
    );
    assert_eq!(mask[198..].iter().filter(|&&m| m).count(), 5);
}

#[test]
fn unreadable_tokenizers_are_refused_by_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tokenizer.json");
    std::fs::write(&file, "{not json").unwrap();
    let err = PromptTokenizer::from_file(&file, 48).map(|_| ()).unwrap_err();
    assert!(
        matches!(err, PromptError::Tokenizer { .. }) && err.to_string().contains("tokenizer.json"),
        "{err}"
    );
    // A tokenizer without Qwen's pad token.
    let text = std::fs::read_to_string(fixture().join("tokenizer.json"))
        .unwrap()
        .replace("<|endoftext|>", "<|end|>");
    std::fs::write(&file, text).unwrap();
    let err = PromptTokenizer::from_file(&file, 48).map(|_| ()).unwrap_err();
    assert!(matches!(err, PromptError::NoPad { .. }), "{err}");
}
