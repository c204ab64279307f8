//! The fused attention's forward on CPU f32 (output rows with their log-sum-exp, or merged
//! rows for inference) and its `CustomOp3` impl, whose `bwd` hands over to `backward.rs`.

use super::tile::{tile_keys, tile_probs, Dims, TileSrc, TILE};
use super::{blocks_slice, FusedAttention};
use crate::kernels::{f32_slice, mul_a_b, mul_a_bt, SyncPtr};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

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
