//! The geometry of one image's convolution and the copies the gemm path multiplies: tap-major
//! columns (im2col) and the three shifted copies of a 3x3 stride-1 kernel's input rows.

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
    pub(super) fn is_pointwise(&self) -> bool {
        self.k == 1 && self.s == 1 && self.top == 0 && self.left == 0
    }

    /// A stride-1 convolution whose output rows are as wide as the input's (the 3x3 "same"
    /// convolutions): its columns are shifted copies of whole input rows.
    pub(super) fn is_shifted(&self) -> bool {
        self.s == 1 && self.k > 1 && self.ow == self.w && self.left < self.w && self.k <= self.w
    }

    /// For output rows `oy0..oy1` of a [`Geometry::is_shifted`] convolution: `sh` `[C, K (kx),
    /// R + K - 1, W]` (`R` the block's rows) with `sh[c, kx, r, ox] = x[c, oy0 - top + r,
    /// ox + kx - left]`, zero outside the image. Kernel row `ky`'s columns are then the rows
    /// `ky..ky + R` of every `(c, kx)` plane: one strided matrix, about `K` times fewer copies
    /// than im2col (each plane is one flat copy, its wrapped border columns zeroed after).
    pub(super) fn shifted_rows(&self, x: &[f32], oy0: usize, oy1: usize, sh: &mut [f32]) {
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
    pub(super) fn im2col_rows(&self, x: &[f32], oy0: usize, oy1: usize, cols: &mut [f32]) {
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
