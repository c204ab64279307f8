//! The inference kernels of `qwen25vl::kernels` against the composed candle ops, on odd
//! shapes: the linear layer with its bias, residual and LoRA adapter fused into the product
//! (gemm rows and the column-split matrix-vector path), and the vision attention's split of
//! the `qkv` rows into rotated heads, and the SwiGLU of two layers computed in place.

use anyhow::Result;
use candle_core::{Device, Tensor};
use qwen25vl::kernels::{linear_infer, qkv_heads, swiglu_infer};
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
