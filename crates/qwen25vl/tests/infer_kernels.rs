//! The inference kernels of `qwen25vl::kernels` against the composed candle ops, on odd
//! shapes: the linear layer with its bias, residual and LoRA adapter fused into the product
//! (gemm rows and the column-split matrix-vector path), and the vision attention's split of
//! the `qkv` rows into rotated heads, and the SwiGLU of two layers computed in place.

use anyhow::Result;
use candle_core::{Device, Tensor};
use qwen25vl::attention::{attention_merged, attention_merged_infer, AttnSpans};
use qwen25vl::kernels::{
    heads_infer, linear_infer, linear_infer_unbiased, qkv_heads, qkv_heads_biased, swiglu_infer,
};
use qwen25vl::lora::{LoraConfig, LoraLinear};

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

fn randn(shape: &[usize], seed: u64) -> Result<Tensor> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

/// Rows of 1, 3 (column blocks over the threads) and 37, 130 (gemm rows); widths that are
/// not multiples of any vector width; with and without bias, residual and adapter.
#[test]
fn linear_infer_matches_the_composed_layer() -> Result<()> {
    let (inp, out) = (45, 4100);
    for (seed, rows) in [1usize, 3, 37, 130].into_iter().enumerate() {
        let seed = seed as u64 * 10;
        let w = randn(&[out, inp], seed + 1)?;
        let b = randn(&[out], seed + 2)?;
        let x = randn(&[1, rows, inp], seed + 3)?;
        let r = randn(&[1, rows, out], seed + 4)?;
        for bias in [false, true] {
            let mut lin = LoraLinear::new(w.clone(), bias.then(|| b.clone()));
            for adapter in [false, true] {
                if adapter {
                    let cfg = LoraConfig {
                        r: 3,
                        dropout: 0.0,
                        ..Default::default()
                    };
                    lin.attach_adapter(&cfg, seed + 5)?;
                    // B is zero after the PEFT init: give it values so the adapter counts.
                    let ad = lin.adapter.as_mut().unwrap();
                    ad.b.set(&randn(&[out, 3], seed + 6)?)?;
                }
                let want = lin.forward(&x)?;
                let got = linear_infer(&lin, &x, None)?.expect("CPU f32 applies");
                assert_eq!(got.dims(), want.dims());
                let d = max_diff(&got, &want)?;
                assert!(d < 2e-5, "rows {rows} bias {bias} adapter {adapter}: {d}");
                let want = (&r + &want)?;
                let got = linear_infer(&lin, &x, Some(&r))?.expect("CPU f32 applies");
                let d = max_diff(&got, &want)?;
                assert!(
                    d < 2e-5,
                    "residual, rows {rows} bias {bias} adapter {adapter}: {d}"
                );
            }
        }
    }
    Ok(())
}

/// A residual of the wrong shape is an error, not a silent broadcast.
#[test]
fn linear_infer_rejects_a_misshapen_residual() -> Result<()> {
    let lin = LoraLinear::new(randn(&[7, 5], 1)?, None);
    let x = randn(&[3, 5], 2)?;
    assert!(linear_infer(&lin, &x, Some(&randn(&[3, 6], 3)?)).is_err());
    assert!(linear_infer(&lin, &randn(&[3, 4], 4)?, None).is_err());
    Ok(())
}

/// `qkv_heads` equals narrowing the parts, the composed rotary embedding and the head split.
#[test]
fn qkv_heads_matches_narrow_rope_and_split() -> Result<()> {
    for (seq, heads, d) in [(1usize, 1usize, 2usize), (37, 3, 10), (130, 6, 64)] {
        let hid = heads * d;
        let qkv = randn(&[seq, 3 * hid], seq as u64)?;
        let cos = randn(&[seq, 1, d], seq as u64 + 1)?;
        let sin = randn(&[seq, 1, d], seq as u64 + 2)?;
        let [q, k, v] = qkv_heads(&qkv, heads, &cos, &sin)?;
        let x = qkv.unsqueeze(0)?;
        let (c3, s3) = (cos.reshape((1, seq, d))?, sin.reshape((1, seq, d))?);
        let part = |i: usize| x.narrow(2, i * hid, hid);
        let wq = qwen25vl::fused::rope_heads_composed(&part(0)?, heads, &c3, &s3)?;
        let wk = qwen25vl::fused::rope_heads_composed(&part(1)?, heads, &c3, &s3)?;
        let wv = part(2)?
            .reshape((1, seq, heads, d))?
            .transpose(1, 2)?
            .contiguous()?;
        for (got, want, what) in [(&q, &wq, "q"), (&k, &wk, "k"), (&v, &wv, "v")] {
            assert_eq!(got.dims(), &[1, heads, seq, d]);
            let diff = max_diff(got, want)?;
            assert!(diff < 1e-6, "{what} ({seq}, {heads}, {d}): {diff}");
        }
    }
    assert!(qkv_heads(
        &randn(&[4, 10], 1)?,
        3,
        &randn(&[4, 1, 2], 2)?,
        &randn(&[4, 1, 2], 3)?
    )
    .is_err());
    Ok(())
}

/// `swiglu_infer` equals the two composed layers and `silu(g) * u` (odd widths, more than
/// one chunk of the element-wise pass), with and without biases.
#[test]
fn swiglu_infer_matches_the_composed_layers() -> Result<()> {
    let (inp, out) = (19, 1031);
    for (rows, bias) in [(1usize, false), (5, true), (23, false), (41, true)] {
        let s = rows as u64;
        let gate = LoraLinear::new(
            randn(&[out, inp], s)?,
            bias.then(|| randn(&[out], s + 1).unwrap()),
        );
        let up = LoraLinear::new(
            randn(&[out, inp], s + 2)?,
            bias.then(|| randn(&[out], s + 3).unwrap()),
        );
        let x = (randn(&[1, rows, inp], s + 4)? * 3.0)?;
        let want = (gate.forward(&x)?.silu()? * up.forward(&x)?)?;
        let got = swiglu_infer(&gate, &up, &x)?.expect("CPU f32 applies");
        assert_eq!(got.dims(), want.dims());
        let d = max_diff(&got, &want)?;
        assert!(d < 5e-5, "rows {rows} bias {bias}: {d}");
    }
    Ok(())
}

/// `linear_infer_unbiased` is the layer's output less its bias (gemm rows and the column-split
/// path, with an adapter).
#[test]
fn linear_infer_unbiased_leaves_the_bias_out() -> Result<()> {
    let (inp, out) = (33, 2600);
    for rows in [2usize, 9, 70] {
        let s = rows as u64;
        let b = randn(&[out], s + 1)?;
        let mut lin = LoraLinear::new(randn(&[out, inp], s)?, Some(b.clone()));
        let cfg = LoraConfig {
            r: 2,
            dropout: 0.0,
            ..Default::default()
        };
        lin.attach_adapter(&cfg, s + 2)?;
        lin.adapter
            .as_mut()
            .unwrap()
            .b
            .set(&randn(&[out, 2], s + 3)?)?;
        let x = randn(&[rows, inp], s + 4)?;
        let want = lin.forward(&x)?.broadcast_sub(&b)?;
        let got = linear_infer_unbiased(&lin, &x)?.expect("CPU f32 applies");
        let d = max_diff(&got, &want)?;
        assert!(d < 2e-5, "rows {rows}: {d}");
    }
    Ok(())
}

/// `qkv_heads_biased` equals `qkv_heads` on the rows with the bias added, bit for bit; a bias
/// of the wrong length is an error.
#[test]
fn qkv_heads_biased_adds_the_bias_first() -> Result<()> {
    for (seq, heads, d) in [(1usize, 1usize, 2usize), (37, 3, 10), (130, 6, 64)] {
        let hid = heads * d;
        let qkv = randn(&[seq, 3 * hid], seq as u64 + 7)?;
        let bias = randn(&[3 * hid], seq as u64 + 8)?;
        let cos = randn(&[seq, 1, d], seq as u64 + 9)?;
        let sin = randn(&[seq, 1, d], seq as u64 + 10)?;
        let got = qkv_heads_biased(&qkv, Some(&bias), heads, &cos, &sin)?;
        let want = qkv_heads(&qkv.broadcast_add(&bias)?, heads, &cos, &sin)?;
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.dims(), w.dims());
            assert_eq!(max_diff(g, w)?, 0.0, "({seq}, {heads}, {d})");
        }
    }
    let bad = randn(&[5], 1)?;
    assert!(qkv_heads_biased(
        &randn(&[4, 12], 1)?,
        Some(&bad),
        2,
        &randn(&[4, 1, 2], 2)?,
        &randn(&[4, 1, 2], 3)?
    )
    .is_err());
    Ok(())
}

/// Only the gate has a bias (the up's counts as zeros), over several row blocks.
#[test]
fn swiglu_infer_with_one_bias() -> Result<()> {
    let (inp, out, rows) = (11, 700, 53);
    let gate = LoraLinear::new(randn(&[out, inp], 1)?, Some(randn(&[out], 2)?));
    let up = LoraLinear::new(randn(&[out, inp], 3)?, None);
    let x = (randn(&[rows, inp], 4)? * 2.0)?;
    let want = (gate.forward(&x)?.silu()? * up.forward(&x)?)?;
    let got = swiglu_infer(&gate, &up, &x)?.expect("CPU f32 applies");
    let d = max_diff(&got, &want)?;
    assert!(d < 5e-5, "{d}");
    Ok(())
}

/// The inference attention with merged heads equals the training op's merged output, bit for
/// bit: causal with GQA over several tiles, after a cached past read in place from a larger
/// buffer, windows, and rows (a whole tile among them) that see no key.
#[test]
fn attention_merged_infer_matches_the_training_op() -> Result<()> {
    let r4 = |s: &[usize], seed| randn(s, seed);
    let check = |q: Tensor, k: Tensor, v: Tensor, spans: AttnSpans, what: &str| -> Result<()> {
        let want = attention_merged(&q, &k, &v, &spans, 0.35)?;
        let got = attention_merged_infer(&q, &k, &v, &spans, 0.35)?;
        assert_eq!(got.dims(), want.dims(), "{what}");
        assert_eq!(max_diff(&got, &want)?, 0.0, "{what}");
        Ok(())
    };
    check(
        r4(&[2, 8, 131, 12], 1)?,
        r4(&[2, 2, 131, 12], 2)?,
        r4(&[2, 2, 131, 12], 3)?,
        AttnSpans::causal(2, 131, 0),
        "causal",
    )?;
    let (past, l, cap) = (70, 3, 96);
    let kc = r4(&[1, 2, cap, 8], 4)?.narrow(2, 0, past + l)?;
    let vc = r4(&[1, 2, cap, 8], 5)?.narrow(2, 0, past + l)?;
    check(
        r4(&[1, 4, l, 8], 6)?,
        kc,
        vc,
        AttnSpans::causal(1, l, past),
        "cached past",
    )?;
    check(
        r4(&[1, 3, 148, 8], 7)?,
        r4(&[1, 3, 148, 8], 8)?,
        r4(&[1, 3, 148, 8], 9)?,
        AttnSpans::windows(&[64, 64, 20]),
        "windows",
    )?;
    // Rows 0..70 see nothing (the first tile entirely), the rest a causal range.
    let spans: Vec<[u32; 4]> = (0..90u32)
        .map(|t| {
            if t < 70 {
                [0, 0, 0, 0]
            } else {
                [0, 0, 60, t + 1]
            }
        })
        .collect();
    check(
        r4(&[1, 2, 90, 6], 10)?,
        r4(&[1, 1, 90, 6], 11)?,
        r4(&[1, 1, 90, 6], 12)?,
        AttnSpans::new(1, 90, 90, spans)?,
        "empty rows",
    )?;
    Ok(())
}

/// `heads_infer` equals the training op's rotation (or split) of the biased rows, bit for bit,
/// for two items of odd length; mismatched tables or bias are errors.
#[test]
fn heads_infer_matches_the_fused_rope_and_split() -> Result<()> {
    for (b, l, heads, d) in [
        (1usize, 1usize, 1usize, 2usize),
        (2, 37, 3, 10),
        (2, 70, 8, 64),
    ] {
        let s = l as u64;
        let x = randn(&[b, l, heads * d], s)?;
        let bias = randn(&[heads * d], s + 1)?;
        let cos = randn(&[b, l, d], s + 2)?;
        let sin = randn(&[b, l, d], s + 3)?;
        let xb = x.broadcast_add(&bias)?;
        let got = heads_infer(&x, Some(&bias), heads, Some((&cos, &sin)))?;
        let want = qwen25vl::fused::rope_heads(&xb, heads, &cos, &sin)?;
        assert_eq!(got.dims(), &[b, heads, l, d]);
        assert_eq!(max_diff(&got, &want)?, 0.0, "rope ({b}, {l}, {heads}, {d})");
        let got = heads_infer(&x, None, heads, None)?;
        let want = qwen25vl::fused::split_heads(&x, heads)?;
        assert_eq!(
            max_diff(&got, &want)?,
            0.0,
            "split ({b}, {l}, {heads}, {d})"
        );
    }
    let x = randn(&[1, 4, 12], 1)?;
    let t = randn(&[1, 4, 5], 2)?;
    assert!(heads_infer(&x, None, 2, Some((&t, &t))).is_err());
    assert!(heads_infer(&x, Some(&randn(&[5], 3)?), 2, None).is_err());
    Ok(())
}
