//! LoRA adapters in the PEFT layout: `adapter_config.json` + `adapter_model.safetensors` with
//! PEFT key names, written and read so that an adapter moves between fantasyvln and
//! transformers + peft in both directions.
//!
//! Keys (task type `CAUSAL_LM`, prefix `base_model.model.`), for the in-memory module names of
//! transformers >= 4.52 ([`PeftLayout::Nested`], the default):
//! `base_model.model.model.language_model.layers.{i}.self_attn.q_proj.lora_A.weight` `[r, in]`,
//! `….lora_B.weight` `[out, r]`; older transformers ([`PeftLayout::Legacy`]) drop
//! `language_model.`. Both are accepted on reading. The new token rows are stored as PEFT
//! "trainable tokens" (`trainable_token_indices` in the config):
//! `base_model.model.model.language_model.embed_tokens.token_adapter.trainable_tokens_delta`
//! and `base_model.model.lm_head.token_adapter.trainable_tokens_delta`, `[n_new, hidden]`, holding
//! the full values of the rows listed in `trainable_token_indices` (PEFT copies them over the
//! base rows in forward).
//!
//! The files: `save` (writing an adapter directory), `load` (reading one and attaching it to a
//! model); this one holds the file names and the mapping between checkpoint paths and PEFT
//! module names.

use serde_json::{json, Value};

use crate::lora::LoraConfig;

mod load;
mod save;

pub use load::{read_adapter, LoadedAdapter, PeftConfig};
pub use save::{save_adapter, save_model_adapter, TokenRowsRef};

/// File name of the adapter config.
pub const ADAPTER_CONFIG: &str = "adapter_config.json";
/// File name of the adapter weights.
pub const ADAPTER_WEIGHTS: &str = "adapter_model.safetensors";

/// Which in-memory module names the PEFT keys use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PeftLayout {
    /// transformers >= 4.52: `model.language_model.*`, `model.visual.*`.
    #[default]
    Nested,
    /// older transformers: `model.*`, `visual.*` (the on-disk checkpoint names).
    Legacy,
}

/// PEFT module name of a checkpoint path (`model.layers.0.self_attn.q_proj` →
/// `model.language_model.layers.0.self_attn.q_proj` in the nested layout).
pub fn peft_module_name(checkpoint_path: &str, layout: PeftLayout) -> String {
    match layout {
        PeftLayout::Legacy => checkpoint_path.to_string(),
        PeftLayout::Nested => {
            if let Some(rest) = checkpoint_path.strip_prefix("model.") {
                if rest.starts_with("language_model.") || rest.starts_with("visual.") {
                    checkpoint_path.to_string()
                } else {
                    format!("model.language_model.{rest}")
                }
            } else if let Some(rest) = checkpoint_path.strip_prefix("visual.") {
                format!("model.visual.{rest}")
            } else {
                checkpoint_path.to_string()
            }
        }
    }
}

/// Checkpoint path of a PEFT module name (either layout; the `base_model.model.` prefix is
/// optional).
pub fn checkpoint_path(peft_module: &str) -> String {
    let m = peft_module
        .strip_prefix("base_model.model.")
        .unwrap_or(peft_module);
    if let Some(rest) = m.strip_prefix("model.language_model.") {
        format!("model.{rest}")
    } else if let Some(rest) = m.strip_prefix("model.visual.") {
        format!("visual.{rest}")
    } else {
        m.to_string()
    }
}

/// The PEFT `target_modules` value for a config: `"all-linear"` as such, else a regex (full match, as PEFT applies it) over
/// the language-model layers in both layouts, or the plain suffix list when the vision tower is
/// included.
pub fn target_modules_value(cfg: &LoraConfig) -> Value {
    if cfg.target_modules == ["all-linear"] {
        // PEFT takes this one as a plain string, not a list.
        json!("all-linear")
    } else if cfg.include_vision {
        json!(cfg.target_modules)
    } else {
        let alts: Vec<String> = cfg.target_modules.iter().map(|t| regex_escape(t)).collect();
        json!(format!(
            r"^(?:model\.language_model|model)\.layers\.\d+\.(?:self_attn|mlp)\.(?:{})$",
            alts.join("|")
        ))
    }
}

fn regex_escape(s: &str) -> String {
    s.chars()
        .flat_map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' {
                vec![c]
            } else {
                vec!['\\', c]
            }
        })
        .collect()
}
