//! Fused SwiGLU, `silu(gate) * up`, with the gradients of both inputs in one pass.

use super::{out_tensor, ELEMS_PER_TASK};
use crate::kernels::{exp_in_place, f32_slice, with_f32s};
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// `y = silu(gate) * up`.
#[derive(Debug, Clone, Copy)]
struct SwiGluOp;

/// `sigmoid(g)` of a chunk into `out`.
fn sigmoid_into(g: &[f32], out: &mut [f32]) {
    out.iter_mut().zip(g).for_each(|(o, &v)| *o = -v);
    exp_in_place(out);
    out.iter_mut().for_each(|o| *o = 1.0 / (1.0 + *o));
}

impl CustomOp2 for SwiGluOp {
    fn name(&self) -> &'static str {
        "fused-swiglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, "swiglu gate")?;
        let u = f32_slice(s2, l2, "swiglu up")?;
        if l1.dims() != l2.dims() {
            candle_core::bail!("swiglu: gate {:?} and up {:?} differ", l1.dims(), l2.dims());
        }
        let mut y = vec![0f32; g.len()];
        y.par_chunks_mut(ELEMS_PER_TASK)
            .zip(
                g.par_chunks(ELEMS_PER_TASK)
                    .zip(u.par_chunks(ELEMS_PER_TASK)),
            )
            .for_each(|(yc, (gc, uc))| {
                sigmoid_into(gc, yc);
                for ((o, &gg), &uu) in yc.iter_mut().zip(gc).zip(uc) {
                    *o *= gg * uu;
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dg, du) = with_f32s([gate, up, grad], "swiglu backward", |[gs, us, ds]| {
            let mut dg = vec![0f32; gs.len()];
            let mut du = vec![0f32; gs.len()];
            dg.par_chunks_mut(ELEMS_PER_TASK)
                .zip(du.par_chunks_mut(ELEMS_PER_TASK))
                .zip(gs.par_chunks(ELEMS_PER_TASK))
                .zip(
                    us.par_chunks(ELEMS_PER_TASK)
                        .zip(ds.par_chunks(ELEMS_PER_TASK)),
                )
                .for_each(|(((dgc, duc), gc), (uc, dc))| {
                    // dgc holds sigmoid(g) first.
                    sigmoid_into(gc, dgc);
                    for ((((dgo, duo), &gg), &uu), &dd) in
                        dgc.iter_mut().zip(duc.iter_mut()).zip(gc).zip(uc).zip(dc)
                    {
                        let sg = *dgo;
                        *duo = dd * gg * sg;
                        *dgo = dd * uu * sg * (1.0 + gg * (1.0 - sg));
                    }
                });
            (dg, du)
        })?;
        Ok((
            Some(out_tensor(dg, gate.dims(), gate)?),
            Some(out_tensor(du, gate.dims(), gate)?),
        ))
    }
}

/// `silu(gate) * up` as one fused node (gradients for both).
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    gate.contiguous()?.apply_op2(&up.contiguous()?, SwiGluOp)
}

#[cfg(test)]
mod tests {
    use super::super::test_util::{compare, finite_differences};
    use super::*;
    use crate::test_util::uniform;

    #[test]
    fn swiglu_matches_the_composition() {
        // Large enough for several rayon tasks.
        compare(
            &[
                (uniform(1.5, &[130, 257], 9) * 4.0).unwrap(),
                uniform(1.5, &[130, 257], 10),
            ],
            &|t| swiglu(&t[0], &t[1]),
            &|t| t[0].silu()? * &t[1],
            1e-4,
        );
    }

    #[test]
    fn swiglu_backward_matches_finite_differences() {
        let (n, inp) = (4, 3);
        finite_differences(
            &[uniform(1.5, &[n, inp], 29), uniform(1.5, &[n, inp], 30)],
            &|t| swiglu(&t[0], &t[1]),
            42,
        );
    }
}
