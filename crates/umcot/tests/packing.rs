//! Packed batches (every sequence back to back in one row, block-diagonal attention) give the
//! logits and the gradients of right-padded ones, and the fused attention of training gives
//! what the composed one gives.

use anyhow::Result;
use candle_core::Device;
use image::RgbImage;
use umcot::navmodel::{build_batch_as, BatchLayout, ModelSpec, NavModel, SeqInput};

fn frame(seed: u8) -> RgbImage {
    RgbImage::from_fn(56, 56, |x, y| {
        image::Rgb([
            (x as u8).wrapping_mul(seed),
            (y as u8).wrapping_add(seed),
            seed.wrapping_mul(7),
        ])
    })
}

/// Gradients by trainable parameter name.
type NamedGrads = Vec<(String, Vec<f32>)>;

/// Logits at every answer row, their sum of squares' gradients per trainable parameter.
fn run(nav: &mut NavModel, layout: BatchLayout) -> Result<(Vec<f32>, NamedGrads)> {
    let prompts = [
        (
            "go to the bed <image> now",
            vec![frame(3)],
            "<answer>left</answer>",
        ),
        (
            "first <image> then <image>, find the plant and stop",
            vec![frame(5), frame(9)],
            "<answer>forward forward stop</answer>",
        ),
        ("stop", vec![], "<answer>stop</answer>"),
    ];
    let mut owned = Vec::new();
    for (p, imgs, a) in &prompts {
        let refs: Vec<&RgbImage> = imgs.iter().collect();
        let (embeds, grids) = if refs.is_empty() {
            (None, vec![])
        } else {
            let (e, g) = nav.embed_frames(&refs)?;
            (Some(e), g)
        };
        let enc = nav.encode(p, &grids, Some(a))?;
        let rows: Vec<usize> = (0..enc.input_ids.len() - 1)
            .filter(|&t| enc.answer_mask[t + 1])
            .collect();
        owned.push((enc.input_ids, grids, embeds, rows));
    }
    let seqs: Vec<SeqInput> = owned
        .iter()
        .map(|(ids, grids, e, rows)| SeqInput {
            ids,
            grids,
            image_embeds: e.as_ref(),
            pixels: None,
            rows,
        })
        .collect();
    let batch = build_batch_as(nav, &seqs, layout)?;
    // The layouts differ for real: one row of the total length, or one padded row each.
    let rows = batch.input_ids.dim(0)?;
    assert_eq!(rows, if layout == BatchLayout::Packed { 1 } else { 3 });
    let logits = nav.gathered_logits(&batch, true)?;
    let loss = logits.sqr()?.sum_all()?;
    let grads = loss.backward()?;
    let mut g = Vec::new();
    for (name, var) in nav.trainable() {
        let t = grads
            .get(var.as_tensor())
            .cloned()
            .unwrap_or(var.as_tensor().zeros_like()?);
        g.push((name, t.flatten_all()?.to_vec1::<f32>()?));
    }
    Ok((logits.flatten_all()?.to_vec1()?, g))
}

fn rel_diff(a: &[f32], b: &[f32]) -> f32 {
    let scale = a.iter().fold(1e-6f32, |m, x| m.max(x.abs()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
        / scale
}

#[test]
fn packed_batches_give_the_padded_logits_and_gradients() -> Result<()> {
    let dev = Device::Cpu;
    let spec = ModelSpec {
        image_side: 56,
        ..ModelSpec::tiny(1)
    };
    let mut nav = NavModel::new(&spec, &dev)?;
    let (lp, gp) = run(&mut nav, BatchLayout::Padded)?;
    let (lk, gk) = run(&mut nav, BatchLayout::Packed)?;
    assert_eq!(lp.len(), lk.len());
    let d = rel_diff(&lp, &lk);
    assert!(d < 1e-5, "logits differ by {d} (relative)");
    let mut nonzero = 0;
    for ((name, a), (_, b)) in gp.iter().zip(&gk) {
        let d = rel_diff(a, b);
        assert!(d < 1e-5, "{name}: gradients differ by {d} (relative)");
        nonzero += usize::from(a.iter().any(|&x| x != 0.0));
    }
    assert!(nonzero > 10, "only {nonzero} parameters got a gradient");
    Ok(())
}
