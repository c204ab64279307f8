//! The multi-scale residual quantizer (`VectorQuantizer2`, `models/quant.py`): partially shared
//! phi convs, plain L2 nearest neighbour, area down / bicubic up resampling at every scale.
//!
//! The file `nearest` holds the fused nearest-code search on the CPU; this one the quantizer.

use crate::config::VqVaeConfig;
use crate::conv::Conv2d;
use crate::resample::Resamplers;
use crate::vae::conv;
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

mod nearest;

use nearest::NearestOp;

/// `Phi`: `h·(1-r) + conv3x3(h)·r`.
#[derive(Clone, Debug)]
pub struct Phi {
    conv: Conv2d,
    ratio: f64,
}

impl Module for Phi {
    fn forward(&self, h: &Tensor) -> Result<Tensor> {
        self.conv.forward_mix(h, 1.0 - self.ratio, self.ratio)
    }
}

/// numpy `linspace(start, stop, num)` in f64 (`i·step + start`, last element set to `stop`).
fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    if num == 1 {
        return vec![start];
    }
    let step = (stop - start) / (num - 1) as f64;
    let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
    v[num - 1] = stop;
    v
}

/// Which of the `k` phi convs serves scale `si` of `sn` (`PhiPartiallyShared.__getitem__`).
/// For `sn == 10, k == 4` this is the fixed table `[0,0,1,1,1,2,2,3,3,3]` (spec var.md §2.2).
pub fn phi_index(si: usize, sn: usize, k: usize) -> usize {
    if sn == 10 && k == 4 {
        return [0, 0, 1, 1, 1, 2, 2, 3, 3, 3][si];
    }
    if k <= 1 {
        return 0;
    }
    let kf = k as f64;
    let ticks = if k == 4 {
        linspace(1.0 / 3.0 / kf, 1.0 - 1.0 / 3.0 / kf, k)
    } else {
        linspace(1.0 / 2.0 / kf, 1.0 - 1.0 / 2.0 / kf, k)
    };
    let at = if sn > 1 {
        si as f64 / (sn - 1) as f64
    } else {
        0.0
    };
    let mut best = 0;
    for (i, t) in ticks.iter().enumerate() {
        if (t - at).abs() < (ticks[best] - at).abs() {
            best = i;
        }
    }
    best
}

/// The quantizer: codebook, phi convs and the resampling matrices.
#[derive(Clone, Debug)]
pub struct Quantizer {
    /// Codebook `[V, Cvae]` (f32).
    pub embedding: Tensor,
    phis: Vec<Phi>,
    /// Scale sides.
    pub patch_nums: Vec<usize>,
    resamplers: Resamplers,
    vocab_size: usize,
    cvae: usize,
}

/// One scale's encoding result.
pub struct ScaleOut {
    /// Token ids per batch element, raster order, `[B][pn*pn]`.
    pub idx: Vec<Vec<u32>>,
    /// The upsampled, phi-refined code map `h` added to f_hat at this scale, `[B,C,H,W]`.
    pub h: Tensor,
}

impl Quantizer {
    /// Loads or creates the quantizer under `vb` (normally `quantize`).
    pub fn new(vb: VarBuilder, cfg: &VqVaeConfig) -> Result<Self> {
        let embedding = vb.pp("embedding").get_with_hints(
            (cfg.vocab_size, cfg.z_channels),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.5,
            },
        )?;
        let mut phis = Vec::new();
        if cfg.quant_resi.abs() > 1e-6 {
            for k in 0..cfg.share_quant_resi {
                let c = conv(
                    vb.pp("quant_resi").pp("qresi_ls").pp(k),
                    cfg.z_channels,
                    cfg.z_channels,
                    3,
                    1,
                    1,
                )?;
                phis.push(Phi {
                    conv: c,
                    ratio: cfg.quant_resi.abs(),
                });
            }
        }
        Ok(Self {
            embedding,
            phis,
            patch_nums: cfg.patch_nums.clone(),
            resamplers: Resamplers::new(&cfg.patch_nums, vb.device())?,
            vocab_size: cfg.vocab_size,
            cvae: cfg.z_channels,
        })
    }

    /// Codebook size.
    pub fn vocab_size(&self) -> usize {
        self.vocab_size
    }

    /// Latent channels.
    pub fn cvae(&self) -> usize {
        self.cvae
    }

    /// Number of scales.
    pub fn num_scales(&self) -> usize {
        self.patch_nums.len()
    }

    /// Latent side (last patch number).
    pub fn full(&self) -> usize {
        self.resamplers.full
    }

    /// Area downsampling to side `pn`.
    pub fn area(&self, x: &Tensor, pn: usize) -> Result<Tensor> {
        self.resamplers.area_down(x, pn)
    }

    /// phi of scale `si` applied to `h` (identity when quant_resi is 0).
    pub fn phi(&self, si: usize, h: &Tensor) -> Result<Tensor> {
        if self.phis.is_empty() {
            return Ok(h.clone());
        }
        let k = phi_index(si, self.num_scales(), self.phis.len());
        self.phis[k].forward(h)
    }

    /// Nearest codebook entry (L2) of each row of `z` `[N, C]`: argmin of `‖z‖² + ‖e‖² − 2 z·e`.
    pub fn nearest(&self, z: &Tensor) -> Result<Tensor> {
        let emb = self.embedding.detach();
        let zz = z.sqr()?.sum_keepdim(1)?; // N,1
        let ee = emb.sqr()?.sum(1)?.unsqueeze(0)?; // 1,V
        if z.device().is_cpu() && z.dtype() == DType::F32 && emb.dtype() == DType::F32 {
            // The same f32 operations per element, a block of rows at a time, without the
            // three N x V temporaries.
            let op = NearestOp {
                zz: zz.flatten_all()?.to_vec1()?,
                ee: ee.flatten_all()?.to_vec1()?,
            };
            return z.contiguous()?.apply_op2_no_bwd(&emb.contiguous()?, &op);
        }
        let ze = z.matmul(&emb.t()?)?; // N,V
        let d = zz.broadcast_add(&ee)?.broadcast_sub(&(ze * 2.0)?)?;
        d.argmin(1)
    }

    /// Codebook lookup of `idx` `[B, pn*pn]` (u32) as a map `[B, C, pn, pn]`.
    pub fn embed_map(&self, idx: &Tensor, pn: usize) -> Result<Tensor> {
        let (b, l) = idx.dims2()?;
        let h = self.embedding.index_select(&idx.flatten_all()?, 0)?; // B*l, C
        h.reshape((b, l, self.cvae))?
            .transpose(1, 2)?
            .reshape((b, self.cvae, pn, pn))
    }

    /// `h` of scale `si` from its code map `[B,C,pn,pn]`: bicubic up to full (skipped at the
    /// last scale), then phi.
    pub fn code_to_h(&self, si: usize, code: &Tensor) -> Result<Tensor> {
        let pn = self.patch_nums[si];
        let up = if si + 1 == self.num_scales() {
            code.clone()
        } else {
            self.resamplers.bicubic_up(code, pn)?
        };
        self.phi(si, &up)
    }

    /// Quantizes one scale of the residual `f_rest` `[B,C,H,W]`.
    pub fn quantize_scale(&self, si: usize, f_rest: &Tensor) -> Result<(Tensor, Tensor)> {
        let pn = self.patch_nums[si];
        let (b, c, _, _) = f_rest.dims4()?;
        let z = if si + 1 == self.num_scales() {
            f_rest.clone()
        } else {
            self.area(f_rest, pn)?
        };
        let z_nc = z.permute((0, 2, 3, 1))?.reshape((b * pn * pn, c))?;
        let idx = self.nearest(&z_nc)?.reshape((b, pn * pn))?;
        let code = self.embed_map(&idx, pn)?;
        let h = self.code_to_h(si, &code)?;
        Ok((idx, h))
    }

    /// `f_to_idxBl_or_fhat`: token ids per scale `[scale][B, pn²]` (u32 tensors) and the
    /// cumulative f_hat after each scale, for latent `f` `[B,C,H,W]` (f32).
    pub fn encode(&self, f: &Tensor, upto: usize) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let (_, _, h, w) = f.dims4()?;
        let full = self.full();
        if h != full || w != full {
            candle_core::bail!("latent is {h}x{w}, the last patch number is {full}");
        }
        let f = f.detach();
        let mut f_rest = f.clone();
        let mut f_hat = f.zeros_like()?;
        let mut idxs = Vec::new();
        let mut fhats = Vec::new();
        for si in 0..upto.min(self.num_scales()) {
            let (idx, hh) = self.quantize_scale(si, &f_rest)?;
            f_hat = (f_hat + &hh)?;
            f_rest = (f_rest - &hh)?;
            idxs.push(idx);
            fhats.push(f_hat.clone());
        }
        Ok((idxs, fhats))
    }

    /// The token ids of [`Quantizer::encode`] alone (no cumulative f_hat is kept).
    pub fn encode_idx(&self, f: &Tensor, upto: usize) -> Result<Vec<Tensor>> {
        let (_, _, h, w) = f.dims4()?;
        let full = self.full();
        if h != full || w != full {
            candle_core::bail!("latent is {h}x{w}, the last patch number is {full}");
        }
        let mut f_rest = f.detach();
        let mut idxs = Vec::new();
        for si in 0..upto.min(self.num_scales()) {
            let (idx, hh) = self.quantize_scale(si, &f_rest)?;
            f_rest = (f_rest - &hh)?;
            idxs.push(idx);
        }
        Ok(idxs)
    }

    /// `embed_to_fhat` for token maps of the first `idx.len()` scales (`[B, pn²]` u32 each):
    /// the cumulative f_hat after the last given scale, `[B,C,full,full]`.
    pub fn idx_to_fhat(&self, idx: &[Tensor]) -> Result<Tensor> {
        let b = idx.first().map(|t| t.dims()[0]).unwrap_or(1);
        let full = self.full();
        let mut f_hat = Tensor::zeros(
            (b, self.cvae, full, full),
            DType::F32,
            self.embedding.device(),
        )?;
        for (si, t) in idx.iter().enumerate() {
            let code = self.embed_map(t, self.patch_nums[si])?;
            f_hat = (f_hat + self.code_to_h(si, &code)?)?;
        }
        Ok(f_hat)
    }

    /// `idxBl_to_var_input`: teacher-forcing input `[B, L - first_l, C]` of the transformer:
    /// the area-downsampled cumulative f_hat after scale si, at side pn_{si+1}, for si < K-1.
    pub fn idx_to_var_input(&self, idx: &[Tensor]) -> Result<Tensor> {
        let b = idx[0].dims()[0];
        let full = self.full();
        let sn = self.num_scales();
        let mut f_hat = Tensor::zeros(
            (b, self.cvae, full, full),
            DType::F32,
            self.embedding.device(),
        )?;
        let mut parts = Vec::new();
        for (si, ids) in idx.iter().enumerate().take(sn - 1) {
            let code = self.embed_map(ids, self.patch_nums[si])?;
            let up = self.resamplers.bicubic_up(&code, self.patch_nums[si])?;
            f_hat = (f_hat + self.phi(si, &up)?)?;
            let pn = self.patch_nums[si + 1];
            let nxt = self
                .area(&f_hat, pn)?
                .reshape((b, self.cvae, pn * pn))?
                .transpose(1, 2)?;
            parts.push(nxt);
        }
        Tensor::cat(&parts, 1)
    }

    /// `get_next_autoregressive_input`: adds scale `si`'s code map `[B,C,pn,pn]` to `f_hat` and
    /// returns the new f_hat and the next scale's input (area of f_hat at pn_{si+1}; f_hat itself
    /// at the last scale).
    pub fn next_input(&self, si: usize, f_hat: &Tensor, code: &Tensor) -> Result<(Tensor, Tensor)> {
        let f_hat = (f_hat + self.code_to_h(si, code)?)?;
        if si + 1 == self.num_scales() {
            Ok((f_hat.clone(), f_hat))
        } else {
            let nxt = self.area(&f_hat, self.patch_nums[si + 1])?;
            Ok((f_hat, nxt))
        }
    }

    /// Training forward of the quantizer (`VectorQuantizer2.forward`): straight-through f_hat
    /// and the mean over scales of `beta·mse(f_hat.detach(), f) + mse(f_hat, f.detach())`.
    /// Only differentiable ops; the codes come from a detached residual.
    pub fn forward_train(&self, f: &Tensor, beta: f64) -> Result<(Tensor, Tensor, Vec<Vec<u32>>)> {
        let f_ng = f.detach();
        let mut f_rest = f_ng.clone();
        let mut f_hat = f_ng.zeros_like()?;
        let mut loss: Option<Tensor> = None;
        let mut used = Vec::new();
        let sn = self.num_scales();
        for si in 0..sn {
            let (idx, hh) = self.quantize_scale(si, &f_rest)?;
            used.push(idx.flatten_all()?.to_vec1::<u32>()?);
            f_hat = (f_hat + &hh)?;
            f_rest = (f_rest - hh.detach())?;
            let commit = (f_hat.detach() - f)?.sqr()?.mean_all()?;
            let cb = (&f_hat - &f_ng)?.sqr()?.mean_all()?;
            let l = ((commit * beta)? + cb)?;
            loss = Some(match loss {
                Some(acc) => (acc + l)?,
                None => l,
            });
        }
        let loss = (loss.expect("at least one scale") / sn as f64)?;
        let st = ((f_hat.detach() - f_ng)? + f)?;
        Ok((st, loss, used))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phi_table_matches_float64_linspace() {
        let table: Vec<usize> = (0..10).map(|si| phi_index(si, 10, 4)).collect();
        assert_eq!(table, vec![0, 0, 1, 1, 1, 2, 2, 3, 3, 3]);
        // The general path agrees with the hard-coded one except possibly at the two ties.
        let kf = 4.0f64;
        let ticks = linspace(1.0 / 3.0 / kf, 1.0 - 1.0 / 3.0 / kf, 4);
        assert!((ticks[1] - 0.361111).abs() < 1e-6);
        assert_eq!(phi_index(0, 4, 2), 0);
        assert_eq!(phi_index(3, 4, 2), 1);
    }
}
