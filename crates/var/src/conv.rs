//! 2-D convolution that runs inference on the CPU as im2col + one gemm per image.
//!
//! candle 0.11's CPU `conv2d` is a direct loop nest (no im2col), which made VQ-VAE encoding 3x
//! slower than PyTorch. Inference (no gradient tracked through the weights or the input) on a
//! CPU f32 tensor unrolls each image's patches into a `[C * K * K, OH * OW]` matrix (one row
//! per kernel tap) and multiplies the weights with it straight into the NCHW output; everything
//! else (training the domain tokenizer, other devices) keeps candle's op, which has a backward.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};
use rayon::prelude::*;

/// A convolution with its stride and padding (state-dict keys `weight`, `bias`).
#[derive(Clone, Debug)]
pub struct Conv2d {
    inner: candle_nn::Conv2d,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    /// Wraps a candle convolution (dilation 1, groups 1).
    pub fn new(inner: candle_nn::Conv2d) -> Self {
        let cfg = *inner.config();
        Self {
            stride: cfg.stride,
            padding: cfg.padding,
            inner,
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
    }

    fn im2col_forward(&self, x: &Tensor) -> Result<Tensor> {
        let w = self.inner.weight();
        let (oc, c, kh, kw) = w.dims4()?;
        let (n, xc, h, wd) = x.dims4()?;
        if xc != c || kh != kw {
            return self.inner.forward(x);
        }
        let (k, s, p) = (kh, self.stride, self.padding);
        if h + 2 * p < k || wd + 2 * p < k {
            return self.inner.forward(x);
        }
        let oh = (h + 2 * p - k) / s + 1;
        let ow = (wd + 2 * p - k) / s + 1;
        let op = ConvOp {
            geom: Geometry {
                c,
                h,
                w: wd,
                k,
                s,
                p,
                oh,
                ow,
            },
            oc,
            bias: match self.inner.bias() {
                Some(b) => Some(b.to_vec1()?),
                None => None,
            },
        };
        x.contiguous()?
            .apply_op2_no_bwd(&w.contiguous()?, &op)?
            .reshape((n, oc, oh, ow))
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.fast_path(x) {
            self.im2col_forward(x)
        } else {
            self.inner.forward(x)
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

/// Column buffers (f32 elements, all images together) up to which a batch's images are
/// convolved side by side: 128 MB. Larger layers (the official width's 256-pixel levels: 377 MB
/// of columns per image) go one image at a time with a threaded product.
const SCRATCH_BUDGET: usize = 32 << 20;

/// The shape of one image's convolution.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    oh: usize,
    ow: usize,
}

impl Geometry {
    /// A 1x1 convolution without stride or padding reads its input as the columns.
    fn is_pointwise(&self) -> bool {
        self.k == 1 && self.s == 1 && self.p == 0
    }

    /// One image `[C, H, W]` -> `cols` `[C * K * K, OH * OW]`: row `(c, ky, kx)` (the weights'
    /// order) holds that tap of every output position, zeros where it hangs over the padded
    /// border. Rows are filled a run of output columns at a time, so a stride-1 kernel copies
    /// whole image rows instead of `K` values per position; every element is written.
    fn im2col(&self, x: &[f32], cols: &mut [f32]) {
        let Geometry {
            h,
            w,
            k,
            s,
            p,
            oh,
            ow,
            ..
        } = *self;
        let plane = oh * ow;
        cols.par_chunks_mut(plane).enumerate().for_each(|(r, dst)| {
            let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
            let src = &x[ci * h * w..][..h * w];
            // Output columns whose input column `ox * s + kx - p` is inside the image.
            let ox_lo = p.saturating_sub(kx).div_ceil(s);
            let ox_hi = ((w + p).saturating_sub(kx)).div_ceil(s).min(ow);
            if ox_lo >= ox_hi {
                dst.fill(0.0);
                return;
            }
            for oy in 0..oh {
                let d = &mut dst[oy * ow..(oy + 1) * ow];
                let iy = (oy * s + ky) as isize - p as isize;
                if iy < 0 || iy >= h as isize {
                    d.fill(0.0);
                    continue;
                }
                d[..ox_lo].fill(0.0);
                d[ox_hi..].fill(0.0);
                let line = &src[iy as usize * w..][..w];
                let x0 = ox_lo * s + kx - p;
                if s == 1 {
                    d[ox_lo..ox_hi].copy_from_slice(&line[x0..x0 + ox_hi - ox_lo]);
                } else {
                    for (j, o) in d[ox_lo..ox_hi].iter_mut().enumerate() {
                        *o = line[x0 + j * s];
                    }
                }
            }
        });
    }
}

/// The convolution of `x` `[N, C, H, W]` with weights `[OC, C, K, K]`: per image the columns
/// (into a scratch buffer reused across images; the images of a batch side by side on the
/// threads when their columns fit [`SCRATCH_BUDGET`]), then `out[OC, P] = bias + W · cols`
/// written straight into the NCHW output (the transposed orientation, positions as the
/// product's rows, measured no faster).
struct ConvOp {
    geom: Geometry,
    oc: usize,
    bias: Option<Vec<f32>>,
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
        let g = self.geom;
        let (oc, plane, taps) = (self.oc, g.oh * g.ow, g.c * g.k * g.k);
        let n = l1.dims()[0];
        if x.len() != n * g.c * g.h * g.w || wt.len() != oc * taps {
            candle_core::bail!("conv2d: input or weights do not match the geometry");
        }
        let image = g.c * g.h * g.w;
        let scratch_len = if g.is_pointwise() { 0 } else { taps * plane };
        // One image: its columns, the bias, `y (OC x P) = W (OC x taps) · cols (taps x P)`.
        let one = |xi: &[f32], y: &mut [f32], scratch: &mut [f32], parallel: bool| {
            let cols: &[f32] = if g.is_pointwise() {
                xi
            } else {
                g.im2col(xi, scratch);
                scratch
            };
            if let Some(b) = &self.bias {
                for (row, &bv) in y.chunks_mut(plane).zip(b) {
                    row.fill(bv);
                }
            }
            vecmath::matmul(
                (oc, plane, taps),
                y,
                plane,
                self.bias.is_some(),
                wt,
                (taps, 1),
                cols,
                (plane, 1),
                1.0,
                parallel,
            );
        };
        let mut out = vec![0f32; n * oc * plane];
        let threads = rayon::current_num_threads();
        if threads > 1 && n >= threads && scratch_len * n <= SCRATCH_BUDGET {
            // Images side by side (a serial product each): small layers split into threads
            // poorly, whole images do not.
            out.par_chunks_mut(oc * plane)
                .zip(x.par_chunks(image))
                .for_each_init(
                    || vec![0f32; scratch_len],
                    |scratch, (y, xi)| one(xi, y, scratch, false),
                );
        } else {
            let mut scratch = vec![0f32; scratch_len];
            for (y, xi) in out.chunks_mut(oc * plane).zip(x.chunks(image)) {
                one(xi, y, &mut scratch, true);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, oc, plane))))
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

    /// im2col + gemm equals candle's convolution for the VQ-VAE's kernel shapes, odd sizes.
    #[test]
    fn im2col_matches_candle_conv2d() -> Result<()> {
        let dev = Device::Cpu;
        for ((k, s, p, cin, cout, h, w), bias) in [
            (3, 1, 1, 5, 7, 9, 11),
            (3, 2, 0, 4, 6, 10, 7),
            (3, 2, 1, 3, 4, 8, 9),
            (3, 2, 2, 2, 3, 5, 6),
            (1, 1, 0, 8, 3, 5, 5),
            (3, 1, 0, 2, 2, 3, 4),
        ]
        .into_iter()
        .flat_map(|shape| [(shape, true), (shape, false)])
        {
            let c = conv_with(k, s, p, cin, cout, bias);
            let x = uniform((2, cin, h, w), (h * 100 + w) as u64)?.to_device(&dev)?;
            assert!(c.fast_path(&x));
            let fast = c.forward(&x)?;
            let reference = c.inner.forward(&x)?;
            assert_eq!(fast.dims(), reference.dims());
            let d = (fast - reference)?
                .abs()?
                .flatten_all()?
                .max(0)?
                .to_scalar::<f32>()?;
            assert!(d < 1e-4, "k{k} s{s} p{p} bias {bias}: differs by {d}");
        }
        Ok(())
    }

    /// The batch's images side by side on two threads give what one thread gives, bit for bit.
    #[test]
    fn images_side_by_side_match_one_at_a_time() -> Result<()> {
        let c = conv(3, 1, 1, 4, 6);
        let x = uniform((4, 4, 9, 7), 5)?;
        let run = |threads: usize| -> Result<Vec<f32>> {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            pool.install(|| c.forward(&x)?.flatten_all()?.to_vec1::<f32>())
        };
        assert_eq!(run(1)?, run(2)?);
        Ok(())
    }

    /// With gradients tracked the candle op (which has a backward) runs.
    #[test]
    fn training_keeps_the_differentiable_op() -> Result<()> {
        let c = conv(3, 1, 1, 2, 2);
        let x = Var::from_tensor(&uniform((1, 2, 4, 4), 7)?)?;
        assert!(!c.fast_path(x.as_tensor()));
        let g = c.forward(x.as_tensor())?.sum_all()?.backward()?;
        assert!(g.get(x.as_tensor()).is_some());
        Ok(())
    }
}
