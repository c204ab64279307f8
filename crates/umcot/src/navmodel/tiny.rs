//! The `tiny` preset: the built-in architecture (random init, trains on a CPU) with the ids of
//! a tokenizer.

use anyhow::{Context, Result};
use qwen25vl::tokenizer::QwenTokenizer;
use qwen25vl::Config;

use super::tiny_tokenizer;

/// The built-in tiny architecture (random init, trains on a CPU).
pub const TINY_CONFIG: &str = include_str!("../presets/tiny.json");

/// The `tiny` preset's architecture with the ids of the built-in tokenizer.
pub fn tiny_config() -> Result<Config> {
    tiny_config_for(&tiny_tokenizer()?)
}

pub(super) fn tiny_config_for(tok: &QwenTokenizer) -> Result<Config> {
    Config::from_value(&tiny_config_value(tok)?).context("the built-in tiny config")
}

/// The `tiny` architecture as `config.json` text, with the ids of `tok`.
pub(super) fn tiny_config_value(tok: &QwenTokenizer) -> Result<serde_json::Value> {
    let mut v: serde_json::Value =
        serde_json::from_str(TINY_CONFIG).context("the built-in tiny config")?;
    let sp = tok.specials();
    v["vocab_size"] = tok.vocab_size().into();
    v["image_token_id"] = sp.image_pad.into();
    v["video_token_id"] = sp.video_pad.into();
    v["vision_start_token_id"] = sp.vision_start.into();
    v["vision_end_token_id"] = sp.vision_end.into();
    Ok(v)
}
