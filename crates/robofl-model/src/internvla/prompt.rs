//! The prefix prompt as upstream builds it (`Qwen3_VLProcessorTransformFn`): for each
//! camera view `vision_start, image × n, vision_end` (masked out when the view is missing),
//! then the task text through Qwen's tokenizer (`tokenizer.json`, read with the
//! `tokenizers` crate), truncated to `max_length` tokens and right-padded with the pad
//! token, its mask 0 on the padding.

use std::path::{Path, PathBuf};

use tokenizers::Tokenizer;

use super::BackboneConfig;

/// Qwen's pad token (`<|endoftext|>`, 151643 in Qwen3-VL's vocabulary).
pub const PAD_TOKEN: &str = "<|endoftext|>";

#[derive(Debug, thiserror::Error)]
pub enum PromptError {
    #[error("{file}: not a readable tokenizer.json: {reason}")]
    Tokenizer { file: PathBuf, reason: String },
    #[error("{file}: the tokenizer has no pad token '{PAD_TOKEN}'")]
    NoPad { file: PathBuf },
    #[error("{file}: cannot tokenize the task text: {reason}")]
    Encode { file: PathBuf, reason: String },
}

pub struct PromptTokenizer {
    tokenizer: Tokenizer,
    pad_id: i64,
    max_length: usize,
    file: PathBuf,
}

impl PromptTokenizer {
    /// Reads `tokenizer.json`; task texts become at most `max_length` tokens (upstream: 48).
    pub fn from_file(file: &Path, max_length: usize) -> Result<Self, PromptError> {
        let tokenizer = Tokenizer::from_file(file)
            .map_err(|e| PromptError::Tokenizer { file: file.to_path_buf(), reason: e.to_string() })?;
        let pad_id = tokenizer
            .token_to_id(PAD_TOKEN)
            .ok_or_else(|| PromptError::NoPad { file: file.to_path_buf() })?;
        Ok(PromptTokenizer { tokenizer, pad_id: pad_id as i64, max_length, file: file.to_path_buf() })
    }

    /// The task text's ids and mask, `max_length` each.
    pub fn text(&self, text: &str) -> Result<(Vec<i64>, Vec<bool>), PromptError> {
        let encoding = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| PromptError::Encode { file: self.file.clone(), reason: e.to_string() })?;
        let mut ids: Vec<i64> = encoding.get_ids().iter().take(self.max_length).map(|&i| i as i64).collect();
        let mut mask = vec![true; ids.len()];
        ids.resize(self.max_length, self.pad_id);
        mask.resize(self.max_length, false);
        Ok((ids, mask))
    }

    /// The whole prefix prompt: every view's image block (`tokens_per_view` image tokens),
    /// then the text.
    pub fn prompt(
        &self,
        backbone: &BackboneConfig,
        views_present: &[bool],
        tokens_per_view: usize,
        text: &str,
    ) -> Result<(Vec<i64>, Vec<bool>), PromptError> {
        let mut ids = Vec::new();
        let mut mask = Vec::new();
        for &present in views_present {
            ids.push(backbone.vision_start_token_id as i64);
            ids.extend(std::iter::repeat_n(backbone.image_token_id as i64, tokens_per_view));
            ids.push(backbone.vision_end_token_id as i64);
            mask.extend(std::iter::repeat_n(present, tokens_per_view + 2));
        }
        let (text_ids, text_mask) = self.text(text)?;
        ids.extend(text_ids);
        mask.extend(text_mask);
        Ok((ids, mask))
    }
}
