//! The instruction tokenizer of the understanding path.
//!
//! The real backbone uses Qwen3-VL's byte-level BPE; the built-in suite needs no such
//! vocabulary, so robofl ships a small, dependency-free word tokenizer:
//!
//! 1. lowercase the instruction and split it on every character that is not ASCII
//!    alphanumeric (empty pieces are dropped);
//! 2. map each word `w` to `1 + fnv1a64(w) mod (vocab_size − 1)`; id 0 is padding;
//! 3. keep the first `max_tokens` ids and right-pad with 0, returning a validity mask.
//!
//! Hash collisions are possible in principle; [`InstructionTokenizer::collisions`] lists
//! them for a vocabulary, and a test checks the built-in suite has none.

use std::collections::BTreeMap;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InstructionTokenizer {
    pub vocab_size: usize,
    pub max_tokens: usize,
}

/// Token ids and their validity, both `max_tokens` long.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tokens {
    pub ids: Vec<u32>,
    pub valid: Vec<bool>,
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl InstructionTokenizer {
    pub fn new(vocab_size: usize, max_tokens: usize) -> Self {
        assert!(vocab_size >= 2, "vocabulary needs padding plus one word id");
        InstructionTokenizer { vocab_size, max_tokens }
    }

    pub fn words(text: &str) -> Vec<String> {
        text.to_lowercase()
            .split(|c: char| !c.is_ascii_alphanumeric())
            .filter(|w| !w.is_empty())
            .map(str::to_string)
            .collect()
    }

    pub fn word_id(&self, word: &str) -> u32 {
        (1 + fnv1a64(word.as_bytes()) % (self.vocab_size as u64 - 1)) as u32
    }

    pub fn encode(&self, text: &str) -> Tokens {
        let mut ids: Vec<u32> =
            Self::words(text).iter().take(self.max_tokens).map(|w| self.word_id(w)).collect();
        let mut valid = vec![true; ids.len()];
        ids.resize(self.max_tokens, 0);
        valid.resize(self.max_tokens, false);
        Tokens { ids, valid }
    }

    /// Distinct words of `texts` that share an id.
    pub fn collisions<'a>(&self, texts: impl IntoIterator<Item = &'a str>) -> Vec<(String, String)> {
        let mut by_id: BTreeMap<u32, String> = BTreeMap::new();
        let mut out = Vec::new();
        for text in texts {
            for w in Self::words(text) {
                let id = self.word_id(&w);
                match by_id.get(&id) {
                    Some(other) if *other != w => out.push((other.clone(), w.clone())),
                    Some(_) => {}
                    None => {
                        by_id.insert(id, w);
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TaskSuite;

    #[test]
    fn fnv1a_matches_reference_vectors() {
        // Reference values of the FNV-1a 64-bit specification.
        assert_eq!(fnv1a64(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x85944171f73967e8);
    }

    #[test]
    fn encode_pads_and_truncates() {
        let t = InstructionTokenizer::new(256, 4);
        let a = t.encode("Push the RED block, now!");
        assert_eq!(a.ids.len(), 4);
        assert_eq!(a.valid, vec![true; 4]);
        assert_eq!(a.ids[0], t.word_id("push"));
        let b = t.encode("reach");
        assert_eq!(b.valid, vec![true, false, false, false]);
        assert_eq!(&b.ids[1..], &[0, 0, 0]);
        assert!(a.ids.iter().all(|&i| (i as usize) < 256));
    }

    #[test]
    fn builtin_suite_has_no_collisions_in_the_tiny_vocabulary() {
        let t = InstructionTokenizer::new(256, 12);
        let suite = TaskSuite::builtin();
        let c = t.collisions(suite.tasks.iter().map(|t| t.instruction.as_str()));
        assert!(c.is_empty(), "{c:?}");
    }
}
