//! Linear layers with optional LoRA adapters (PEFT semantics: `y = x W^T + b + s * drop(x) A^T B^T`
//! with `s = alpha / r`, or `alpha / sqrt(r)` for rsLoRA).
//!
//! Every linear layer of the model is a [`LoraLinear`], so adapters can be attached, merged and
//! saved without touching the model code. Without an adapter it is a plain linear layer.
//!
//! The adapter matrices are [`Var`]s kept in f32 (so optimiser moments are f32) and cast to the
//! activation dtype inside [`LoraLinear::forward`]; the base weight is a plain [`Tensor`] and hence
//! frozen (candle only tracks gradients that lead to a `Var`).

use anyhow::{bail, Context};
use candle_core::{DType, Result, Tensor, Var};
use rand::{Rng, SeedableRng};

/// The linear-layer names of the language model that LoRA targets by default (PEFT suffix names).
pub const DEFAULT_TARGET_MODULES: [&str; 7] = [
    "q_proj",
    "k_proj",
    "v_proj",
    "o_proj",
    "gate_proj",
    "up_proj",
    "down_proj",
];

/// LoRA hyper-parameters (the fields of PEFT's `LoraConfig` that fantasyvln uses).
#[derive(Debug, Clone, PartialEq)]
pub struct LoraConfig {
    /// Rank `r` of the adapter.
    pub r: usize,
    /// `lora_alpha`; the adapter output is scaled by `alpha / r` (or `alpha / sqrt(r)`).
    pub alpha: f64,
    /// Dropout probability applied to the adapter input in training mode.
    pub dropout: f64,
    /// Module name suffixes to adapt (e.g. `q_proj`), matched against the last path component.
    pub target_modules: Vec<String>,
    /// Adapt the vision tower too (`visual.*`); FantasyVLN keeps it frozen (default false).
    pub include_vision: bool,
    /// rsLoRA scaling `alpha / sqrt(r)` instead of `alpha / r`.
    pub use_rslora: bool,
}

impl Default for LoraConfig {
    /// FantasyVLN's setting: rank 32, alpha 64, dropout 0.05, all linear layers of the language model.
    fn default() -> Self {
        Self {
            r: 32,
            alpha: 64.0,
            dropout: 0.05,
            target_modules: DEFAULT_TARGET_MODULES
                .iter()
                .map(|s| s.to_string())
                .collect(),
            include_vision: false,
            use_rslora: false,
        }
    }
}

impl LoraConfig {
    /// The adapter scale `alpha / r` (or `alpha / sqrt(r)` with rsLoRA).
    pub fn scale(&self) -> f64 {
        scale_for(self.alpha, self.r, self.use_rslora)
    }

    /// Checks the hyper-parameters (rank > 0, dropout in `[0, 1)`, at least one target).
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.r == 0 {
            bail!("LoRA rank r must be > 0");
        }
        if !(0.0..1.0).contains(&self.dropout) {
            bail!("LoRA dropout must be in [0, 1), got {}", self.dropout);
        }
        if !self.alpha.is_finite() {
            bail!("LoRA alpha must be finite, got {}", self.alpha);
        }
        if self.target_modules.is_empty() {
            bail!("LoRA target_modules is empty");
        }
        Ok(())
    }

    /// Whether the linear layer at checkpoint path `name` (e.g. `model.layers.0.self_attn.q_proj`)
    /// is a target: its last path component is in `target_modules`, and it belongs to the
    /// language model unless `include_vision` is set. `lm_head` is never a target (as PEFT's
    /// `all-linear`).
    pub fn targets(&self, name: &str) -> bool {
        if name == "lm_head" || name.ends_with(".lm_head") {
            return false;
        }
        let is_vision = name.starts_with("visual.") || name.starts_with("model.visual.");
        if is_vision && !self.include_vision {
            return false;
        }
        let last = name.rsplit('.').next().unwrap_or(name);
        self.target_modules
            .iter()
            .any(|t| t == last || t == "all-linear")
    }
}

/// `alpha / r`, or `alpha / sqrt(r)` for rsLoRA.
pub fn scale_for(alpha: f64, r: usize, use_rslora: bool) -> f64 {
    if use_rslora {
        alpha / (r as f64).sqrt()
    } else {
        alpha / r as f64
    }
}

/// The trainable low-rank pair of one linear layer.
#[derive(Debug, Clone)]
pub struct LoraAdapter {
    /// `lora_A.weight`, shape `[r, in]`, f32.
    pub a: Var,
    /// `lora_B.weight`, shape `[out, r]`, f32 (zero-initialised, as PEFT does).
    pub b: Var,
    /// `alpha / r` (or `alpha / sqrt(r)`).
    pub scale: f64,
    /// Dropout probability on the adapter input (training mode only).
    pub dropout: f64,
    /// Training mode: dropout active.
    pub training: bool,
    /// Frozen: the adapter is applied but receives no gradient.
    pub frozen: bool,
    /// The adapter has been folded into the base weight ([`LoraLinear::merge`]); forward skips it.
    pub merged: bool,
}

impl LoraAdapter {
    /// Rank of the adapter.
    pub fn rank(&self) -> usize {
        self.a.as_tensor().dim(0).unwrap_or(0)
    }

    /// `scale * B A` in f32, shape `[out, in]`.
    pub fn delta_weight(&self) -> Result<Tensor> {
        self.b.as_tensor().matmul(self.a.as_tensor())? * self.scale
    }

    /// The adapter's output `scale * drop(x) A^T B^T` (dropout in training mode only).
    fn delta(&self, x: &Tensor) -> Result<Tensor> {
        let a = self.factor(&self.a, x.dtype())?;
        let b = self.factor(&self.b, x.dtype())?;
        let xin = if self.training && self.dropout > 0.0 {
            candle_nn::ops::dropout(x, self.dropout as f32)?
        } else {
            x.clone()
        };
        let low = xin.broadcast_matmul(&a.t()?)?;
        low.broadcast_matmul(&b.t()?)? * self.scale
    }

    fn factor(&self, v: &Var, dtype: DType) -> Result<Tensor> {
        let t = if self.frozen {
            v.as_tensor().detach()
        } else {
            v.as_tensor().clone()
        };
        t.to_dtype(dtype)
    }
}

/// The linear layer at `vb`'s path: `weight` `[out, inp]` and, with `bias`, `bias` `[out]`.
pub fn linear(
    vb: &candle_nn::VarBuilder,
    out: usize,
    inp: usize,
    bias: bool,
) -> anyhow::Result<LoraLinear> {
    let weight = vb.get((out, inp), "weight")?;
    let bias = if bias {
        Some(vb.get(out, "bias")?)
    } else {
        None
    };
    Ok(LoraLinear::new(weight, bias))
}

/// A linear layer `x W^T + b`, optionally with a LoRA adapter.
#[derive(Debug, Clone)]
pub struct LoraLinear {
    /// Base weight `[out, in]` (frozen: a plain tensor, never a `Var`).
    pub weight: Tensor,
    /// Optional bias `[out]`.
    pub bias: Option<Tensor>,
    /// The adapter, if attached.
    pub adapter: Option<LoraAdapter>,
}

impl LoraLinear {
    /// A plain linear layer.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            weight,
            bias,
            adapter: None,
        }
    }

    /// Input features (`in`).
    pub fn in_features(&self) -> Result<usize> {
        self.weight.dim(1)
    }

    /// Output features (`out`).
    pub fn out_features(&self) -> Result<usize> {
        self.weight.dim(0)
    }

    /// Applies the layer to `x` of shape `[..., in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.broadcast_matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        match &self.adapter {
            Some(ad) if !ad.merged => y + ad.delta(x)?,
            _ => Ok(y),
        }
    }

    /// [`LoraLinear::forward`] on `x` `[..., in]` as fused CPU f32 nodes
    /// ([`crate::fused`]): the base product never gets a weight gradient, and a trainable
    /// adapter without dropout is part of the same node. A base weight that carries a graph
    /// (merged from trainable factors) takes the composed path, which keeps its gradient.
    pub fn forward_fused(&self, x: &Tensor) -> Result<Tensor> {
        if self.weight.track_op() || self.bias.as_ref().is_some_and(|b| b.track_op()) {
            return self.forward(x);
        }
        let bias = self.bias.as_ref();
        match &self.adapter {
            Some(ad) if !(ad.merged || ad.frozen || (ad.training && ad.dropout > 0.0)) => {
                crate::fused::lora_linear(
                    x,
                    &self.weight,
                    bias,
                    ad.a.as_tensor(),
                    ad.b.as_tensor(),
                    ad.scale,
                )
            }
            Some(ad) if !ad.merged => {
                crate::fused::frozen_linear(x, &self.weight, bias)? + ad.delta(x)?
            }
            _ => crate::fused::frozen_linear(x, &self.weight, bias),
        }
    }

    /// Attaches a fresh adapter initialised as PEFT does: `A ~ U(-1/sqrt(in), 1/sqrt(in))`
    /// (kaiming-uniform with `a = sqrt(5)`), `B = 0`. `seed` makes the init reproducible.
    /// Errors if an adapter is already attached.
    pub fn attach_adapter(&mut self, cfg: &LoraConfig, seed: u64) -> anyhow::Result<()> {
        cfg.validate()?;
        if self.adapter.is_some() {
            bail!("layer already has a LoRA adapter");
        }
        let (out, inp) = self
            .weight
            .dims2()
            .context("LoRA base weight must be 2-D")?;
        let dev = self.weight.device();
        let bound = 1.0 / (inp as f64).sqrt();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let a: Vec<f32> = (0..cfg.r * inp)
            .map(|_| rng.random_range(-bound..bound) as f32)
            .collect();
        let a = Var::from_tensor(&Tensor::from_vec(a, (cfg.r, inp), dev)?)?;
        let b = Var::zeros((out, cfg.r), DType::F32, dev)?;
        self.adapter = Some(LoraAdapter {
            a,
            b,
            scale: cfg.scale(),
            dropout: cfg.dropout,
            training: false,
            frozen: false,
            merged: false,
        });
        Ok(())
    }

    /// Attaches an adapter from given factors `a [r, in]`, `b [out, r]` (stored as f32 Vars).
    pub fn set_adapter(
        &mut self,
        a: &Tensor,
        b: &Tensor,
        scale: f64,
        dropout: f64,
    ) -> anyhow::Result<()> {
        let (out, inp) = self
            .weight
            .dims2()
            .context("LoRA base weight must be 2-D")?;
        let (r, ain) = a.dims2().context("lora_A must be 2-D")?;
        let (bout, br) = b.dims2().context("lora_B must be 2-D")?;
        if ain != inp || bout != out || br != r {
            bail!(
                "LoRA shapes do not fit the layer [out {out}, in {inp}]: lora_A {:?}, lora_B {:?}",
                a.dims(),
                b.dims()
            );
        }
        let dev = self.weight.device();
        let a = Var::from_tensor(&a.to_device(dev)?.to_dtype(DType::F32)?)?;
        let b = Var::from_tensor(&b.to_device(dev)?.to_dtype(DType::F32)?)?;
        self.adapter = Some(LoraAdapter {
            a,
            b,
            scale,
            dropout,
            training: false,
            frozen: false,
            merged: false,
        });
        Ok(())
    }

    /// Folds the adapter into the base weight: `W <- W + s B A` (computed in f32, stored in the
    /// weight's dtype). Forward then skips the adapter. No-op without an adapter or when merged.
    pub fn merge(&mut self) -> Result<()> {
        if let Some(ad) = self.adapter.as_mut() {
            if !ad.merged {
                let w = self.weight.to_dtype(DType::F32)?;
                let w = (w + ad.delta_weight()?)?;
                self.weight = w.to_dtype(self.weight.dtype())?;
                ad.merged = true;
            }
        }
        Ok(())
    }

    /// Undoes [`LoraLinear::merge`]: `W <- W - s B A`. No-op when not merged.
    pub fn unmerge(&mut self) -> Result<()> {
        if let Some(ad) = self.adapter.as_mut() {
            if ad.merged {
                let w = self.weight.to_dtype(DType::F32)?;
                let w = (w - ad.delta_weight()?)?;
                self.weight = w.to_dtype(self.weight.dtype())?;
                ad.merged = false;
            }
        }
        Ok(())
    }

    /// Removes the adapter, merging it first when `merge` is true (for serving a merged model).
    pub fn take_adapter(&mut self, merge: bool) -> Result<Option<LoraAdapter>> {
        if merge {
            self.merge()?;
        } else {
            self.unmerge()?;
        }
        Ok(self.adapter.take())
    }

    /// Freezes (`true`) or unfreezes the adapter: a frozen adapter is still applied but its
    /// factors are detached from the graph.
    pub fn set_frozen(&mut self, frozen: bool) {
        if let Some(ad) = self.adapter.as_mut() {
            ad.frozen = frozen;
        }
    }

    /// Switches dropout on (`true`, training) or off (evaluation).
    pub fn set_training(&mut self, training: bool) {
        if let Some(ad) = self.adapter.as_mut() {
            ad.training = training;
        }
    }
}

/// A stable 64-bit seed for the layer `name` derived from a global `seed` (FNV-1a of the name),
/// so adapter init does not depend on the order layers are visited in.
pub fn layer_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Attaches fresh adapters (see [`LoraLinear::attach_adapter`]) to every layer whose name
/// [`LoraConfig::targets`]. `layers` yields `(checkpoint path, layer)` pairs, e.g. from the
/// model's linear-layer visitor. Returns the names of the adapted layers; errors if none matched.
pub fn apply_lora<'a, S, I>(layers: I, cfg: &LoraConfig, seed: u64) -> anyhow::Result<Vec<String>>
where
    S: AsRef<str>,
    I: IntoIterator<Item = (S, &'a mut LoraLinear)>,
{
    cfg.validate()?;
    let mut adapted = Vec::new();
    for (name, layer) in layers {
        let name = name.as_ref();
        if cfg.targets(name) {
            layer
                .attach_adapter(cfg, layer_seed(seed, name))
                .with_context(|| format!("attaching LoRA to {name}"))?;
            adapted.push(name.to_string());
        }
    }
    if adapted.is_empty() {
        bail!(
            "LoRA target_modules {:?} matched no linear layer",
            cfg.target_modules
        );
    }
    Ok(adapted)
}
