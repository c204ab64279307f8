//! Reading an adapter directory in the PEFT layout (either key layout; the unsupported PEFT
//! options are refused by name) and attaching it to a model: the LoRA factors to the linear
//! layers, the trainable tokens to `embed_tokens` / `lm_head`.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context};
use candle_core::{DType, Device, Tensor};
use serde_json::Value;

use super::{checkpoint_path, ADAPTER_CONFIG, ADAPTER_WEIGHTS};
use crate::lora::{scale_for, LoraConfig, LoraLinear};
use crate::vocab::TokenRows;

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
