//! The fused attention against the composed path (values and gradients) and finite
//! differences.

use super::*;
use crate::test_util::uniform;
use candle_core::Var;
use rand::{Rng, SeedableRng};

/// Values and gradients of `sum(w * attention(q, k, v))` on both paths.
fn both(
    shape_q: (usize, usize, usize, usize),
    shape_k: (usize, usize, usize, usize),
    spans: &AttnSpans,
) -> Result<Vec<(Tensor, Tensor)>> {
    let q = Var::from_tensor(&uniform(1.0, shape_q, 1))?;
    let k = Var::from_tensor(&uniform(1.0, shape_k, 2))?;
    let v = Var::from_tensor(&uniform(1.0, shape_k, 3))?;
    let w = uniform(1.0, shape_q, 4);
    let scale = 1.0 / (shape_q.3 as f64).sqrt();
    let mut out = Vec::new();
    for fused in [true, false] {
        let f = if fused { attention } else { attention_composed };
        let y = f(q.as_tensor(), k.as_tensor(), v.as_tensor(), spans, scale)?;
        let g = (&y * &w)?.sum_all()?.backward()?;
        out.push((y, g.get(q.as_tensor()).unwrap().clone()));
        out.push((
            g.get(k.as_tensor()).unwrap().clone(),
            g.get(v.as_tensor()).unwrap().clone(),
        ));
    }
    Ok(out)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    crate::check::max_abs_diff(a, b).unwrap() as f32
}

fn check(spans: AttnSpans, q: (usize, usize, usize, usize), k: (usize, usize, usize, usize)) {
    let r = both(q, k, &spans).unwrap();
    let (fused_y, fused_dq) = &r[0];
    let (fused_dk, fused_dv) = &r[1];
    let (ref_y, ref_dq) = &r[2];
    let (ref_dk, ref_dv) = &r[3];
    for (name, a, b) in [
        ("y", fused_y, ref_y),
        ("dq", fused_dq, ref_dq),
        ("dk", fused_dk, ref_dk),
        ("dv", fused_dv, ref_dv),
    ] {
        let e = max_diff(a, b);
        assert!(e < 2e-5, "{name}: fused vs composed differ by {e}");
    }
}

/// Causal attention with GQA, odd lengths and a head width that is no multiple of 8.
#[test]
fn fused_causal_matches_composed_values_and_gradients() {
    check(AttnSpans::causal(2, 7, 0), (2, 4, 7, 12), (2, 2, 7, 12));
    check(AttnSpans::causal(1, 33, 0), (1, 2, 33, 16), (1, 1, 33, 16));
    // Queries after a cached past.
    check(AttnSpans::causal(2, 3, 5), (2, 2, 3, 8), (2, 2, 8, 8));
    // Several query tiles, the last one partial.
    check(
        AttnSpans::causal(1, 150, 0),
        (1, 2, 150, 16),
        (1, 1, 150, 16),
    );
    // Four query heads stacked per kv head, two items, two kv heads, three tiles.
    check(AttnSpans::causal(2, 130, 0), (2, 8, 130, 8), (2, 2, 130, 8));
}

/// Keys and values read in place from a larger buffer (a KV cache narrowed to its filled
/// positions, two items, GQA): the same output as from contiguous copies, which the
/// composed path gets.
#[test]
fn fused_reads_narrowed_cache_blocks_in_place() -> Result<()> {
    let (b, h, hkv, l, past, cap, d) = (2, 4, 2, 3, 6, 16, 8);
    let q = uniform(1.0, (b, h, l, d), 5);
    let kc = uniform(1.0, (b, hkv, cap, d), 6).narrow(2, 0, past + l)?;
    let vc = uniform(1.0, (b, hkv, cap, d), 7).narrow(2, 0, past + l)?;
    assert!(!kc.is_contiguous());
    let spans = AttnSpans::causal(b, l, past);
    let fused = attention(&q, &kc, &vc, &spans, 0.3)?;
    let composed = attention_composed(&q, &kc.contiguous()?, &vc.contiguous()?, &spans, 0.3)?;
    let e = max_diff(&fused, &composed);
    assert!(e < 2e-6, "narrowed cache: fused vs composed differ by {e}");
    Ok(())
}

/// Packed sequences (block-diagonal causal), windows, and two-range spans.
#[test]
fn fused_packed_windows_and_two_ranges_match_composed() {
    check(
        AttnSpans::packed(&[5, 1, 9]),
        (1, 4, 15, 16),
        (1, 2, 15, 16),
    );
    // Sequences that cross tile boundaries.
    check(
        AttnSpans::packed(&[70, 3, 90]),
        (1, 2, 163, 8),
        (1, 1, 163, 8),
    );
    check(AttnSpans::windows(&[4, 4, 3]), (1, 2, 11, 8), (1, 2, 11, 8));
    // Windows across tiles with three query heads per kv head.
    check(
        AttnSpans::windows(&[64, 64, 20]),
        (1, 3, 148, 8),
        (1, 1, 148, 8),
    );
    // A shared prefix of 4 keys plus each branch's own causal range.
    let spans: Vec<[u32; 4]> = (0..10u32)
        .map(|t| {
            if t < 4 {
                [0, 0, 0, t + 1]
            } else if t < 7 {
                [0, 4, 4, t + 1]
            } else {
                [0, 4, 7, t + 1]
            }
        })
        .collect();
    let s = AttnSpans::new(1, 10, 10, spans).unwrap();
    check(s, (1, 2, 10, 8), (1, 1, 10, 8));
}

/// Central finite differences of `sum(w * attention)` agree with the fused backward.
#[test]
fn fused_backward_matches_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let spans = AttnSpans::packed(&[3, 4]);
    let to64 = |t: Tensor| t.to_dtype(DType::F64);
    let q = uniform(1.0, (1, 2, 7, 4), 11);
    let k = uniform(1.0, (1, 1, 7, 4), 12);
    let v = uniform(1.0, (1, 1, 7, 4), 13);
    let w = uniform(1.0, (1, 2, 7, 4), 14);
    let qv = Var::from_tensor(&q)?;
    let y = attention(qv.as_tensor(), &k, &v, &spans, 0.5)?;
    let g = (&y * &w)?.sum_all()?.backward()?;
    let dq = g
        .get(qv.as_tensor())
        .unwrap()
        .flatten_all()?
        .to_vec1::<f32>()?;
    // The f64 composed path as the function whose slope we take.
    let (k64, v64, w64) = (to64(k)?, to64(v)?, to64(w)?);
    let f = |qq: &Tensor| -> Result<f64> {
        let y = attention_composed(qq, &k64, &v64, &spans, 0.5)?;
        (y * &w64)?.sum_all()?.to_scalar::<f64>()
    };
    let base = to64(q)?.flatten_all()?.to_vec1::<f64>()?;
    let eps = 1e-5;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for _ in 0..12 {
        let i = rng.random_range(0..base.len());
        let mut p = base.clone();
        p[i] += eps;
        let mut m = base.clone();
        m[i] -= eps;
        let fp = f(&Tensor::from_vec(p, (1, 2, 7, 4), &dev)?)?;
        let fm = f(&Tensor::from_vec(m, (1, 2, 7, 4), &dev)?)?;
        let num = (fp - fm) / (2.0 * eps);
        assert!(
            (num - dq[i] as f64).abs() < 1e-3 * (1.0 + num.abs()),
            "dq[{i}]: finite difference {num}, backward {}",
            dq[i]
        );
    }
    Ok(())
}

#[test]
fn bad_spans_are_errors() {
    assert!(AttnSpans::new(1, 2, 3, vec![[0, 0, 0, 4], [0, 0, 0, 1]]).is_err());
    assert!(AttnSpans::new(1, 2, 3, vec![[0, 0, 0, 1]]).is_err());
    assert!(AttnSpans::new(1, 1, 3, vec![[2, 1, 0, 1]]).is_err());
}
