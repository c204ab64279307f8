//! The Qwen2.5-VL tokenizer: the `tokenizers` crate on the model's `tokenizer.json`, with the
//! special-token ids the chat template and the vision splice need, plus a trainer for the small
//! byte-level BPE of tiny test configs (`assets/tokenizer_tiny/`; the corpus is the caller's).

use std::collections::HashSet;
use std::path::Path;

use anyhow::{anyhow, bail, Context};
use tokenizers::models::bpe::{BpeTrainerBuilder, BPE};
use tokenizers::models::TrainerWrapper;
use tokenizers::normalizers::NFC;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::pre_tokenizers::split::{Split, SplitPattern};
use tokenizers::{AddedToken, SplitDelimiterBehavior, Tokenizer};

/// `<|endoftext|>` (also the padding token of Qwen2.5).
pub const ENDOFTEXT: &str = "<|endoftext|>";
/// `<|im_start|>`.
pub const IM_START: &str = "<|im_start|>";
/// `<|im_end|>` (the eos of the instruct models).
pub const IM_END: &str = "<|im_end|>";
/// `<|vision_start|>`.
pub const VISION_START: &str = "<|vision_start|>";
/// `<|vision_end|>`.
pub const VISION_END: &str = "<|vision_end|>";
/// `<|image_pad|>`: one per merged image token.
pub const IMAGE_PAD: &str = "<|image_pad|>";
/// `<|video_pad|>`.
pub const VIDEO_PAD: &str = "<|video_pad|>";

/// Qwen2.5's added special tokens in the order of the hub tokenizer (ids 151643..=151658 there).
pub const QWEN_SPECIAL_TOKENS: [&str; 16] = [
    ENDOFTEXT,
    IM_START,
    IM_END,
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    VISION_START,
    VISION_END,
    "<|vision_pad|>",
    IMAGE_PAD,
    VIDEO_PAD,
    "<tool_call>",
    "</tool_call>",
];

/// The Qwen2 pre-tokenisation regex (split before byte-level mapping).
pub const QWEN_SPLIT_REGEX: &str = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";

/// Ids of the special tokens the chat template and the model use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpecialIds {
    /// `<|endoftext|>`.
    pub endoftext: u32,
    /// `<|im_start|>`.
    pub im_start: u32,
    /// `<|im_end|>`.
    pub im_end: u32,
    /// `<|vision_start|>`.
    pub vision_start: u32,
    /// `<|vision_end|>`.
    pub vision_end: u32,
    /// `<|image_pad|>`.
    pub image_pad: u32,
    /// `<|video_pad|>`.
    pub video_pad: u32,
}

/// Token ids with their byte offsets `(start, end)` in the encoded text.
pub type IdsWithOffsets = (Vec<u32>, Vec<(usize, usize)>);

/// A Qwen2.5-VL tokenizer.
#[derive(Clone)]
pub struct QwenTokenizer {
    inner: Tokenizer,
    specials: SpecialIds,
}

impl std::fmt::Debug for QwenTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QwenTokenizer")
            .field("vocab_size", &self.vocab_size())
            .field("specials", &self.specials)
            .finish()
    }
}

/// The shipped tiny tokenizer (`assets/tokenizer_tiny/tokenizer.json`), embedded in the binary.
pub const TINY_TOKENIZER_JSON: &[u8] =
    include_bytes!("../../../assets/tokenizer_tiny/tokenizer.json");

/// Size of the tiny tokenizer's vocabulary (equal to the tiny fixture model's `vocab_size`).
pub const TINY_VOCAB_SIZE: usize = 600;

impl QwenTokenizer {
    /// Wraps a loaded tokenizer; errors if a special token the template needs is missing.
    pub fn from_tokenizer(inner: Tokenizer) -> anyhow::Result<Self> {
        let id = |t: &str| {
            inner
                .token_to_id(t)
                .ok_or_else(|| anyhow!("tokenizer has no special token {t}"))
        };
        let specials = SpecialIds {
            endoftext: id(ENDOFTEXT)?,
            im_start: id(IM_START)?,
            im_end: id(IM_END)?,
            vision_start: id(VISION_START)?,
            vision_end: id(VISION_END)?,
            image_pad: id(IMAGE_PAD)?,
            video_pad: id(VIDEO_PAD)?,
        };
        Ok(Self { inner, specials })
    }

    /// Loads a `tokenizer.json`.
    pub fn from_file(path: impl AsRef<Path>) -> anyhow::Result<Self> {
        let path = path.as_ref();
        let inner = Tokenizer::from_file(path)
            .map_err(|e| anyhow!("reading tokenizer {}: {e}", path.display()))?;
        Self::from_tokenizer(inner).with_context(|| format!("tokenizer {}", path.display()))
    }

    /// Loads `tokenizer.json` from a model directory.
    pub fn from_model_dir(dir: impl AsRef<Path>) -> anyhow::Result<Self> {
        Self::from_file(dir.as_ref().join("tokenizer.json"))
    }

    /// Parses a `tokenizer.json` from bytes.
    pub fn from_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let inner = Tokenizer::from_bytes(bytes).map_err(|e| anyhow!("parsing tokenizer: {e}"))?;
        Self::from_tokenizer(inner)
    }

    /// The shipped tiny BPE tokenizer (vocabulary of [`TINY_VOCAB_SIZE`], Qwen's specials at
    /// ids 584..=599 with `<|image_pad|>` 596, `<|video_pad|>` 597, `<|vision_start|>` 598,
    /// `<|vision_end|>` 599, as in the tiny fixture model).
    pub fn tiny() -> anyhow::Result<Self> {
        Self::from_bytes(TINY_TOKENIZER_JSON).context("the embedded tiny tokenizer")
    }

    /// The special-token ids.
    pub fn specials(&self) -> SpecialIds {
        self.specials
    }

    /// The underlying `tokenizers` tokenizer.
    pub fn inner(&self) -> &Tokenizer {
        &self.inner
    }

    /// Number of ids, added tokens included (`len(tokenizer)` in transformers).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Encodes text (special tokens written in the text are recognised; Qwen adds no bos).
    pub fn encode(&self, text: &str) -> anyhow::Result<Vec<u32>> {
        let enc = self
            .inner
            .encode_fast(text, false)
            .map_err(|e| anyhow!("tokenizing {:?}: {e}", truncate(text)))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Encodes text and returns the ids with their byte offsets `(start, end)` in `text`.
    pub fn encode_with_offsets(&self, text: &str) -> anyhow::Result<IdsWithOffsets> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| anyhow!("tokenizing {:?}: {e}", truncate(text)))?;
        Ok((enc.get_ids().to_vec(), enc.get_offsets().to_vec()))
    }

    /// Decodes ids to text.
    pub fn decode(&self, ids: &[u32], skip_special_tokens: bool) -> anyhow::Result<String> {
        self.inner
            .decode(ids, skip_special_tokens)
            .map_err(|e| anyhow!("decoding {ids:?}: {e}"))
    }

    /// The id of a token, if it exists.
    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// The token of an id, if it exists.
    pub fn id_to_token(&self, id: u32) -> Option<String> {
        self.inner.id_to_token(id)
    }

    /// Adds special tokens (as transformers' `add_special_tokens`): tokens already present keep
    /// their id, new ones get the next free ids in order. Returns the id of every token.
    pub fn add_special_tokens(&mut self, tokens: &[String]) -> anyhow::Result<Vec<u32>> {
        let added: Vec<AddedToken> = tokens
            .iter()
            .filter(|t| self.inner.token_to_id(t).is_none())
            .map(|t| AddedToken::from(t.clone(), true))
            .collect();
        self.inner.add_special_tokens(&added);
        tokens
            .iter()
            .map(|t| {
                self.inner
                    .token_to_id(t)
                    .ok_or_else(|| anyhow!("token {t} was not added"))
            })
            .collect()
    }

    /// Checks that the vision token ids agree with the model config's.
    pub fn check_vision_ids(
        &self,
        image_token_id: u32,
        video_token_id: u32,
        vision_start_token_id: u32,
        vision_end_token_id: u32,
    ) -> anyhow::Result<()> {
        let s = self.specials;
        for (name, tok, cfg) in [
            ("image_token_id", s.image_pad, image_token_id),
            ("video_token_id", s.video_pad, video_token_id),
            (
                "vision_start_token_id",
                s.vision_start,
                vision_start_token_id,
            ),
            ("vision_end_token_id", s.vision_end, vision_end_token_id),
        ] {
            if tok != cfg {
                bail!("config {name} is {cfg} but the tokenizer has id {tok}");
            }
        }
        Ok(())
    }

    /// Serialises to `tokenizer.json` text.
    pub fn to_json(&self, pretty: bool) -> anyhow::Result<String> {
        self.inner
            .to_string(pretty)
            .map_err(|e| anyhow!("serialising tokenizer: {e}"))
    }

    /// Writes `tokenizer.json` atomically (temp file + rename).
    pub fn save(&self, path: impl AsRef<Path>) -> anyhow::Result<()> {
        let path = path.as_ref();
        write_atomic(path, self.to_json(false)?.as_bytes())
    }
}

fn truncate(s: &str) -> String {
    s.chars().take(60).collect()
}

/// Writes `bytes` to `path` atomically (the workspace's one helper, [`durable::write_atomic`]).
pub use durable::write_atomic;

/// The order in which the tiny tokenizer adds Qwen's specials after its BPE vocabulary, chosen so
/// that the vision ids land on the last four ids as in the tiny fixture model's config.
pub const TINY_SPECIAL_ORDER: [&str; 16] = [
    ENDOFTEXT,
    IM_START,
    IM_END,
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_pad|>",
    "<tool_call>",
    "</tool_call>",
    IMAGE_PAD,
    VIDEO_PAD,
    VISION_START,
    VISION_END,
];

/// Trains a byte-level BPE with Qwen2's normaliser (NFC) and pre-tokeniser (regex split then
/// byte level) on `corpus`, with `total_vocab - 16` BPE entries followed by Qwen's 16 special
/// tokens in [`TINY_SPECIAL_ORDER`]. Deterministic for a given corpus.
pub fn train_tiny_bpe(corpus: &[String], total_vocab: usize) -> anyhow::Result<QwenTokenizer> {
    let n_special = TINY_SPECIAL_ORDER.len();
    if total_vocab < 256 + n_special + 1 {
        bail!(
            "tiny vocabulary {total_vocab} is too small (needs > {})",
            256 + n_special
        );
    }
    let bpe_size = total_vocab - n_special;
    let mut tok = Tokenizer::new(BPE::default());
    tok.with_normalizer(Some(NFC));
    let split = Split::new(
        SplitPattern::Regex(QWEN_SPLIT_REGEX.to_string()),
        SplitDelimiterBehavior::Isolated,
        false,
    )
    .map_err(|e| anyhow!("split regex: {e}"))?;
    tok.with_pre_tokenizer(Some(Sequence::new(vec![
        split.into(),
        ByteLevel::new(false, false, false).into(),
    ])));
    tok.with_decoder(Some(ByteLevel::default()));
    let alphabet: HashSet<char> = ByteLevel::alphabet().into_iter().collect();
    let mut trainer: TrainerWrapper = BpeTrainerBuilder::new()
        .vocab_size(bpe_size)
        .min_frequency(2)
        .show_progress(false)
        .initial_alphabet(alphabet)
        .build()
        .into();
    tok.train(&mut trainer, corpus.iter())
        .map_err(|e| anyhow!("training BPE: {e}"))?;
    let got = tok.get_vocab_size(true);
    if got != bpe_size {
        bail!("BPE training produced {got} entries instead of {bpe_size}: the corpus is too small");
    }
    let specials: Vec<AddedToken> = TINY_SPECIAL_ORDER
        .iter()
        .map(|t| AddedToken::from(t.to_string(), true))
        .collect();
    tok.add_special_tokens(&specials);
    let q = QwenTokenizer::from_tokenizer(tok)?;
    if q.vocab_size() != total_vocab {
        bail!(
            "tiny tokenizer has {} ids, expected {total_vocab}",
            q.vocab_size()
        );
    }
    Ok(q)
}
