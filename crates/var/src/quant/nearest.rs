//! The nearest-code search of [`super::Quantizer::nearest`] on the CPU: a custom op that takes
//! the products by gemm a block of rows at a time and the arg-min over the codebook in 16
//! lanes (AVX-512 or AVX2 where the CPU has them), giving the composed ops' indices.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape};
use rayon::prelude::*;

/// Row-wise `argmin_j (zz[i] + ee[j]) - 2 z[i]·e[j]` of `z` `[N, C]` against the codebook
/// `e` `[V, C]` (the first index on ties, as `argmin`), computed as the composed ops do: the
/// products by the same gemm call as candle's `z.matmul(&e.t())` (a block of rows at a time,
/// so the `rows x V` products stay in cache), then the distances in the same order.
pub(super) struct NearestOp {
    pub(super) zz: Vec<f32>,
    pub(super) ee: Vec<f32>,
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
            // ze[i, j] = z[r0 + i]·e[j]: rows `r0..r1` of `z` times `eᵀ`, `rows x V`.
            let ze = vecmath::mul_a_bt(&z[r0 * c..r1 * c], emb, (rows, vocab, c), 1.0, false);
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
    use crate::quant::Quantizer;
    use crate::resample::Resamplers;
    use candle_core::Tensor;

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
