//! The single-head spatial attention of `AttnBlock` for CPU inference, one kernel per image.
//!
//! The composed candle ops copy `q`, `k`, `v` and the transposed probabilities into contiguous
//! tensors, scale the scores in a pass of their own and run the softmax as five element-wise
//! passes with a scalar `exp`. Here both products read the fused `qkv` conv's output in place
//! (strided operands of gemm), and each score row is scaled, exponentiated (`vecmath`'s
//! vectorised `exp`) and normalised while it is in cache.

use crate::conv::contiguous_f32;
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// `softmax(qᵀk / √C) ` applied to `v`: `[B, 3C, HW]` (`q`, `k`, `v` stacked on the channels,
/// as the `qkv` conv writes them) to `[B, C, HW]`, `out[c, i] = Σ_j v[c, j] P[i, j]`. `None`
/// where the kernel does not apply (not CPU f32, or tracked for a gradient): the caller runs
/// the composed ops.
pub fn attention(qkv: &Tensor, c: usize) -> Result<Option<Tensor>> {
    if !qkv.device().is_cpu() || qkv.dtype() != DType::F32 || qkv.track_op() {
        return Ok(None);
    }
    let (b, three_c, hw) = qkv.dims3()?;
    if three_c != 3 * c {
        candle_core::bail!("attention: {three_c} channels for width {c}");
    }
    let op = AttnOp { c };
    let out = qkv.contiguous()?.apply_op1_no_bwd(&op)?;
    Ok(Some(out.reshape((b, c, hw))?))
}

struct AttnOp {
    c: usize,
}

impl AttnOp {
    /// One image: `qkv` `[3C, HW]` into `out` `[C, HW]`.
    fn image(&self, qkv: &[f32], out: &mut [f32], hw: usize) {
        let c = self.c;
        let (q, k, v) = (&qkv[..c * hw], &qkv[c * hw..2 * c * hw], &qkv[2 * c * hw..]);
        // The composed op's `* C^-0.5`, an f32 multiply.
        let scale = (c as f64).powf(-0.5) as f32;
        // s[i, j] = Σ_c q[c, i] k[c, j]: qᵀ k, both `[C, HW]` row-major.
        let mut s = vecmath::mul_at_b(q, k, (hw, hw, c), 1.0, false);
        for row in s.chunks_exact_mut(hw) {
            for x in row.iter_mut() {
                *x *= scale;
            }
            let m = vecmath::max(row);
            let sum = vecmath::exp_shifted_sum(row, m);
            for x in row.iter_mut() {
                *x /= sum;
            }
        }
        // out[c, i] = Σ_j v[c, j] s[i, j]: lhs v (row stride HW), rhs sᵀ (column stride HW).
        vecmath::matmul(
            (c, hw, hw),
            out,
            hw,
            false,
            v,
            (hw, 1),
            &s,
            (1, hw),
            1.0,
            false,
        );
    }
}

impl CustomOp1 for AttnOp {
    fn name(&self) -> &'static str {
        "spatial-attention"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = contiguous_f32(st, l, "attention")?;
        let (b, hw) = (l.dims()[0], l.dims()[2]);
        let c = self.c;
        let mut out = vec![0f32; b * c * hw];
        if b == 0 || hw == 0 || c == 0 {
            return Ok((CpuStorage::F32(out), Shape::from((b, c, hw))));
        }
        let image = 3 * c * hw;
        if crate::threads::available() > 1 && b > 1 {
            out.par_chunks_mut(c * hw)
                .zip(qkv.par_chunks(image))
                .for_each(|(o, x)| self.image(x, o, hw));
        } else {
            for (o, x) in out.chunks_mut(c * hw).zip(qkv.chunks(image)) {
                self.image(x, o, hw);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c, hw))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::{Rng, SeedableRng};

    /// The composed ops `AttnBlock` runs for training (and ran for inference before).
    fn composed(qkv: &Tensor, c: usize) -> Result<Tensor> {
        let (b, _, hw) = qkv.dims3()?;
        let qkv = qkv.reshape((b, 3, c, hw))?;
        let q = qkv
            .narrow(1, 0, 1)?
            .squeeze(1)?
            .transpose(1, 2)?
            .contiguous()?;
        let k = qkv.narrow(1, 1, 1)?.squeeze(1)?.contiguous()?;
        let v = qkv.narrow(1, 2, 1)?.squeeze(1)?.contiguous()?;
        let attn = (q.matmul(&k)? * (c as f64).powf(-0.5))?;
        let attn = candle_nn::ops::softmax(&attn, 2)?;
        v.matmul(&attn.transpose(1, 2)?.contiguous()?)
    }

    /// The kernel equals the composed ops on odd shapes (one position, a width of one, scores
    /// large enough to need the max shift), on one and two threads.
    #[test]
    fn attention_matches_the_composed_ops() -> Result<()> {
        for (b, c, hw, amp) in [
            (2, 5, 21, 1.0f32),
            (1, 64, 256, 3.0),
            (3, 1, 1, 1.0),
            (2, 3, 17, 20.0),
        ] {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64((b * c * hw) as u64);
            let v: Vec<f32> = (0..b * 3 * c * hw)
                .map(|_| rng.random_range(-1.0f32..1.0) * amp)
                .collect();
            let qkv = Tensor::from_vec(v, (b, 3 * c, hw), &Device::Cpu)?;
            let want = composed(&qkv, c)?;
            for threads in [1, 2] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| attention(&qkv, c))?.expect("CPU f32");
                let d = (&got - &want)?
                    .abs()?
                    .flatten_all()?
                    .max(0)?
                    .to_scalar::<f32>()?;
                let scale = want.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
                assert!(
                    d <= 1e-5 * scale.max(1.0),
                    "{b} x {c} x {hw}: differs by {d}"
                );
            }
        }
        Ok(())
    }
}
