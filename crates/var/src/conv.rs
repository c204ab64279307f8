//! 2-D convolution for CPU inference: Winograd F(2x2, 3x3) or a direct AVX-512 kernel, else
//! im2col + gemm, a block of output rows at a time.
//!
//! candle 0.11's CPU `conv2d` is a direct loop nest (no im2col), which made VQ-VAE encoding 3x
//! slower than PyTorch. Inference (no gradient tracked through the weights or the input) on a
//! CPU f32 tensor runs a block of output rows at a time, sized to stay in the core's L2 cache:
//! on CPUs with AVX-512, 3x3 stride-1 kernels over at least 16 channels and 32 columns take
//! [`crate::winograd`] (2.25x fewer products), the other stride-1 ones [`crate::direct`]; the
//! rest (1x1, strided, other CPUs) unrolls the block's patches into a `[C * K * K, rows * OW]`
//! matrix (one row per kernel tap) and multiplies the weights with it straight into the NCHW
//! output. The zero padding of `Downsample`, the residual add after a block and the phi mix
//! of the quantizer are folded into the same pass ([`Conv2d::forward_padded`],
//! [`Conv2d::forward_add`], [`Conv2d::forward_mix`]). Everything else (training the domain
//! tokenizer, other devices) keeps candle's ops, which have a backward.

use crate::{direct, threads, winograd};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;
use std::mem::MaybeUninit;
use std::sync::{Arc, OnceLock};

/// A convolution with its stride and padding (state-dict keys `weight`, `bias`).
#[derive(Clone, Debug)]
pub struct Conv2d {
    inner: candle_nn::Conv2d,
    stride: usize,
    padding: usize,
    packed: Arc<PackedWeights>,
}

/// Zero padding added around a convolution's input, on top of the convolution's own.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Padding {
    /// Rows above.
    pub top: usize,
    /// Rows below.
    pub bottom: usize,
    /// Columns on the left.
    pub left: usize,
    /// Columns on the right.
    pub right: usize,
}

/// What happens to each block of the output after its product (while it is in cache).
#[derive(Clone, Copy, Debug)]
enum Epilogue {
    /// Nothing: `bias + W · cols`.
    None,
    /// `+ residual` (the op's third input, shaped like the output).
    Add,
    /// `x * keep + out * ratio`, with `x` the input (the quantizer's phi; same shape as the
    /// output).
    Mix { keep: f32, ratio: f32 },
}

impl Conv2d {
    /// Wraps a candle convolution (dilation 1, groups 1).
    pub fn new(inner: candle_nn::Conv2d) -> Self {
        let cfg = *inner.config();
        Self {
            stride: cfg.stride,
            padding: cfg.padding,
            inner,
            packed: Arc::default(),
        }
    }

    fn fast_path(&self, x: &Tensor) -> bool {
        let w = self.inner.weight();
        let cfg = self.inner.config();
        x.device().is_cpu()
            && x.dtype() == DType::F32
            && w.dtype() == DType::F32
            && cfg.dilation == 1
            && cfg.groups == 1
            && !x.track_op()
            && !w.track_op()
            && self.inner.bias().is_none_or(|b| !b.track_op())
    }

    /// `conv(x) + residual` (the residual blocks' and attention's skip connections), the add
    /// done on each output block right after its product.
    pub fn forward_add(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        if let Some(y) = self.fused(x, Padding::default(), Epilogue::None, Some(residual))? {
            return Ok(y);
        }
        self.forward(x)? + residual
    }

    /// The convolution of `x` padded with zeros by `pad` (`Downsample`'s right and bottom
    /// row), without materialising the padded input on the fast path.
    pub fn forward_padded(&self, x: &Tensor, pad: Padding) -> Result<Tensor> {
        if let Some(y) = self.fused(x, pad, Epilogue::None, None)? {
            return Ok(y);
        }
        let x = x
            .pad_with_zeros(3, pad.left, pad.right)?
            .pad_with_zeros(2, pad.top, pad.bottom)?;
        self.inner.forward(&x)
    }

    /// `x * keep + conv(x) * ratio` (the quantizer's `Phi`), mixed on each output block right
    /// after its product; the convolution must keep the input's shape.
    pub fn forward_mix(&self, x: &Tensor, keep: f64, ratio: f64) -> Result<Tensor> {
        let epi = Epilogue::Mix {
            keep: keep as f32,
            ratio: ratio as f32,
        };
        if let Some(y) = self.fused(x, Padding::default(), epi, None)? {
            return Ok(y);
        }
        (x * keep)? + (self.forward(x)? * ratio)?
    }

    /// The fast path (`None` where it does not apply: the caller runs candle's ops).
    fn fused(
        &self,
        x: &Tensor,
        pad: Padding,
        epilogue: Epilogue,
        residual: Option<&Tensor>,
    ) -> Result<Option<Tensor>> {
        if !self.fast_path(x) {
            return Ok(None);
        }
        let w = self.inner.weight();
        let (oc, c, kh, kw) = w.dims4()?;
        let (n, xc, h, wd) = x.dims4()?;
        if xc != c || kh != kw {
            return Ok(None);
        }
        let (k, s, p) = (kh, self.stride, self.padding);
        let (ph, pw) = (
            h + 2 * p + pad.top + pad.bottom,
            wd + 2 * p + pad.left + pad.right,
        );
        if ph < k || pw < k {
            return Ok(None);
        }
        let (oh, ow) = ((ph - k) / s + 1, (pw - k) / s + 1);
        if matches!(epilogue, Epilogue::Mix { .. }) && (oc != c || oh != h || ow != wd) {
            candle_core::bail!("conv mix: the convolution changes the shape");
        }
        if let Some(r) = residual {
            let ok = r.device().is_cpu()
                && r.dtype() == DType::F32
                && !r.track_op()
                && r.dims() == [n, oc, oh, ow];
            if !ok {
                return Ok(None);
            }
        }
        let geom = Geometry {
            c,
            h,
            w: wd,
            k,
            s,
            top: p + pad.top,
            left: p + pad.left,
            oh,
            ow,
        };
        let forced = FORCE.with(|f| f.get());
        // Strided kernels stay on im2col + gemm, which measured faster than the direct kernel's
        // phase-split loads there.
        let kernel = if geom.is_pointwise()
            || !direct::supported()
            || forced == Forced::Gemm
            || (geom.s > 1 && forced == Forced::No)
        {
            Kernel::Gemm
        } else if winograd::applies(&geom) && forced == Forced::No {
            // 3x3 stride-1 kernels take Winograd's fewer products.
            Kernel::Winograd
        } else {
            Kernel::Direct
        };
        let packed = match kernel {
            Kernel::Gemm => Arc::default(),
            Kernel::Direct => self
                .packed
                .direct
                .get_or_init(|| {
                    let wt = w.flatten_all().and_then(|w| w.to_vec1());
                    Arc::new(wt.map_or_else(
                        |_| Vec::new(),
                        |wt| direct::pack_weights(&wt, oc, c * k * k),
                    ))
                })
                .clone(),
            Kernel::Winograd => {
                self.packed
                    .winograd
                    .get_or_init(|| {
                        let wt = w.flatten_all().and_then(|w| w.to_vec1());
                        Arc::new(wt.map_or_else(
                            |_| Vec::new(),
                            |wt| winograd::transform_weights(&wt, oc, c),
                        ))
                    })
                    .clone()
            }
        };
        let op = ConvOp {
            geom,
            kernel,
            packed,
            oc,
            bias: match self.inner.bias() {
                Some(b) => Some(b.to_vec1()?),
                None => None,
            },
            epilogue: if residual.is_some() {
                Epilogue::Add
            } else {
                epilogue
            },
        };
        let (x, w) = (x.contiguous()?, w.contiguous()?);
        let y = match residual {
            Some(r) => x.apply_op3_no_bwd(&w, &r.contiguous()?, &op)?,
            None => x.apply_op2_no_bwd(&w, &op)?,
        };
        Ok(Some(y.reshape((n, oc, oh, ow))?))
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self.fused(x, Padding::default(), Epilogue::None, None)? {
            Some(y) => Ok(y),
            None => self.inner.forward(x),
        }
    }
}

/// The f32 elements of a contiguous CPU tensor (the input of the inference kernels here and in
/// [`crate::norm`] and [`crate::quant`]).
pub(crate) fn contiguous_f32<'a>(st: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = st else {
        candle_core::bail!("{what}: expected f32");
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("{what}: expected a contiguous input");
    };
    Ok(&v[a..b])
}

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
enum Forced {
    /// The fastest that applies.
    No,
    /// The direct kernel, not Winograd (strided kernels included).
    #[cfg_attr(not(test), allow(dead_code))]
    Direct,
    /// im2col + gemm.
    Gemm,
}

thread_local! {
    static FORCE: std::cell::Cell<Forced> = const { std::cell::Cell::new(Forced::No) };
}

thread_local! {
    /// Each thread's column buffer, reused across calls: every element a block uses is written
    /// by [`Geometry::im2col_rows`] first, so it is never cleared.
    static COLS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The shape of one image's convolution (`top`/`left`: zero rows/columns before the input).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geometry {
    pub(crate) c: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) k: usize,
    pub(crate) s: usize,
    pub(crate) top: usize,
    pub(crate) left: usize,
    pub(crate) oh: usize,
    pub(crate) ow: usize,
}

impl Geometry {
    /// A 1x1 convolution without stride or padding reads its input as the columns.
    fn is_pointwise(&self) -> bool {
        self.k == 1 && self.s == 1 && self.top == 0 && self.left == 0
    }

    /// A stride-1 convolution whose output rows are as wide as the input's (the 3x3 "same"
    /// convolutions): its columns are shifted copies of whole input rows.
    fn is_shifted(&self) -> bool {
        self.s == 1 && self.k > 1 && self.ow == self.w && self.left < self.w && self.k <= self.w
    }

    /// For output rows `oy0..oy1` of a [`Geometry::is_shifted`] convolution: `sh` `[C, K (kx),
    /// R + K - 1, W]` (`R` the block's rows) with `sh[c, kx, r, ox] = x[c, oy0 - top + r,
    /// ox + kx - left]`, zero outside the image. Kernel row `ky`'s columns are then the rows
    /// `ky..ky + R` of every `(c, kx)` plane: one strided matrix, about `K` times fewer copies
    /// than im2col (each plane is one flat copy, its wrapped border columns zeroed after).
    fn shifted_rows(&self, x: &[f32], oy0: usize, oy1: usize, sh: &mut [f32]) {
        let Geometry {
            c,
            h,
            w,
            k,
            top,
            left,
            ..
        } = *self;
        let rows = oy1 - oy0 + k - 1;
        let plane = rows * w;
        // Buffer rows `r_lo..r_hi` hold input rows `oy0 - top + r` inside the image.
        let r_lo = top.saturating_sub(oy0).min(rows);
        let r_hi = (h + top).saturating_sub(oy0).clamp(r_lo, rows);
        for (p, dst) in sh[..c * k * plane].chunks_exact_mut(plane).enumerate() {
            let (ci, kx) = (p / k, p % k);
            let src = &x[ci * h * w..][..h * w];
            dst[..r_lo * w].fill(0.0);
            dst[r_hi * w..].fill(0.0);
            if r_lo == r_hi {
                continue;
            }
            let d = &mut dst[r_lo * w..r_hi * w];
            let shift = kx as isize - left as isize;
            // The flat source index of d[0], and the part of `d` whose source is in the image.
            let start = ((oy0 + r_lo - top) * w) as isize + shift;
            let a = (-start).clamp(0, d.len() as isize) as usize;
            let b = ((h * w) as isize - start).clamp(a as isize, d.len() as isize) as usize;
            d[..a].fill(0.0);
            d[b..].fill(0.0);
            let s0 = (start + a as isize) as usize;
            d[a..b].copy_from_slice(&src[s0..s0 + (b - a)]);
            // Columns whose source `ox + shift` left the row read the neighbouring row.
            let cut = shift.unsigned_abs();
            for line in d.chunks_exact_mut(w) {
                if shift < 0 {
                    line[..cut].fill(0.0);
                } else if shift > 0 {
                    line[w - cut..].fill(0.0);
                }
            }
        }
    }

    /// Output rows `oy0..oy1` of one image `[C, H, W]` -> `cols` `[C * K * K, (oy1 - oy0) *
    /// OW]`: row `(c, ky, kx)` (the weights' order) holds that tap of every output position of
    /// the block, zeros where it hangs over the padded border. Rows are filled a run of output
    /// columns at a time, so a stride-1 kernel copies whole image rows instead of `K` values per
    /// position; every element is written.
    fn im2col_rows(&self, x: &[f32], oy0: usize, oy1: usize, cols: &mut [f32]) {
        let Geometry {
            h,
            w,
            k,
            s,
            top,
            left,
            ow,
            ..
        } = *self;
        let nb = (oy1 - oy0) * ow;
        for (r, dst) in cols.chunks_exact_mut(nb).enumerate() {
            let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
            let src = &x[ci * h * w..][..h * w];
            // Output columns whose input column `ox * s + kx - left` is inside the image.
            let ox_lo = left.saturating_sub(kx).div_ceil(s).min(ow);
            let ox_hi = ((w + left).saturating_sub(kx)).div_ceil(s).min(ow);
            if ox_lo >= ox_hi {
                dst.fill(0.0);
                continue;
            }
            for (oy, d) in (oy0..oy1).zip(dst.chunks_exact_mut(ow)) {
                let iy = (oy * s + ky) as isize - top as isize;
                if iy < 0 || iy >= h as isize {
                    d.fill(0.0);
                    continue;
                }
                d[..ox_lo].fill(0.0);
                d[ox_hi..].fill(0.0);
                let line = &src[iy as usize * w..][..w];
                let x0 = ox_lo * s + kx - left;
                if s == 1 {
                    d[ox_lo..ox_hi].copy_from_slice(&line[x0..x0 + ox_hi - ox_lo]);
                } else {
                    for (j, o) in d[ox_lo..ox_hi].iter_mut().enumerate() {
                        *o = line[x0 + j * s];
                    }
                }
            }
        }
    }
}

/// The convolution of `x` `[N, C, H, W]` with weights `[OC, C, K, K]`, in blocks of output
/// rows of one image each: the block's columns (in this thread's buffer), its output rows set
/// to the bias, `out[OC, block] += W · cols` straight into the NCHW output, then the epilogue.
/// Blocks run side by side on the threads ([`threads::available`]), a serial product each: a
/// layer splits into threads poorly, its blocks do not.
struct ConvOp {
    geom: Geometry,
    oc: usize,
    bias: Option<Vec<f32>>,
    epilogue: Epilogue,
    /// The weights as the chosen kernel reads them (empty for im2col + gemm).
    kernel: Kernel,
    packed: Arc<Vec<f32>>,
}

/// The kernel of one call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernel {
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
struct PackedWeights {
    direct: OnceLock<Arc<Vec<f32>>>,
    winograd: OnceLock<Arc<Vec<f32>>>,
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
            if wino {
                COLS.with(|buf| {
                    // SAFETY: as for the direct kernel below; `oy0` is even (whole tile rows).
                    unsafe {
                        winograd::conv_rows(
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
            } else if direct {
                COLS.with(|buf| {
                    // SAFETY: the block's segments are this task's alone (see `segment`); the
                    // weights are packed for `oc` channels; `direct` implies AVX-512F.
                    unsafe {
                        direct::conv_rows(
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::Conv2dConfig;
    use rand::{Rng, SeedableRng};

    /// Seeded values uniform in [-1, 1) (candle's random tensors are not seeded).
    fn uniform<S: Into<candle_core::Shape>>(shape: S, seed: u64) -> Result<Tensor> {
        let shape = shape.into();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..shape.elem_count())
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
    }

    fn conv(k: usize, stride: usize, padding: usize, cin: usize, cout: usize) -> Conv2d {
        conv_with(k, stride, padding, cin, cout, true)
    }

    fn conv_with(
        k: usize,
        stride: usize,
        padding: usize,
        cin: usize,
        cout: usize,
        bias: bool,
    ) -> Conv2d {
        let cfg = Conv2dConfig {
            padding,
            stride,
            ..Default::default()
        };
        // Plain tensors (not variables), as loaded checkpoints are: the fast path applies.
        let seed = (k * 1000 + stride * 100 + cin * 10 + cout) as u64;
        let scale = 1.0 / ((cin * k * k) as f64).sqrt();
        let w = (uniform((cout, cin, k, k), seed).unwrap() * scale).unwrap();
        let b = (uniform(cout, seed + 1).unwrap() * scale).unwrap();
        Conv2d::new(candle_nn::Conv2d::new(w, bias.then_some(b), cfg))
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        assert_eq!(a.dims(), b.dims());
        (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
    }

    fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(f)
    }

    /// im2col + gemm equals candle's convolution for the VQ-VAE's kernel shapes, odd sizes,
    /// and for layers of several blocks (wide rows, many taps).
    #[test]
    fn im2col_matches_candle_conv2d() -> Result<()> {
        for ((k, s, p, cin, cout, h, w), bias) in [
            (3, 1, 1, 5, 7, 9, 11),
            (3, 2, 0, 4, 6, 10, 7),
            (3, 2, 1, 3, 4, 8, 9),
            (3, 2, 2, 2, 3, 5, 6),
            (1, 1, 0, 8, 3, 5, 5),
            (3, 1, 0, 2, 2, 3, 4),
            // 576 taps x 203 columns: 2 rows per block, 3 blocks with a short last one.
            (3, 1, 1, 64, 5, 5, 203),
            (3, 2, 0, 64, 3, 9, 401),
        ]
        .into_iter()
        .flat_map(|shape| [(shape, true), (shape, false)])
        {
            let c = conv_with(k, s, p, cin, cout, bias);
            let x = uniform((2, cin, h, w), (h * 100 + w) as u64)?;
            assert!(c.fast_path(&x));
            let reference = c.inner.forward(&x)?;
            for threads in [1, 2, 3] {
                let fast = on_threads(threads, || c.forward(&x))?;
                let d = max_diff(&fast, &reference)?;
                assert!(
                    d < 1e-4,
                    "k{k} s{s} p{p} {h}x{w} bias {bias}: differs by {d}"
                );
            }
        }
        Ok(())
    }

    /// `f` with this thread's convolutions forced onto `path`.
    fn forced<R>(path: Forced, f: impl FnOnce() -> R) -> R {
        FORCE.with(|g| g.set(path));
        let r = f();
        FORCE.with(|g| g.set(Forced::No));
        r
    }

    fn on_gemm<R>(f: impl FnOnce() -> R) -> R {
        forced(Forced::Gemm, f)
    }

    /// The direct kernel agrees with im2col + gemm (and candle) on every kernel shape it takes:
    /// odd sizes, rows narrower and wider than a vector, a short last tile of positions,
    /// channels past the last full tile of four, strides 2 and 3, folded padding; on one and
    /// two threads.
    #[test]
    fn direct_matches_the_gemm_path() -> Result<()> {
        let pad = Padding {
            bottom: 1,
            right: 1,
            ..Default::default()
        };
        for (k, s, p, cin, cout, h, w) in [
            (3, 1, 1, 5, 7, 9, 11),
            (3, 1, 1, 3, 9, 17, 33),
            (3, 1, 1, 6, 5, 1, 64),
            (3, 1, 1, 4, 6, 9, 47),
            (3, 1, 0, 3, 4, 6, 40),
            (3, 1, 1, 64, 5, 5, 203),
            (3, 1, 0, 2, 2, 3, 4),
            (3, 1, 1, 1, 1, 1, 1),
            (5, 1, 2, 3, 6, 8, 19),
            (3, 2, 0, 4, 6, 10, 7),
            (3, 2, 1, 3, 4, 8, 9),
            (3, 2, 0, 8, 5, 34, 40),
            (2, 2, 0, 3, 3, 6, 6),
            (3, 3, 1, 2, 5, 11, 13),
        ] {
            let c = conv(k, s, p, cin, cout);
            let x = uniform((2, cin, h, w), (k * 31 + cin * 7 + h * w) as u64)?;
            let reference = c.inner.forward(&x)?;
            let gemm = on_gemm(|| c.forward(&x))?;
            for threads in [1, 2] {
                // Winograd where it applies, and the direct kernel everywhere.
                let fast = on_threads(threads, || c.forward(&x))?;
                let direct = on_threads(threads, || forced(Forced::Direct, || c.forward(&x)))?;
                for y in [fast, direct] {
                    let d = max_diff(&y, &gemm)?.max(max_diff(&y, &reference)?);
                    assert!(d < 1e-4, "k{k} s{s} p{p} {h}x{w}: differs by {d}");
                }
            }
            if s == 2 && p == 0 {
                let direct = c.forward_padded(&x, pad)?;
                let gemm = on_gemm(|| c.forward_padded(&x, pad))?;
                assert!(max_diff(&direct, &gemm)? < 1e-4, "padded k{k} {h}x{w}");
            }
        }
        Ok(())
    }

    /// However the blocks fall on the threads (images side by side, one image split into row
    /// blocks), the output is the same bit for bit.
    #[test]
    fn threads_do_not_change_the_bits() -> Result<()> {
        for (n, cin, h, w) in [(4, 4, 9, 7), (1, 64, 7, 203), (3, 8, 5, 6)] {
            let c = conv(3, 1, 1, cin, 6);
            let x = uniform((n, cin, h, w), 5)?;
            let run = |threads: usize| -> Result<Vec<f32>> {
                on_threads(threads, || c.forward(&x)?.flatten_all()?.to_vec1::<f32>())
            };
            let one = run(1)?;
            assert_eq!(one, run(2)?);
            assert_eq!(one, run(3)?);
            assert_eq!(one, threads::serial(|| on_threads(2, || run(2)))?);
        }
        Ok(())
    }

    /// The folded zero padding equals padding the input first (`Downsample`: one row and one
    /// column after the image, stride 2), and other uneven pads.
    #[test]
    fn folded_padding_matches_padding_first() -> Result<()> {
        for (pad, (k, s, p), (h, w)) in [
            (
                Padding {
                    bottom: 1,
                    right: 1,
                    ..Default::default()
                },
                (3, 2, 0),
                (8, 8),
            ),
            (
                Padding {
                    bottom: 1,
                    right: 1,
                    ..Default::default()
                },
                (3, 2, 0),
                (7, 9),
            ),
            (
                Padding {
                    top: 2,
                    bottom: 0,
                    left: 1,
                    right: 3,
                },
                (3, 1, 1),
                (5, 6),
            ),
        ] {
            let c = conv(k, s, p, 3, 5);
            let x = uniform((2, 3, h, w), 11)?;
            let padded = x
                .pad_with_zeros(3, pad.left, pad.right)?
                .pad_with_zeros(2, pad.top, pad.bottom)?;
            let fast = c.forward_padded(&x, pad)?;
            // Within rounding of the fast path on the padded input (which may take the shifted
            // copies where the folded padding cannot) and of candle's convolution.
            assert!(max_diff(&fast, &c.forward(&padded)?)? < 1e-5);
            assert!(max_diff(&fast, &c.inner.forward(&padded)?)? < 1e-4);
        }
        Ok(())
    }

    /// The fused residual add and phi mix give the bits of the convolution followed by candle's
    /// add and affine ops.
    #[test]
    fn epilogues_match_the_composed_ops() -> Result<()> {
        for (n, ch, h, w) in [(2, 5, 7, 9), (1, 64, 4, 203), (3, 1, 1, 1)] {
            let c = conv(3, 1, 1, ch, ch);
            let x = uniform((n, ch, h, w), 21)?;
            let r = uniform((n, ch, h, w), 22)?;
            for threads in [1, 2] {
                on_threads(threads, || -> Result<()> {
                    let plain = c.forward(&x)?;
                    let add = c.forward_add(&x, &r)?;
                    let composed = (&r + &plain)?;
                    assert_eq!(
                        add.flatten_all()?.to_vec1::<f32>()?,
                        composed.flatten_all()?.to_vec1::<f32>()?
                    );
                    let mix = c.forward_mix(&x, 0.5, 0.5)?;
                    let composed = ((&x * 0.5)? + (&plain * 0.5)?)?;
                    assert_eq!(
                        mix.flatten_all()?.to_vec1::<f32>()?,
                        composed.flatten_all()?.to_vec1::<f32>()?
                    );
                    let mix = c.forward_mix(&x, 0.75, 0.25)?;
                    let composed = ((&x * 0.75)? + (&plain * 0.25)?)?;
                    assert!(max_diff(&mix, &composed)? == 0.0);
                    Ok(())
                })?;
            }
        }
        // A residual of another shape is an error of the composed add, not a wrong result.
        let c = conv(3, 1, 1, 2, 2);
        let x = uniform((1, 2, 4, 4), 1)?;
        assert!(c.forward_add(&x, &uniform((1, 2, 4, 5), 2)?).is_err());
        Ok(())
    }

    /// With gradients tracked the candle ops (which have a backward) run, padded, added and
    /// mixed ones included.
    #[test]
    fn training_keeps_the_differentiable_op() -> Result<()> {
        let c = conv(3, 1, 1, 2, 2);
        let x = Var::from_tensor(&uniform((1, 2, 4, 4), 7)?)?;
        assert!(!c.fast_path(x.as_tensor()));
        let x = x.as_tensor();
        let y = (c.forward(x)? + c.forward_add(x, x)? + c.forward_mix(x, 0.5, 0.5)?)?;
        let pad = Padding {
            bottom: 1,
            right: 1,
            ..Default::default()
        };
        let y = (y.sum_all()? + c.forward_padded(x, pad)?.sum_all()?)?;
        let g = y.backward()?;
        assert!(g.get(x).is_some());
        Ok(())
    }
}
