//! Winograd F(2x2, 3x3) for the stride-1 3x3 convolutions on CPUs with AVX-512.
//!
//! Each 2x2 block of outputs ("tile") is `Aᵀ [Σ_c U_c ⊙ (Bᵀ d_c B)] A`, with `d_c` the tile's
//! 4x4 input patch of channel `c` and `U_c = G g_c Gᵀ` the transformed 3x3 weights: 16 products
//! per tile and channel instead of 36. The transforms only add, subtract and halve (exact
//! coefficients; `U` is formed in f64 and rounded once), so results agree with the direct sum
//! to rounding. The 16 sums over channels are 16 matrix products, run by
//! [`crate::direct`]'s register tile with one tap. Every tile's value depends only on its own
//! inputs, in a fixed order, so blocks and threads do not change the bits.

use crate::conv::Geometry;
use crate::direct::{self, Staging, L, NV, OCT};
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Vectors of tiles per product: a panel of 64 tiles x 160 channels (40 KB) stays in the L1
/// cache while every output channel reads it (one of [`NV`] = 6 vectors would not fit).
const PANEL: usize = 4;

/// Elements of a 4x4 transformed tile.
const XI: usize = 16;

/// Input channels below which the transforms cost more than the products save (the RGB
/// input convolution).
const MIN_CHANNELS: usize = 16;

/// Whether `g` takes this path: a 3x3 stride-1 kernel on a CPU with AVX-512F, with output
/// rows of at least 16 tiles (narrower ones would leave lanes of every vector idle) and enough
/// input channels.
pub(crate) fn applies(g: &Geometry) -> bool {
    g.k == 3 && g.s == 1 && g.ow >= 2 * L && g.c >= MIN_CHANNELS && direct::supported()
}

/// `U = G g Gᵀ` of the weights `[OC, C, 3, 3]`, for each of the 16 elements `ξ` packed as
/// [`direct::pack_weights`] packs a 1x1 kernel: `[ξ, tile, C, OCT]`.
pub(crate) fn transform_weights(wt: &[f32], oc: usize, c: usize) -> Vec<f32> {
    const G: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    let mut per_xi = vec![vec![0f32; oc * c]; XI];
    for (at, g) in wt.chunks_exact(9).take(oc * c).enumerate() {
        for (xi, u) in per_xi.iter_mut().enumerate() {
            let (a, b) = (xi / 4, xi % 4);
            let mut sum = 0f64;
            for i in 0..3 {
                for j in 0..3 {
                    sum += G[a][i] * g[i * 3 + j] as f64 * G[b][j];
                }
            }
            u[at] = sum as f32;
        }
    }
    per_xi
        .iter()
        .flat_map(|u| direct::pack_weights(u, oc, c))
        .collect()
}

/// Staged input and transformed tiles of a block of `rows` output rows of `g`.
struct Plan {
    staging: Staging,
    /// Tile rows of the block.
    nty: usize,
    /// Vectors of 16 tiles per tile row.
    ntv: usize,
}

impl Plan {
    fn new(g: &Geometry, rows: usize) -> Self {
        let ntv = g.ow.div_ceil(2).div_ceil(L);
        let nty = rows.div_ceil(2);
        Self {
            // Tile column `t` reads phase columns `t` and `t + 1`.
            staging: Staging {
                width: (ntv * L + 1).next_multiple_of(L),
                rows: 2 * nty + 2,
                phases: 2,
            },
            nty,
            ntv,
        }
    }

    /// Tiles of the block (each tile row padded to whole vectors).
    fn tiles(&self) -> usize {
        self.nty * self.ntv * L
    }
}

/// Elements of one block's buffers (staged rows, transformed tiles, their products) for `rows`
/// output rows of `oc` channels; [`crate::conv`] sizes its blocks by this.
pub(crate) fn block_len(g: &Geometry, oc: usize, rows: usize) -> usize {
    let plan = Plan::new(g, rows);
    plan.staging.len(g.c) + XI * (g.c + oc) * plan.tiles()
}

/// Output rows `oy0..oy1` (`oy0` even) of one image `x` `[C, H, W]`, as
/// [`direct::conv_rows`] with `u` from [`transform_weights`].
///
/// # Safety
/// As [`direct::conv_rows`].
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn conv_rows(
    g: &Geometry,
    x: &[f32],
    u: &[f32],
    oc: usize,
    bias: Option<&[f32]>,
    (oy0, oy1): (usize, usize),
    out: *mut f32,
    plane: usize,
    buf: &mut Vec<f32>,
) {
    let plan = Plan::new(g, oy1 - oy0);
    let (slen, tp) = (plan.staging.len(g.c), plan.tiles());
    let len = block_len(g, oc, oy1 - oy0);
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    let (staged, rest) = buf[..len].split_at_mut(slen);
    let (v, m) = rest.split_at_mut(XI * g.c * tp);
    plan.staging
        .stage(g, x, oy0 as isize - g.top as isize, staged);
    // SAFETY: AVX-512F by the caller; the buffers are sized by the plan.
    unsafe { input_transform(staged, &plan, g.c, v) };
    let tiles = oc.div_ceil(OCT);
    let per_xi = tiles * g.c * OCT;
    assert!(u.len() == XI * per_xi && m.len() >= XI * oc * tp);
    let positions = plan.nty * plan.ntv;
    let mut acc = [[[0f32; L]; NV]; OCT];
    // One element ξ at a time, so that its transformed tiles and weights stay cached while
    // every output channel reads them: `m[ξ, o, tile]`.
    for xi in 0..XI {
        let (vx, mx) = (&v[xi * g.c * tp..], &mut m[xi * oc * tp..]);
        for p0 in (0..positions).step_by(PANEL) {
            let valid = PANEL.min(positions - p0);
            let mut off = [0usize; NV];
            for (i, o) in off.iter_mut().enumerate().take(valid) {
                *o = (p0 + i) * L;
            }
            for t in 0..tiles {
                // SAFETY: channel `c` of element `xi` holds `tp` tiles, `(p0 + valid) * L <=
                // tp`; the weights of tile `t` lie inside `u` (asserted above).
                unsafe {
                    direct::tile(
                        valid,
                        vx.as_ptr(),
                        tp,
                        g.c,
                        &[0],
                        &off,
                        u[xi * per_xi + t * g.c * OCT..].as_ptr(),
                        &[0.0; OCT],
                        &mut acc,
                    )
                };
                for lane in 0..OCT.min(oc - t * OCT) {
                    let row = &mut mx[(t * OCT + lane) * tp + p0 * L..][..valid * L];
                    for (d, a) in row.chunks_exact_mut(L).zip(&acc[lane]) {
                        d.copy_from_slice(a);
                    }
                }
            }
        }
    }
    for o in 0..oc {
        let b = bias.map_or(0.0, |b| b[o]);
        for p in 0..positions {
            let (ty, xv) = (p / plan.ntv, p % plan.ntv);
            // SAFETY: AVX-512F by the caller; `m` holds every element of channel `o`.
            let y = unsafe { output_transform(m, oc * tp, o * tp + p * L, b) };
            let x0 = xv * 2 * L;
            let n = (2 * L).min(g.ow - x0);
            for (dy, row) in y.iter().enumerate() {
                let oy = 2 * ty + dy;
                if oy < oy1 - oy0 {
                    // SAFETY: row `oy` of the block, columns `x0..x0 + n <= OW`, of channel
                    // `o < OC`: handed over by the caller.
                    unsafe {
                        std::ptr::copy_nonoverlapping(
                            row.as_ptr(),
                            out.add(o * plane + oy * g.ow + x0),
                            n,
                        )
                    };
                }
            }
        }
    }
}

/// `v[ξ, c, tile] = (Bᵀ d B)[ξ]` for every tile of the block, 16 tiles at a time (phase
/// columns make a tile's 4 input columns 4 unit-stride vectors).
///
/// # Safety
/// AVX-512F; `staged` and `v` sized by `plan` for `c` channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn input_transform(staged: &[f32], plan: &Plan, c: usize, v: &mut [f32]) {
    let st = &plan.staging;
    let (rs, width, tp) = (st.row(), st.width, plan.tiles());
    let cs = st.rows * rs;
    assert!(staged.len() >= c * cs && v.len() >= XI * c * tp);
    // Row i (input rows `2ty + i`) of `Bᵀ d`, per column j: the same combination both ways.
    let bt = |d: [__m512; 4]| -> [__m512; 4] {
        [
            _mm512_sub_ps(d[0], d[2]),
            _mm512_add_ps(d[1], d[2]),
            _mm512_sub_ps(d[2], d[1]),
            _mm512_sub_ps(d[1], d[3]),
        ]
    };
    for ci in 0..c {
        for ty in 0..plan.nty {
            for xv in 0..plan.ntv {
                let base = ci * cs + 2 * ty * rs + xv * L;
                let mut d = [[_mm512_setzero_ps(); 4]; 4];
                for (i, row) in d.iter_mut().enumerate() {
                    for (j, e) in row.iter_mut().enumerate() {
                        let at = base + i * rs + (j % 2) * width + j / 2;
                        // SAFETY: `at + 16 <= c * cs`: the row and phase column exist (plan).
                        *e = unsafe { _mm512_loadu_ps(staged.as_ptr().add(at)) };
                    }
                }
                // Columns first: t[i][j] = (Bᵀ d)[i][j].
                let mut t = [[_mm512_setzero_ps(); 4]; 4];
                for j in 0..4 {
                    let col = bt([d[0][j], d[1][j], d[2][j], d[3][j]]);
                    for i in 0..4 {
                        t[i][j] = col[i];
                    }
                }
                let at = ci * tp + (ty * plan.ntv + xv) * L;
                for (a, row) in t.iter().enumerate() {
                    for (b, e) in bt(*row).into_iter().enumerate() {
                        // SAFETY: element `a * 4 + b`, channel `ci`, tiles `at..at + 16`.
                        unsafe {
                            _mm512_storeu_ps(v.as_mut_ptr().add((a * 4 + b) * c * tp + at), e)
                        };
                    }
                }
            }
        }
    }
}

/// The two output rows (32 interleaved columns each) of 16 tiles: `Aᵀ m A + bias`, element ξ
/// of the tiles at `m[ξ * stride + at..][..16]`.
///
/// # Safety
/// AVX-512F; `m` holds `15 * stride + at + 16` elements.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::needless_range_loop)]
unsafe fn output_transform(m: &[f32], stride: usize, at: usize, bias: f32) -> [[f32; 2 * L]; 2] {
    assert!(m.len() >= 15 * stride + at + L);
    // SAFETY: inside `m` (asserted above).
    let m = |xi: usize| unsafe { _mm512_loadu_ps(m.as_ptr().add(xi * stride + at)) };
    // Aᵀ over the rows, then over the columns.
    let at = |a: __m512, b: __m512, c: __m512, d: __m512| {
        (
            _mm512_add_ps(_mm512_add_ps(a, b), c),
            _mm512_sub_ps(_mm512_sub_ps(b, c), d),
        )
    };
    let mut s = [[_mm512_setzero_ps(); 4]; 2];
    for j in 0..4 {
        let (r0, r1) = at(m(j), m(4 + j), m(8 + j), m(12 + j));
        s[0][j] = r0;
        s[1][j] = r1;
    }
    let b = _mm512_set1_ps(bias);
    let lo = _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
    let hi = _mm512_set_epi32(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8);
    let mut y = [[0f32; 2 * L]; 2];
    for (r, row) in s.iter().enumerate() {
        let (even, odd) = at(row[0], row[1], row[2], row[3]);
        let (even, odd) = (_mm512_add_ps(even, b), _mm512_add_ps(odd, b));
        // Tile t's columns 2t and 2t + 1.
        // SAFETY: 32 floats.
        unsafe {
            _mm512_storeu_ps(y[r].as_mut_ptr(), _mm512_permutex2var_ps(even, lo, odd));
            _mm512_storeu_ps(
                y[r].as_mut_ptr().add(L),
                _mm512_permutex2var_ps(even, hi, odd),
            );
        }
    }
    y
}

/// Never called: [`applies`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn input_transform(_: &[f32], _: &Plan, _: usize, _: &mut [f32]) {
    unreachable!("Winograd needs AVX-512")
}

/// Never called: [`applies`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn output_transform(_: &[f32], _: usize, _: usize, _: f32) -> [[f32; 2 * L]; 2] {
    unreachable!("Winograd needs AVX-512")
}
