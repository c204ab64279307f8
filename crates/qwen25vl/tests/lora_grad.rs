//! Training readiness on the tiny fixture model (`fixtures/qwen25vl_tiny`): with the
//! FantasyVLN-shaped vocabulary extension and LoRA on every language-model linear layer, the
//! differentiable forward gives every LoRA factor and every new token row a non-zero gradient,
//! and the gradients match central finite differences.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor, Var};
use qwen25vl::lora::{apply_lora, LoraConfig};
use qwen25vl::tokenizer::QwenTokenizer;
use qwen25vl::trainable::Trainable;
use qwen25vl::vocab::{extend_tokenizer, ExtendedVocab};
use qwen25vl::{ForwardInput, ForwardMode, Qwen25VL};

mod common;

fn fixture() -> PathBuf {
    common::upstream_tiny()
}

struct Setup {
    model: Qwen25VL,
    vocab: ExtendedVocab,
    new_ids: std::ops::Range<u32>,
}

fn setup(dtype: DType) -> Setup {
    let mut tok = QwenTokenizer::tiny().unwrap();
    let ext = extend_tokenizer(&mut tok, &common::added_tokens()).unwrap();
    let mut model = Qwen25VL::load(&fixture(), dtype, &Device::Cpu).unwrap();
    let vocab = ExtendedVocab::extend(&mut model, &ext).unwrap();
    let cfg = LoraConfig {
        r: 4,
        alpha: 8.0,
        dropout: 0.0,
        ..Default::default()
    };
    let adapted = apply_lora(model.linears_mut(), &cfg, 42).unwrap();
    assert_eq!(adapted.len(), 2 * 7, "all 7 linears of both decoder layers");
    Setup {
        model,
        vocab,
        new_ids: ext.first_new_id as u32..ext.tokenizer_len as u32,
    }
}

fn trainable(s: &mut Setup) -> Trainable {
    Trainable::from_model(&mut s.model, Some(&s.vocab))
}

/// Mean next-token cross-entropy of one sequence (differentiable forward).
fn seq_loss(
    model: &Qwen25VL,
    ids: &[u32],
    image_embeds: Option<&Tensor>,
    grids: &[[usize; 3]],
) -> Tensor {
    let dev = model.device().clone();
    let input_ids = Tensor::new(ids, &dev).unwrap().unsqueeze(0).unwrap();
    let (pos, _) = model.position_ids(ids, grids).unwrap();
    let inp = ForwardInput {
        input_ids: &input_ids,
        image_embeds,
        position_ids: &pos,
        attention_mask: None,
    };
    let logits = model
        .forward(&inp, ForwardMode::Differentiable)
        .unwrap()
        .squeeze(0)
        .unwrap();
    let l = ids.len();
    let pred = logits.narrow(0, 0, l - 1).unwrap();
    let target = Tensor::new(&ids[1..], &dev).unwrap();
    candle_nn::loss::cross_entropy(&pred, &target).unwrap()
}

fn fixture_inputs(model: &Qwen25VL) -> (Vec<u32>, Tensor, Vec<[usize; 3]>) {
    let exp = candle_core::safetensors::load(fixture().join("expected.safetensors"), &Device::Cpu)
        .unwrap();
    let ids: Vec<u32> = exp["input_ids"]
        .flatten_all()
        .unwrap()
        .to_dtype(DType::U32)
        .unwrap()
        .to_vec1()
        .unwrap();
    let g: Vec<Vec<i64>> = exp["image_grid_thw"].to_vec2().unwrap();
    let grids: Vec<[usize; 3]> = g
        .iter()
        .map(|r| [r[0] as usize, r[1] as usize, r[2] as usize])
        .collect();
    let pv = exp["pixel_values"].to_dtype(model.dtype()).unwrap();
    let emb = model
        .encode_images(&pv, &grids, ForwardMode::Inference)
        .unwrap()
        .detach();
    (ids, emb, grids)
}

fn row_norms(g: &Tensor) -> Vec<f32> {
    g.to_dtype(DType::F32)
        .unwrap()
        .abs()
        .unwrap()
        .sum(1)
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn every_lora_factor_and_new_token_row_gets_a_gradient() {
    let mut s = setup(DType::F32);
    let t = trainable(&mut s);
    assert_eq!(t.len(), 2 * 7 * 2 + 2);
    let (fx_ids, emb, grids) = fixture_inputs(&s.model);
    let im_start = 585u32;
    let im_end = 586u32;
    // Loss over the fixture's image prompt followed by an answer, plus every new token in
    // text-only chunks (so each new embedding row is used once).
    let total = |m: &Qwen25VL| -> Tensor {
        let mut ids = fx_ids.clone();
        // <no_textual_think><no_visual_think><answer><|forward|><|left|></answer><|im_end|>
        ids.extend([
            common::added_id(13),
            common::added_id(14),
            common::added_id(9),
            common::added_id(1),
            common::added_id(2),
            common::added_id(10),
            im_end,
        ]);
        let mut loss = seq_loss(m, &ids, Some(&emb), &grids);
        let all: Vec<u32> = s.new_ids.clone().collect();
        for chunk in all.chunks(600) {
            let mut ids = vec![im_start];
            ids.extend_from_slice(chunk);
            ids.push(im_end);
            loss = (loss + seq_loss(m, &ids, None, &[])).unwrap();
        }
        loss
    };
    let grads = total(&s.model).backward().unwrap();
    // PEFT init: B = 0, so B gets a gradient and A none yet (dL/dA = s B^T ...).
    for p in &t.params {
        let g = grads
            .get(p.var.as_tensor())
            .unwrap_or_else(|| panic!("{} has no gradient", p.name));
        let m = common::abs_max(g);
        if p.name.ends_with("lora_A.weight") {
            assert_eq!(m, 0.0, "{}: with B = 0 the gradient of A is 0", p.name);
        } else {
            assert!(m > 0.0, "{}: zero gradient", p.name);
        }
    }
    // Frozen weights get nothing.
    assert!(grads
        .get(&s.model.model.layers[0].self_attn.q_proj.weight)
        .is_none());
    // One SGD step, then every parameter has a non-zero gradient.
    for p in &t.params {
        let g = grads.get(p.var.as_tensor()).unwrap();
        p.var
            .set(&(p.var.as_tensor() - (g * 0.5).unwrap()).unwrap())
            .unwrap();
    }
    s.vocab.install(&mut s.model).unwrap();
    let grads = total(&s.model).backward().unwrap();
    let missing = t.missing_grads(&grads).unwrap();
    assert!(
        missing.is_empty(),
        "parameters without gradient: {missing:?}"
    );
    let n_new = s.new_ids.len();
    for (name, rows) in [
        ("embed_tokens", &s.vocab.embed_tokens),
        ("lm_head", s.vocab.lm_head.as_ref().unwrap()),
    ] {
        let g = grads.get(rows.extra.as_ref().unwrap().as_tensor()).unwrap();
        let norms = row_norms(g);
        assert_eq!(norms.len(), n_new);
        let zero: Vec<usize> = norms
            .iter()
            .enumerate()
            .filter(|(_, &v)| v == 0.0)
            .map(|(i, _)| i)
            .collect();
        assert!(
            zero.is_empty(),
            "{name}: new rows without gradient: {:?}",
            &zero[..zero.len().min(10)]
        );
    }
    assert!(t.grad_norm(&grads).unwrap() > 0.0);
}

/// Central finite differences of the loss w.r.t. one coordinate of `var`.
fn finite_difference(
    s: &mut Setup,
    var: &Var,
    idx: usize,
    eps: f32,
    loss: &dyn Fn(&Qwen25VL) -> f64,
) -> f64 {
    let base = var.as_tensor().clone().copy().unwrap();
    let shape = base.shape().clone();
    let mut v: Vec<f32> = base.flatten_all().unwrap().to_vec1().unwrap();
    let orig = v[idx];
    let mut eval = |x: f32, v: &mut Vec<f32>| -> f64 {
        v[idx] = x;
        var.set(&Tensor::from_vec(v.clone(), shape.clone(), &Device::Cpu).unwrap())
            .unwrap();
        s.vocab.install(&mut s.model).unwrap();
        loss(&s.model)
    };
    let lp = eval(orig + eps, &mut v);
    let lm = eval(orig - eps, &mut v);
    let h = ((orig + eps) as f64) - ((orig - eps) as f64);
    var.set(&base).unwrap();
    s.vocab.install(&mut s.model).unwrap();
    (lp - lm) / h
}

#[test]
fn gradients_match_finite_differences() {
    // f64 activations end to end (normalisation and softmax stay f64 for f64 inputs), so the
    // central differences are limited by their O(eps^2) truncation only; eps is 1% of the
    // parameter's RMS (the new token rows start as the mean row, whose entries are ~1e-3).
    let mut s = setup(DType::F64);
    let t = trainable(&mut s);
    // Move B away from 0 so the A factors have gradients.
    for p in t
        .params
        .iter()
        .filter(|p| p.name.ends_with("lora_B.weight"))
    {
        let shape = p.var.as_tensor().shape().clone();
        let seed = p.name.bytes().fold(401u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x100_0000_01B3)
        });
        p.var
            .set(&common::randn(0.05, shape, seed).unwrap())
            .unwrap();
    }
    let (mut ids, emb, grids) = fixture_inputs(&s.model);
    // <textual_think><visual_think><var><|5|><|4096|></var><answer><|forward|><|stop|></answer>
    ids.extend([
        common::added_id(11),
        common::added_id(12),
        common::added_id(7),
        common::added_id(15 + 5),
        common::added_id(15 + 4096),
        common::added_id(8),
        common::added_id(9),
        common::added_id(1),
        common::added_id(0),
        common::added_id(10),
    ]);
    let loss_fn = |m: &Qwen25VL| -> f64 {
        seq_loss(m, &ids, Some(&emb), &grids)
            .to_scalar::<f64>()
            .unwrap()
    };
    let loss = seq_loss(&s.model, &ids, Some(&emb), &grids);
    let grads = loss.backward().unwrap();
    let pick = [
        "model.layers.0.self_attn.q_proj.lora_A.weight",
        "model.layers.0.self_attn.q_proj.lora_B.weight",
        "model.layers.0.mlp.down_proj.lora_A.weight",
        "model.layers.1.self_attn.v_proj.lora_B.weight",
        "model.layers.1.mlp.gate_proj.lora_A.weight",
        "model.layers.1.self_attn.o_proj.lora_B.weight",
        "model.embed_tokens.new_rows",
        "lm_head.new_rows",
    ];
    let mut checked = 0;
    let mut worst = 0f64;
    for name in pick {
        let p = t
            .params
            .iter()
            .find(|p| p.name == name)
            .unwrap_or_else(|| panic!("no parameter {name}"));
        let rms = p
            .var
            .as_tensor()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .sqrt()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let eps = 1e-2 * rms;
        let g: Vec<f32> = grads
            .get(p.var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1()
            .unwrap();
        // The coordinate with the largest gradient, and two fixed others with a non-negligible one.
        let mut order: Vec<usize> = (0..g.len()).collect();
        order.sort_by(|&a, &b| g[b].abs().partial_cmp(&g[a].abs()).unwrap());
        let max = g[order[0]].abs();
        assert!(max > 0.0, "{name}: zero gradient");
        let mut coords = vec![order[0]];
        coords.extend(
            order
                .iter()
                .copied()
                .filter(|&i| g[i].abs() > 0.05 * max)
                .skip(1)
                .step_by(7)
                .take(2),
        );
        for idx in coords {
            let fd = finite_difference(&mut s, &p.var, idx, eps, &loss_fn);
            let err = (fd - g[idx] as f64).abs();
            let rel = err / (g[idx] as f64).abs();
            worst = worst.max(rel);
            eprintln!(
                "{name}[{idx}]: grad {:.6e} fd {fd:.6e} rel err {rel:.2e}",
                g[idx]
            );
            assert!(
                err <= 1e-3 * (g[idx] as f64).abs() + 1e-7,
                "{name}[{idx}]: grad {} vs finite difference {fd}",
                g[idx]
            );
            checked += 1;
        }
    }
    eprintln!("checked {checked} coordinates, worst relative error {worst:.2e}");
    assert!(checked >= 16);
}
