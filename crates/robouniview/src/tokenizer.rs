//! The instruction prompt (docs/model.md §6): `<image>{instruction.strip()}<|endofchunk|><|endoftext|>`,
//! tokenised with the checkpoint's `tokenizer.json` (GPT-NeoX-20B BPE plus `<|endofchunk|>`,
//! `<image>`, `<PAD>`), no BOS, truncated to at most 32 tokens and never padded: the authors run
//! the prompt at its own length, and pads would enter the max-pool and change the action.

use crate::error::{Error, Result};

pub const MAX_TOKENS: usize = 32;

pub struct PromptTokenizer {
    inner: tokenizers::Tokenizer,
    max_tokens: usize,
    cache: Option<(String, Encoded)>,
}

/// Token ids of one prompt, and whether truncation cut it.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    pub ids: Vec<u32>,
    pub truncated_from: Option<usize>,
}

impl PromptTokenizer {
    pub fn from_file(path: &str) -> Result<Self> {
        let inner = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| Error::Format { path: path.into(), message: format!("not a tokenizer.json: {e}") })?;
        Self::check(inner, path)
    }

    pub fn from_json(json: &str) -> Result<Self> {
        let inner = json
            .parse::<tokenizers::Tokenizer>()
            .map_err(|e| Error::Format { path: "tokenizer".into(), message: format!("not a tokenizer.json: {e}") })?;
        Self::check(inner, "tokenizer")
    }

    fn check(inner: tokenizers::Tokenizer, path: &str) -> Result<Self> {
        for t in ["<image>", "<|endofchunk|>", "<|endoftext|>"] {
            if inner.token_to_id(t).is_none() {
                return Err(Error::Format { path: path.into(), message: format!("tokenizer has no `{t}` token") });
            }
        }
        Ok(Self { inner, max_tokens: MAX_TOKENS, cache: None })
    }

    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Tokenise an instruction (cached until the instruction changes).
    pub fn encode(&mut self, instruction: &str) -> Result<Encoded> {
        if let Some((text, enc)) = &self.cache {
            if text == instruction {
                return Ok(enc.clone());
            }
        }
        let trimmed = python_strip(instruction);
        if trimmed.is_empty() {
            return Err(Error::BadInput { what: "instruction".into(), message: "is empty".into() });
        }
        let prompt = format!("<image>{trimmed}<|endofchunk|><|endoftext|>");
        let enc = self
            .inner
            .encode(prompt.as_str(), false)
            .map_err(|e| Error::BadInput { what: "instruction".into(), message: format!("tokenizer failed: {e}") })?;
        let mut ids = enc.get_ids().to_vec();
        let truncated_from = (ids.len() > self.max_tokens).then_some(ids.len());
        ids.truncate(self.max_tokens);
        let out = Encoded { ids, truncated_from };
        self.cache = Some((instruction.to_string(), out.clone()));
        Ok(out)
    }
}

/// Python's `str.strip()`: Unicode White_Space plus the separators U+001C..U+001F, which
/// Python counts as whitespace and Rust's `trim` does not.
pub fn python_strip(s: &str) -> &str {
    s.trim_matches(|c: char| c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c))
}
