//! Writing an adapter directory in the PEFT layout: the LoRA factors of the adapted layers and
//! the new token rows as trainable tokens, with the matching `adapter_config.json`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::bail;
use candle_core::{DType, Tensor};
use serde_json::{json, Value};

use super::{peft_module_name, target_modules_value, PeftLayout, ADAPTER_CONFIG, ADAPTER_WEIGHTS};
use crate::lora::{LoraConfig, LoraLinear};
use crate::tokenizer::write_atomic;
use crate::vocab::TokenRows;

/// The new token rows to save with an adapter.
#[derive(Debug, Clone, Copy, Default)]
pub struct TokenRowsRef<'a> {
    /// Extended `embed_tokens`.
    pub embed_tokens: Option<&'a TokenRows>,
    /// Extended `lm_head` (`None` when tied or not extended).
    pub lm_head: Option<&'a TokenRows>,
}

/// Writes an adapter directory in the PEFT layout (both files atomically). `layers` yields the
/// model's linear layers by checkpoint path; those with an unmerged adapter are saved.
pub fn save_adapter<'a, S, I>(
    dir: impl AsRef<Path>,
    cfg: &LoraConfig,
    layers: I,
    rows: TokenRowsRef<'_>,
    base_model_name_or_path: &str,
    layout: PeftLayout,
) -> anyhow::Result<usize>
where
    S: AsRef<str>,
    I: IntoIterator<Item = (S, &'a LoraLinear)>,
{
    let dir = dir.as_ref();
    let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut n = 0;
    for (name, layer) in layers {
        let name = name.as_ref();
        if let Some(ad) = &layer.adapter {
            if ad.merged {
                bail!("layer {name}: the adapter is merged; unmerge before saving");
            }
            let key = format!("base_model.model.{}", peft_module_name(name, layout));
            tensors.insert(
                format!("{key}.lora_A.weight"),
                ad.a.as_tensor().to_dtype(DType::F32)?,
            );
            tensors.insert(
                format!("{key}.lora_B.weight"),
                ad.b.as_tensor().to_dtype(DType::F32)?,
            );
            n += 1;
        }
    }
    if n == 0 {
        bail!("no layer has a LoRA adapter to save");
    }
    let mut trainable = serde_json::Map::new();
    for (module, r) in [
        ("embed_tokens", rows.embed_tokens),
        ("lm_head", rows.lm_head),
    ] {
        let Some(r) = r else { continue };
        let Some(extra) = &r.extra else { continue };
        let path = if module == "embed_tokens" {
            "model.embed_tokens"
        } else {
            "lm_head"
        };
        let key = format!(
            "base_model.model.{}.token_adapter.trainable_tokens_delta",
            peft_module_name(path, layout)
        );
        tensors.insert(key, extra.as_tensor().to_dtype(DType::F32)?);
        let idx: Vec<usize> = (r.n_base()..r.rows()).collect();
        trainable.insert(module.to_string(), json!(idx));
    }
    let config = json!({
        "peft_type": "LORA",
        "task_type": "CAUSAL_LM",
        "base_model_name_or_path": base_model_name_or_path,
        "r": cfg.r,
        "lora_alpha": cfg.alpha,
        "lora_dropout": cfg.dropout,
        "target_modules": target_modules_value(cfg),
        "bias": "none",
        "use_rslora": cfg.use_rslora,
        "use_dora": false,
        "fan_in_fan_out": false,
        "init_lora_weights": true,
        "inference_mode": true,
        "modules_to_save": null,
        "rank_pattern": {},
        "alpha_pattern": {},
        "trainable_token_indices": if trainable.is_empty() { Value::Null } else { Value::Object(trainable) },
    });
    write_atomic(
        &dir.join(ADAPTER_CONFIG),
        serde_json::to_string_pretty(&config)?.as_bytes(),
    )?;
    let weights = dir.join(ADAPTER_WEIGHTS);
    let map: HashMap<String, Tensor> = tensors.into_iter().collect();
    durable::write_atomic_with(&weights, |tmp| {
        Ok(candle_core::safetensors::save(&map, tmp)?)
    })?;
    Ok(n)
}

/// Saves the adapters of `model` (and the new rows of `vocab`) in the PEFT layout.
pub fn save_model_adapter(
    dir: impl AsRef<Path>,
    model: &mut crate::model::Qwen25VL,
    cfg: &LoraConfig,
    vocab: Option<&crate::vocab::ExtendedVocab>,
    base_model_name_or_path: &str,
    layout: PeftLayout,
) -> anyhow::Result<usize> {
    let rows = vocab.map(|v| v.rows_ref()).unwrap_or_default();
    let layers = model.linears_mut();
    save_adapter(
        dir,
        cfg,
        layers.into_iter().map(|(n, l)| (n, &*l)),
        rows,
        base_model_name_or_path,
        layout,
    )
}
