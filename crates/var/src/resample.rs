//! PyTorch-exact resamplers for the small latent maps of the multi-scale quantizer.
//!
//! Both `F.interpolate(mode='area')` (adaptive average pooling) and
//! `F.interpolate(mode='bicubic', align_corners=False)` are linear and separable, so each is a
//! matrix `M` (out x in) applied as `Y = M_h · X · M_wᵀ` on every channel (spec var.md §2.6).
//! The matrices are built with the same f32 arithmetic PyTorch's CPU kernels use.

use candle_core::{DType, Device, Result, Tensor};

/// The Keys cubic convolution constant PyTorch uses for bicubic resampling.
const CUBIC_A: f32 = -0.75;

fn cubic_conv1(x: f32) -> f32 {
    ((CUBIC_A + 2.0) * x - (CUBIC_A + 3.0)) * x * x + 1.0
}

fn cubic_conv2(x: f32) -> f32 {
    ((CUBIC_A * x - 5.0 * CUBIC_A) * x + 8.0 * CUBIC_A) * x - 4.0 * CUBIC_A
}

/// Row-major `out x inp` weights of `adaptive_avg_pool1d` (= `mode='area'`): output `o`
/// averages inputs `[floor(o·in/out), ceil((o+1)·in/out))`; windows may overlap.
pub fn area_weights(inp: usize, out: usize) -> Vec<f32> {
    let mut m = vec![0f32; out * inp];
    for o in 0..out {
        let start = (o * inp) / out;
        let end = ((o + 1) * inp).div_ceil(out);
        let w = 1.0 / (end - start) as f32;
        for i in start..end {
            m[o * inp + i] = w;
        }
    }
    m
}

/// Row-major `out x inp` weights of 1-D bicubic interpolation with `align_corners=False`,
/// A = -0.75, unclamped source coordinate and replicate-clamped taps (weights of clamped taps
/// accumulate). `inp == out` is the identity, as in PyTorch.
pub fn bicubic_weights(inp: usize, out: usize) -> Vec<f32> {
    let mut m = vec![0f32; out * inp];
    if inp == out {
        for i in 0..out {
            m[i * inp + i] = 1.0;
        }
        return m;
    }
    let scale = inp as f32 / out as f32;
    for o in 0..out {
        let src = scale * (o as f32 + 0.5) - 0.5;
        let i0 = src.floor();
        let t = src - i0;
        let i0 = i0 as isize;
        let w = [
            cubic_conv2(t + 1.0),
            cubic_conv1(t),
            cubic_conv1(1.0 - t),
            cubic_conv2(2.0 - t),
        ];
        for (k, wk) in w.iter().enumerate() {
            let idx = (i0 - 1 + k as isize).clamp(0, inp as isize - 1) as usize;
            m[o * inp + idx] += wk;
        }
    }
    m
}

/// Applies a separable 2-D resampling `Y = M · X · Mᵀ` to `x` of shape `[B, C, in, in]` with
/// `m` given as a `[out, in]` f32 tensor; returns `[B, C, out, out]` in x's dtype.
pub fn apply_separable(x: &Tensor, m: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (out, inp) = m.dims2()?;
    if h != inp || w != inp {
        candle_core::bail!("resample: input is {h}x{w}, matrix expects {inp}x{inp}");
    }
    let m = m.to_dtype(x.dtype())?;
    let xs = x.reshape((b * c, h, w))?;
    // rows: [out, in] @ [N, in, in] -> [N, out, in]; cols: [N, out, in] @ [in, out] -> [N, out, out]
    let y = m.broadcast_matmul(&xs)?;
    let y = y.broadcast_matmul(&m.t()?)?;
    y.reshape((b, c, out, out))
}

/// Precomputed area (down) and bicubic (up) matrices between every scale side and the full
/// latent side, as tensors on one device.
#[derive(Clone, Debug)]
pub struct Resamplers {
    /// Full latent side (the last patch number, 16 at 256 px).
    pub full: usize,
    /// `area[pn]`: `[pn, full]` adaptive-average-pool matrix (None for `pn == full`).
    area: Vec<Option<Tensor>>,
    /// `up[pn]`: `[full, pn]` bicubic matrix (None for `pn == full`).
    up: Vec<Option<Tensor>>,
}

impl Resamplers {
    /// Builds the matrices for every side in `patch_nums` (the last one is the full side).
    pub fn new(patch_nums: &[usize], device: &Device) -> Result<Self> {
        let full = *patch_nums.last().expect("patch_nums is non-empty");
        let mut area = vec![None; full + 1];
        let mut up = vec![None; full + 1];
        for &pn in patch_nums {
            if pn == full || area[pn].is_some() {
                continue;
            }
            area[pn] = Some(Tensor::from_vec(
                area_weights(full, pn),
                (pn, full),
                device,
            )?);
            up[pn] = Some(Tensor::from_vec(
                bicubic_weights(pn, full),
                (full, pn),
                device,
            )?);
        }
        Ok(Self { full, area, up })
    }

    /// `F.interpolate(x, size=pn, mode='area')` for `x` of side `full`.
    pub fn area_down(&self, x: &Tensor, pn: usize) -> Result<Tensor> {
        match self.area.get(pn).and_then(|m| m.as_ref()) {
            Some(m) => apply_separable(x, m),
            None if pn == self.full => Ok(x.clone()),
            None => candle_core::bail!("no area matrix for side {pn}"),
        }
    }

    /// `F.interpolate(x, size=full, mode='bicubic')` for `x` of side `pn`.
    pub fn bicubic_up(&self, x: &Tensor, pn: usize) -> Result<Tensor> {
        match self.up.get(pn).and_then(|m| m.as_ref()) {
            Some(m) => apply_separable(x, m),
            None if pn == self.full => Ok(x.clone()),
            None => candle_core::bail!("no bicubic matrix for side {pn}"),
        }
    }
}

/// Checks that a tensor is f32 (the resamplers and f_hat accumulation stay f32, as upstream).
pub fn ensure_f32(x: &Tensor) -> Result<Tensor> {
    if x.dtype() == DType::F32 {
        Ok(x.clone())
    } else {
        x.to_dtype(DType::F32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_rows_sum_to_one_and_windows_overlap() {
        for pn in [1, 2, 3, 4, 5, 6, 8, 10, 13] {
            let m = area_weights(16, pn);
            for o in 0..pn {
                let s: f32 = m[o * 16..(o + 1) * 16].iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "pn {pn} row {o} sums to {s}");
            }
        }
        // 16 -> 3: [0,6) [5,11) [10,16)
        let m = area_weights(16, 3);
        assert!(m[5] > 0.0 && m[16 + 5] > 0.0 && m[10] == 0.0 && m[16 + 4] == 0.0);
    }

    #[test]
    fn bicubic_matches_spec_values() {
        let m = bicubic_weights(2, 16);
        assert!((m[0] - 1.103821).abs() < 1e-5 && (m[1] + 0.103821).abs() < 1e-5);
        assert!((m[14] - 0.570190).abs() < 1e-5 && (m[15] - 0.429810).abs() < 1e-5);
        let m = bicubic_weights(13, 16);
        let r1 = &m[13..26];
        assert!((r1[0] - 0.259140).abs() < 1e-5);
        assert!((r1[1] - 0.849831).abs() < 1e-5);
        assert!((r1[2] + 0.108971).abs() < 1e-5);
        let m = bicubic_weights(1, 16);
        assert!(m.iter().all(|&w| (w - 1.0).abs() < 1e-6));
        for pn in [2, 3, 4, 5, 6, 8, 10, 13] {
            let m = bicubic_weights(pn, 16);
            for o in 0..16 {
                let s: f32 = m[o * pn..(o + 1) * pn].iter().sum();
                assert!((s - 1.0).abs() < 1e-5, "pn {pn} row {o} sums to {s}");
            }
        }
    }

    #[test]
    fn separable_apply_is_identity_for_identity_matrix() {
        let dev = Device::Cpu;
        // Seeded values (candle's random tensors are not seeded).
        let v: Vec<f32> = (0..96)
            .map(|i| ((i * 37 % 96) as f32 / 48.0) - 1.0)
            .collect();
        let x = Tensor::from_vec(v, (2, 3, 4, 4), &dev).unwrap();
        let eye = Tensor::eye(4, DType::F32, &dev).unwrap();
        let y = apply_separable(&x, &eye).unwrap();
        let d = (x - y).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
    }
}
