//! Fused scaled-dot-product attention for CPU f32, forward and backward, that never
//! materialises the `L x Lk` score matrix.
//!
//! Which keys a query row sees is given by [`AttnSpans`]: two half-open key ranges per query
//! position. That covers the causal mask (with a cached past), right padding, packed batches
//! (block-diagonal causal: one sample's tokens see only that sample's earlier tokens) and the
//! vision tower's window attention. The forward keeps the log-sum-exp of every row, and the
//! backward recomputes the probabilities from it (as flash attention does), so the autograd
//! graph holds `O(L * head_dim)` per layer instead of `O(L * Lk)`.
//!
//! Other devices and dtypes use [`attention_composed`]: the same spans turned into an additive
//! mask over candle ops that have a backward (the CUDA build's path until a kernel exists).

use crate::kernels::{exp_shifted, exp_shifted_sum, f32_slice, matmul, mul_a_b, mul_a_bt, SyncPtr};
use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

/// Key ranges per query position: row `t` of batch item `b` attends to the keys in
/// `[a0, b0) ∪ [a1, b1)` (indices into the key axis, cached past included).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttnSpans {
    batch: usize,
    rows: usize,
    keys: usize,
    spans: Arc<Vec<[u32; 4]>>,
}

impl AttnSpans {
    /// Spans from explicit ranges, `spans[b * rows + t] = [a0, b0, a1, b1]`; checks that every
    /// range lies inside `0..keys` and is not reversed.
    pub fn new(batch: usize, rows: usize, keys: usize, spans: Vec<[u32; 4]>) -> Result<Self> {
        if spans.len() != batch * rows {
            candle_core::bail!(
                "attention spans: {} entries for {batch} x {rows} query rows",
                spans.len()
            );
        }
        for (i, s) in spans.iter().enumerate() {
            if s[0] > s[1] || s[2] > s[3] || s[1] as usize > keys || s[3] as usize > keys {
                candle_core::bail!("attention spans: row {i} has ranges {s:?} outside 0..{keys}");
            }
        }
        Ok(Self {
            batch,
            rows,
            keys,
            spans: Arc::new(spans),
        })
    }

    /// The causal mask of `rows` new queries after `past` cached keys, the same for every item.
    pub fn causal(batch: usize, rows: usize, past: usize) -> Self {
        let spans = (0..batch)
            .flat_map(|_| (0..rows).map(move |t| [0, 0, 0, (past + t + 1) as u32]))
            .collect();
        Self {
            batch,
            rows,
            keys: past + rows,
            spans: Arc::new(spans),
        }
    }

    /// Block-diagonal causal attention over sequences of `lengths` packed back to back into one
    /// row of `sum(lengths)` positions (batch 1): a token sees its own sequence's earlier tokens.
    pub fn packed(lengths: &[usize]) -> Self {
        Self::blocks(lengths, true)
    }

    /// Non-causal attention inside consecutive windows of `lengths` (the vision tower's
    /// `cu_seqlens`), batch 1.
    pub fn windows(lengths: &[usize]) -> Self {
        Self::blocks(lengths, false)
    }

    /// Consecutive blocks of `lengths` positions (batch 1), each attending within itself:
    /// causally or to the whole block.
    fn blocks(lengths: &[usize], causal: bool) -> Self {
        let total: usize = lengths.iter().sum();
        let mut spans = Vec::with_capacity(total);
        let mut start = 0u32;
        for &n in lengths {
            let end = start + n as u32;
            spans.extend(
                (0..n as u32).map(|t| [0, 0, start, if causal { start + t + 1 } else { end }]),
            );
            start = end;
        }
        Self {
            batch: 1,
            rows: total,
            keys: total,
            spans: Arc::new(spans),
        }
    }

    /// Batch items.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Query positions per item.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Key positions per item.
    pub fn keys(&self) -> usize {
        self.keys
    }

    /// The additive mask `(B, rows, keys)` (0 where allowed, -inf elsewhere) for the composed
    /// path.
    pub fn to_mask(&self, dtype: DType, device: &Device) -> Result<Tensor> {
        let (r, k) = (self.rows, self.keys);
        let mut m = vec![f32::NEG_INFINITY; self.batch * r * k];
        for (i, s) in self.spans.iter().enumerate() {
            let row = &mut m[i * k..(i + 1) * k];
            row[s[0] as usize..s[1] as usize].fill(0.0);
            row[s[2] as usize..s[3] as usize].fill(0.0);
        }
        Tensor::from_vec(m, (self.batch, r, k), device)?.to_dtype(dtype)
    }

    fn ranges(&self, b: usize, t: usize) -> [std::ops::Range<usize>; 2] {
        let s = self.spans[b * self.rows + t];
        [s[0] as usize..s[1] as usize, s[2] as usize..s[3] as usize]
    }
}

/// Attention of `q` `(B, H, L, D)` over `k`, `v` `(B, Hkv, Lk, D)` (grouped-query: query head
/// `h` reads kv head `h / (H / Hkv)`), softmax in f32, rows restricted to `spans`. Returns
/// `(B, H, L, D)`. Differentiable on every path; fused on CPU f32.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    let d = q.dim(3)?;
    match fused_rows(q, k, v, spans, scale)? {
        // The op's last column carries each row's log-sum-exp for the backward.
        Some(out) => out.narrow(3, 0, d),
        None => attention_composed(q, k, v, spans, scale),
    }
}

/// [`attention`] with the heads merged back into rows: `(B, L, H * D)`, the input of the
/// output projection (one fused node for the merge on CPU f32).
pub fn attention_merged(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    let (b, h, l, d) = q.dims4()?;
    match fused_rows(q, k, v, spans, scale)? {
        Some(out) if crate::fused::enabled(&out) => crate::fused::merge_heads(&out, d),
        Some(out) => out.narrow(3, 0, d)?.transpose(1, 2)?.reshape((b, l, h * d)),
        None => attention_composed(q, k, v, spans, scale)?
            .transpose(1, 2)?
            .reshape((b, l, h * d)),
    }
}

/// The fused op's output rows `(B, H, L, D + 1)` (output, log-sum-exp), or `None` where the
/// tensors are not CPU f32 (after checking that the shapes fit).
fn fused_rows(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Option<Tensor>> {
    check_shapes(q, k, v, spans)?;
    if !fusable(q, k, v) {
        return Ok(None);
    }
    let op = FusedAttention::new(spans, scale, false);
    Ok(Some(q.contiguous()?.apply_op3(
        &row_blocks(k)?,
        &row_blocks(v)?,
        op,
    )?))
}

/// Whether the fused op takes these tensors: all CPU f32.
fn fusable(q: &Tensor, k: &Tensor, v: &Tensor) -> bool {
    q.device().is_cpu() && [q, k, v].iter().all(|t| t.dtype() == DType::F32)
}

/// [`attention_merged`] for inference: on CPU f32 the fused op writes each tile's rows
/// straight into the merged `(B, L, H * D)` output (no log-sum-exp column, no zeroed output
/// and no separate merge pass); no gradient flows through it. Elsewhere [`attention_merged`].
pub fn attention_merged_infer(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    if !(crate::fused::enabled(q) && fusable(q, k, v)) {
        return attention_merged(q, k, v, spans, scale);
    }
    // The shape checks of the training op.
    check_shapes(q, k, v, spans)?;
    let op = FusedAttention::new(spans, scale, true);
    q.contiguous()?
        .apply_op3_no_bwd(&row_blocks(k)?, &row_blocks(v)?, &op)
}

/// Checks that `q` `(B, H, L, D)`, `k`, `v` `(B, Hkv, Lk, D)` and `spans` fit together.
fn check_shapes(q: &Tensor, k: &Tensor, v: &Tensor, spans: &AttnSpans) -> Result<()> {
    let (b, h, l, d) = q.dims4()?;
    let (kb, hkv, lk, kd) = k.dims4()?;
    if kb != b || kd != d || v.dims() != k.dims() || hkv == 0 || h % hkv != 0 {
        candle_core::bail!(
            "attention: q {:?}, k {:?}, v {:?} do not fit together",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    if spans.batch != b || spans.rows != l || spans.keys != lk {
        candle_core::bail!(
            "attention: spans for ({}, {}, {}) but q has {b} x {l} rows over {lk} keys",
            spans.batch,
            spans.rows,
            spans.keys
        );
    }
    Ok(())
}

/// `t` `(B, Hkv, Lk, D)` as the fused forward reads it: every `(item, head)` block a run of
/// contiguous rows of `D`, the blocks at any stride. A KV cache narrowed to its filled
/// positions already is one, so decoding does not copy the whole cache every step.
fn row_blocks(t: &Tensor) -> Result<Tensor> {
    let (_, _, lk, d) = t.dims4()?;
    let st = t.stride();
    if (st[3] == 1 || d == 1) && (st[2] == d || lk == 1) {
        Ok(t.clone())
    } else {
        t.contiguous()
    }
}

/// The storage of a [`row_blocks`] tensor from its start, with the strides of its item and
/// head axes: block `(bi, h)` starts at `bi * strides[0] + h * strides[1]`.
fn blocks_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<(&'a [f32], [usize; 2])> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: expected f32");
    };
    let st = l.stride();
    Ok((&v[l.start_offset()..], [st[0], st[1]]))
}

/// [`attention`] composed of candle ops (the fallback for non-CPU or non-f32 tensors, and the
/// reference of the fused op's tests).
pub fn attention_composed(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    spans: &AttnSpans,
    scale: f64,
) -> Result<Tensor> {
    let (b, h, l, d) = q.dims4()?;
    let (_, hkv, lk, _) = k.dims4()?;
    let rep = h / hkv;
    let up = crate::ops::upcast(q.dtype());
    let qg = q.contiguous()?.reshape((b, hkv, rep * l, d))?;
    let att = (qg.matmul(&k.contiguous()?.t()?)? * scale)?.to_dtype(up)?;
    let mask = spans.to_mask(up, q.device())?.reshape((b, 1, 1, l, lk))?;
    let att = att
        .reshape((b, hkv, rep, l, lk))?
        .broadcast_add(&mask)?
        .reshape((b, hkv, rep * l, lk))?;
    let att = crate::ops::softmax_last(&att, crate::ops::ForwardMode::Differentiable)?
        .to_dtype(q.dtype())?;
    att.matmul(&v.contiguous()?)?.reshape((b, h, l, d))
}

#[derive(Debug, Clone)]
struct FusedAttention {
    spans: AttnSpans,
    scale: f32,
    /// Inference: the output `(B, L, H * D)` with the heads merged, no log-sum-exp column
    /// (so no backward).
    merged: bool,
}

impl FusedAttention {
    fn new(spans: &AttnSpans, scale: f64, merged: bool) -> Self {
        Self {
            spans: spans.clone(),
            scale: scale as f32,
            merged,
        }
    }
}

/// Query rows per tile: the tile's scores (`TILE x keys`) stay in cache.
const TILE: usize = 64;

struct Dims {
    b: usize,
    h: usize,
    l: usize,
    d: usize,
    hkv: usize,
    lk: usize,
}

/// The keys a tile of query rows `t0..t1` of item `b` may see, as one range covering both
/// spans of every row (rows with nothing to see are skipped).
fn tile_keys(spans: &AttnSpans, b: usize, t0: usize, t1: usize) -> std::ops::Range<usize> {
    let (mut lo, mut hi) = (usize::MAX, 0);
    for t in t0..t1 {
        for r in spans.ranges(b, t) {
            if !r.is_empty() {
                lo = lo.min(r.start);
                hi = hi.max(r.end);
            }
        }
    }
    if lo >= hi {
        0..0
    } else {
        lo..hi
    }
}

/// Scores of a tile, masked and turned into probabilities in place: `s` holds
/// `(t1 - t0) x keys.len()` scaled scores on entry. With `lse` given (the backward) the
/// forward's log-sum-exp is used; otherwise it is computed and written to `lse_out`. The
/// exponentials run vectorised over each row's visible keys only.
fn tile_probs(
    s: &mut [f32],
    spans: &AttnSpans,
    b: usize,
    t0: usize,
    keys: &std::ops::Range<usize>,
    lse_in: Option<&dyn Fn(usize) -> f32>,
    lse_out: &mut dyn FnMut(usize, f32),
) {
    let nk = keys.len();
    for (i, row) in s.chunks_mut(nk).enumerate() {
        let t = t0 + i;
        // The row's visible keys as up to two disjoint, ordered ranges relative to the tile
        // (no allocation: this runs once per query row and tile).
        let clip = |r: std::ops::Range<usize>| {
            r.start.max(keys.start).min(keys.end) - keys.start
                ..r.end.max(keys.start).min(keys.end) - keys.start
        };
        let [r0, r1] = spans.ranges(b, t).map(clip);
        let (mut a, mut c) = if r1.start < r0.start {
            (r1, r0)
        } else {
            (r0, r1)
        };
        if a.is_empty() {
            a = std::mem::replace(&mut c, 0..0);
        } else if !c.is_empty() && c.start <= a.end {
            a.end = a.end.max(c.end);
            c = 0..0;
        }
        let vis = [a, c];
        let vis = &vis[..vis.iter().filter(|r| !r.is_empty()).count()];
        // Everything outside the visible ranges has probability 0.
        let mut from = 0;
        for r in vis {
            row[from..r.start].fill(0.0);
            from = r.end;
        }
        row[from..].fill(0.0);
        // The forward's sum of exp(x - m) over the row, reused as the normaliser.
        let mut total = 0f32;
        let lse = match lse_in {
            Some(f) => f(t),
            None if vis.is_empty() => f32::NEG_INFINITY,
            None => {
                let m = vis
                    .iter()
                    .map(|r| crate::kernels::max(&row[r.clone()]))
                    .fold(f32::NEG_INFINITY, f32::max);
                if m == f32::NEG_INFINITY {
                    f32::NEG_INFINITY
                } else {
                    total = vis
                        .iter()
                        .map(|r| exp_shifted_sum(&mut row[r.clone()], m))
                        .sum();
                    m + total.ln()
                }
            }
        };
        if lse == f32::NEG_INFINITY {
            row.fill(0.0);
        } else if lse_in.is_some() {
            for r in vis {
                exp_shifted(&mut row[r.clone()], lse);
            }
        } else {
            // The row holds exp(x - m) already: divide by their sum.
            let inv = 1.0 / total;
            for r in vis {
                row[r.clone()].iter_mut().for_each(|x| *x *= inv);
            }
        }
        lse_out(t, lse);
    }
}

/// The operands of the fused forward as it reads them: `q` contiguous, `k` and `v` from
/// their blocks' start with the strides of the item and head axes ([`blocks_slice`]).
struct TileSrc<'a> {
    q: &'a [f32],
    k: &'a [f32],
    kst: [usize; 2],
    v: &'a [f32],
    vst: [usize; 2],
}

impl FusedAttention {
    /// The output rows `P V` of one task, tile `ti` of the query rows of the `rep` heads that
    /// share kv head `unit % hkv` of item `unit / hkv`, stacked head after head
    /// (`rep * rows x d`), or `None` when the tile sees no key. The heads' rows go into one
    /// product with the tile's keys and one with its values, so each K and V block is
    /// packed for gemm once instead of `rep` times. `lse(head in group, row, lse)` receives
    /// every row's log-sum-exp.
    fn tile_output(
        &self,
        src: &TileSrc,
        dims: &Dims,
        unit: usize,
        ti: usize,
        lse: &mut dyn FnMut(usize, usize, f32),
    ) -> Option<Vec<f32>> {
        let Dims { h, l, d, hkv, .. } = *dims;
        let rep = h / hkv;
        let (bi, g) = (unit / hkv, unit % hkv);
        let (t0, t1) = (ti * TILE, l.min(ti * TILE + TILE));
        let (ko, vo) = (
            bi * src.kst[0] + g * src.kst[1],
            bi * src.vst[0] + g * src.vst[1],
        );
        let keys = tile_keys(&self.spans, bi, t0, t1);
        let (rows, nk) = (t1 - t0, keys.len());
        if nk == 0 {
            return None;
        }
        // The tile's query rows of the group's heads, `rep * rows x d`.
        let first = bi * h + g * rep;
        let q_rows = |hh: usize| &src.q[((first + hh) * l + t0) * d..((first + hh) * l + t1) * d];
        let stacked: Vec<f32>;
        let qt = if rep == 1 {
            q_rows(0)
        } else {
            stacked = (0..rep).flat_map(|hh| q_rows(hh).iter().copied()).collect();
            &stacked
        };
        let kt = &src.k[ko + keys.start * d..ko + keys.end * d];
        let vt = &src.v[vo + keys.start * d..vo + keys.end * d];
        // S = Q K^T (K^T: element (c, j) = kt[j * d + c]).
        let mut sc = mul_a_bt(qt, kt, (rep * rows, nk, d), self.scale, false);
        for (hh, s) in sc.chunks_mut(rows * nk).enumerate() {
            tile_probs(s, &self.spans, bi, t0, &keys, None, &mut |t, x| {
                lse(hh, t, x)
            });
        }
        Some(mul_a_b(&sc, vt, (rep * rows, d, nk), 1.0, false))
    }

    /// The inference forward: every task writes its heads' rows of its tile into the merged
    /// `(B, L, H * D)` output, which starts unfilled (the tasks cover every element once).
    fn forward_merged(&self, src: &TileSrc, dims: &Dims) -> Vec<f32> {
        let Dims {
            b, h, l, d, hkv, ..
        } = *dims;
        let rep = h / hkv;
        let n_tiles = l.div_ceil(TILE);
        let len = b * l * h * d;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        let ptr = SyncPtr(out.as_mut_ptr());
        (0..b * hkv * n_tiles).into_par_iter().for_each(|task| {
            let (unit, ti) = (task / n_tiles, task % n_tiles);
            let (bi, g) = (unit / hkv, unit % hkv);
            let (t0, t1) = (ti * TILE, l.min(ti * TILE + TILE));
            let pv = self.tile_output(src, dims, unit, ti, &mut |_, _, _| {});
            for hh in 0..rep {
                let head = g * rep + hh;
                for t in t0..t1 {
                    let at = ((bi * l + t) * h + head) * d;
                    // SAFETY: row t of head `head` of item bi is written by this task only
                    // (one task per item, kv group and tile), inside the allocation of `len`.
                    let dst = unsafe { std::slice::from_raw_parts_mut(ptr.get().add(at), d) };
                    match &pv {
                        Some(pv) => {
                            let r = (hh * (t1 - t0) + (t - t0)) * d;
                            dst.copy_from_slice(&pv[r..r + d]);
                        }
                        // A tile that sees no key: rows of zeros, as the training op's.
                        None => dst.fill(0.0),
                    }
                }
            }
        });
        // SAFETY: the tasks above wrote all `len` elements.
        unsafe { out.set_len(len) };
        out
    }
}

impl CustomOp3 for FusedAttention {
    fn name(&self) -> &'static str {
        "fused-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let q = f32_slice(s1, l1, "fused attention q")?;
        let (k, kst) = blocks_slice(s2, l2, "fused attention k")?;
        let (v, vst) = blocks_slice(s3, l3, "fused attention v")?;
        let [b, h, l, d] = <[usize; 4]>::try_from(l1.dims())
            .map_err(|_| candle_core::Error::Msg("fused attention: q must have rank 4".into()))?;
        let dims = Dims {
            b,
            h,
            l,
            d,
            hkv: l2.dims()[1],
            lk: l2.dims()[2],
        };
        let src = TileSrc { q, k, kst, v, vst };
        if self.merged {
            let out = self.forward_merged(&src, &dims);
            return Ok((CpuStorage::F32(out), Shape::from((b, l, h * d))));
        }
        let w = d + 1;
        let mut out = vec![0f32; b * h * l * w];
        let (hkv, rep) = (dims.hkv, h / dims.hkv);
        let n_tiles = l.div_ceil(TILE);
        // One task per (item, kv head, tile of query rows), over the `rep` query heads that
        // share the kv head (see `tile_output`). A task's output is `rep` disjoint runs of
        // rows, handed out in memory order.
        let mut outs: Vec<Vec<&mut [f32]>> = (0..b * hkv * n_tiles)
            .map(|_| Vec::with_capacity(rep))
            .collect();
        let mut rest: &mut [f32] = &mut out;
        for bh in 0..b * h {
            let unit = (bh / h) * hkv + (bh % h) / rep;
            for ti in 0..n_tiles {
                let rows = l.min(ti * TILE + TILE) - ti * TILE;
                let (c, r) = std::mem::take(&mut rest).split_at_mut(rows * w);
                outs[unit * n_tiles + ti].push(c);
                rest = r;
            }
        }
        outs.into_par_iter().enumerate().for_each(|(task, mut o)| {
            let (unit, ti) = (task / n_tiles, task % n_tiles);
            let t0 = ti * TILE;
            let pv = self.tile_output(&src, &dims, unit, ti, &mut |hh, t, lse| {
                o[hh][(t - t0) * w + d] = lse;
            });
            let rows = l.min(t0 + TILE) - t0;
            match pv {
                // Each head's rows into the first d columns of its output rows.
                Some(pv) => {
                    for (head, ph) in o.iter_mut().zip(pv.chunks(rows * d)) {
                        for (orow, prow) in head.chunks_mut(w).zip(ph.chunks(d)) {
                            orow[..d].copy_from_slice(prow);
                        }
                    }
                }
                None => {
                    for head in o.iter_mut() {
                        for i in 0..rows {
                            head[i * w + d] = f32::NEG_INFINITY;
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, h, l, w))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, h, l, d) = q.dims4()?;
        let (_, hkv, lk, _) = k.dims4()?;
        let dims = Dims {
            b,
            h,
            l,
            d,
            hkv,
            lk,
        };
        let host = |t: &Tensor| -> Result<Vec<f32>> { t.flatten_all()?.to_vec1::<f32>() };
        let (qv, kv, vv) = (host(q)?, host(k)?, host(v)?);
        let (res, gres) = (host(res)?, host(grad_res)?);
        let (dq, dk, dv) = self.backward(&dims, &qv, &kv, &vv, &res, &gres);
        let dev = q.device();
        Ok((
            Some(Tensor::from_vec(dq, (b, h, l, d), dev)?),
            Some(Tensor::from_vec(dk, (b, hkv, lk, d), dev)?),
            Some(Tensor::from_vec(dv, (b, hkv, lk, d), dev)?),
        ))
    }
}

/// One backward task's result: its unit, the unit's partial dK and dV, and its dQ tiles by
/// first row.
type TaskGrads = (usize, Vec<f32>, Vec<f32>, Vec<(usize, Vec<f32>)>);

impl FusedAttention {
    /// `(dq, dk, dv)` from the forward's output rows `res` (`o` and log-sum-exp) and their
    /// gradient `gres` (both `(b, h, l, d + 1)`).
    fn backward(
        &self,
        dims: &Dims,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        res: &[f32],
        gres: &[f32],
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let Dims {
            b,
            h,
            l,
            d,
            hkv,
            lk,
        } = *dims;
        let w = d + 1;
        let rep = h / hkv;
        let unit_len = lk * d;
        // Tasks: the query tiles of one (item, kv head) unit, split into groups so that there
        // are enough tasks for every thread; each group accumulates its own dK, dV of the unit.
        let n_tiles = l.div_ceil(TILE);
        let units = b * hkv;
        let groups = (2 * rayon::current_num_threads())
            .div_ceil(units)
            .clamp(1, (rep * n_tiles).max(1));
        let results: Vec<TaskGrads> = (0..units * groups)
            .into_par_iter()
            .map(|task| {
                let (unit, g) = (task / groups, task % groups);
                let (bi, kvh) = (unit / hkv, unit % hkv);
                let kvo = unit * unit_len;
                let (ku, vu) = (&k[kvo..kvo + unit_len], &v[kvo..kvo + unit_len]);
                let mut dk = vec![0f32; unit_len];
                let mut dv = vec![0f32; unit_len];
                let mut dq_tiles = Vec::new();
                for tile in (0..rep * n_tiles).filter(|i| i % groups == g) {
                    let head = kvh * rep + tile / n_tiles;
                    let t0 = (tile % n_tiles) * TILE;
                    let t1 = l.min(t0 + TILE);
                    let bh = bi * h + head;
                    let keys = tile_keys(&self.spans, bi, t0, t1);
                    let (rows, nk) = (t1 - t0, keys.len());
                    if nk == 0 {
                        continue;
                    }
                    let r0 = bh * l + t0;
                    let qt = &q[r0 * d..(r0 + rows) * d];
                    let kt = &ku[keys.start * d..keys.end * d];
                    let vt = &vu[keys.start * d..keys.end * d];
                    // dO of the tile (the lse column's gradient is ignored) and
                    // D = rowsum(dO * O).
                    let mut go = vec![0f32; rows * d];
                    let mut delta = vec![0f32; rows];
                    for i in 0..rows {
                        let (gr, orow) = (
                            &gres[(r0 + i) * w..(r0 + i) * w + d],
                            &res[(r0 + i) * w..(r0 + i) * w + d],
                        );
                        go[i * d..(i + 1) * d].copy_from_slice(gr);
                        delta[i] = gr.iter().zip(orow).map(|(a, b)| a * b).sum();
                    }
                    // P from the recomputed scores and the saved log-sum-exp.
                    let mut p = mul_a_bt(qt, kt, (rows, nk, d), self.scale, false);
                    let lse = |t: usize| res[(bh * l + t) * w + d];
                    tile_probs(
                        &mut p,
                        &self.spans,
                        bi,
                        t0,
                        &keys,
                        Some(&lse),
                        &mut |_, _| {},
                    );
                    // dV += P^T dO.
                    matmul(
                        (nk, d, rows),
                        &mut dv[keys.start * d..keys.end * d],
                        d,
                        true,
                        &p,
                        (1, nk),
                        &go,
                        (d, 1),
                        1.0,
                        false,
                    );
                    // dP = dO V^T, then dS = P * (dP - D) * scale, in place.
                    let mut ds = mul_a_bt(&go, vt, (rows, nk, d), 1.0, false);
                    for i in 0..rows {
                        let (dsr, pr) = (&mut ds[i * nk..(i + 1) * nk], &p[i * nk..(i + 1) * nk]);
                        for (x, &pp) in dsr.iter_mut().zip(pr) {
                            *x = pp * (*x - delta[i]) * self.scale;
                        }
                    }
                    // dQ = dS K; dK += dS^T Q.
                    let dqt = mul_a_b(&ds, kt, (rows, d, nk), 1.0, false);
                    matmul(
                        (nk, d, rows),
                        &mut dk[keys.start * d..keys.end * d],
                        d,
                        true,
                        &ds,
                        (1, nk),
                        qt,
                        (d, 1),
                        1.0,
                        false,
                    );
                    dq_tiles.push((r0, dqt));
                }
                (unit, dk, dv, dq_tiles)
            })
            .collect();
        let mut dq = vec![0f32; b * h * l * d];
        let mut dk = vec![0f32; b * hkv * unit_len];
        let mut dv = vec![0f32; b * hkv * unit_len];
        for (unit, udk, udv, tiles) in results {
            let o = unit * unit_len;
            dk[o..o + unit_len]
                .iter_mut()
                .zip(&udk)
                .for_each(|(x, y)| *x += y);
            dv[o..o + unit_len]
                .iter_mut()
                .zip(&udv)
                .for_each(|(x, y)| *x += y);
            for (r0, t) in tiles {
                dq[r0 * d..r0 * d + t.len()].copy_from_slice(&t);
            }
        }
        (dq, dk, dv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;
    use rand::{Rng, SeedableRng};

    fn randn(shape: (usize, usize, usize, usize), seed: u64) -> Result<Tensor> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
    }

    /// Values and gradients of `sum(w * attention(q, k, v))` on both paths.
    fn both(
        shape_q: (usize, usize, usize, usize),
        shape_k: (usize, usize, usize, usize),
        spans: &AttnSpans,
    ) -> Result<Vec<(Tensor, Tensor)>> {
        let q = Var::from_tensor(&randn(shape_q, 1)?)?;
        let k = Var::from_tensor(&randn(shape_k, 2)?)?;
        let v = Var::from_tensor(&randn(shape_k, 3)?)?;
        let w = randn(shape_q, 4)?;
        let scale = 1.0 / (shape_q.3 as f64).sqrt();
        let mut out = Vec::new();
        for fused in [true, false] {
            let f = if fused { attention } else { attention_composed };
            let y = f(q.as_tensor(), k.as_tensor(), v.as_tensor(), spans, scale)?;
            let g = (&y * &w)?.sum_all()?.backward()?;
            out.push((y, g.get(q.as_tensor()).unwrap().clone()));
            out.push((
                g.get(k.as_tensor()).unwrap().clone(),
                g.get(v.as_tensor()).unwrap().clone(),
            ));
        }
        Ok(out)
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        crate::check::max_abs_diff(a, b).unwrap() as f32
    }

    fn check(spans: AttnSpans, q: (usize, usize, usize, usize), k: (usize, usize, usize, usize)) {
        let r = both(q, k, &spans).unwrap();
        let (fused_y, fused_dq) = &r[0];
        let (fused_dk, fused_dv) = &r[1];
        let (ref_y, ref_dq) = &r[2];
        let (ref_dk, ref_dv) = &r[3];
        for (name, a, b) in [
            ("y", fused_y, ref_y),
            ("dq", fused_dq, ref_dq),
            ("dk", fused_dk, ref_dk),
            ("dv", fused_dv, ref_dv),
        ] {
            let e = max_diff(a, b);
            assert!(e < 2e-5, "{name}: fused vs composed differ by {e}");
        }
    }

    /// Causal attention with GQA, odd lengths and a head width that is no multiple of 8.
    #[test]
    fn fused_causal_matches_composed_values_and_gradients() {
        check(AttnSpans::causal(2, 7, 0), (2, 4, 7, 12), (2, 2, 7, 12));
        check(AttnSpans::causal(1, 33, 0), (1, 2, 33, 16), (1, 1, 33, 16));
        // Queries after a cached past.
        check(AttnSpans::causal(2, 3, 5), (2, 2, 3, 8), (2, 2, 8, 8));
        // Several query tiles, the last one partial.
        check(
            AttnSpans::causal(1, 150, 0),
            (1, 2, 150, 16),
            (1, 1, 150, 16),
        );
        // Four query heads stacked per kv head, two items, two kv heads, three tiles.
        check(AttnSpans::causal(2, 130, 0), (2, 8, 130, 8), (2, 2, 130, 8));
    }

    /// Keys and values read in place from a larger buffer (a KV cache narrowed to its filled
    /// positions, two items, GQA): the same output as from contiguous copies, which the
    /// composed path gets.
    #[test]
    fn fused_reads_narrowed_cache_blocks_in_place() -> Result<()> {
        let (b, h, hkv, l, past, cap, d) = (2, 4, 2, 3, 6, 16, 8);
        let q = randn((b, h, l, d), 5)?;
        let kc = randn((b, hkv, cap, d), 6)?.narrow(2, 0, past + l)?;
        let vc = randn((b, hkv, cap, d), 7)?.narrow(2, 0, past + l)?;
        assert!(!kc.is_contiguous());
        let spans = AttnSpans::causal(b, l, past);
        let fused = attention(&q, &kc, &vc, &spans, 0.3)?;
        let composed = attention_composed(&q, &kc.contiguous()?, &vc.contiguous()?, &spans, 0.3)?;
        let e = max_diff(&fused, &composed);
        assert!(e < 2e-6, "narrowed cache: fused vs composed differ by {e}");
        Ok(())
    }

    /// Packed sequences (block-diagonal causal), windows, and two-range spans.
    #[test]
    fn fused_packed_windows_and_two_ranges_match_composed() {
        check(
            AttnSpans::packed(&[5, 1, 9]),
            (1, 4, 15, 16),
            (1, 2, 15, 16),
        );
        // Sequences that cross tile boundaries.
        check(
            AttnSpans::packed(&[70, 3, 90]),
            (1, 2, 163, 8),
            (1, 1, 163, 8),
        );
        check(AttnSpans::windows(&[4, 4, 3]), (1, 2, 11, 8), (1, 2, 11, 8));
        // Windows across tiles with three query heads per kv head.
        check(
            AttnSpans::windows(&[64, 64, 20]),
            (1, 3, 148, 8),
            (1, 1, 148, 8),
        );
        // A shared prefix of 4 keys plus each branch's own causal range.
        let spans: Vec<[u32; 4]> = (0..10u32)
            .map(|t| {
                if t < 4 {
                    [0, 0, 0, t + 1]
                } else if t < 7 {
                    [0, 4, 4, t + 1]
                } else {
                    [0, 4, 7, t + 1]
                }
            })
            .collect();
        let s = AttnSpans::new(1, 10, 10, spans).unwrap();
        check(s, (1, 2, 10, 8), (1, 1, 10, 8));
    }

    /// Central finite differences of `sum(w * attention)` agree with the fused backward.
    #[test]
    fn fused_backward_matches_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let spans = AttnSpans::packed(&[3, 4]);
        let to64 = |t: Tensor| t.to_dtype(DType::F64);
        let q = randn((1, 2, 7, 4), 11)?;
        let k = randn((1, 1, 7, 4), 12)?;
        let v = randn((1, 1, 7, 4), 13)?;
        let w = randn((1, 2, 7, 4), 14)?;
        let qv = Var::from_tensor(&q)?;
        let y = attention(qv.as_tensor(), &k, &v, &spans, 0.5)?;
        let g = (&y * &w)?.sum_all()?.backward()?;
        let dq = g
            .get(qv.as_tensor())
            .unwrap()
            .flatten_all()?
            .to_vec1::<f32>()?;
        // The f64 composed path as the function whose slope we take.
        let (k64, v64, w64) = (to64(k)?, to64(v)?, to64(w)?);
        let f = |qq: &Tensor| -> Result<f64> {
            let y = attention_composed(qq, &k64, &v64, &spans, 0.5)?;
            (y * &w64)?.sum_all()?.to_scalar::<f64>()
        };
        let base = to64(q)?.flatten_all()?.to_vec1::<f64>()?;
        let eps = 1e-5;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..12 {
            let i = rng.random_range(0..base.len());
            let mut p = base.clone();
            p[i] += eps;
            let mut m = base.clone();
            m[i] -= eps;
            let fp = f(&Tensor::from_vec(p, (1, 2, 7, 4), &dev)?)?;
            let fm = f(&Tensor::from_vec(m, (1, 2, 7, 4), &dev)?)?;
            let num = (fp - fm) / (2.0 * eps);
            assert!(
                (num - dq[i] as f64).abs() < 1e-3 * (1.0 + num.abs()),
                "dq[{i}]: finite difference {num}, backward {}",
                dq[i]
            );
        }
        Ok(())
    }

    #[test]
    fn bad_spans_are_errors() {
        assert!(AttnSpans::new(1, 2, 3, vec![[0, 0, 0, 4], [0, 0, 0, 1]]).is_err());
        assert!(AttnSpans::new(1, 2, 3, vec![[0, 0, 0, 1]]).is_err());
        assert!(AttnSpans::new(1, 1, 3, vec![[2, 1, 0, 1]]).is_err());
    }
}
