//! `Normalize(C)` of the reference (GroupNorm, 32 groups, eps 1e-6, affine), optionally followed
//! by SiLU, as one pass over the data for CPU inference.
//!
//! candle's `GroupNorm` is composed of eight element-wise ops (sum, sub, sqr, sum, div, sqrt,
//! mul, add) and the SiLU after it of three more, each a full read and write of the activation.
//! Inference on a CPU f32 tensor (nothing tracked for a gradient) runs the fused kernel; training
//! the domain tokenizer keeps the composed ops, which have a backward.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::{GroupNorm, VarBuilder};
use rayon::prelude::*;
use std::mem::MaybeUninit;

const GROUPS: usize = 32;
const EPS: f64 = 1e-6;
/// Elements per partial sum of the statistics.
const BLOCK: usize = 256;

/// GroupNorm with the reference's 32 groups and eps (state-dict keys `weight`, `bias`).
#[derive(Clone, Debug)]
pub struct Normalize {
    inner: GroupNorm,
    weight: Tensor,
    bias: Tensor,
}

impl Normalize {
    /// Loads or creates the norm of `c` channels under `vb` (weight 1, bias 0 when created).
    pub fn new(vb: VarBuilder, c: usize) -> Result<Self> {
        let weight = vb.get_with_hints(c, "weight", candle_nn::Init::Const(1.))?;
        let bias = vb.get_with_hints(c, "bias", candle_nn::Init::Const(0.))?;
        let inner = GroupNorm::new(weight.clone(), bias.clone(), c, GROUPS, EPS)?;
        Ok(Self {
            inner,
            weight,
            bias,
        })
    }

    /// The norm followed by SiLU (`nonlinearity(norm(x))` of the reference).
    pub fn forward_silu(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, true)
    }

    fn fast_path(&self, x: &Tensor) -> bool {
        x.device().is_cpu()
            && x.dtype() == DType::F32
            && self.weight.dtype() == DType::F32
            && x.rank() >= 3
            && x.dims()[1].is_multiple_of(GROUPS)
            && !x.track_op()
            && !self.weight.track_op()
            && !self.bias.track_op()
    }

    fn apply(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        if !self.fast_path(x) {
            let y = self.inner.forward(x)?;
            return if silu { y.silu() } else { Ok(y) };
        }
        let op = GroupNormOp {
            weight: self.weight.to_vec1()?,
            bias: self.bias.to_vec1()?,
            silu,
        };
        x.contiguous()?.apply_op1_no_bwd(&op)
    }
}

impl Module for Normalize {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, false)
    }
}

/// The fused kernel: statistics per (item, group) (lane sums of blocks, added in f64), then one
/// pass that normalises, applies the channel's affine and, with `silu`, `y / (1 + exp(-y))`.
struct GroupNormOp {
    weight: Vec<f32>,
    bias: Vec<f32>,
    silu: bool,
}

impl CustomOp1 for GroupNormOp {
    fn name(&self) -> &'static str {
        "group-norm-silu"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = crate::conv::contiguous_f32(st, l, "group norm")?;
        let dims = l.dims();
        let c = dims[1];
        if self.weight.len() != c || self.bias.len() != c {
            candle_core::bail!("group norm: {c} channels, {} weights", self.weight.len());
        }
        let plane: usize = dims[2..].iter().product();
        let per_group = c / GROUPS;
        let len = per_group * plane;
        if len == 0 {
            return Ok((CpuStorage::F32(Vec::new()), l.shape().clone()));
        }
        // Every element is written once below: no zeroed buffer first.
        let mut out: Vec<f32> = Vec::with_capacity(x.len());
        let group = |ng: usize, dst: &mut [MaybeUninit<f32>], src: &[f32]| {
            let g = ng % GROUPS;
            // Lane sums in f32 over blocks, the blocks added in f64: two passes, as the
            // composed op (mean first, then the mean square of the deviations).
            let mean = src
                .chunks(BLOCK)
                .map(|b| vecmath::sum(b) as f64)
                .sum::<f64>()
                / len as f64;
            let mean = mean as f32;
            let mut dev = [0f32; BLOCK];
            let var = src
                .chunks(BLOCK)
                .map(|b| {
                    let d = &mut dev[..b.len()];
                    for (d, &v) in d.iter_mut().zip(b) {
                        *d = (v - mean) * (v - mean);
                    }
                    vecmath::sum(d) as f64
                })
                .sum::<f64>()
                / len as f64;
            let inv = (1.0 / (var + EPS).sqrt()) as f32;
            for ci in 0..per_group {
                let ch = g * per_group + ci;
                let (w, bias) = (self.weight[ch] * inv, self.bias[ch]);
                let rows = ci * plane..(ci + 1) * plane;
                let d = &mut dst[rows.clone()];
                for (o, &v) in d.iter_mut().zip(&src[rows]) {
                    o.write((v - mean) * w + bias);
                }
                // SAFETY: every element of `d` was written just above.
                let d = unsafe { &mut *(d as *mut [MaybeUninit<f32>] as *mut [f32]) };
                if self.silu {
                    vecmath::silu_in_place(d);
                }
            }
        };
        let spare = &mut out.spare_capacity_mut()[..x.len()];
        if crate::threads::available() > 1 {
            spare
                .par_chunks_mut(len)
                .zip(x.par_chunks(len))
                .enumerate()
                .for_each(|(ng, (dst, src))| group(ng, dst, src));
        } else {
            for (ng, (dst, src)) in spare.chunks_mut(len).zip(x.chunks(len)).enumerate() {
                group(ng, dst, src);
            }
        }
        // SAFETY: the groups cover the output, each element written once.
        unsafe { out.set_len(x.len()) };
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::{Rng, SeedableRng};

    fn uniform(shape: &[usize], seed: u64, scale: f32, shift: f32) -> Tensor {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| rng.random_range(-1.0f32..1.0) * scale + shift)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// The fused kernel equals candle's composed GroupNorm (and SiLU) on shapes of the VQ-VAE,
    /// including an offset mean (where a one-pass variance would lose digits).
    #[test]
    fn fused_matches_composed_group_norm() -> Result<()> {
        for (i, shape) in [[2usize, 32, 5, 7], [1, 64, 4, 4], [3, 96, 2, 3]]
            .iter()
            .enumerate()
        {
            let c = shape[1];
            let (weight, bias) = (
                uniform(&[c], 10 + i as u64, 1.0, 1.0),
                uniform(&[c], 20 + i as u64, 0.5, 0.0),
            );
            let norm = Normalize {
                inner: GroupNorm::new(weight.clone(), bias.clone(), c, GROUPS, EPS)?,
                weight,
                bias,
            };
            let x = uniform(shape, i as u64, 3.0, 50.0);
            assert!(norm.fast_path(&x));
            for (silu, threads) in [(false, 1), (true, 1), (false, 2), (true, 2)] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let fused = pool.install(|| norm.apply(&x, silu))?;
                let composed = norm.inner.forward(&x)?;
                let composed = if silu { composed.silu()? } else { composed };
                let d = (fused - composed)?
                    .abs()?
                    .flatten_all()?
                    .max(0)?
                    .to_scalar::<f32>()?;
                assert!(
                    d < 2e-5,
                    "{shape:?} silu {silu} threads {threads}: differs by {d}"
                );
            }
        }
        Ok(())
    }
}
