//! Subword tokenisers (WordPiece, BPE, …) through Hugging Face's `tokenizers` crate (issue 18):
//! a lab's R2R instructions are encoded with BERT's or RoBERTa's vocabulary, and a teacher
//! trained on such ids only reads them right if icod encodes exactly as Python does. A
//! `tokenizer.json` is the tokenizer whole; a BERT `vocab.txt` means the pipeline Hugging Face
//! builds around it (`BertWordPieceTokenizer`: BERT's normaliser, lower-cased; BERT's
//! pre-tokeniser; WordPiece with `[UNK]` and `##` pieces; `[CLS] … [SEP]`).
//!
//! The tokenizer's canonical JSON travels in checkpoints (see [`super::TextTokenizer`]), so a
//! model is evaluated with the tokenizer it learned with, and its sha256 identifies it.

use std::path::Path;

use sha2::{Digest, Sha256};
use tokenizers::models::wordpiece::WordPiece;
use tokenizers::normalizers::BertNormalizer;
use tokenizers::pre_tokenizers::bert::BertPreTokenizer;
use tokenizers::processors::bert::BertProcessing;
use tokenizers::{Model, PostProcessor, Tokenizer, TruncationDirection};

use super::error::{EnvError, Result};

/// A loaded subword tokenizer and the identity of its JSON.
#[derive(Clone)]
pub struct Subwords {
    tokenizer: Tokenizer,
    /// The tokenizer serialised by the crate (compact): what a checkpoint records.
    json: String,
    sha256: String,
}

impl std::fmt::Debug for Subwords {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subwords")
            .field("vocab_size", &self.vocab_size())
            .field("sha256", &self.sha256)
            .finish()
    }
}

impl PartialEq for Subwords {
    fn eq(&self, other: &Self) -> bool {
        self.sha256 == other.sha256
    }
}

impl Subwords {
    /// Reads a `tokenizer.json`, or builds BERT's WordPiece pipeline around a `vocab.txt`
    /// (any file whose name ends in `.txt`).
    pub fn load(path: &Path) -> Result<Self> {
        let bad = |message: String| EnvError::invalid(path, message);
        if !path.is_file() {
            return Err(bad("no such tokenizer file".into()));
        }
        let tokenizer = if path.extension().is_some_and(|e| e == "txt") {
            bert_from_vocab(path).map_err(|e| bad(format!("not a BERT vocab.txt: {e}")))?
        } else {
            Tokenizer::from_file(path).map_err(|e| bad(format!("not a tokenizer.json: {e}")))?
        };
        Self::new(tokenizer).map_err(bad)
    }

    /// A tokenizer from the JSON a checkpoint recorded ([`Subwords::to_json`]).
    pub fn from_json(json: &str) -> std::result::Result<Self, String> {
        let tokenizer: Tokenizer = json.parse().map_err(|e| format!("not a tokenizer: {e}"))?;
        Self::new(tokenizer)
    }

    fn new(tokenizer: Tokenizer) -> std::result::Result<Self, String> {
        let json = tokenizer
            .to_string(false)
            .map_err(|e| format!("the tokenizer does not serialise: {e}"))?;
        let sha256 = hex::encode(Sha256::digest(json.as_bytes()));
        Ok(Subwords {
            tokenizer,
            json,
            sha256,
        })
    }

    /// Token ids of `text` with the tokenizer's special tokens, cut to `max_len` as the
    /// tokenizer's own truncation cuts (the special tokens stay).
    pub fn encode(&self, text: &str, max_len: usize) -> std::result::Result<Vec<u32>, String> {
        let added = self
            .tokenizer
            .get_post_processor()
            .map_or(0, |p| p.added_tokens(false));
        let mut encoding = self
            .tokenizer
            .encode(text, false)
            .map_err(|e| e.to_string())?;
        encoding.truncate(max_len.saturating_sub(added), 0, TruncationDirection::Right);
        let encoding = self
            .tokenizer
            .post_process(encoding, None, true)
            .map_err(|e| e.to_string())?;
        Ok(encoding.get_ids().to_vec())
    }

    /// The size of the id space, added tokens included.
    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    pub fn to_json(&self) -> &str {
        &self.json
    }

    /// sha256 of [`Subwords::to_json`]: which tokenizer this is.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }
}

/// `BertWordPieceTokenizer(vocab.txt, lowercase=True)`: what a BERT vocabulary means.
fn bert_from_vocab(path: &Path) -> std::result::Result<Tokenizer, String> {
    let file = path.to_str().ok_or("the path is not UTF-8")?;
    let model = WordPiece::from_file(file)
        .unk_token("[UNK]".into())
        .build()
        .map_err(|e| e.to_string())?;
    let id = |token: &str| {
        model
            .get_vocab()
            .get(token)
            .copied()
            .ok_or_else(|| format!("it has no {token} token"))
    };
    let (cls, sep) = (id("[CLS]")?, id("[SEP]")?);
    id("[UNK]")?;
    let mut tokenizer = Tokenizer::new(model);
    tokenizer
        .with_normalizer(Some(BertNormalizer::new(true, true, None, true)))
        .map_err(|e| e.to_string())?
        .with_pre_tokenizer(Some(BertPreTokenizer))
        .with_post_processor(Some(BertProcessing::new(
            ("[SEP]".into(), sep),
            ("[CLS]".into(), cls),
        )))
        .with_decoder(Some(tokenizers::decoders::wordpiece::WordPiece::default()));
    Ok(tokenizer)
}
