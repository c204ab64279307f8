//! The convolution op: which kernel a call takes (Winograd, direct, or im2col + gemm), the
//! packed weights, and the loop over blocks of output rows with the folded epilogues.

use super::{contiguous_f32, Epilogue, Geometry};
use crate::{direct, threads, winograd};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;
use std::mem::MaybeUninit;
use std::sync::{Arc, OnceLock};

/// Column elements (f32) of one block: 1 MB, half of this machine's 2 MB L2 per core, so that
/// a block's columns are still cached when the product reads them (whole-image columns of the
/// official width's 256-pixel level are 377 MB: written to memory, faulted in, then packed again
/// by gemm). A block is at least one output row.
const BLOCK_ELEMS: usize = 1 << 18;

/// The same for the shifted copies of [`Geometry::shifted_rows`] (4 MB): `K - 1` of a block's
/// input rows are halo, so taller blocks copy less (the official width's level 0 gets 6 rows);
/// 1 and 16 MB measured the same.
const SHIFTED_ELEMS: usize = 1 << 20;

/// The same for the staged input rows of [`direct::conv_rows`] (1 MB).
const DIRECT_ELEMS: usize = 1 << 18;

/// The same for a Winograd block's staged rows and transformed tiles (2 MB, the L2 cache: a
/// 256-pixel row of tiles at 160 channels takes it all).
const WINOGRAD_ELEMS: usize = 1 << 19;

/// Tiles (2x2 outputs) a Winograd block has at least, where the image has them: each block
/// reads all the transformed weights once.
const WINOGRAD_TILES: usize = 512;

/// Which kernels a thread's convolutions may take (tests compare them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Forced {
    /// The fastest that applies.
    No,
    /// The direct kernel, not Winograd (strided kernels included).
    #[cfg_attr(not(test), allow(dead_code))]
    Direct,
    /// im2col + gemm.
    Gemm,
}

thread_local! {
    pub(super) static FORCE: std::cell::Cell<Forced> = const { std::cell::Cell::new(Forced::No) };
}

thread_local! {
    /// Each thread's column buffer, reused across calls: every element a block uses is written
    /// by [`Geometry::im2col_rows`] first, so it is never cleared.
    static COLS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The convolution of `x` `[N, C, H, W]` with weights `[OC, C, K, K]`, in blocks of output
/// rows of one image each: the block's columns (in this thread's buffer), its output rows set
/// to the bias, `out[OC, block] += W · cols` straight into the NCHW output, then the epilogue.
/// Blocks run side by side on the threads ([`threads::available`]), a serial product each: a
/// layer splits into threads poorly, its blocks do not.
pub(super) struct ConvOp {
    pub(super) geom: Geometry,
    pub(super) oc: usize,
    pub(super) bias: Option<Vec<f32>>,
    pub(super) epilogue: Epilogue,
    /// The weights as the chosen kernel reads them (empty for im2col + gemm).
    pub(super) kernel: Kernel,
    pub(super) packed: Arc<Vec<f32>>,
}

/// The kernel of one call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Kernel {
    /// im2col (or shifted rows, or the input itself for 1x1) and gemm.
    Gemm,
    /// [`direct::conv_rows`].
    Direct,
    /// [`winograd::conv_rows`].
    Winograd,
}

/// A convolution's weights packed for the direct and Winograd kernels, made on first use
/// (inference weights are not variables, so they never change).
#[derive(Debug, Default)]
pub(super) struct PackedWeights {
    pub(super) direct: OnceLock<Arc<Vec<f32>>>,
    pub(super) winograd: OnceLock<Arc<Vec<f32>>>,
}

impl PackedWeights {
    /// The weights `w` `[OC, C, K, K]` as `kernel` reads them, made on the first call (empty for
    /// im2col + gemm, which reads `w` itself); an error reading `w` is returned, not cached.
    pub(super) fn for_kernel(
        &self,
        kernel: Kernel,
        w: &Tensor,
        (oc, c, k): (usize, usize, usize),
    ) -> Result<Arc<Vec<f32>>> {
        let cell = match kernel {
            Kernel::Gemm => return Ok(Arc::default()),
            Kernel::Direct => &self.direct,
            Kernel::Winograd => &self.winograd,
        };
        if let Some(p) = cell.get() {
            return Ok(p.clone());
        }
        let wt: Vec<f32> = w.flatten_all()?.to_vec1()?;
        let p = Arc::new(match kernel {
            Kernel::Winograd => winograd::transform_weights(&wt, oc, c),
            _ => direct::pack_weights(&wt, oc, c * k * k),
        });
        Ok(cell.get_or_init(|| p).clone())
    }
}

impl ConvOp {
    /// The output of `n` images (`residual` with the output's layout for [`Epilogue::Add`]).
    fn run(&self, x: &[f32], wt: &[f32], residual: Option<&[f32]>, n: usize) -> Result<Vec<f32>> {
        let g = self.geom;
        let (oc, plane, taps) = (self.oc, g.oh * g.ow, g.c * g.k * g.k);
        let image = g.c * g.h * g.w;
        let out_len = n * oc * plane;
        if x.len() != n * image || wt.len() != oc * taps {
            candle_core::bail!("conv2d: input or weights do not match the geometry");
        }
        if matches!(self.epilogue, Epilogue::Add) && residual.is_none_or(|r| r.len() != out_len) {
            candle_core::bail!("conv2d: the residual does not match the output");
        }
        let threads = threads::available();
        // Every kernel but the 1x1 one (whose input is already its columns) runs directly where
        // the CPU has AVX-512.
        let (direct, wino) = (self.kernel != Kernel::Gemm, self.kernel == Kernel::Winograd);
        let packed = &self.packed[..];
        if direct && packed.is_empty() {
            candle_core::bail!("conv2d: the weights could not be packed");
        }
        // Stride-1 convolutions that keep the width take the shifted copies, with the weights
        // regrouped per kernel row: `[K (ky), OC, C * K (c, kx)]`.
        let shifted: Vec<f32> = if !direct && g.is_shifted() {
            let k = g.k;
            let mut v = Vec::with_capacity(oc * taps);
            for ky in 0..k {
                for o in 0..oc {
                    for ci in 0..g.c {
                        let at = o * taps + ci * k * k + ky * k;
                        v.extend_from_slice(&wt[at..at + k]);
                    }
                }
            }
            v
        } else {
            Vec::new()
        };
        let mut rows = if g.is_pointwise() {
            g.oh
        } else if wino {
            // Whole tile rows (2 output rows) whose buffers fit the budget, or enough tiles
            // to pay for streaming the transformed weights once per block.
            let mut rows = 2;
            while rows + 2 <= g.oh.next_multiple_of(2)
                && (winograd::block_len(&g, oc, rows + 2) <= WINOGRAD_ELEMS
                    || rows / 2 * g.ow / 2 < WINOGRAD_TILES)
            {
                rows += 2;
            }
            rows
        } else if direct {
            // Staged input rows that fit the budget, as output rows.
            let row = direct::Staging::new(&g, 1).row() * g.c;
            ((DIRECT_ELEMS / row).saturating_sub(g.k) / g.s + 1).clamp(1, g.oh)
        } else if g.is_shifted() {
            (SHIFTED_ELEMS / (g.c * g.k * g.w))
                .saturating_sub(g.k - 1)
                .clamp(1, g.oh)
        } else {
            (BLOCK_ELEMS / (taps * g.ow)).clamp(1, g.oh)
        };
        if threads > 1 && n < threads {
            // Fewer images than threads: at least one block per thread.
            rows = rows.min(g.oh.div_ceil(threads.div_ceil(n)));
            if wino {
                // Blocks start on a tile row.
                rows = rows.next_multiple_of(2);
            }
        }
        let per_image = g.oh.div_ceil(rows);
        let mut out: Vec<f32> = Vec::with_capacity(out_len);
        // The tasks fill disjoint blocks of the output (see the SAFETY notes below).
        let dst = vecmath::SyncPtr(out.as_mut_ptr());
        let block = |item: usize| {
            let (i, b) = (item / per_image, item % per_image);
            let (oy0, oy1) = (b * rows, ((b + 1) * rows).min(g.oh));
            let (p0, nb) = (oy0 * g.ow, (oy1 - oy0) * g.ow);
            let xi = &x[i * image..][..image];
            let base = i * oc * plane + p0;
            // The block's `OC` output row segments: disjoint from every other block's.
            let segment = |o: usize| -> *mut f32 {
                // SAFETY: `base + o * plane + nb <= out_len`, inside the allocation.
                unsafe { dst.get().add(base + o * plane) }
            };
            if direct {
                // Both kernels take the same arguments; Winograd's weights are transformed.
                let kernel = if wino {
                    winograd::conv_rows
                } else {
                    direct::conv_rows
                };
                COLS.with(|buf| {
                    // SAFETY: the block's segments are this task's alone (see `segment`); the
                    // weights are packed (or transformed) for `oc` channels; `direct` implies
                    // AVX-512F; Winograd's `oy0` is even (whole tile rows).
                    unsafe {
                        kernel(
                            &g,
                            xi,
                            packed,
                            oc,
                            self.bias.as_deref(),
                            (oy0, oy1),
                            segment(0),
                            plane,
                            &mut buf.borrow_mut(),
                        )
                    }
                });
            } else {
                for o in 0..oc {
                    let init = self.bias.as_ref().map_or(0.0, |b| b[o]);
                    // SAFETY: this task alone touches the segment; writing needs no initialised
                    // memory.
                    let seg = unsafe {
                        std::slice::from_raw_parts_mut(segment(o) as *mut MaybeUninit<f32>, nb)
                    };
                    seg.fill(MaybeUninit::new(init));
                }
                // `out[OC, block] += lhs (OC x kk, row stride kk) · rhs (kk x nb, row stride rs)`.
                let product = |lhs: &[f32], kk: usize, rhs: &[f32], rs: usize| {
                    // The operand views must lie inside their slices: this keeps the call sound.
                    assert!(lhs.len() >= oc * kk && rhs.len() > (kk - 1) * rs + nb - 1);
                    // SAFETY: lhs and rhs lie inside their slices (asserted above), and the
                    // destination rows `o * plane + (0..nb)` past `base` are this block's
                    // initialised segments.
                    unsafe {
                        gemm::gemm(
                            oc,
                            nb,
                            kk,
                            dst.get().add(base),
                            1,
                            plane as isize,
                            true,
                            lhs.as_ptr(),
                            1,
                            kk as isize,
                            rhs.as_ptr(),
                            1,
                            rs as isize,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm::Parallelism::None,
                        )
                    }
                };
                if g.is_pointwise() {
                    product(wt, taps, &xi[p0..], plane);
                } else {
                    let len = if shifted.is_empty() {
                        taps * nb
                    } else {
                        g.c * g.k * (oy1 - oy0 + g.k - 1) * g.w
                    };
                    COLS.with(|buf| {
                        let mut buf = buf.borrow_mut();
                        if buf.len() < len {
                            buf.resize(len, 0.0);
                        }
                        let cols = &mut buf[..len];
                        if shifted.is_empty() {
                            g.im2col_rows(xi, oy0, oy1, cols);
                            product(wt, taps, cols, nb);
                        } else {
                            // One product per kernel row `ky`: its input rows start `ky` rows
                            // into each `(c, kx)` plane of the shifted copies.
                            g.shifted_rows(xi, oy0, oy1, cols);
                            let (kk, rs) = (g.c * g.k, len / (g.c * g.k));
                            for ky in 0..g.k {
                                product(&shifted[ky * oc * kk..], kk, &cols[ky * g.w..], rs);
                            }
                        }
                    });
                }
            }
            for o in 0..oc {
                // SAFETY: the segment is this task's and initialised above.
                let seg = unsafe { std::slice::from_raw_parts_mut(segment(o), nb) };
                let at = i * oc * plane + o * plane + p0;
                match self.epilogue {
                    Epilogue::None => {}
                    Epilogue::Add => {
                        let r = &residual.expect("checked above")[at..at + nb];
                        for (y, &r) in seg.iter_mut().zip(r) {
                            *y += r;
                        }
                    }
                    Epilogue::Mix { keep, ratio } => {
                        // The input has the output's shape (checked by the caller).
                        for (y, &v) in seg.iter_mut().zip(&x[at..at + nb]) {
                            *y = v * keep + *y * ratio;
                        }
                    }
                }
            }
        };
        let items = n * per_image;
        if threads > 1 && items > 1 {
            (0..items).into_par_iter().for_each(block);
        } else {
            (0..items).for_each(block);
        }
        // SAFETY: the blocks cover every (image, channel, position) once, each initialised.
        unsafe { out.set_len(out_len) };
        Ok(out)
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "conv2d-im2col"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "conv2d")?;
        let wt = contiguous_f32(s2, l2, "conv2d weights")?;
        let n = l1.dims()[0];
        let out = self.run(x, wt, None, n)?;
        let shape = Shape::from((n, self.oc, self.geom.oh * self.geom.ow));
        Ok((CpuStorage::F32(out), shape))
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "conv2d-im2col-add"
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
        let x = contiguous_f32(s1, l1, "conv2d")?;
        let wt = contiguous_f32(s2, l2, "conv2d weights")?;
        let r = contiguous_f32(s3, l3, "conv2d residual")?;
        let n = l1.dims()[0];
        let out = self.run(x, wt, Some(r), n)?;
        let shape = Shape::from((n, self.oc, self.geom.oh * self.geom.ow));
        Ok((CpuStorage::F32(out), shape))
    }
}
