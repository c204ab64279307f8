//! Direct convolution for CPUs with AVX-512: a register tile of 4 output channels x 6 vectors
//! of 16 output positions, accumulated over every (input channel, kernel tap) with fused
//! multiply-adds straight from a staged copy of the input rows.
//!
//! The im2col + gemm path copies each block's input about `K` times (shifted rows or patches)
//! and gemm packs that copy once more; here a block's input rows are staged once, zero padded
//! and, for strided convolutions, split into column phases, so that every tap of every output
//! vector is one unaligned 16-float load at a fixed offset. Each output element sums its
//! products in one fixed order (the bias, then channel by channel, tap by tap), however the
//! rows fall into blocks and threads: the bits do not depend on the thread count.
//! [`crate::conv`] sends it the stride-1 kernels that Winograd does not take (strided ones
//! measured faster on im2col + gemm); [`crate::winograd`] runs its products on [`tile`].

use crate::conv::Geometry;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Output channels per register tile.
pub(crate) const OCT: usize = 4;
/// Vectors of output positions per register tile (`OCT * NV` accumulators, `NV` inputs and a
/// broadcast weight: 31 of the 32 registers).
pub(crate) const NV: usize = 6;
/// f32 lanes per vector.
pub(crate) const L: usize = 16;

/// Whether this CPU runs the kernel.
pub(crate) fn supported() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The weights `[OC, C, K, K]` (`taps = C * K * K` per output channel) regrouped per tile of
/// [`OCT`] output channels: `[tile, C, K * K, OCT]`, zero for the channels past `OC` in the
/// last tile.
pub(crate) fn pack_weights(wt: &[f32], oc: usize, taps: usize) -> Vec<f32> {
    let tiles = oc.div_ceil(OCT);
    let mut v = vec![0f32; tiles * taps * OCT];
    for (o, w) in wt.chunks_exact(taps).take(oc).enumerate() {
        let (t, lane) = (o / OCT, o % OCT);
        for (j, &x) in w.iter().enumerate() {
            v[(t * taps + j) * OCT + lane] = x;
        }
    }
    v
}

/// How a block's input is staged: `[C, rows, phases, width]` with element `(c, r, ph, q)` the
/// zero-padded input at row `iy0 + r`, column `q * phases + ph - left` (a strided kernel reads
/// each phase with stride 1).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Staging {
    pub(crate) width: usize,
    pub(crate) rows: usize,
    pub(crate) phases: usize,
}

impl Staging {
    /// The staging of `out_rows` output rows of `g`: wide enough that the last vector of a row
    /// reads its 16 lanes (those past the row are computed and dropped) at every tap.
    pub(crate) fn new(g: &Geometry, out_rows: usize) -> Self {
        Self {
            width: (g.ow.div_ceil(L) * L + (g.k - 1) / g.s).next_multiple_of(L),
            rows: (out_rows - 1) * g.s + g.k,
            phases: g.s,
        }
    }

    /// Elements of one staged input row (all phases).
    pub(crate) fn row(&self) -> usize {
        self.phases * self.width
    }

    /// Elements of the staged block of `c` channels.
    pub(crate) fn len(&self, c: usize) -> usize {
        c * self.rows * self.row()
    }

    /// Fills `buf` (exactly [`Staging::len`] long) from input row `iy0` of the image `x`
    /// `[C, H, W]`; every element is written.
    pub(crate) fn stage(&self, g: &Geometry, x: &[f32], iy0: isize, buf: &mut [f32]) {
        let (w, s, width) = (g.w, self.phases, self.width);
        let rs = self.row();
        for (ci, plane) in buf.chunks_exact_mut(self.rows * rs).enumerate() {
            let src = &x[ci * g.h * w..][..g.h * w];
            for (r, drow) in plane.chunks_exact_mut(rs).enumerate() {
                let iy = iy0 + r as isize;
                if iy < 0 || iy >= g.h as isize {
                    drow.fill(0.0);
                    continue;
                }
                let line = &src[iy as usize * w..][..w];
                for (ph, d) in drow.chunks_exact_mut(width).enumerate() {
                    if s == 1 {
                        // Column q holds input column q - left.
                        let lo = g.left.min(width);
                        let hi = (g.left + w).min(width);
                        d[..lo].fill(0.0);
                        d[lo..hi].copy_from_slice(&line[..hi - lo]);
                        d[hi..].fill(0.0);
                    } else {
                        // Columns q with input column `q * s + ph - left` in the image, copied
                        // without a branch per element.
                        let lo = g.left.saturating_sub(ph).div_ceil(s).min(width);
                        let hi = (w + g.left).saturating_sub(ph).div_ceil(s).clamp(lo, width);
                        d[..lo].fill(0.0);
                        d[hi..].fill(0.0);
                        if lo < hi {
                            let ix0 = lo * s + ph - g.left;
                            for (o, &v) in d[lo..hi].iter_mut().zip(line[ix0..].iter().step_by(s)) {
                                *o = v;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Output rows `oy0..oy1` of one image `x` `[C, H, W]`: stages the rows into `buf` (resized as
/// needed), runs the tiles and writes `bias + W · x` to `out`, the block's first element of
/// output channel 0, with channel stride `plane`.
///
/// # Safety
/// `out + o * plane + (0..(oy1 - oy0) * OW)` must be valid for writes and touched by no one
/// else during the call, for every output channel `o < OC` (`packed` from [`pack_weights`] for
/// `OC` channels and `g`'s taps). The CPU must have AVX-512F ([`supported`]).
#[allow(clippy::too_many_arguments)]
// Index loops over the small fixed arrays keep the kernels' register tiles explicit.
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn conv_rows(
    g: &Geometry,
    x: &[f32],
    packed: &[f32],
    oc: usize,
    bias: Option<&[f32]>,
    (oy0, oy1): (usize, usize),
    out: *mut f32,
    plane: usize,
    buf: &mut Vec<f32>,
) {
    let st = Staging::new(g, oy1 - oy0);
    let len = st.len(g.c);
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    let buf = &mut buf[..len];
    st.stage(g, x, (oy0 * g.s) as isize - g.top as isize, buf);
    let (s, k, width) = (g.s, g.k, st.width);
    let rs = st.row();
    let taps: Vec<usize> = (0..k * k)
        .map(|t| {
            let (ky, kx) = (t / k, t % k);
            ky * rs + (kx % s) * width + kx / s
        })
        .collect();
    let per_row = g.ow.div_ceil(L);
    let positions = (oy1 - oy0) * per_row;
    // Position p: output row p / per_row, its vector p % per_row.
    let offset = |p: usize| (p / per_row) * s * rs + (p % per_row) * L;
    let cs = st.rows * rs;
    let max_tap = taps.iter().copied().max().unwrap_or(0);
    // Every load of the kernel lies inside the staged block.
    assert!((g.c - 1) * cs + max_tap + offset(positions - 1) + L <= buf.len());
    assert!(packed.len() == oc.div_ceil(OCT) * g.c * k * k * OCT);
    let mut acc = [[[0f32; L]; NV]; OCT];
    for t in 0..oc.div_ceil(OCT) {
        let wt = &packed[t * g.c * k * k * OCT..];
        let mut b = [0f32; OCT];
        for (lane, v) in b.iter_mut().enumerate() {
            *v = bias
                .and_then(|b| b.get(t * OCT + lane))
                .copied()
                .unwrap_or(0.0);
        }
        for p0 in (0..positions).step_by(NV) {
            let valid = NV.min(positions - p0);
            let mut off = [0usize; NV];
            for (v, o) in off.iter_mut().enumerate().take(valid) {
                *o = offset(p0 + v);
            }
            // SAFETY: the loads stay inside `buf` (asserted above), the weights inside
            // `packed`; the caller guarantees AVX-512F.
            unsafe {
                tile(
                    valid,
                    buf.as_ptr(),
                    cs,
                    g.c,
                    &taps,
                    &off,
                    wt.as_ptr(),
                    &b,
                    &mut acc,
                )
            };
            for lane in 0..OCT.min(oc - t * OCT) {
                for (v, a) in acc[lane].iter().enumerate().take(valid) {
                    let p = p0 + v;
                    let (r, xv) = (p / per_row, p % per_row);
                    let n = L.min(g.ow - xv * L);
                    let at = (t * OCT + lane) * plane + r * g.ow + xv * L;
                    // SAFETY: `r < oy1 - oy0` and `xv * L + n <= OW`: inside this block's
                    // rows of channel `t * OCT + lane < OC`, which the caller hands over.
                    unsafe { std::ptr::copy_nonoverlapping(a.as_ptr(), out.add(at), n) };
                }
            }
        }
    }
}

/// The accumulators of one tile: `[OCT][NV][16]`, output channel-major.
pub(crate) type Acc = [[[f32; L]; NV]; OCT];

/// One register tile of `nv <= NV` position vectors: `acc[o][v] = bias[o] + Σ_c Σ_tap w[c,
/// tap, o] · src[c * cs + tap + off[v] ..][..16]`, the sum in that order (`acc[o][nv..]` is
/// left as it was). Fewer vectors than [`NV`] compile their own loop, so a short last tile
/// does no extra products.
///
/// # Safety
/// AVX-512F; every `src` load `(c * cs + taps[j] + off[v]) .. + 16` for `v < nv` and every
/// weight `w[(c * taps.len() + j) * OCT + o]` must be readable.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn tile(
    nv: usize,
    src: *const f32,
    cs: usize,
    c: usize,
    taps: &[usize],
    off: &[usize; NV],
    w: *const f32,
    bias: &[f32; OCT],
    out: &mut Acc,
) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded from the caller.
    unsafe {
        match nv {
            6 => tile_n::<6>(src, cs, c, taps, off, w, bias, out),
            5 => tile_n::<5>(src, cs, c, taps, off, w, bias, out),
            4 => tile_n::<4>(src, cs, c, taps, off, w, bias, out),
            3 => tile_n::<3>(src, cs, c, taps, off, w, bias, out),
            2 => tile_n::<2>(src, cs, c, taps, off, w, bias, out),
            1 => tile_n::<1>(src, cs, c, taps, off, w, bias, out),
            _ => unreachable!("1 to {NV} vectors"),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (nv, src, cs, c, taps, off, w, bias, out);
        unreachable!("the direct convolution needs AVX-512")
    }
}

/// [`tile`] for `N` vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
unsafe fn tile_n<const N: usize>(
    src: *const f32,
    cs: usize,
    c: usize,
    taps: &[usize],
    off: &[usize; NV],
    w: *const f32,
    bias: &[f32; OCT],
    out: &mut Acc,
) {
    let mut acc = [[_mm512_setzero_ps(); N]; OCT];
    for o in 0..OCT {
        let b = _mm512_set1_ps(bias[o]);
        for a in acc[o].iter_mut() {
            *a = b;
        }
    }
    let mut wp = w;
    let mut sc = src;
    for _ in 0..c {
        for &t in taps {
            // SAFETY: in bounds by the caller's contract.
            unsafe {
                let p = sc.add(t);
                let mut x = [_mm512_setzero_ps(); N];
                for v in 0..N {
                    x[v] = _mm512_loadu_ps(p.add(off[v]));
                }
                for o in 0..OCT {
                    let wv = _mm512_set1_ps(*wp.add(o));
                    for v in 0..N {
                        acc[o][v] = _mm512_fmadd_ps(wv, x[v], acc[o][v]);
                    }
                }
                wp = wp.add(OCT);
            }
        }
        // SAFETY: the next channel's plane (one past the last one at most).
        sc = unsafe { sc.add(cs) };
    }
    for o in 0..OCT {
        for v in 0..N {
            // SAFETY: `out[o][v]` is 16 floats.
            unsafe { _mm512_storeu_ps(out[o][v].as_mut_ptr(), acc[o][v]) };
        }
    }
}
