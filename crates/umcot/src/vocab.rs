//! The FantasyVLN vocabulary: the special tokens the method adds to the base tokenizer.
//!
//! Token order follows Fantasy-AMAP/fantasy-vln `special_tokens/action_and_var_tokens.txt`:
//! `<|stop|> <|forward|> <|left|> <|right|> <|NAV|> <think> </think> <var> </var> <answer>
//! </answer> <textual_think> <visual_think> <no_textual_think> <no_visual_think> <|0|> .. <|4096|>`
//! (4112 tokens). They get consecutive ids starting at `len(tokenizer)`
//! ([`qwen25vl::vocab::extend_tokenizer`]): on the hub Qwen2.5-VL tokenizer (151 665 ids)
//! `<|stop|>` = 151665, `<|forward|>` 151666, `<|left|>` 151667, `<|right|>` 151668, `<|NAV|>`
//! 151669, `<think>` 151670, `</think>` 151671, `<var>` 151672, `</var>` 151673, `<answer>`
//! 151674, `</answer>` 151675, `<textual_think>` 151676, `<visual_think>` 151677,
//! `<no_textual_think>` 151678, `<no_visual_think>` 151679, `<|0|>` 151680 .. `<|4096|>` 155776;
//! the embedding grows to 155 777 rows. On the 600-id tiny tokenizer `<|stop|>` = 600 ..
//! `<|4096|>` = 4711 (4712 rows).

use anyhow::{anyhow, bail};
use qwen25vl::tokenizer::QwenTokenizer;
use qwen25vl::vocab::VocabExtension;

/// The named FantasyVLN tokens, in the upstream order (before the VAR tokens).
pub const FANTASY_NAMED_TOKENS: [&str; 15] = [
    "<|stop|>",
    "<|forward|>",
    "<|left|>",
    "<|right|>",
    "<|NAV|>",
    "<think>",
    "</think>",
    "<var>",
    "</var>",
    "<answer>",
    "</answer>",
    "<textual_think>",
    "<visual_think>",
    "<no_textual_think>",
    "<no_visual_think>",
];

/// Number of VAR code tokens `<|0|>`..`<|4096|>`.
pub const VAR_TOKEN_COUNT: usize = 4097;

/// The name of VAR token `k` (`<|k|>`).
pub fn var_token(k: usize) -> String {
    format!("<|{k}|>")
}

/// All FantasyVLN tokens in the order they are added (15 named + 4097 VAR tokens).
pub fn fantasy_token_list() -> Vec<String> {
    let mut v: Vec<String> = FANTASY_NAMED_TOKENS.iter().map(|s| s.to_string()).collect();
    v.extend((0..VAR_TOKEN_COUNT).map(var_token));
    v
}

/// The ids of the FantasyVLN tokens after vocabulary extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FantasyTokens {
    /// `<|stop|>`.
    pub stop: u32,
    /// `<|forward|>`.
    pub forward: u32,
    /// `<|left|>`.
    pub left: u32,
    /// `<|right|>`.
    pub right: u32,
    /// `<|NAV|>`.
    pub nav: u32,
    /// `<think>`.
    pub think_start: u32,
    /// `</think>`.
    pub think_end: u32,
    /// `<var>`.
    pub var_start: u32,
    /// `</var>`.
    pub var_end: u32,
    /// `<answer>`.
    pub answer_start: u32,
    /// `</answer>`.
    pub answer_end: u32,
    /// `<textual_think>`.
    pub textual_think: u32,
    /// `<visual_think>`.
    pub visual_think: u32,
    /// `<no_textual_think>`.
    pub no_textual_think: u32,
    /// `<no_visual_think>`.
    pub no_visual_think: u32,
    /// Id of `<|0|>`; `<|k|>` is `var_base + k` (checked contiguous).
    pub var_base: u32,
}

impl FantasyTokens {
    /// Looks every FantasyVLN token up in `tok`; errors naming the first missing token, or if
    /// the VAR tokens are not contiguous.
    pub fn from_tokenizer(tok: &QwenTokenizer) -> anyhow::Result<Self> {
        let id = |t: &str| {
            tok.token_to_id(t).ok_or_else(|| {
                anyhow!("tokenizer lacks FantasyVLN token {t} (run vocabulary extension first)")
            })
        };
        let var_base = id("<|0|>")?;
        for k in [1, VAR_TOKEN_COUNT / 2, VAR_TOKEN_COUNT - 1] {
            let got = id(&var_token(k))?;
            if got != var_base + k as u32 {
                bail!(
                    "VAR token <|{k}|> has id {got}, expected {} (not contiguous)",
                    var_base + k as u32
                );
            }
        }
        Ok(Self {
            stop: id("<|stop|>")?,
            forward: id("<|forward|>")?,
            left: id("<|left|>")?,
            right: id("<|right|>")?,
            nav: id("<|NAV|>")?,
            think_start: id("<think>")?,
            think_end: id("</think>")?,
            var_start: id("<var>")?,
            var_end: id("</var>")?,
            answer_start: id("<answer>")?,
            answer_end: id("</answer>")?,
            textual_think: id("<textual_think>")?,
            visual_think: id("<visual_think>")?,
            no_textual_think: id("<no_textual_think>")?,
            no_visual_think: id("<no_visual_think>")?,
            var_base,
        })
    }

    /// The four action ids in upstream order: stop, forward, left, right.
    pub fn action_ids(&self) -> [u32; 4] {
        [self.stop, self.forward, self.left, self.right]
    }

    /// The id of VAR code `k` (`<|k|>`); errors when `k > 4096`.
    pub fn var_id(&self, k: usize) -> anyhow::Result<u32> {
        if k >= VAR_TOKEN_COUNT {
            bail!("VAR code {k} out of range 0..{VAR_TOKEN_COUNT}");
        }
        Ok(self.var_base + k as u32)
    }

    /// The VAR code of an id, if it is a VAR token.
    pub fn var_code(&self, id: u32) -> Option<usize> {
        (id >= self.var_base && id < self.var_base + VAR_TOKEN_COUNT as u32)
            .then(|| (id - self.var_base) as usize)
    }

    /// Gating token pair `(textual, visual)` for a mode.
    pub fn gating(&self, textual: bool, visual: bool) -> [u32; 2] {
        [
            if textual {
                self.textual_think
            } else {
                self.no_textual_think
            },
            if visual {
                self.visual_think
            } else {
                self.no_visual_think
            },
        ]
    }

    /// Name of an id among the named FantasyVLN tokens or `<|k|>` for VAR tokens.
    pub fn name_of(&self, id: u32) -> Option<String> {
        if let Some(k) = self.var_code(id) {
            return Some(var_token(k));
        }
        let ids = [
            self.stop,
            self.forward,
            self.left,
            self.right,
            self.nav,
            self.think_start,
            self.think_end,
            self.var_start,
            self.var_end,
            self.answer_start,
            self.answer_end,
            self.textual_think,
            self.visual_think,
            self.no_textual_think,
            self.no_visual_think,
        ];
        ids.iter()
            .position(|&x| x == id)
            .map(|i| FANTASY_NAMED_TOKENS[i].to_string())
    }
}

/// Adds the FantasyVLN tokens to `tok` (idempotent: already present tokens keep their ids),
/// checks that they form one contiguous range, and returns the extension with their ids.
pub fn extend_tokenizer(
    tok: &mut QwenTokenizer,
) -> anyhow::Result<(VocabExtension, FantasyTokens)> {
    let ext = qwen25vl::vocab::extend_tokenizer(tok, &fantasy_token_list())?;
    Ok((ext, FantasyTokens::from_tokenizer(tok)?))
}
