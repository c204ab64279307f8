//! `config.json` of a Qwen2.5-VL checkpoint, read in the three layouts seen in the wild:
//! the hub's flat layout (LM fields at the top level, `rope_scaling`), the nested layout written
//! by transformers 4.57 (`text_config` with `rope_scaling`, `vision_config.in_channels`) and the
//! nested layout of transformers 5 (`text_config.rope_parameters`).

use anyhow::{anyhow, bail, Context, Result};
use serde_json::Value;
use std::path::Path;

/// Language-model (Qwen2 decoder) hyper-parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct TextConfig {
    /// Vocabulary size (rows of `embed_tokens`).
    pub vocab_size: usize,
    /// Hidden width.
    pub hidden_size: usize,
    /// MLP inner width.
    pub intermediate_size: usize,
    /// Number of decoder layers.
    pub num_hidden_layers: usize,
    /// Query heads.
    pub num_attention_heads: usize,
    /// Key/value heads (GQA).
    pub num_key_value_heads: usize,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f64,
    /// RoPE base.
    pub rope_theta: f64,
    /// M-RoPE sections (t, h, w) in frequency pairs; sums to `head_dim / 2`.
    pub mrope_section: Vec<usize>,
    /// Maximum positions (informational).
    pub max_position_embeddings: usize,
    /// Whether `lm_head` shares `embed_tokens`.
    pub tie_word_embeddings: bool,
}

impl TextConfig {
    /// Per-head width, `hidden_size / num_attention_heads`.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

/// Vision tower hyper-parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    /// Number of blocks.
    pub depth: usize,
    /// Hidden width.
    pub hidden_size: usize,
    /// SwiGLU inner width.
    pub intermediate_size: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Input channels (3).
    pub in_channels: usize,
    /// Output width of the merger (= LM hidden size).
    pub out_hidden_size: usize,
    /// Patch side in pixels (14).
    pub patch_size: usize,
    /// Merge side (2).
    pub spatial_merge_size: usize,
    /// Frames per temporal patch (2).
    pub temporal_patch_size: usize,
    /// Attention window side in pixels (112).
    pub window_size: usize,
    /// Blocks that use full (per image) attention instead of window attention.
    pub fullatt_block_indexes: Vec<usize>,
    /// Temporal positions per second (videos).
    pub tokens_per_second: f64,
}

impl VisionConfig {
    /// Per-head width.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }
    /// Values in one row of `pixel_values`: `in_channels * temporal_patch_size * patch_size²`.
    pub fn patch_dim(&self) -> usize {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }
    /// Patches merged into one LM token (`spatial_merge_size²`).
    pub fn merge_unit(&self) -> usize {
        self.spatial_merge_size * self.spatial_merge_size
    }
}

/// The whole model configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Language model.
    pub text: TextConfig,
    /// Vision tower.
    pub vision: VisionConfig,
    /// `<|image_pad|>` id.
    pub image_token_id: u32,
    /// `<|video_pad|>` id.
    pub video_token_id: u32,
    /// `<|vision_start|>` id.
    pub vision_start_token_id: u32,
    /// `<|vision_end|>` id.
    pub vision_end_token_id: u32,
}

fn req<'a>(obj: &'a Value, key: &str, ctx: &str) -> Result<&'a Value> {
    obj.get(key)
        .filter(|v| !v.is_null())
        .ok_or_else(|| anyhow!("missing field `{key}` in {ctx}"))
}

fn req_usize(obj: &Value, key: &str, ctx: &str) -> Result<usize> {
    let v = req(obj, key, ctx)?;
    v.as_u64()
        .and_then(|x| usize::try_from(x).ok())
        .ok_or_else(|| anyhow!("field `{key}` in {ctx} must be a non-negative integer, got {v}"))
}

fn req_f64(obj: &Value, key: &str, ctx: &str) -> Result<f64> {
    let v = req(obj, key, ctx)?;
    v.as_f64()
        .ok_or_else(|| anyhow!("field `{key}` in {ctx} must be a number, got {v}"))
}

fn usize_list(v: &Value, key: &str, ctx: &str) -> Result<Vec<usize>> {
    let arr = v
        .as_array()
        .ok_or_else(|| anyhow!("field `{key}` in {ctx} must be a list, got {v}"))?;
    arr.iter()
        .map(|x| {
            x.as_u64()
                .map(|x| x as usize)
                .ok_or_else(|| anyhow!("field `{key}` in {ctx}: bad entry {x}"))
        })
        .collect()
}

fn opt_bool(obj: &Value, key: &str) -> Option<bool> {
    obj.get(key).and_then(|v| v.as_bool())
}

impl Config {
    /// Reads `config.json` from `path` (a file, or a directory holding `config.json`).
    pub fn from_path(path: &Path) -> Result<Self> {
        let file = if path.is_dir() {
            path.join("config.json")
        } else {
            path.to_path_buf()
        };
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("reading {}", file.display()))?;
        Self::from_json_str(&text).with_context(|| format!("parsing {}", file.display()))
    }

    /// Parses a config from JSON text (any of the three layouts).
    pub fn from_json_str(text: &str) -> Result<Self> {
        let root: Value = serde_json::from_str(text).context("config is not valid JSON")?;
        Self::from_value(&root)
    }

    /// Parses a config from a JSON value (any of the three layouts).
    pub fn from_value(root: &Value) -> Result<Self> {
        if !root.is_object() {
            bail!("config must be a JSON object");
        }
        let (tc, tctx) = match root.get("text_config").filter(|v| v.is_object()) {
            Some(t) => (t, "text_config"),
            None => (root, "config (top level)"),
        };
        // rope: v5 `rope_parameters`, else `rope_scaling` + `rope_theta`.
        let (mrope_section, rope_theta) =
            if let Some(rp) = tc.get("rope_parameters").filter(|v| v.is_object()) {
                let ms = usize_list(
                    req(rp, "mrope_section", "text rope_parameters")?,
                    "mrope_section",
                    "rope_parameters",
                )?;
                let theta = match rp.get("rope_theta").and_then(|v| v.as_f64()) {
                    Some(t) => t,
                    None => req_f64(tc, "rope_theta", tctx)?,
                };
                (ms, theta)
            } else {
                let rs = req(tc, "rope_scaling", tctx)?;
                let ms = usize_list(
                    req(rs, "mrope_section", &format!("{tctx}.rope_scaling"))?,
                    "mrope_section",
                    "rope_scaling",
                )?;
                (ms, req_f64(tc, "rope_theta", tctx)?)
            };
        let tie = opt_bool(root, "tie_word_embeddings")
            .or_else(|| opt_bool(tc, "tie_word_embeddings"))
            .unwrap_or(false);
        let text = TextConfig {
            vocab_size: req_usize(tc, "vocab_size", tctx)?,
            hidden_size: req_usize(tc, "hidden_size", tctx)?,
            intermediate_size: req_usize(tc, "intermediate_size", tctx)?,
            num_hidden_layers: req_usize(tc, "num_hidden_layers", tctx)?,
            num_attention_heads: req_usize(tc, "num_attention_heads", tctx)?,
            num_key_value_heads: req_usize(tc, "num_key_value_heads", tctx)?,
            rms_norm_eps: req_f64(tc, "rms_norm_eps", tctx)?,
            rope_theta,
            mrope_section,
            max_position_embeddings: tc
                .get("max_position_embeddings")
                .and_then(|v| v.as_u64())
                .unwrap_or(32768) as usize,
            tie_word_embeddings: tie,
        };
        let vc = req(root, "vision_config", "config")?;
        let vctx = "vision_config";
        let in_channels = match vc
            .get("in_channels")
            .or_else(|| vc.get("in_chans"))
            .and_then(|v| v.as_u64())
        {
            Some(c) => c as usize,
            None => bail!("missing field `in_channels` (or `in_chans`) in vision_config"),
        };
        let vision = VisionConfig {
            depth: req_usize(vc, "depth", vctx)?,
            hidden_size: req_usize(vc, "hidden_size", vctx)?,
            intermediate_size: req_usize(vc, "intermediate_size", vctx)?,
            num_heads: req_usize(vc, "num_heads", vctx)?,
            in_channels,
            out_hidden_size: req_usize(vc, "out_hidden_size", vctx)?,
            patch_size: req_usize(vc, "patch_size", vctx)?,
            spatial_merge_size: req_usize(vc, "spatial_merge_size", vctx)?,
            temporal_patch_size: req_usize(vc, "temporal_patch_size", vctx)?,
            window_size: req_usize(vc, "window_size", vctx)?,
            fullatt_block_indexes: usize_list(
                req(vc, "fullatt_block_indexes", vctx)?,
                "fullatt_block_indexes",
                vctx,
            )?,
            tokens_per_second: vc
                .get("tokens_per_second")
                .and_then(|v| v.as_f64())
                .unwrap_or(2.0),
        };
        let id = |k: &str| -> Result<u32> {
            let v = root
                .get(k)
                .or_else(|| tc.get(k))
                .ok_or_else(|| anyhow!("missing field `{k}` in config"))?;
            v.as_u64()
                .and_then(|x| u32::try_from(x).ok())
                .ok_or_else(|| anyhow!("field `{k}` must be a token id (0..2^32), got {v}"))
        };
        let cfg = Config {
            text,
            vision,
            image_token_id: id("image_token_id")?,
            video_token_id: id("video_token_id")?,
            vision_start_token_id: id("vision_start_token_id")?,
            vision_end_token_id: id("vision_end_token_id")?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the shape constraints the model relies on: every size within its bound (so
    /// nothing divides by zero or allocates without limit), every float finite and positive,
    /// and the divisibilities below. Errors name the field and its value.
    pub fn validate(&self) -> Result<()> {
        let t = &self.text;
        let v = &self.vision;
        for (field, value, max) in [
            ("vocab_size", t.vocab_size, 1 << 22),
            ("hidden_size", t.hidden_size, 1 << 16),
            ("intermediate_size", t.intermediate_size, 1 << 18),
            ("num_hidden_layers", t.num_hidden_layers, 1024),
            ("num_attention_heads", t.num_attention_heads, 1024),
            ("num_key_value_heads", t.num_key_value_heads, 1024),
            (
                "max_position_embeddings",
                t.max_position_embeddings,
                1 << 24,
            ),
            ("vision_config.depth", v.depth, 1024),
            ("vision_config.hidden_size", v.hidden_size, 1 << 16),
            (
                "vision_config.intermediate_size",
                v.intermediate_size,
                1 << 18,
            ),
            ("vision_config.num_heads", v.num_heads, 1024),
            ("vision_config.in_channels", v.in_channels, 16),
            ("vision_config.patch_size", v.patch_size, 1024),
            ("vision_config.spatial_merge_size", v.spatial_merge_size, 64),
            (
                "vision_config.temporal_patch_size",
                v.temporal_patch_size,
                64,
            ),
            ("vision_config.window_size", v.window_size, 1 << 16),
        ] {
            if !(1..=max).contains(&value) {
                bail!("config field `{field}` = {value} is out of range (1..={max})");
            }
        }
        for (field, value) in [
            ("rms_norm_eps", t.rms_norm_eps),
            ("rope_theta", t.rope_theta),
            ("vision_config.tokens_per_second", v.tokens_per_second),
        ] {
            if !(value.is_finite() && value > 0.0) {
                bail!("config field `{field}` = {value} must be a finite number > 0");
            }
        }
        if let Some(&s) = t.mrope_section.iter().find(|&&s| s > 1 << 16) {
            bail!("config field `mrope_section` entry {s} is out of range");
        }
        if t.num_attention_heads == 0 || !t.hidden_size.is_multiple_of(t.num_attention_heads) {
            bail!(
                "text hidden_size {} is not divisible by num_attention_heads {}",
                t.hidden_size,
                t.num_attention_heads
            );
        }
        if t.num_key_value_heads == 0
            || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads)
        {
            bail!(
                "num_attention_heads {} is not divisible by num_key_value_heads {}",
                t.num_attention_heads,
                t.num_key_value_heads
            );
        }
        if t.mrope_section.len() != 3 || t.mrope_section.iter().sum::<usize>() * 2 != t.head_dim() {
            bail!(
                "mrope_section {:?} must have 3 entries summing to head_dim/2 = {}",
                t.mrope_section,
                t.head_dim() / 2
            );
        }
        if v.num_heads == 0
            || !v.hidden_size.is_multiple_of(v.num_heads)
            || !v.head_dim().is_multiple_of(4)
        {
            bail!(
                "vision hidden_size {} / num_heads {} must give a head_dim divisible by 4",
                v.hidden_size,
                v.num_heads
            );
        }
        if v.out_hidden_size != t.hidden_size {
            bail!(
                "vision out_hidden_size {} != text hidden_size {}",
                v.out_hidden_size,
                t.hidden_size
            );
        }
        if let Some(&b) = v.fullatt_block_indexes.iter().find(|&&b| b >= v.depth) {
            bail!(
                "fullatt_block_indexes entry {b} >= vision depth {}",
                v.depth
            );
        }
        let win = v.window_size / v.spatial_merge_size / v.patch_size;
        if win == 0 {
            bail!(
                "window_size {} too small for patch {} x merge {}",
                v.window_size,
                v.patch_size,
                v.spatial_merge_size
            );
        }
        for (k, id) in [
            ("image_token_id", self.image_token_id),
            ("vision_start_token_id", self.vision_start_token_id),
        ] {
            if id as usize >= t.vocab_size {
                bail!("{k} {id} is outside the vocabulary of {}", t.vocab_size);
            }
        }
        Ok(())
    }
}
