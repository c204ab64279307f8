//! Fused RMSNorm over the last dimension with a frozen weight, and its composed reference.

use super::{host_vec, out_tensor, ROWS_PER_TASK};
use crate::kernels::{f32_slice, with_f32s};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// `y = x / sqrt(mean(x^2) + eps) * w` over the last dimension, `w` frozen.
#[derive(Debug, Clone)]
struct RmsNormOp {
    w: Vec<f32>,
    eps: f32,
}

/// `1 / sqrt(mean(row^2) + eps)`, the sum over 16 lanes (one chain of dependent additions
/// per row was most of the op's time).
fn rstd(row: &[f32], eps: f32) -> f32 {
    let ss = vecmath::sum_squares(row);
    1.0 / (ss / row.len() as f32 + eps).sqrt()
}

impl CustomOp1 for RmsNormOp {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "rms_norm input")?;
        let h = self.w.len();
        if l.dims().last() != Some(&h) {
            candle_core::bail!("rms_norm: input {:?} for a weight of {h}", l.dims());
        }
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(h * ROWS_PER_TASK)
            .zip(x.par_chunks(h * ROWS_PER_TASK))
            .for_each(|(yr, xr)| {
                for (yo, xi) in yr.chunks_mut(h).zip(xr.chunks(h)) {
                    let r = rstd(xi, self.eps);
                    for ((o, &v), &w) in yo.iter_mut().zip(xi).zip(&self.w) {
                        *o = v * r * w;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let h = self.w.len();
        let dx = with_f32s([x, g], "rms_norm backward", |[xs, gs]| {
            let mut dx = vec![0f32; xs.len()];
            // dx = r (g w - x̂ mean(g w x̂)), x̂ = x r.
            dx.par_chunks_mut(h * ROWS_PER_TASK)
                .zip(
                    xs.par_chunks(h * ROWS_PER_TASK)
                        .zip(gs.par_chunks(h * ROWS_PER_TASK)),
                )
                .for_each(|(dr, (xr, gr))| {
                    for ((d, xi), gi) in dr.chunks_mut(h).zip(xr.chunks(h)).zip(gr.chunks(h)) {
                        let r = rstd(xi, self.eps);
                        let dot: f32 = xi
                            .iter()
                            .zip(gi)
                            .zip(&self.w)
                            .map(|((&v, &gg), &w)| v * r * gg * w)
                            .sum();
                        let m = dot / h as f32;
                        for (((o, &v), &gg), &w) in d.iter_mut().zip(xi).zip(gi).zip(&self.w) {
                            *o = r * (gg * w - v * r * m);
                        }
                    }
                });
            dx
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

/// RMSNorm over the last dimension with a frozen `weight`, one fused node (gradient w.r.t. `x`).
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let op = RmsNormOp {
        w: host_vec(weight, "rms_norm weight")?,
        eps: eps as f32,
    };
    x.contiguous()?.apply_op1(op)
}

/// The composed reference of [`rms_norm`] (candle ops).
pub fn rms_norm_composed(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)?.broadcast_mul(weight)
}

#[cfg(test)]
mod tests {
    use super::super::test_util::{compare, finite_differences};
    use super::*;
    use crate::test_util::uniform;

    #[test]
    fn rms_norm_matches_the_composition() {
        let weight = uniform(1.5, &[24], 7);
        compare(
            &[uniform(1.5, &[3, 7, 24], 8)],
            &|t| rms_norm(&t[0], &weight, 1e-6),
            &|t| rms_norm_composed(&t[0], &weight, 1e-6),
            1e-4,
        );
    }

    #[test]
    fn rms_norm_backward_matches_finite_differences() {
        let (n, inp) = (4, 3);
        let weight = uniform(1.5, &[inp], 22);
        finite_differences(
            &[uniform(1.5, &[n, inp], 28)],
            &|t| rms_norm(&t[0], &weight, 1e-5),
            41,
        );
    }
}
