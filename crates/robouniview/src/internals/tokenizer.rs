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
    load_warnings: Vec<String>,
}

/// Token ids of one prompt, and what the caller should know about it.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    pub ids: Vec<u32>,
    /// The prompt's length before truncation to [`MAX_TOKENS`], when it was cut.
    pub truncated_from: Option<usize>,
    /// The instruction was empty or only whitespace: the prompt is the authors' 3-token
    /// `<image><|endofchunk|><|endoftext|>`, which their code runs without complaint.
    pub empty_instruction: bool,
}

impl Encoded {
    /// Warnings for the step's `Action::warnings`.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if let Some(n) = self.truncated_from {
            w.push(format!("the instruction's prompt has {n} tokens; truncated to {MAX_TOKENS} as the authors do"));
        }
        if self.empty_instruction {
            w.push("the instruction is empty; running the prompt `<image><|endofchunk|><|endoftext|>` as the authors' code does".into());
        }
        w
    }
}

impl PromptTokenizer {
    pub fn from_file(path: &str) -> Result<Self> {
        let inner = guarded(path, || tokenizers::Tokenizer::from_file(path))?
            .map_err(|e| Error::Format { path: path.into(), message: format!("not a tokenizer.json: {e}") })?;
        Self::check(inner, path)
    }

    pub fn from_json(json: &str) -> Result<Self> {
        let inner = guarded("tokenizer", || json.parse::<tokenizers::Tokenizer>())?
            .map_err(|e| Error::Format { path: "tokenizer".into(), message: format!("not a tokenizer.json: {e}") })?;
        Self::check(inner, "tokenizer")
    }

    fn check(mut inner: tokenizers::Tokenizer, path: &str) -> Result<Self> {
        for t in ["<image>", "<|endofchunk|>", "<|endoftext|>"] {
            if inner.token_to_id(t).is_none() {
                return Err(Error::Format { path: path.into(), message: format!("tokenizer has no `{t}` token") });
            }
        }
        // The prompt is never padded and is truncated only to MAX_TOKENS, here: settings in the
        // file would change the prompt (pads enter the max-pool) without a word.
        let mut load_warnings = Vec::new();
        if let Some(p) = inner.get_padding() {
            load_warnings.push(format!(
                "{path}: padding settings ({:?} to {:?}, pad token `{}`) switched off: the prompt is never padded",
                p.direction, p.strategy, p.pad_token
            ));
            inner.with_padding(None);
        }
        if let Some(t) = inner.get_truncation() {
            load_warnings.push(format!(
                "{path}: truncation settings (max_length {}, {:?}) switched off: prompts are truncated to {MAX_TOKENS} tokens",
                t.max_length, t.direction
            ));
            if inner.with_truncation(None).is_err() {
                return Err(Error::Format { path: path.into(), message: "its truncation settings cannot be switched off".into() });
            }
        }
        Ok(Self { inner, max_tokens: MAX_TOKENS, cache: None, load_warnings })
    }

    /// What loading changed in the file's settings (padding or truncation switched off).
    pub fn load_warnings(&self) -> &[String] {
        &self.load_warnings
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
        let prompt = format!("<image>{trimmed}<|endofchunk|><|endoftext|>");
        let inner = &self.inner;
        let enc = guarded("instruction", || inner.encode(prompt.as_str(), false))?
            .map_err(|e| Error::BadInput { what: "instruction".into(), message: format!("tokenizer failed: {e}") })?;
        let mut ids = enc.get_ids().to_vec();
        let truncated_from = (ids.len() > self.max_tokens).then_some(ids.len());
        ids.truncate(self.max_tokens);
        let out = Encoded { ids, truncated_from, empty_instruction: trimmed.is_empty() };
        self.cache = Some((instruction.to_string(), out.clone()));
        Ok(out)
    }
}

/// `f()`, with a panic inside the tokenizers library (a tokenizer.json it accepts but cannot run)
/// turned into an error naming `what`.
fn guarded<T>(what: &str, f: impl FnOnce() -> T) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|_| Error::BadInput {
        what: what.into(),
        message: "the tokenizer library failed on it (a malformed tokenizer.json?)".into(),
    })
}

/// Python's `str.strip()`: Unicode White_Space plus the separators U+001C..U+001F, which
/// Python counts as whitespace and Rust's `trim` does not.
pub fn python_strip(s: &str) -> &str {
    s.trim_matches(|c: char| c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c))
}
