//! The query tiles of the fused attention: which keys a tile sees, and its scores turned
//! into probabilities (forward and backward share both).

use super::AttnSpans;
use crate::kernels::{exp_shifted, exp_shifted_sum};

/// Query rows per tile: the tile's scores (`TILE x keys`) stay in cache.
pub(super) const TILE: usize = 64;

pub(super) struct Dims {
    pub(super) b: usize,
    pub(super) h: usize,
    pub(super) l: usize,
    pub(super) d: usize,
    pub(super) hkv: usize,
    pub(super) lk: usize,
}

/// The keys a tile of query rows `t0..t1` of item `b` may see, as one range covering both
/// spans of every row (rows with nothing to see are skipped).
pub(super) fn tile_keys(
    spans: &AttnSpans,
    b: usize,
    t0: usize,
    t1: usize,
) -> std::ops::Range<usize> {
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
pub(super) fn tile_probs(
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
/// their blocks' start with the strides of the item and head axes ([`blocks_slice`](super::blocks_slice)).
pub(super) struct TileSrc<'a> {
    pub(super) q: &'a [f32],
    pub(super) k: &'a [f32],
    pub(super) kst: [usize; 2],
    pub(super) v: &'a [f32],
    pub(super) vst: [usize; 2],
}
