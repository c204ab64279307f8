//! Fused split and merge of attention heads, the split with the rotary embedding, and the
//! rotary embedding's composed reference.

use super::{host_vec, out_tensor};
use crate::kernels::{f32_slice, with_f32, SyncPtr};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Splits `x` `(B, L, H * D)` (a projection's output) into heads `(B, H, L, D)`, rotating each
/// row by `x * cos + rotate_half(x) * sin` when tables `(B, L, D)` are held.
#[derive(Debug, Clone)]
struct SplitHeadsOp {
    heads: usize,
    rot: Option<(Vec<f32>, Vec<f32>)>,
}

/// Merges heads `(B, H, L, W)` into `(B, L, H * D)`, keeping the first `D <= W` columns of each
/// row (the fused attention's output carries a log-sum-exp column after them).
#[derive(Debug, Clone, Copy)]
struct MergeHeadsOp {
    d: usize,
}

/// One row: `y[..h] = x[..h] c[..h] - x[h..] s[..h]`, `y[h..] = x[h..] c[h..] + x[..h] s[h..]`
/// (forward), or its transpose (backward).
fn rope_row(x: &[f32], c: &[f32], s: &[f32], y: &mut [f32], backward: bool) {
    let h = x.len() / 2;
    for j in 0..h {
        let (x1, x2) = (x[j], x[j + h]);
        if backward {
            // dx1 = g1 c1 + g2 s2 ; dx2 = g2 c2 - g1 s1.
            y[j] = x1 * c[j] + x2 * s[j + h];
            y[j + h] = x2 * c[j + h] - x1 * s[j];
        } else {
            y[j] = x1 * c[j] - x2 * s[j];
            y[j + h] = x2 * c[j + h] + x1 * s[j + h];
        }
    }
}

/// Moves rows between the `(B, L, H, ·)` and `(B, H, L, ·)` orders: row `(b, l, h)` of `src`
/// (rows of `src_w`) goes to `(b, h, l)` of the result (rows of `dst_w`) when `to_heads`, and
/// back otherwise; `f(src_row, dst_row, position b * L + l)` writes each row (the rest of a
/// wider destination row stays 0).
fn permute_rows(
    src: &[f32],
    (b, l, h): (usize, usize, usize),
    (src_w, dst_w): (usize, usize),
    to_heads: bool,
    f: impl Fn(&[f32], &mut [f32], usize) + Sync,
) -> Vec<f32> {
    let mut out = vec![0f32; b * l * h * dst_w];
    let out_ptr = SyncPtr(out.as_mut_ptr());
    (0..b * l).into_par_iter().with_min_len(16).for_each(|p| {
        let (bi, li) = (p / l, p % l);
        for hi in 0..h {
            let blh = (bi * l + li) * h + hi;
            let bhl = (bi * h + hi) * l + li;
            let (from, to) = if to_heads { (blh, bhl) } else { (bhl, blh) };
            // SAFETY: each destination row is written by exactly one task (one per (b, l),
            // looping over h), and `out` outlives the parallel loop.
            let dst =
                unsafe { std::slice::from_raw_parts_mut(out_ptr.get().add(to * dst_w), dst_w) };
            f(&src[from * src_w..(from + 1) * src_w], dst, p);
        }
    });
    out
}

impl SplitHeadsOp {
    /// `src` in `(B, L, H, D)` order to `(B, H, L, D)` (forward) or back (backward, with the
    /// transposed rotation).
    fn apply(
        &self,
        src: &[f32],
        (b, l, h, d): (usize, usize, usize, usize),
        backward: bool,
    ) -> Vec<f32> {
        let dims = (b, l, h);
        match &self.rot {
            Some((cos, sin)) => permute_rows(src, dims, (d, d), !backward, |x, y, p| {
                rope_row(
                    x,
                    &cos[p * d..(p + 1) * d],
                    &sin[p * d..(p + 1) * d],
                    y,
                    backward,
                )
            }),
            None => permute_rows(src, dims, (d, d), !backward, |x, y, _| y.copy_from_slice(x)),
        }
    }
}

impl CustomOp1 for SplitHeadsOp {
    fn name(&self) -> &'static str {
        "fused-split-heads"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "split_heads input")?;
        let [b, len, hd] = <[usize; 3]>::try_from(l.dims()).map_err(|_| {
            candle_core::Error::Msg("split_heads: input must be (B, L, H * D)".into())
        })?;
        let h = self.heads;
        if h == 0 || hd % h != 0 {
            candle_core::bail!("split_heads: {hd} columns do not split into {h} heads");
        }
        let d = hd / h;
        if let Some((cos, _)) = &self.rot {
            if cos.len() != b * len * d || !d.is_multiple_of(2) {
                candle_core::bail!(
                    "rope: tables of {} values for input {:?} in {h} heads",
                    cos.len(),
                    l.dims()
                );
            }
        }
        let y = self.apply(x, (b, len, h, d), false);
        Ok((CpuStorage::F32(y), Shape::from((b, h, len, d))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (b, l, hd) = x.dims3()?;
        let h = self.heads;
        let dx = with_f32(g, "split_heads gradient", |gs| {
            self.apply(gs, (b, l, h, hd / h), true)
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

impl CustomOp1 for MergeHeadsOp {
    fn name(&self) -> &'static str {
        "fused-merge-heads"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "merge_heads input")?;
        let [b, h, len, w] = <[usize; 4]>::try_from(l.dims()).map_err(|_| {
            candle_core::Error::Msg("merge_heads: input must be (B, H, L, W)".into())
        })?;
        let d = self.d;
        if d > w {
            candle_core::bail!("merge_heads: {d} columns of rows of {w}");
        }
        let y = permute_rows(x, (b, len, h), (w, d), false, |x, y, _| {
            y.copy_from_slice(&x[..d])
        });
        Ok((CpuStorage::F32(y), Shape::from((b, len, h * d))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, l, w) = x.dims4()?;
        let d = self.d;
        let dx = with_f32(g, "merge_heads gradient", |gs| {
            permute_rows(gs, (b, l, h), (d, w), true, |g, dx, _| {
                dx[..d].copy_from_slice(g)
            })
        })?;
        Ok(Some(out_tensor(dx, x.dims(), x)?))
    }
}

/// The rotary embedding of the `heads` heads of `x` `(B, L, heads * D)` with full-width tables
/// `cos`, `sin` `(B, L, D)`, returned as `(B, heads, L, D)`: one fused node (gradient w.r.t.
/// `x`).
pub fn rope_heads(x: &Tensor, heads: usize, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let op = SplitHeadsOp {
        heads,
        rot: Some((host_vec(cos, "rope cos")?, host_vec(sin, "rope sin")?)),
    };
    x.contiguous()?.apply_op1(op)
}

/// `x` `(B, L, heads * D)` as `(B, heads, L, D)`, contiguous: one fused node.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SplitHeadsOp { heads, rot: None })
}

/// The first `d` columns of `x` `(B, H, L, W)` as `(B, L, H * d)`: one fused node.
pub fn merge_heads(x: &Tensor, d: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(MergeHeadsOp { d })
}

/// The composed reference of [`rope_heads`] (candle ops).
pub fn rope_heads_composed(x: &Tensor, heads: usize, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let (b, l, hd) = x.dims3()?;
    let xt = x
        .reshape((b, l, heads, hd / heads))?
        .transpose(1, 2)?
        .contiguous()?;
    let (cos, sin) = (cos.unsqueeze(1)?, sin.unsqueeze(1)?);
    crate::ops::apply_rotary(&xt, &cos, &sin)
}

#[cfg(test)]
mod tests {
    use super::super::test_util::{compare, finite_differences};
    use super::*;
    use crate::test_util::uniform;

    #[test]
    fn rope_split_and_merge_match_the_composition() {
        let (b, l, h, d) = (2, 9, 3, 8);
        let cos = uniform(1.5, &[b, l, d], 11);
        let sin = uniform(1.5, &[b, l, d], 12);
        compare(
            &[uniform(1.5, &[b, l, h * d], 13)],
            &|t| rope_heads(&t[0], h, &cos, &sin),
            &|t| rope_heads_composed(&t[0], h, &cos, &sin),
            1e-5,
        );
        compare(
            &[uniform(1.5, &[b, l, h * d], 14)],
            &|t| split_heads(&t[0], h),
            &|t| t[0].reshape((b, l, h, d))?.transpose(1, 2)?.contiguous(),
            1e-6,
        );
        // Merge drops the extra (log-sum-exp) column of each row.
        compare(
            &[uniform(1.5, &[b, h, l, d + 1], 15)],
            &|t| merge_heads(&t[0], d),
            &|t| {
                t[0].narrow(3, 0, d)?
                    .transpose(1, 2)?
                    .contiguous()?
                    .reshape((b, l, h * d))
            },
            1e-6,
        );
    }

    #[test]
    fn rope_backward_matches_finite_differences() {
        let n = 4;
        let cos = uniform(1.5, &[1, n, 4], 23);
        let sin = uniform(1.5, &[1, n, 4], 24);
        finite_differences(
            &[uniform(1.5, &[1, n, 2 * 4], 31)],
            &|t| rope_heads(&t[0], 2, &cos, &sin),
            43,
        );
    }
}
