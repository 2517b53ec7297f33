//! Word-level tokenizer built from the train split, the way the original R2R baselines did it:
//! lower-case, punctuation split off as its own token, a handful of special tokens. It is saved
//! next to checkpoints so a model always reads instructions with the vocabulary it learned.
//! Datasets that ship `instr_encodings` (RoBERTa ids, as GOAT/DUET preprocess them) bypass it.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::error::{EnvError, Result};

pub const PAD: &str = "[PAD]";
pub const UNK: &str = "[UNK]";
pub const CLS: &str = "[CLS]";
pub const SEP: &str = "[SEP]";
pub const PAD_ID: u32 = 0;
pub const UNK_ID: u32 = 1;
pub const CLS_ID: u32 = 2;
pub const SEP_ID: u32 = 3;

/// Splits an instruction into lower-cased words and single punctuation marks.
pub fn split_words(text: &str) -> Vec<String> {
    let mut words = Vec::new();
    let mut word = String::new();
    for ch in text.chars() {
        if ch.is_alphanumeric() || ch == '\'' {
            word.extend(ch.to_lowercase());
        } else {
            if !word.is_empty() {
                words.push(std::mem::take(&mut word));
            }
            if !ch.is_whitespace() {
                words.push(ch.to_string());
            }
        }
    }
    if !word.is_empty() {
        words.push(word);
    }
    words
}

/// A word vocabulary: ids 0–3 are the special tokens, then words by descending train frequency
/// (ties alphabetical, so the same train split always gives the same ids).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Vocab {
    tokens: Vec<String>,
    #[serde(skip)]
    ids: HashMap<String, u32>,
}

impl Vocab {
    /// Builds the vocabulary from instructions, keeping words seen at least `min_count` times.
    pub fn build<'a>(instructions: impl IntoIterator<Item = &'a str>, min_count: usize) -> Self {
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        for text in instructions {
            for w in split_words(text) {
                *counts.entry(w).or_default() += 1;
            }
        }
        let mut words: Vec<(String, usize)> = counts
            .into_iter()
            .filter(|(_, c)| *c >= min_count.max(1))
            .collect();
        words.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        let tokens = [PAD, UNK, CLS, SEP]
            .into_iter()
            .map(String::from)
            .chain(words.into_iter().map(|(w, _)| w))
            .collect();
        Self::from_tokens(tokens)
    }

    fn from_tokens(tokens: Vec<String>) -> Self {
        let ids = tokens
            .iter()
            .enumerate()
            .map(|(i, t)| (t.clone(), i as u32))
            .collect();
        Vocab { tokens, ids }
    }

    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    pub fn token(&self, id: u32) -> Option<&str> {
        self.tokens.get(id as usize).map(String::as_str)
    }

    pub fn id(&self, token: &str) -> u32 {
        self.ids.get(token).copied().unwrap_or(UNK_ID)
    }

    /// `[CLS] words… [SEP]`, truncated to `max_len` tokens (the [SEP] is kept).
    pub fn encode(&self, text: &str, max_len: usize) -> Vec<u32> {
        let mut ids = vec![CLS_ID];
        ids.extend(split_words(text).iter().map(|w| self.id(w)));
        ids.truncate(max_len.max(2) - 1);
        ids.push(SEP_ID);
        ids
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a vocabulary serialises")
    }

    pub fn from_json(text: &str) -> std::result::Result<Self, String> {
        #[derive(Deserialize)]
        struct Wire {
            tokens: Vec<String>,
        }
        let wire: Wire = serde_json::from_str(text).map_err(|e| e.to_string())?;
        let specials = [PAD, UNK, CLS, SEP];
        if wire.tokens.len() < 4 || wire.tokens[..4] != specials {
            return Err(format!("tokens must start with {specials:?}"));
        }
        Ok(Self::from_tokens(wire.tokens))
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_json()).map_err(|e| EnvError::io(path, e))
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| EnvError::io(path, e))?;
        Self::from_json(&text).map_err(|m| EnvError::invalid(path, m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_punctuation_and_lowercases() {
        assert_eq!(
            split_words("Walk past the sofa, then STOP."),
            ["walk", "past", "the", "sofa", ",", "then", "stop", "."]
        );
        assert_eq!(split_words("chairs/stool"), ["chairs", "/", "stool"]);
    }

    #[test]
    fn ids_by_frequency_then_alphabet() {
        let v = Vocab::build(["b a a", "c b a"], 1);
        assert_eq!(v.token(4), Some("a"));
        assert_eq!(v.token(5), Some("b"));
        assert_eq!(v.token(6), Some("c"));
        assert_eq!(v.encode("A d", 10), vec![CLS_ID, 4, UNK_ID, SEP_ID]);
        assert_eq!(v.encode("a b c a b c", 4), vec![CLS_ID, 4, 5, SEP_ID]);
    }

    #[test]
    fn min_count_drops_rare_words_and_json_round_trips() {
        let v = Vocab::build(["x x y"], 2);
        assert_eq!(v.len(), 5);
        assert_eq!(v.id("y"), UNK_ID);
        let back = Vocab::from_json(&v.to_json()).unwrap();
        assert_eq!(back, v);
        assert_eq!(back.id("x"), 4);
        assert!(Vocab::from_json(r#"{"tokens":["a"]}"#).is_err());
    }
}
