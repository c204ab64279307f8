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

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{anyhow, bail, Context};
use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};

use crate::lora::{scale_for, LoraConfig, LoraLinear};
use crate::tokenizer::write_atomic;
use crate::vocab::TokenRows;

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

/// The hyper-parameters read from `adapter_config.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct PeftConfig {
    /// `r` (the default rank; per-layer ranks come from the tensor shapes).
    pub r: usize,
    /// `lora_alpha`.
    pub alpha: f64,
    /// `lora_dropout`.
    pub dropout: f64,
    /// `use_rslora`.
    pub use_rslora: bool,
    /// `target_modules` as written (a list or a regex string).
    pub target_modules: Value,
    /// `base_model_name_or_path`.
    pub base_model_name_or_path: Option<String>,
    /// `trainable_token_indices` per module (`embed_tokens`, `lm_head`).
    pub trainable_token_indices: BTreeMap<String, Vec<usize>>,
}

/// A PEFT adapter read from disk.
#[derive(Debug, Clone)]
pub struct LoadedAdapter {
    /// The config.
    pub config: PeftConfig,
    /// `(lora_A [r, in], lora_B [out, r])` per checkpoint path of the adapted layer.
    pub lora: BTreeMap<String, (Tensor, Tensor)>,
    /// Trainable token rows per module (`embed_tokens`, `lm_head`): indices and values.
    pub token_rows: BTreeMap<String, (Vec<usize>, Tensor)>,
}

fn field<'a>(cfg: &'a Value, name: &str, file: &Path) -> anyhow::Result<&'a Value> {
    cfg.get(name)
        .ok_or_else(|| anyhow!("{}: missing field `{name}`", file.display()))
}

fn parse_config(text: &str, file: &Path) -> anyhow::Result<PeftConfig> {
    let v: Value =
        serde_json::from_str(text).with_context(|| format!("parsing {}", file.display()))?;
    let peft_type = field(&v, "peft_type", file)?.as_str().unwrap_or("");
    if peft_type != "LORA" {
        bail!(
            "{}: peft_type is {peft_type:?}, only \"LORA\" is supported",
            file.display()
        );
    }
    let r = field(&v, "r", file)?
        .as_u64()
        .filter(|&r| r > 0)
        .ok_or_else(|| anyhow!("{}: field `r` must be a positive integer", file.display()))?
        as usize;
    let alpha = field(&v, "lora_alpha", file)?
        .as_f64()
        .ok_or_else(|| anyhow!("{}: field `lora_alpha` must be a number", file.display()))?;
    let dropout = v.get("lora_dropout").and_then(Value::as_f64).unwrap_or(0.0);
    let flag = |k: &str| v.get(k).and_then(Value::as_bool).unwrap_or(false);
    if flag("use_dora") {
        bail!("{}: use_dora = true is not supported", file.display());
    }
    if flag("fan_in_fan_out") {
        bail!("{}: fan_in_fan_out = true is not supported", file.display());
    }
    if let Some(b) = v.get("bias").and_then(Value::as_str) {
        if b != "none" {
            bail!(
                "{}: bias = {b:?} is not supported (only \"none\")",
                file.display()
            );
        }
    }
    for pat in ["rank_pattern", "alpha_pattern"] {
        if v.get(pat)
            .and_then(Value::as_object)
            .map(|o| !o.is_empty())
            .unwrap_or(false)
        {
            bail!("{}: a non-empty `{pat}` is not supported", file.display());
        }
    }
    if v.get("modules_to_save")
        .map(|m| !m.is_null() && m.as_array().map(|a| !a.is_empty()).unwrap_or(true))
        .unwrap_or(false)
    {
        bail!(
            "{}: `modules_to_save` is not supported (use trainable_token_indices)",
            file.display()
        );
    }
    let mut tti = BTreeMap::new();
    match v.get("trainable_token_indices") {
        None | Some(Value::Null) => {}
        Some(Value::Array(a)) => {
            tti.insert("embed_tokens".to_string(), indices(a, file)?);
        }
        Some(Value::Object(o)) => {
            for (k, a) in o {
                let a = a.as_array().ok_or_else(|| {
                    anyhow!(
                        "{}: trainable_token_indices.{k} must be a list",
                        file.display()
                    )
                })?;
                tti.insert(k.clone(), indices(a, file)?);
            }
        }
        Some(_) => bail!(
            "{}: trainable_token_indices must be a list or an object",
            file.display()
        ),
    }
    Ok(PeftConfig {
        r,
        alpha,
        dropout,
        use_rslora: flag("use_rslora"),
        target_modules: v.get("target_modules").cloned().unwrap_or(Value::Null),
        base_model_name_or_path: v
            .get("base_model_name_or_path")
            .and_then(Value::as_str)
            .map(String::from),
        trainable_token_indices: tti,
    })
}

fn indices(a: &[Value], file: &Path) -> anyhow::Result<Vec<usize>> {
    a.iter()
        .map(|x| {
            x.as_u64()
                .map(|x| x as usize)
                .ok_or_else(|| anyhow!("{}: token index {x} is not an integer", file.display()))
        })
        .collect()
}

/// Reads an adapter directory (`adapter_config.json` + `adapter_model.safetensors`).
pub fn read_adapter(dir: impl AsRef<Path>, device: &Device) -> anyhow::Result<LoadedAdapter> {
    let dir = dir.as_ref();
    let cfg_path = dir.join(ADAPTER_CONFIG);
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("reading {}", cfg_path.display()))?;
    let config = parse_config(&text, &cfg_path)?;
    let w_path = dir.join(ADAPTER_WEIGHTS);
    let tensors = candle_core::safetensors::load(&w_path, device)
        .with_context(|| format!("reading {}", w_path.display()))?;
    let mut a_map: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut b_map: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut token_rows = BTreeMap::new();
    for (key, t) in tensors {
        let t = t.to_dtype(DType::F32)?;
        if let Some(m) = key
            .strip_suffix(".lora_A.weight")
            .or_else(|| key.strip_suffix(".lora_A.default.weight"))
        {
            a_map.insert(checkpoint_path(m), t);
        } else if let Some(m) = key
            .strip_suffix(".lora_B.weight")
            .or_else(|| key.strip_suffix(".lora_B.default.weight"))
        {
            b_map.insert(checkpoint_path(m), t);
        } else if let Some(m) = key.strip_suffix(".token_adapter.trainable_tokens_delta") {
            let path = checkpoint_path(m);
            let module = path.rsplit('.').next().unwrap_or(&path).to_string();
            let idx = config
                .trainable_token_indices
                .get(&module)
                .cloned()
                .ok_or_else(|| {
                    anyhow!(
                        "{}: tensor {key} but no trainable_token_indices for {module} in {}",
                        w_path.display(),
                        cfg_path.display()
                    )
                })?;
            let rows = t.dim(0)?;
            if rows != idx.len() {
                bail!(
                    "{}: {key} has {rows} rows but trainable_token_indices.{module} lists {}",
                    w_path.display(),
                    idx.len()
                );
            }
            token_rows.insert(module, (idx, t));
        } else {
            bail!("{}: unexpected tensor {key}", w_path.display());
        }
    }
    let mut lora = BTreeMap::new();
    for (name, a) in a_map {
        let b = b_map
            .remove(&name)
            .ok_or_else(|| anyhow!("{}: {name} has lora_A but no lora_B", w_path.display()))?;
        lora.insert(name, (a, b));
    }
    if let Some(name) = b_map.keys().next() {
        bail!("{}: {name} has lora_B but no lora_A", w_path.display());
    }
    if lora.is_empty() {
        bail!("{}: no LoRA tensors", w_path.display());
    }
    Ok(LoadedAdapter {
        config,
        lora,
        token_rows,
    })
}

impl LoadedAdapter {
    /// Attaches the adapters to the model's linear layers (by checkpoint path); errors if an
    /// adapter names a layer the model does not have or a shape does not fit. Returns how many
    /// layers were adapted.
    pub fn apply<'a, S, I>(&self, layers: I) -> anyhow::Result<usize>
    where
        S: AsRef<str>,
        I: IntoIterator<Item = (S, &'a mut LoraLinear)>,
    {
        let mut seen = 0;
        for (name, layer) in layers {
            let name = name.as_ref();
            if let Some((a, b)) = self.lora.get(name) {
                let r = a.dim(0)?;
                let scale = scale_for(self.config.alpha, r, self.config.use_rslora);
                layer
                    .set_adapter(a, b, scale, self.config.dropout)
                    .with_context(|| format!("adapter for {name}"))?;
                seen += 1;
            }
        }
        if seen != self.lora.len() {
            bail!(
                "the adapter has {} layers but only {seen} exist in the model",
                self.lora.len()
            );
        }
        Ok(seen)
    }

    /// The trainable token rows for `module` (`embed_tokens` or `lm_head`) applied to the base
    /// matrix `base [rows, hidden]`: the indices must be one contiguous range `[n, m)` with
    /// `n <= rows`; the matrix grows to `m` rows if needed. `None` if the adapter has none.
    pub fn token_rows(&self, module: &str, base: &Tensor) -> anyhow::Result<Option<TokenRows>> {
        let Some((idx, vals)) = self.token_rows.get(module) else {
            return Ok(None);
        };
        let first = *idx
            .first()
            .ok_or_else(|| anyhow!("empty trainable_token_indices for {module}"))?;
        if idx.iter().enumerate().any(|(k, &i)| i != first + k) {
            bail!("trainable_token_indices for {module} are not one contiguous range; only new trailing rows are supported");
        }
        let (rows, hidden) = base.dims2()?;
        if first > rows || first == 0 {
            bail!("trainable tokens of {module} start at {first}, outside the base matrix of {rows} rows");
        }
        if vals.dim(1)? != hidden {
            bail!("trainable tokens of {module} have width {} but the model's hidden size is {hidden}", vals.dim(1)?);
        }
        Ok(Some(TokenRows {
            base: base.narrow(0, 0, first)?,
            extra: Some(candle_core::Var::from_tensor(
                &vals.to_device(base.device())?.to_dtype(DType::F32)?,
            )?),
        }))
    }

    /// A [`LoraConfig`] equivalent to the file's (target modules from the adapted layer names).
    pub fn lora_config(&self) -> LoraConfig {
        let mut t: Vec<String> = self
            .lora
            .keys()
            .map(|k| k.rsplit('.').next().unwrap_or(k).to_string())
            .collect();
        t.sort();
        t.dedup();
        LoraConfig {
            r: self.config.r,
            alpha: self.config.alpha,
            dropout: self.config.dropout,
            target_modules: t,
            include_vision: self.lora.keys().any(|k| k.starts_with("visual.")),
            use_rslora: self.config.use_rslora,
        }
    }
}

impl LoadedAdapter {
    /// Loads the adapter into `model`: grows and installs `embed_tokens` / `lm_head` from the
    /// trainable tokens (if any) and attaches the LoRA factors. Returns the extended vocabulary
    /// (to keep training the new rows, or `None` when the adapter has no trainable tokens).
    pub fn load_into(
        &self,
        model: &mut crate::model::Qwen25VL,
    ) -> anyhow::Result<Option<crate::vocab::ExtendedVocab>> {
        let embed = self.token_rows("embed_tokens", model.embed_tokens())?;
        let vocab = match embed {
            None => {
                if self.token_rows.contains_key("lm_head") {
                    bail!("the adapter has trainable lm_head tokens but none for embed_tokens");
                }
                None
            }
            Some(embed_tokens) => {
                let lm_head = if model.is_tied() {
                    None
                } else {
                    let rows = self
                        .token_rows("lm_head", &model.lm_head().weight)?
                        .ok_or_else(|| anyhow!("the model's lm_head is untied but the adapter has no trainable lm_head tokens"))?;
                    if rows.rows() != embed_tokens.rows() {
                        bail!(
                            "trainable tokens: embed_tokens has {} rows, lm_head {}",
                            embed_tokens.rows(),
                            rows.rows()
                        );
                    }
                    Some(rows)
                };
                let v = crate::vocab::ExtendedVocab {
                    embed_tokens,
                    lm_head,
                };
                v.install(model)?;
                Some(v)
            }
        };
        self.apply(model.linears_mut())?;
        Ok(vocab)
    }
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
