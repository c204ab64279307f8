//! The attention's heads in inference on CPU f32: a projection's rows (plus bias) split into
//! heads and rotated by RoPE in one pass, for the vision `qkv` rows and the decoder's projections.

use super::{with_f32, with_f32s};
use candle_core::{Result, Tensor};

/// The vision attention's input split, inference only: `qkv` `(seq, 3 * heads * d)` (rows
/// `[q | k | v]`) into `q`, `k` with the rotary embedding of `cos`, `sin` `(seq, d)` applied
/// and `v`, each `(1, heads, seq, d)` contiguous. The same arithmetic per element as
/// [`crate::fused::rope_heads`] and [`crate::fused::split_heads`] on the narrowed parts, in
/// one pass over `qkv` with no copy of the parts or the tables.
pub fn qkv_heads(qkv: &Tensor, heads: usize, cos: &Tensor, sin: &Tensor) -> Result<[Tensor; 3]> {
    qkv_heads_biased(qkv, None, heads, cos, sin)
}

/// [`qkv_heads`] of `qkv + bias` (`bias` `(3 * heads * d)`, added to each row before the
/// rotation, as a product whose destination started as the bias rounds it): the product of
/// [`linear_infer_unbiased`] and its layer's bias in one pass.
///
/// [`linear_infer_unbiased`]: super::linear_infer_unbiased
pub fn qkv_heads_biased(
    qkv: &Tensor,
    bias: Option<&Tensor>,
    heads: usize,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<[Tensor; 3]> {
    let (seq, w) = qkv.dims2()?;
    if heads == 0 || !w.is_multiple_of(3 * heads) {
        candle_core::bail!("qkv_heads: {w} columns do not split into 3 x {heads} heads");
    }
    let d = w / (3 * heads);
    if !d.is_multiple_of(2) || cos.elem_count() != seq * d || sin.elem_count() != seq * d {
        candle_core::bail!(
            "qkv_heads: tables {:?} / {:?} for {seq} rows of head width {d}",
            cos.dims(),
            sin.dims()
        );
    }
    let bias = host_bias(bias, w, "qkv_heads")?;
    let hid = heads * d;
    let parts = with_f32s([qkv, cos, sin], "qkv_heads", |[x, c, s]| {
        let part = |i: usize, rot: Option<(&[f32], &[f32])>| {
            let b = bias.as_deref().map(|b| &b[i * hid..(i + 1) * hid]);
            let src = HeadRows {
                rows: x,
                width: w,
                col: i * hid,
            };
            heads_from_rows(&src, b, (1, seq, heads, d), rot)
        };
        [part(0, Some((c, s))), part(1, Some((c, s))), part(2, None)]
    })?;
    let dev = qkv.device();
    let [q, k, v] = parts;
    Ok([
        Tensor::from_vec(q, (1, heads, seq, d), dev)?,
        Tensor::from_vec(k, (1, heads, seq, d), dev)?,
        Tensor::from_vec(v, (1, heads, seq, d), dev)?,
    ])
}

/// The heads `(B, heads, L, D)` of a projection's rows `x + bias` (`x` `(B, L, heads * D)`),
/// rotated by full-width tables `cos`, `sin` `(B, L, D)` when given, inference only: the
/// same arithmetic per element as [`crate::fused::rope_heads`] (or
/// [`crate::fused::split_heads`] without tables) on the biased rows, in one pass with no
/// zeroed output and no copy of the tables.
pub fn heads_infer(
    x: &Tensor,
    bias: Option<&Tensor>,
    heads: usize,
    rot: Option<(&Tensor, &Tensor)>,
) -> Result<Tensor> {
    let (b, l, w) = x.dims3()?;
    if heads == 0 || !w.is_multiple_of(heads) {
        candle_core::bail!("heads_infer: {w} columns do not split into {heads} heads");
    }
    let d = w / heads;
    if let Some((c, s)) = rot {
        if !d.is_multiple_of(2) || c.elem_count() != b * l * d || s.elem_count() != b * l * d {
            candle_core::bail!(
                "heads_infer: tables {:?} / {:?} for {b} x {l} rows of head width {d}",
                c.dims(),
                s.dims()
            );
        }
    }
    let bias = host_bias(bias, w, "heads_infer")?;
    let y = with_f32(x, "heads_infer", |xs| -> Result<Vec<f32>> {
        let src = HeadRows {
            rows: xs,
            width: w,
            col: 0,
        };
        Ok(match rot {
            Some((c, s)) => with_f32s([c, s], "heads_infer tables", |[c, s]| {
                heads_from_rows(&src, bias.as_deref(), (b, l, heads, d), Some((c, s)))
            })?,
            None => heads_from_rows(&src, bias.as_deref(), (b, l, heads, d), None),
        })
    })??;
    Tensor::from_vec(y, (b, heads, l, d), x.device())
}

/// A bias of `width` elements on the host, or an error naming `what`.
fn host_bias(bias: Option<&Tensor>, width: usize, what: &str) -> Result<Option<Vec<f32>>> {
    match bias {
        Some(b) if b.elem_count() == width => Ok(Some(with_f32(b, what, |s| s.to_vec())?)),
        Some(b) => candle_core::bail!("{what}: bias {:?} for {width} columns", b.dims()),
        None => Ok(None),
    }
}

/// Rows of `width` elements whose columns `col..` hold the heads that [`heads_from_rows`]
/// reads.
struct HeadRows<'a> {
    rows: &'a [f32],
    width: usize,
    col: usize,
}

/// The heads `(B, heads, L, D)` of `src` plus `bias` (`heads * D`), rotated by `rot` (`cos`,
/// `sin` `(B, L, D)`) when given: one task per (item, head) block, each written in full
/// straight into unfilled memory.
fn heads_from_rows(
    src: &HeadRows,
    bias: Option<&[f32]>,
    (b, l, heads, d): (usize, usize, usize, usize),
    rot: Option<(&[f32], &[f32])>,
) -> Vec<f32> {
    use rayon::prelude::*;
    let len = b * heads * l * d;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(l * d)
        .enumerate()
        .for_each(|(bh, blk)| {
            let (bi, h) = (bh / heads, bh % heads);
            let col = src.col + h * d;
            let bias = bias.map_or(&[][..], |v| &v[h * d..(h + 1) * d]);
            for (t, y) in blk.chunks_mut(d).enumerate() {
                let at = (bi * l + t) * src.width + col;
                let xr = &src.rows[at..at + d];
                match rot {
                    Some((c, s)) => {
                        let p = (bi * l + t) * d;
                        vecmath::rope_row_into(xr, bias, &c[p..p + d], &s[p..p + d], y);
                    }
                    None => vecmath::add_row_into(xr, bias, y),
                }
            }
        });
    // SAFETY: the blocks above cover all `len` elements, each block (`l` rows of `d`) written
    // in full by its task.
    unsafe { out.set_len(len) };
    out
}
