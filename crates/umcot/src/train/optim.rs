//! AdamW with decoupled weight decay, global-norm gradient clipping and the cosine schedule with
//! linear warmup used by FantasyVLN (ms-swift defaults: lr 1e-4, weight decay 0.1, 5% warmup).
//!
//! Written here rather than taken from `candle_nn::AdamW` because a resumable trainer must save
//! and restore the moment estimates exactly; the state is plain named tensors.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use candle_core::{backprop::GradStore, DType, Tensor, Var};

/// Gradients by parameter name; summed across micro-batches for accumulation.
pub type Grads = BTreeMap<String, Tensor>;

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay (applied as `p -= lr * wd * p`).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.1,
        }
    }
}

/// Cosine decay to zero after a linear warmup (transformers' `get_cosine_schedule_with_warmup`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CosineSchedule {
    /// Optimizer steps of linear warmup from 0 to the peak.
    pub warmup_steps: usize,
    /// Total optimizer steps.
    pub total_steps: usize,
}

impl CosineSchedule {
    /// A schedule over `total_steps` with `warmup_ratio` of them warming up (rounded up, as
    /// `math.ceil(total * ratio)` in transformers).
    pub fn with_ratio(total_steps: usize, warmup_ratio: f64) -> Self {
        let warmup_steps = (total_steps as f64 * warmup_ratio).ceil() as usize;
        Self {
            warmup_steps,
            total_steps,
        }
    }

    /// The learning-rate multiplier at optimizer step `step` (0-based, before the update).
    pub fn factor(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return step as f64 / self.warmup_steps.max(1) as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = (step - self.warmup_steps) as f64 / span as f64;
        (0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())).max(0.0)
    }
}

/// One trainable parameter with its moment estimates.
struct Slot {
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// AdamW over a fixed, named set of parameters.
pub struct AdamW {
    cfg: AdamWConfig,
    slots: BTreeMap<String, Slot>,
    /// Number of updates applied so far (the bias-correction step).
    t: usize,
    /// Data-parallel group whose ranks' gradients are averaged before each step (none: one
    /// process).
    collective: Option<Box<dyn super::dist::Collective>>,
}

impl AdamW {
    /// An optimizer over `params` (name -> variable), moments at zero.
    pub fn new(params: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        let mut slots = BTreeMap::new();
        for (name, var) in params {
            let zeros = var.as_tensor().zeros_like()?.to_dtype(DType::F32)?;
            let slot = Slot {
                var,
                m: zeros.clone(),
                v: zeros,
            };
            if slots.insert(name.clone(), slot).is_some() {
                bail!("parameter {name:?} given twice to the optimizer");
            }
        }
        Ok(Self {
            cfg,
            slots,
            t: 0,
            collective: None,
        })
    }

    /// Updates applied so far.
    pub fn steps(&self) -> usize {
        self.t
    }

    /// The parameter names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.slots.keys().map(String::as_str)
    }

    /// Adds the gradients in `store` of the optimised parameters into `acc` (by name).
    pub fn accumulate(&self, acc: &mut Grads, store: &GradStore) -> Result<()> {
        for (name, slot) in &self.slots {
            if let Some(g) = store.get(slot.var.as_tensor()) {
                let g = g.to_dtype(DType::F32)?;
                let sum = match acc.remove(name) {
                    Some(prev) => (prev + g)?,
                    None => g,
                };
                acc.insert(name.clone(), sum);
            }
        }
        Ok(())
    }

    /// The global L2 norm of `grads`.
    pub fn grad_norm(grads: &Grads) -> Result<f64> {
        let mut sq = 0f64;
        for g in grads.values() {
            sq += g
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
        }
        Ok(sq.sqrt())
    }

    /// One update with learning rate `lr`; gradients are scaled by `grad_scale` first (for
    /// clipping and accumulation). Parameters without a gradient are only decayed.
    pub fn step(&mut self, grads: &Grads, lr: f64, grad_scale: f64) -> Result<()> {
        self.t += 1;
        let AdamWConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
            ..
        } = self.cfg;
        let bc1 = 1.0 - beta1.powi(self.t as i32);
        let bc2 = 1.0 - beta2.powi(self.t as i32);
        let coefs = StepCoefs::new(&self.cfg, lr, grad_scale, bc1, bc2);
        for (name, slot) in self.slots.iter_mut() {
            if let Some(g) = grads.get(name) {
                if fused_update(slot, g, &coefs)
                    .with_context(|| format!("AdamW update of {name}"))?
                {
                    continue;
                }
            }
            let p = slot.var.as_tensor();
            let decayed = (p.to_dtype(DType::F32)? * (1.0 - lr * weight_decay))?;
            let Some(g) = grads.get(name) else {
                slot.var.set(&decayed.to_dtype(p.dtype())?)?;
                continue;
            };
            let g = (g.to_dtype(DType::F32)? * grad_scale)
                .with_context(|| format!("gradient of {name}"))?;
            slot.m = ((&slot.m * beta1)? + (&g * (1.0 - beta1))?)?;
            slot.v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&slot.m / bc1)?;
            let v_hat = (&slot.v / bc2)?;
            let update = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let next = (decayed - (update * lr)?)?;
            slot.var.set(&next.to_dtype(p.dtype())?)?;
        }
        Ok(())
    }

    /// Averages `grads` summed over `accumulation` micro-batches (and, in a data-parallel group,
    /// over the ranks first: every rank then takes the same step), clips the global norm to
    /// `max_norm` (if positive) and steps; returns the pre-clip norm of the averaged gradient.
    /// A non-finite norm (a NaN or infinite gradient) skips the update entirely, so parameters
    /// and moments stay finite; the caller sees the norm and decides (see `train::guard`).
    pub fn clipped_step(
        &mut self,
        grads: &Grads,
        lr: f64,
        max_norm: f64,
        accumulation: usize,
    ) -> Result<f64> {
        let reduced = self.reduce_grads(grads)?;
        let grads = reduced.as_ref().unwrap_or(grads);
        let acc = 1.0 / accumulation.max(1) as f64;
        let norm = Self::grad_norm(grads)? * acc;
        if !norm.is_finite() {
            return Ok(norm);
        }
        let clip = if max_norm > 0.0 && norm > max_norm {
            max_norm / (norm + 1e-6)
        } else {
            1.0
        };
        self.step(grads, lr, acc * clip)?;
        Ok(norm)
    }

    /// Averages the gradients over the ranks of `c` before every [`AdamW::clipped_step`]
    /// (data-parallel training, [`super::dist`]); at world size 1 nothing changes.
    pub fn set_collective(&mut self, c: Box<dyn super::dist::Collective>) {
        self.collective = Some(c);
    }

    /// The data-parallel group set by [`AdamW::set_collective`], if any.
    pub fn collective_mut(&mut self) -> Option<&mut (dyn super::dist::Collective + 'static)> {
        self.collective.as_deref_mut()
    }

    /// Gives every rank rank 0's parameter values (a no-op without a group of several ranks):
    /// seeded initialisation agrees anyway, this makes it certain.
    pub fn broadcast_params_from_rank0(&mut self) -> Result<()> {
        let Some(c) = self.collective.as_deref_mut() else {
            return Ok(());
        };
        if c.world_size() == 1 {
            return Ok(());
        }
        let keep = if c.rank() == 0 { 1.0 } else { 0.0 };
        for (name, slot) in &self.slots {
            let p = slot.var.as_tensor();
            let mine = (p.to_dtype(DType::F32)? * keep)?;
            let p0 = c
                .all_reduce_sum(&mine)
                .with_context(|| format!("broadcasting {name} from rank 0"))?;
            slot.var.set(&p0.to_dtype(p.dtype())?)?;
        }
        Ok(())
    }

    /// The mean over the group's ranks of each rank's `grads` (summed over its micro-batches),
    /// in f32, as one flat buffer per step. A parameter keeps a gradient when any rank had one
    /// (a flag per parameter travels with the buffer); the others get none, as on one process.
    fn reduce_grads(&mut self, grads: &Grads) -> Result<Option<Grads>> {
        let Some(c) = self.collective.as_deref_mut() else {
            return Ok(None);
        };
        let world = c.world_size();
        if c.is_single() {
            return Ok(None);
        }
        let dev = match self.slots.values().next() {
            Some(s) => s.var.device().clone(),
            None => return Ok(Some(Grads::new())),
        };
        let mut parts = Vec::with_capacity(self.slots.len() + 1);
        let mut flags = Vec::with_capacity(self.slots.len());
        for (name, slot) in &self.slots {
            match grads.get(name) {
                Some(g) => {
                    parts.push(g.to_dtype(DType::F32)?.flatten_all()?);
                    flags.push(1f32);
                }
                None => {
                    parts.push(Tensor::zeros(slot.var.elem_count(), DType::F32, &dev)?);
                    flags.push(0f32);
                }
            }
        }
        let n_flags = flags.len();
        parts.push(Tensor::from_vec(flags, n_flags, &dev)?);
        let flat = Tensor::cat(&parts, 0)?;
        let sum = c
            .all_reduce_sum(&flat)
            .context("all-reducing the gradients")?;
        let total = sum.dim(0)?;
        let present = sum.narrow(0, total - n_flags, n_flags)?.to_vec1::<f32>()?;
        let mean = (sum / world as f64)?;
        let mut out = Grads::new();
        let mut off = 0;
        for ((name, slot), flag) in self.slots.iter().zip(present) {
            let n = slot.var.elem_count();
            if flag > 0.0 {
                out.insert(
                    name.clone(),
                    mean.narrow(0, off, n)?.reshape(slot.var.dims())?,
                );
            }
            off += n;
        }
        Ok(Some(out))
    }

    /// The state as named tensors (`<name>.exp_avg`, `<name>.exp_avg_sq`) plus the step count.
    pub fn state(&self) -> (BTreeMap<String, Tensor>, usize) {
        let mut out = BTreeMap::new();
        for (name, slot) in &self.slots {
            out.insert(format!("{name}.exp_avg"), slot.m.clone());
            out.insert(format!("{name}.exp_avg_sq"), slot.v.clone());
        }
        (out, self.t)
    }

    /// Restores moments saved by [`AdamW::state`]; every parameter must be present with its shape.
    pub fn load_state(&mut self, tensors: &BTreeMap<String, Tensor>, t: usize) -> Result<()> {
        for (name, slot) in self.slots.iter_mut() {
            for (suffix, dst) in [("exp_avg", &mut slot.m), ("exp_avg_sq", &mut slot.v)] {
                let key = format!("{name}.{suffix}");
                let src = tensors
                    .get(&key)
                    .with_context(|| format!("optimizer state has no tensor {key:?}"))?;
                if src.dims() != dst.dims() {
                    bail!(
                        "optimizer state {key:?} has shape {:?}, expected {:?}",
                        src.dims(),
                        dst.dims()
                    );
                }
                *dst = src.to_dtype(DType::F32)?.to_device(dst.device())?;
            }
        }
        self.t = t;
        Ok(())
    }
}

/// One step's AdamW coefficients, rounded to f32 as candle rounds the scalars of the composed
/// path in [`AdamW::step`], so that the fused update gives the same bits.
#[derive(Debug, Clone, Copy)]
struct StepCoefs {
    decay: f32,
    grad_scale: f32,
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    inv_bc1: f32,
    inv_bc2: f32,
    eps: f32,
    lr: f32,
}

impl StepCoefs {
    fn new(cfg: &AdamWConfig, lr: f64, grad_scale: f64, bc1: f64, bc2: f64) -> Self {
        Self {
            decay: (1.0 - lr * cfg.weight_decay) as f32,
            grad_scale: grad_scale as f32,
            beta1: cfg.beta1 as f32,
            one_minus_beta1: (1.0 - cfg.beta1) as f32,
            beta2: cfg.beta2 as f32,
            one_minus_beta2: (1.0 - cfg.beta2) as f32,
            inv_bc1: (1.0 / bc1) as f32,
            inv_bc2: (1.0 / bc2) as f32,
            eps: cfg.eps as f32,
            lr: lr as f32,
        }
    }

    /// The update of one element: `(p, m, v)` after the step. The operations and their order
    /// are those of the composed path (candle's scalar ops are `x * mul + add`; the `+ 0.0`
    /// changes no value but the sign of a zero, which the next product or sum erases).
    #[inline]
    fn apply(&self, p: f32, g: f32, m: f32, v: f32) -> (f32, f32, f32) {
        let decayed = p * self.decay;
        let g = g * self.grad_scale;
        let m = m * self.beta1 + g * self.one_minus_beta1;
        let v = v * self.beta2 + (g * g) * self.one_minus_beta2;
        let update = (m * self.inv_bc1) / ((v * self.inv_bc2).sqrt() + self.eps);
        (decayed - update * self.lr, m, v)
    }
}

/// Elements per parallel chunk of the fused update (small tensors stay on one thread).
const UPDATE_CHUNK: usize = 1 << 14;

/// The AdamW update of `slot` with gradient `g` in one pass over contiguous CPU f32 tensors
/// (the composed path takes about a dozen candle ops, each a pass and an allocation); `false`
/// where the tensors are not such, for the composed path to handle.
fn fused_update(slot: &mut Slot, g: &Tensor, c: &StepCoefs) -> Result<bool> {
    use candle_core::{CpuStorage, Storage};
    use rayon::prelude::*;
    let p = slot.var.as_tensor();
    let all = [p, g, &slot.m, &slot.v];
    if all
        .iter()
        .any(|t| !t.device().is_cpu() || t.dtype() != DType::F32 || !t.is_contiguous())
        || g.dims() != p.dims()
    {
        return Ok(false);
    }
    let n = p.elem_count();
    let (mut p_new, mut m_new, mut v_new) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    {
        let guards = all.map(|t| t.storage_and_layout());
        let mut slices: Vec<&[f32]> = Vec::with_capacity(4);
        for (storage, layout) in &guards {
            let Storage::Cpu(CpuStorage::F32(data)) = &**storage else {
                return Ok(false);
            };
            slices.push(&data[layout.start_offset()..layout.start_offset() + n]);
        }
        let [ps, gs, ms, vs] = [slices[0], slices[1], slices[2], slices[3]];
        p_new
            .par_chunks_mut(UPDATE_CHUNK)
            .zip(m_new.par_chunks_mut(UPDATE_CHUNK))
            .zip(v_new.par_chunks_mut(UPDATE_CHUNK))
            .enumerate()
            .for_each(|(i, ((po, mo), vo))| {
                let at = i * UPDATE_CHUNK;
                for j in 0..po.len() {
                    let k = at + j;
                    (po[j], mo[j], vo[j]) = c.apply(ps[k], gs[k], ms[k], vs[k]);
                }
            });
    }
    let (dims, dev) = (p.dims().to_vec(), p.device().clone());
    slot.m = Tensor::from_vec(m_new, dims.as_slice(), &dev)?;
    slot.v = Tensor::from_vec(v_new, dims.as_slice(), &dev)?;
    slot.var
        .set(&Tensor::from_vec(p_new, dims.as_slice(), &dev)?)?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The fused update against the composed candle ops (forced through a non-contiguous
    /// gradient), bit for bit, over several steps with decay, scaling and odd sizes.
    #[test]
    fn fused_update_gives_the_composed_bits() -> Result<()> {
        use rand::{Rng, SeedableRng};
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (rows, cols) = (37, 1031);
        let init: Vec<f32> = (0..rows * cols)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let cfg = AdamWConfig {
            lr: 3e-3,
            weight_decay: 0.1,
            ..Default::default()
        };
        let (wa, wb) = (
            Var::from_slice(&init, (rows, cols), &dev)?,
            Var::from_slice(&init, (rows, cols), &dev)?,
        );
        let mut fused = AdamW::new(vec![("w".into(), wa.clone())], cfg)?;
        let mut composed = AdamW::new(vec![("w".into(), wb.clone())], cfg)?;
        for step in 0..4 {
            let g: Vec<f32> = (0..rows * cols)
                .map(|i| {
                    if i % 97 == 0 {
                        0.0
                    } else {
                        rng.random_range(-2.0..2.0)
                    }
                })
                .collect();
            let g = Tensor::from_vec(g, (rows, cols), &dev)?;
            // The transposed copy of the transpose: the same values, not contiguous.
            let g_strided = g.t()?.contiguous()?.t()?;
            assert!(!g_strided.is_contiguous());
            let lr = cfg.lr * (1.0 - 0.2 * step as f64);
            fused.step(&Grads::from([("w".to_string(), g)]), lr, 0.7)?;
            composed.step(&Grads::from([("w".to_string(), g_strided)]), lr, 0.7)?;
            let (a, b) = (wa.as_tensor().flatten_all()?, wb.as_tensor().flatten_all()?);
            let (a, b) = (a.to_vec1::<f32>()?, b.to_vec1::<f32>()?);
            assert!(a
                .iter()
                .zip(&b)
                .all(|(x, y)| x.to_bits() == y.to_bits() || x == y));
            let (sa, _) = fused.state();
            let (sb, _) = composed.state();
            for key in ["w.exp_avg", "w.exp_avg_sq"] {
                let (x, y) = (
                    sa[key].flatten_all()?.to_vec1::<f32>()?,
                    sb[key].flatten_all()?.to_vec1::<f32>()?,
                );
                assert!(
                    x.iter().zip(&y).all(|(p, q)| p == q),
                    "{key} at step {step}"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn cosine_schedule_warms_up_then_decays_to_zero() {
        let s = CosineSchedule::with_ratio(100, 0.05);
        assert_eq!(s.warmup_steps, 5);
        assert_eq!(s.factor(0), 0.0);
        assert!((s.factor(5) - 1.0).abs() < 1e-12);
        assert!((s.factor(5 + 95 / 2) - 0.5).abs() < 0.02);
        assert!(s.factor(100) < 1e-12);
    }

    #[test]
    fn adamw_matches_a_hand_computed_first_step() -> Result<()> {
        // After one step Adam's update is lr * g/|g| (bias-corrected), plus decoupled decay.
        let dev = Device::Cpu;
        let w = Var::from_slice(&[1.0f32, -2.0], 2, &dev)?;
        let loss = (w.as_tensor() * 3.0)?.sum_all()?; // grad = 3 everywhere
        let store = loss.backward()?;
        let cfg = AdamWConfig {
            lr: 0.1,
            weight_decay: 0.5,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], cfg)?;
        let mut grads = Grads::new();
        opt.accumulate(&mut grads, &store)?;
        opt.step(&grads, cfg.lr, 1.0)?;
        let got = w.as_tensor().to_vec1::<f32>()?;
        let expect = [1.0 * (1.0 - 0.05) - 0.1, -2.0 * (1.0 - 0.05) - 0.1];
        for (g, e) in got.iter().zip(expect) {
            assert!((*g as f64 - e).abs() < 1e-6, "{got:?} vs {expect:?}");
        }
        Ok(())
    }

    #[test]
    fn state_round_trip_and_shape_errors() -> Result<()> {
        let dev = Device::Cpu;
        let w = Var::from_slice(&[1.0f32, 2.0, 3.0], 3, &dev)?;
        let store = (w.as_tensor().sqr()?.sum_all()?).backward()?;
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default())?;
        let mut grads = Grads::new();
        opt.accumulate(&mut grads, &store)?;
        opt.step(&grads, 1e-2, 1.0)?;
        let (state, t) = opt.state();
        let w2 = Var::from_slice(&[0.0f32, 0.0, 0.0], 3, &dev)?;
        let mut opt2 = AdamW::new(vec![("w".into(), w2)], AdamWConfig::default())?;
        opt2.load_state(&state, t)?;
        assert_eq!(opt2.steps(), 1);
        let mut bad = state.clone();
        bad.insert("w.exp_avg".into(), Tensor::zeros(2, DType::F32, &dev)?);
        let err = opt2.load_state(&bad, t).unwrap_err().to_string();
        assert!(err.contains("w.exp_avg"), "{err}");
        bad.remove("w.exp_avg");
        let err = opt2.load_state(&bad, t).unwrap_err().to_string();
        assert!(err.contains("no tensor \"w.exp_avg\""), "{err}");
        Ok(())
    }
}
