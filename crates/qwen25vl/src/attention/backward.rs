//! The fused attention's backward: dQ, dK and dV recomputed tile by tile from the saved
//! log-sum-exp (the probabilities are never stored).

use super::tile::{tile_keys, tile_probs, Dims, TILE};
use super::FusedAttention;
use crate::kernels::{matmul, mul_a_b, mul_a_bt};
use rayon::prelude::*;

/// One backward task's result: its unit, the unit's partial dK and dV, and its dQ tiles by
/// first row.
type TaskGrads = (usize, Vec<f32>, Vec<f32>, Vec<(usize, Vec<f32>)>);

impl FusedAttention {
    /// `(dq, dk, dv)` from the forward's output rows `res` (`o` and log-sum-exp) and their
    /// gradient `gres` (both `(b, h, l, d + 1)`).
    pub(super) fn backward(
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
