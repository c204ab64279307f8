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
//!
//! The files: this one (the layer and its fused entry points), `op` (the kernel choice, the
//! packed weights and the loop over blocks of output rows) and `geometry` (one image's
//! convolution shape and the copies the gemm path multiplies).

use crate::{direct, winograd};
use candle_core::{CpuStorage, DType, Layout, Module, Result, Tensor};
use std::sync::Arc;

mod geometry;
mod op;

pub(crate) use geometry::Geometry;
use op::{ConvOp, Forced, Kernel, PackedWeights, FORCE};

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
        let packed = self.packed.for_kernel(kernel, w, (oc, c, k))?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::threads;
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
