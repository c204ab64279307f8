//! Half precision (bf16, f16) tracks the f32 reference logits and their top tokens.

use candle_core::{DType, Device, Tensor};
use qwen25vl::{ForwardMode, Qwen25VL};

use crate::common;
use crate::support::{fixture, logits_of, max_diff};

/// The `k` largest entries of `row`, largest first.
fn top_k(row: &[f32], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..row.len()).collect();
    idx.sort_by(|&a, &b| row[b].total_cmp(&row[a]));
    idx.truncate(k);
    idx
}

/// Half precision tracks the f32 reference: every logit within 5% of the largest reference
/// logit, and at every position the reference's top token is among the top 2 of the half
/// model's and their top-5 sets share at least 3 tokens (so a shift that keeps the absolute
/// error small but reorders the likely tokens fails).
#[test]
fn half_precision_dtypes_track_f32() {
    let fx = fixture();
    let dir = common::upstream_tiny();
    let vocab = *fx.logits.dims().last().unwrap();
    let rows = |t: &Tensor| -> Vec<Vec<f32>> {
        t.to_dtype(DType::F32)
            .unwrap()
            .reshape(((), vocab))
            .unwrap()
            .to_vec2()
            .unwrap()
    };
    let want = rows(&fx.logits);
    for dt in [DType::BF16, DType::F16] {
        let m = Qwen25VL::load(&dir, dt, &Device::Cpu).unwrap();
        let l = logits_of(&m, &fx, ForwardMode::Inference);
        assert_eq!(l.dtype(), dt);
        let d = max_diff(&l, &fx.logits);
        let scale = common::abs_max(&fx.logits);
        eprintln!("{dt:?}: max diff {d} vs scale {scale}");
        assert!(d <= 0.05 * scale, "{dt:?}: max diff {d} vs scale {scale}");
        let got = rows(&l);
        let (mut top1, mut min_overlap) = (0usize, 5usize);
        for (t, (g, w)) in got.iter().zip(&want).enumerate() {
            let (tg, tw) = (top_k(g, 5), top_k(w, 5));
            let overlap = tg.iter().filter(|i| tw.contains(i)).count();
            min_overlap = min_overlap.min(overlap);
            top1 += usize::from(tg[0] == tw[0]);
            assert!(
                tg[..2].contains(&tw[0]) && overlap >= 3,
                "{dt:?} position {t}: top-5 {tg:?} vs f32 {tw:?}"
            );
        }
        eprintln!(
            "{dt:?}: top-1 agrees at {top1} of {} positions, top-5 overlap >= {min_overlap}",
            want.len()
        );
    }
}
