//! Prompt tokenisation as LeRobot does it for pi0, for parity with LeRobot
//! checkpoints (no text cleaning, unlike openpi): the task with a
//! trailing "\n", BOS prepended by the tokenizer, truncated to
//! `tokenizer_max_length`. Padding is not materialised: padded tokens
//! never influence the actions.

use super::config::Policy;
use std::path::Path;
use thiserror::Error;
use tokenizers::Tokenizer;

/// The checkpoint's tokenizer file.
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// PaliGemma's padding token id.
pub const PAD_ID: u32 = 0;
/// PaliGemma's end-of-sequence token id.
pub const EOS_ID: u32 = 1;
/// PaliGemma's beginning-of-sequence token id.
pub const BOS_ID: u32 = 2;

/// Why a prompt could not be tokenised.
#[derive(Debug, Error)]
pub enum TextError {
    /// The tokenizer file could not be read or parsed.
    #[error("cannot load tokenizer {path}: {reason}")]
    Load {
        /// The file's path.
        path: String,
        /// Why it failed.
        reason: String,
    },
    /// The tokenizer failed on the prompt, or a pi0.5 tokenizer was asked to
    /// encode a prompt without the state ([`PromptTokenizer::encode`]).
    #[error("cannot tokenize the prompt: {0}")]
    Encode(String),
    /// A tokenizer could not be built in memory (reserved: nothing in this
    /// crate returns it at present).
    #[error("cannot build the tokenizer: {0}")]
    Build(String),
}

/// Turns a task prompt into token ids as LeRobot's processor does for the
/// checkpoint's policy (see the module documentation).
pub struct PromptTokenizer {
    inner: Tokenizer,
    max_len: usize,
    policy: Policy,
}

impl PromptTokenizer {
    /// Loads `tokenizer.json` from `path`, keeping at most `max_len` tokens per
    /// prompt; a pi0 tokenizer until [`Self::for_policy`].
    pub fn load(path: &Path, max_len: usize) -> Result<Self, TextError> {
        let inner = Tokenizer::from_file(path).map_err(|e| TextError::Load {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Ok(Self {
            inner,
            max_len,
            policy: Policy::Pi0,
        })
    }

    /// The tokenizer of a `policy` checkpoint: pi0.5's refuses a bare
    /// prompt ([`Self::encode`]), since its prompt must hold the state.
    pub fn for_policy(mut self, policy: Policy) -> Self {
        self.policy = policy;
        self
    }

    /// The id of a token by its text (added tokens included), if it has one.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Vocabulary size, added tokens included.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Whether the prompt carries the state (pi0.5): its tokens are then
    /// made per request ([`Self::encode_pi05`]), not once per prompt.
    pub fn holds_state(&self) -> bool {
        self.policy == Policy::Pi05
    }

    /// Token ids of a prompt, LeRobot's pi0 way. A pi0.5 tokenizer refuses:
    /// tokens without the state would give silently wrong actions.
    pub fn encode(&self, prompt: &str) -> Result<Vec<u32>, TextError> {
        if self.policy == Policy::Pi05 {
            return Err(TextError::Encode(
                "a pi0.5 prompt holds the discretised state (encode_pi05); \
                 this path does not pass the state"
                    .into(),
            ));
        }
        let text = if prompt.ends_with('\n') {
            prompt.to_string()
        } else {
            format!("{prompt}\n")
        };
        self.ids(text)
    }

    /// Token ids of pi0.5's prompt for a task and a normalised state
    /// ([`super::pi05::prompt`]; no newline is appended, the prompt ends
    /// with "Action: ").
    pub fn encode_pi05(&self, task: &str, normalized_state: &[f32]) -> Result<Vec<u32>, TextError> {
        let text = super::pi05::prompt(task, normalized_state);
        self.ids(text)
    }

    /// As [`Self::encode_pi05`], with past states (offset, normalised
    /// state) after the current one ([`super::pi05::prompt_with_history`]).
    /// A prompt with history longer than `tokenizer_max_length` is refused
    /// rather than cut: cut, it would lose "Action: " and the newest past
    /// states without a word.
    pub fn encode_pi05_history(
        &self,
        task: &str,
        current: &[f32],
        past: &[(u32, &[f32])],
    ) -> Result<Vec<u32>, TextError> {
        if past.is_empty() {
            return self.encode_pi05(task, current);
        }
        let text = super::pi05::prompt_with_history(task, current, past);
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| TextError::Encode(e.to_string()))?;
        let n = enc.get_ids().len();
        if n > self.max_len {
            return Err(TextError::Encode(format!(
                "the prompt with {} past states is {n} tokens, more than tokenizer_max_length {}: \
                 shorten the task or sample fewer offsets",
                past.len(),
                self.max_len
            )));
        }
        Ok(enc.get_ids().to_vec())
    }

    /// BOS, the text's ids, truncated to `tokenizer_max_length`.
    fn ids(&self, text: String) -> Result<Vec<u32>, TextError> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| TextError::Encode(e.to_string()))?;
        let mut ids = enc.get_ids().to_vec();
        ids.truncate(self.max_len);
        Ok(ids)
    }
}

/// A small byte-level tokenizer for generated checkpoints: `<pad>` 0,
/// `<eos>` 1, `<bos>` 2 (Gemma's ids), then one token per byte, BOS
/// prepended. Any text tokenizes; 259 ids in all.
pub fn byte_level_tokenizer_json() -> String {
    use serde_json::{json, Map, Value};
    let mut vocab = Map::new();
    vocab.insert("<pad>".into(), json!(PAD_ID));
    vocab.insert("<eos>".into(), json!(EOS_ID));
    vocab.insert("<bos>".into(), json!(BOS_ID));
    for (i, ch) in byte_level_alphabet().into_iter().enumerate() {
        vocab.insert(ch.to_string(), json!(3 + i));
    }
    let special = |id: u32, content: &str| {
        json!({"id": id, "content": content, "single_word": false, "lstrip": false,
               "rstrip": false, "normalized": false, "special": true})
    };
    let doc = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(PAD_ID, "<pad>"), special(EOS_ID, "<eos>"), special(BOS_ID, "<bos>")],
        "normalizer": null,
        "pre_tokenizer": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true, "use_regex": false},
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<bos>": {"id": "<bos>", "ids": [BOS_ID], "tokens": ["<bos>"]}}
        },
        "decoder": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true, "use_regex": false},
        "model": {"type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null,
                  "end_of_word_suffix": null, "fuse_unk": false, "byte_fallback": false,
                  "vocab": Value::Object(vocab), "merges": []}
    });
    serde_json::to_string_pretty(&doc).unwrap_or_default()
}

/// GPT-2's byte → printable-char map (what the ByteLevel pre-tokenizer emits).
fn byte_level_alphabet() -> Vec<char> {
    let mut bytes: Vec<u32> = (b'!' as u32..=b'~' as u32)
        .chain(0xA1..=0xAC)
        .chain(0xAE..=0xFF)
        .collect();
    let mut chars = bytes.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bytes.contains(&b) {
            bytes.push(b);
            chars.push(256 + n);
            n += 1;
        }
    }
    let mut pairs: Vec<(u32, u32)> = bytes.into_iter().zip(chars).collect();
    pairs.sort_unstable();
    pairs
        .into_iter()
        .filter_map(|(_, c)| char::from_u32(c))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_tokenizer_follows_lerobots_prompt_rule() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(TOKENIZER_FILE);
        std::fs::write(&path, byte_level_tokenizer_json()).unwrap();
        let tok = PromptTokenizer::load(&path, 48).unwrap();
        assert_eq!(tok.vocab_size(), 259);
        let ids = tok.encode("hi").unwrap();
        // BOS, 'h', 'i', '\n' — each byte b maps to a distinct id ≥ 3.
        assert_eq!(ids.len(), 4);
        assert_eq!(ids[0], BOS_ID);
        assert!(ids[1..].iter().all(|&i| i >= 3));
        assert_eq!(tok.encode("hi\n").unwrap(), ids, "no second newline");
        assert_ne!(tok.encode("ho").unwrap(), ids);
        let long = "x".repeat(100);
        assert_eq!(tok.encode(&long).unwrap().len(), 48, "truncated");
        assert!(tok.encode("ünïcode ✓").unwrap().len() > 5);
    }
}
