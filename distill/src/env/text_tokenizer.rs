//! How a dataset turns instructions into token ids, as one value a checkpoint can record: the
//! word vocabulary built from the train split (the default, and what synthetic houses use), or
//! a subword tokenizer the spec names (`dataset.r2r.tokenizer`, issue 18). Datasets whose
//! annotations carry `instr_encodings` use those ids as given and record neither.

use super::subwords::Subwords;
use super::tokenizer::Vocab;

/// The tokenizer of a dataset's instructions.
#[derive(Debug, Clone, PartialEq)]
pub enum TextTokenizer {
    Words(Vocab),
    /// Boxed: a `tokenizers::Tokenizer` is large, and datasets move this around.
    Subwords(Box<Subwords>),
}

/// The key under which a checkpoint's record holds a subword tokenizer's JSON; a word
/// vocabulary keeps the form it always had (`{"tokens": […]}`).
const SUBWORDS_KEY: &str = "subword_tokenizer";

impl TextTokenizer {
    /// `[CLS] … [SEP]` ids of `text`, at most `max_len` of them (the last special kept).
    /// Only a subword tokenizer can fail (a model that cannot tokenize at all); an unknown
    /// word is `[UNK]`, not an error.
    pub fn encode(&self, text: &str, max_len: usize) -> Result<Vec<u32>, String> {
        match self {
            TextTokenizer::Words(v) => Ok(v.encode(text, max_len)),
            TextTokenizer::Subwords(s) => s.encode(text, max_len),
        }
    }

    /// The size of the id space.
    pub fn len(&self) -> usize {
        match self {
            TextTokenizer::Words(v) => v.len(),
            TextTokenizer::Subwords(s) => s.vocab_size(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// What a checkpoint records (`icod.vocab` in its metadata).
    pub fn to_json(&self) -> String {
        match self {
            TextTokenizer::Words(v) => v.to_json(),
            TextTokenizer::Subwords(s) => format!(
                "{{\"{SUBWORDS_KEY}\":{},\"sha256\":\"{}\"}}",
                s.to_json(),
                s.sha256()
            ),
        }
    }

    /// Reads what [`TextTokenizer::to_json`] wrote.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
        match value.get(SUBWORDS_KEY) {
            Some(tokenizer) => Ok(TextTokenizer::Subwords(Box::new(Subwords::from_json(
                &tokenizer.to_string(),
            )?))),
            None => Ok(TextTokenizer::Words(Vocab::from_json(text)?)),
        }
    }

    /// For people: which tokenizer this is.
    pub fn describe(&self) -> String {
        match self {
            TextTokenizer::Words(v) => format!("a word vocabulary of {} tokens", v.len()),
            TextTokenizer::Subwords(s) => format!(
                "a subword tokenizer of {} tokens (sha256 {})",
                s.vocab_size(),
                &s.sha256()[..12]
            ),
        }
    }
}

impl From<Vocab> for TextTokenizer {
    fn from(v: Vocab) -> Self {
        TextTokenizer::Words(v)
    }
}
