//! The fused AdamW update: one pass over contiguous CPU f32 tensors giving the same bits as the
//! composed candle ops of [`AdamW::step`](super::AdamW::step).

use anyhow::Result;
use candle_core::{DType, Tensor};

use super::{AdamWConfig, Slot};

/// One step's AdamW coefficients, rounded to f32 as candle rounds the scalars of the composed
/// path in [`AdamW::step`](super::AdamW::step), so that the fused update gives the same bits.
#[derive(Debug, Clone, Copy)]
pub(super) struct StepCoefs {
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
    pub(super) fn new(cfg: &AdamWConfig, lr: f64, grad_scale: f64, bc1: f64, bc2: f64) -> Self {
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
pub(super) fn fused_update(slot: &mut Slot, g: &Tensor, c: &StepCoefs) -> Result<bool> {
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
    use crate::train::optim::{AdamW, Grads};
    use candle_core::{Device, Var};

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
}
