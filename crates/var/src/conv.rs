//! 2-D convolution that runs inference on the CPU as im2col + one gemm per image batch.
//!
//! candle 0.11's CPU `conv2d` is a direct loop nest (no im2col), which made VQ-VAE encoding 3x
//! slower than PyTorch. Inference (no gradient tracked through the weights or the input) on a
//! CPU f32 tensor unrolls the input patches into a `[N * OH * OW, C * K * K]` matrix and
//! multiplies it with the weights in one matrix product; everything else (training the domain
//! tokenizer, other devices) keeps candle's op, which has a backward.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Module, Result, Shape, Tensor};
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
        let cols = if k == 1 && s == 1 && p == 0 {
            // A 1x1 convolution is a product over channels: [N, HW, C].
            x.flatten_from(2)?.transpose(1, 2)?
        } else {
            x.contiguous()?.apply_op1_no_bwd(&Im2Col { k, s, p })?
        };
        let w2 = w.reshape((oc, c * k * k))?.t()?;
        // [N, OH*OW, C*K*K] x [C*K*K, OC] -> [N, OH*OW, OC]
        let y = cols.broadcast_matmul(&w2)?;
        let y = match self.inner.bias() {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        y.transpose(1, 2)?.reshape((n, oc, oh, ow))?.contiguous()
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

/// `[N, C, H, W]` -> `[N, OH * OW, C * K * K]`: each output position's receptive field in
/// `(c, ky, kx)` order (the weights' order), zeros where it hangs over the padded border.
#[derive(Debug, Clone, Copy)]
struct Im2Col {
    k: usize,
    s: usize,
    p: usize,
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(v) = st else {
            candle_core::bail!("im2col: expected f32");
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("im2col: expected a contiguous input");
        };
        let x = &v[a..b];
        let [n, c, h, w] = <[usize; 4]>::try_from(l.dims())
            .map_err(|_| candle_core::Error::Msg("im2col: expected rank 4".into()))?;
        let (k, s, p) = (self.k, self.s, self.p);
        let oh = (h + 2 * p - k) / s + 1;
        let ow = (w + 2 * p - k) / s + 1;
        let row = c * k * k;
        let mut out = vec![0f32; n * oh * ow * row];
        out.par_chunks_mut(ow * row)
            .enumerate()
            .for_each(|(ny, chunk)| {
                let (img, oy) = (ny / oh, ny % oh);
                let xi = &x[img * c * h * w..(img + 1) * c * h * w];
                for ox in 0..ow {
                    let r = &mut chunk[ox * row..(ox + 1) * row];
                    for ci in 0..c {
                        for ky in 0..k {
                            let iy = (oy * s + ky) as isize - p as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            let src = &xi[ci * h * w + iy as usize * w..][..w];
                            let dst = &mut r[(ci * k + ky) * k..(ci * k + ky) * k + k];
                            // The kernel columns that land inside the row, copied at once.
                            let x0 = (ox * s) as isize - p as isize;
                            let lo = (-x0).max(0) as usize;
                            let hi = ((w as isize - x0).min(k as isize)).max(0) as usize;
                            if lo < hi {
                                let from = (x0 + lo as isize) as usize;
                                dst[lo..hi].copy_from_slice(&src[from..from + hi - lo]);
                            }
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((n, oh * ow, row))))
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
        Conv2d::new(candle_nn::Conv2d::new(w, Some(b), cfg))
    }

    /// im2col + gemm equals candle's convolution for the VQ-VAE's kernel shapes, odd sizes.
    #[test]
    fn im2col_matches_candle_conv2d() -> Result<()> {
        let dev = Device::Cpu;
        for (k, s, p, cin, cout, h, w) in [
            (3, 1, 1, 5, 7, 9, 11),
            (3, 2, 0, 4, 6, 10, 7),
            (1, 1, 0, 8, 3, 5, 5),
            (3, 1, 0, 2, 2, 3, 4),
        ] {
            let c = conv(k, s, p, cin, cout);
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
            assert!(d < 1e-4, "k{k} s{s} p{p}: differs by {d}");
        }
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
