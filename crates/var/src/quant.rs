//! The multi-scale residual quantizer (`VectorQuantizer2`, `models/quant.py`): partially shared
//! phi convs, plain L2 nearest neighbour, area down / bicubic up resampling at every scale.

use crate::config::VqVaeConfig;
use crate::conv::Conv2d;
use crate::resample::Resamplers;
use crate::vae::conv;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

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

/// Row-wise `argmin_j (zz[i] + ee[j]) - 2 z[i]·e[j]` of `z` `[N, C]` against the codebook
/// `e` `[V, C]` (the first index on ties, as `argmin`), computed as the composed ops do: the
/// products by the same gemm call as candle's `z.matmul(&e.t())` (a block of rows at a time,
/// so the `rows x V` products stay in cache), then the distances in the same order.
struct NearestOp {
    zz: Vec<f32>,
    ee: Vec<f32>,
}

/// Rows of `z` per block of products: 128 x 4096 codes is 2 MB.
const NEAREST_ROWS: usize = 128;

impl CustomOp2 for NearestOp {
    fn name(&self) -> &'static str {
        "nearest-code"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let z = crate::conv::contiguous_f32(s1, l1, "nearest")?;
        let emb = crate::conv::contiguous_f32(s2, l2, "nearest codebook")?;
        let (&[n, c], &[vocab, ec]) = (l1.dims(), l2.dims()) else {
            candle_core::bail!("nearest: expected [N, C] rows and a [V, C] codebook");
        };
        if ec != c || self.zz.len() != n || self.ee.len() != vocab {
            candle_core::bail!("nearest: {n} x {c} rows, a {vocab} x {ec} codebook");
        }
        // Row blocks; a 1-row remainder joins the block before it, so that no block takes
        // gemm's one-row (gemv) path unless the whole product does.
        let mut bounds: Vec<usize> = (0..n).step_by(NEAREST_ROWS).collect();
        if n > 1 && n % NEAREST_ROWS == 1 {
            bounds.pop();
        }
        bounds.push(n);
        let block = |w: &[usize]| -> Vec<u32> {
            let (r0, r1) = (w[0], w[1]);
            let rows = r1 - r0;
            let mut ze = vec![0f32; rows * vocab];
            // SAFETY: dst `rows x V` (row stride V), lhs rows `r0..r1` of `z` (row stride C)
            // and rhs `eᵀ` (`C x V`, column stride C) lie inside their slices; `ze` is
            // exclusively borrowed.
            unsafe {
                gemm::gemm(
                    rows,
                    vocab,
                    c,
                    ze.as_mut_ptr(),
                    1,
                    vocab as isize,
                    false,
                    z[r0 * c..].as_ptr(),
                    1,
                    c as isize,
                    emb.as_ptr(),
                    c as isize,
                    1,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                )
            };
            argmin_rows(&self.zz[r0..r1], &self.ee, &ze)
        };
        let idx: Vec<u32> = if crate::threads::available() > 1 && bounds.len() > 2 {
            bounds
                .par_windows(2)
                .map(block)
                .collect::<Vec<_>>()
                .concat()
        } else {
            bounds.windows(2).flat_map(block).collect()
        };
        Ok((CpuStorage::U32(idx), Shape::from(n)))
    }
}

/// Lanes of the vectorised arg-min: one AVX-512 register.
const LANES: usize = 16;

/// The arg-min of one row (see [`argmin_rows`]); inlined into each compiled copy of its loop.
#[inline(always)]
fn argmin_one(zz: f32, ee: &[f32], row: &[f32]) -> u32 {
    let vocab = ee.len();
    let full = vocab / LANES * LANES;
    // Per lane the first index of its smallest distance (strict `<`, as a scan).
    let mut best = [f32::INFINITY; LANES];
    let mut at = [0u32; LANES];
    let mut j0 = 0;
    while j0 < full {
        let (e, z) = (&ee[j0..j0 + LANES], &row[j0..j0 + LANES]);
        for l in 0..LANES {
            let d = (zz + e[l]) - z[l] * 2.0;
            let better = d < best[l];
            best[l] = if better { d } else { best[l] };
            at[l] = if better { (j0 + l) as u32 } else { at[l] };
        }
        j0 += LANES;
    }
    // The smallest distance, the smallest index among lanes that reach it: the first index a
    // left-to-right scan would keep. No finite distance leaves index 0.
    let (mut b, mut a) = (f32::INFINITY, 0u32);
    for l in 0..LANES {
        if best[l] < b || (best[l] == b && b < f32::INFINITY && at[l] < a) {
            (b, a) = (best[l], at[l]);
        }
    }
    for j in full..vocab {
        let d = (zz + ee[j]) - row[j] * 2.0;
        if d < b {
            (b, a) = (d, j as u32);
        }
    }
    a
}

/// [`argmin_rows`]'s loop, compiled per instruction set (plain loops: an iterator adaptor's
/// closure would be compiled apart, without the instruction set).
#[inline(always)]
fn argmin_rows_body(zz: &[f32], ee: &[f32], ze: &[f32]) -> Vec<u32> {
    let vocab = ee.len();
    let mut out = vec![0u32; zz.len()];
    for (o, (&zz, row)) in out.iter_mut().zip(zz.iter().zip(ze.chunks_exact(vocab))) {
        *o = argmin_one(zz, ee, row);
    }
    out
}

/// For each row `i` of the `[rows, V]` products `ze`, the first `j` of the smallest
/// `(zz[i] + ee[j]) - ze[i, j] * 2` (NaN never chosen), as a left-to-right scan with `<`
/// finds it: 16 lanes (AVX-512 or AVX2 where the CPU has them), the same distances.
fn argmin_rows(zz: &[f32], ee: &[f32], ze: &[f32]) -> Vec<u32> {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        unsafe fn v4(zz: &[f32], ee: &[f32], ze: &[f32]) -> Vec<u32> {
            argmin_rows_body(zz, ee, ze)
        }
        #[target_feature(enable = "avx2")]
        unsafe fn v3(zz: &[f32], ee: &[f32], ze: &[f32]) -> Vec<u32> {
            argmin_rows_body(zz, ee, ze)
        }
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { v4(zz, ee, ze) };
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { v3(zz, ee, ze) };
        }
    }
    argmin_rows_body(zz, ee, ze)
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

    /// The fused nearest-code search picks what the composed distance matrix's argmin picks,
    /// ties included (duplicated codebook rows, in one lane and across lanes): odd row counts
    /// (one row, a block plus one row, several blocks), codebooks narrower than the lanes and
    /// with a remainder, on one and two threads.
    #[test]
    fn nearest_matches_the_composed_argmin() -> Result<()> {
        use rand::{Rng, SeedableRng};
        let dev = candle_core::Device::Cpu;
        for (n, v, c) in [
            (37, 50, 8),
            (1, 50, 8),
            (129, 1024, 16),
            (300, 64, 32),
            (5, 7, 3),
            (257, 33, 16),
        ] {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64((n * v + c) as u64);
            let mut rand =
                |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
            let mut codes = rand(v * c);
            // Row 0 repeated in another lane (17), in the same lane (32, 16 apart) and in the
            // same 16-code chunk (6).
            for dup in [17, 32, 6] {
                if dup < v {
                    codes.copy_within(0..c, dup * c);
                }
            }
            let emb = Tensor::from_vec(codes, (v, c), &dev)?;
            let mut zs = rand(n * c);
            zs[..c].copy_from_slice(&emb.get(0)?.to_vec1::<f32>()?);
            let z = Tensor::from_vec(zs, (n, c), &dev)?;
            let q = Quantizer {
                embedding: emb.clone(),
                phis: vec![],
                patch_nums: vec![1],
                resamplers: Resamplers::new(&[1], &dev)?,
                vocab_size: v,
                cvae: c,
            };
            let zz = z.sqr()?.sum_keepdim(1)?;
            let ee = emb.sqr()?.sum(1)?.unsqueeze(0)?;
            let d = zz
                .broadcast_add(&ee)?
                .broadcast_sub(&(z.matmul(&emb.t()?)? * 2.0)?)?;
            let composed = d.argmin(1)?.to_vec1::<u32>()?;
            for threads in [1, 2] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let fused = pool.install(|| q.nearest(&z))?.to_vec1::<u32>()?;
                assert_eq!(fused, composed, "{n} x {v} x {c}, {threads} threads");
                assert_eq!(fused[0], 0, "the first of equal codes");
            }
        }
        Ok(())
    }
}
