//! LoRA on stand-alone linear layers: PEFT init, merge/unmerge, targeting, freezing, dropout,
//! gradients against finite differences.

use candle_core::{DType, Device, Tensor, Var};
use qwen25vl::lora::{apply_lora, LoraConfig, LoraLinear};
use qwen25vl::trainable::Trainable;

mod common;

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    qwen25vl::check::max_abs_diff(a, b).unwrap()
}

fn layer(out: usize, inp: usize, bias: bool, dtype: DType) -> LoraLinear {
    let w = common::randn(0.5, (out, inp), 101 + (out * 7919 + inp) as u64)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    let b = bias.then(|| {
        common::randn(0.5, out, 102 + (out * 7919 + inp) as u64)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    });
    LoraLinear::new(w, b)
}

fn randomize_b(l: &LoraLinear, seed_scale: f32) {
    let ad = l.adapter.as_ref().unwrap();
    let shape = ad.b.as_tensor().shape().clone();
    ad.b.set(
        &common::randn(
            f64::from(seed_scale),
            shape.clone(),
            103 + shape.elem_count() as u64,
        )
        .unwrap(),
    )
    .unwrap();
}

/// A LoRA config with rank `r`, scale numerator `alpha` and `dropout`, the rest default.
fn lora(r: usize, alpha: f64, dropout: f64) -> LoraConfig {
    LoraConfig {
        r,
        alpha,
        dropout,
        ..Default::default()
    }
}

/// A layer with an attached adapter (init `seed`) whose B is random with std `b_std`, so the
/// adapter path is not zero.
fn adapted(
    (out, inp, bias): (usize, usize, bool),
    dtype: DType,
    cfg: &LoraConfig,
    seed: u64,
    b_std: f32,
) -> LoraLinear {
    let mut l = layer(out, inp, bias, dtype);
    l.attach_adapter(cfg, seed).unwrap();
    randomize_b(&l, b_std);
    l
}

/// The gradients of `sum(forward(x)²)`.
fn square_sum_grads(l: &LoraLinear, x: &Tensor) -> candle_core::backprop::GradStore {
    l.forward(x)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap()
}

#[test]
fn peft_init_and_identity_at_init() {
    let mut l = layer(24, 40, true, DType::F32);
    let cfg = lora(8, 16.0, 0.0);
    let x = common::randn(1.0, (3, 5, 40), 104).unwrap();
    let before = l.forward(&x).unwrap();
    l.attach_adapter(&cfg, 7).unwrap();
    let ad = l.adapter.as_ref().unwrap();
    assert_eq!(ad.a.as_tensor().dims(), &[8, 40]);
    assert_eq!(ad.b.as_tensor().dims(), &[24, 8]);
    assert_eq!(ad.scale, 2.0);
    let a: Vec<f32> = ad.a.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    let bound = 1.0 / (40f32).sqrt();
    assert!(a.iter().all(|v| v.abs() <= bound));
    // Uniform on [-bound, bound]: the sample std is close to bound / sqrt(3).
    let std = (a.iter().map(|v| v * v).sum::<f32>() / a.len() as f32).sqrt();
    assert!((std - bound / 3f32.sqrt()).abs() < 0.1 * bound, "std {std}");
    assert_eq!(common::abs_sum(ad.b.as_tensor()), 0.0);
    assert_eq!(max_abs(&before, &l.forward(&x).unwrap()), 0.0);
    // Same seed, same init; a second adapter is refused.
    let mut l2 = layer(24, 40, true, DType::F32);
    l2.attach_adapter(&cfg, 7).unwrap();
    assert_eq!(
        max_abs(
            l.adapter.as_ref().unwrap().a.as_tensor(),
            l2.adapter.as_ref().unwrap().a.as_tensor()
        ),
        0.0
    );
    assert!(l.attach_adapter(&cfg, 7).is_err());
    // rsLoRA scaling.
    let rs = LoraConfig {
        r: 16,
        alpha: 8.0,
        use_rslora: true,
        ..Default::default()
    };
    assert_eq!(rs.scale(), 2.0);
}

#[test]
fn forward_equals_the_peft_formula() {
    let l = adapted((12, 20, true), DType::F32, &lora(4, 12.0, 0.0), 1, 0.3);
    let x = common::randn(1.0, (7, 20), 105).unwrap();
    let ad = l.adapter.as_ref().unwrap();
    let want = (x
        .matmul(&l.weight.t().unwrap())
        .unwrap()
        .broadcast_add(l.bias.as_ref().unwrap())
        .unwrap()
        + (x.matmul(&ad.a.as_tensor().t().unwrap())
            .unwrap()
            .matmul(&ad.b.as_tensor().t().unwrap())
            .unwrap()
            * 3.0)
            .unwrap())
    .unwrap();
    assert!(max_abs(&want, &l.forward(&x).unwrap()) < 1e-5);
}

#[test]
fn merge_equals_unmerged_and_unmerge_restores() {
    for dtype in [DType::F32, DType::F64] {
        let mut l = adapted((32, 48, false), dtype, &lora(8, 32.0, 0.0), 3, 0.2);
        let orig = l.weight.clone();
        let x = common::randn(1.0, (2, 6, 48), 106)
            .unwrap()
            .to_dtype(dtype)
            .unwrap();
        let unmerged = l.forward(&x).unwrap();
        l.merge().unwrap();
        assert!(l.adapter.as_ref().unwrap().merged);
        let merged = l.forward(&x).unwrap();
        let d = max_abs(&unmerged, &merged);
        assert!(d < 1e-5, "{dtype:?}: merged vs unmerged {d}");
        assert!(max_abs(&orig, &l.weight) > 1e-3, "merge changed the weight");
        l.merge().unwrap(); // idempotent
        assert!(max_abs(&merged, &l.forward(&x).unwrap()) < 1e-12);
        l.unmerge().unwrap();
        let d = max_abs(&orig, &l.weight);
        assert!(d < 1e-6, "{dtype:?}: unmerge restores the weight, diff {d}");
        assert!(max_abs(&unmerged, &l.forward(&x).unwrap()) < 1e-5);
        // take_adapter(merge = true) leaves a plain merged layer.
        let ad = l.take_adapter(true).unwrap().unwrap();
        assert!(ad.merged && l.adapter.is_none());
        assert!(max_abs(&merged, &l.forward(&x).unwrap()) < 1e-5);
    }
}

#[test]
fn targets_only_language_model_linears_by_default() {
    let names = [
        "visual.blocks.0.attn.qkv",
        "visual.blocks.0.mlp.gate_proj",
        "visual.merger.mlp.0",
        "model.layers.0.self_attn.q_proj",
        "model.layers.0.self_attn.k_proj",
        "model.layers.0.self_attn.v_proj",
        "model.layers.0.self_attn.o_proj",
        "model.layers.0.mlp.gate_proj",
        "model.layers.0.mlp.up_proj",
        "model.layers.0.mlp.down_proj",
        "lm_head",
    ];
    let mut layers: Vec<(String, LoraLinear)> = names
        .iter()
        .map(|n| (n.to_string(), layer(8, 8, false, DType::F32)))
        .collect();
    let cfg = LoraConfig::default();
    assert_eq!((cfg.r, cfg.alpha), (32, 64.0));
    let adapted = apply_lora(layers.iter_mut().map(|(n, l)| (n.as_str(), l)), &cfg, 0).unwrap();
    assert_eq!(
        adapted,
        names[3..10]
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
    );
    assert!(
        layers[0].1.adapter.is_none()
            && layers[1].1.adapter.is_none()
            && layers[10].1.adapter.is_none()
    );
    // Per-layer seeds differ.
    let a3 = layers[3].1.adapter.as_ref().unwrap().a.as_tensor().clone();
    let a4 = layers[4].1.adapter.as_ref().unwrap().a.as_tensor().clone();
    assert!(max_abs(&a3, &a4) > 0.0);
    // Vision can be included; a config matching nothing or invalid is an error.
    let vis = LoraConfig {
        include_vision: true,
        target_modules: vec!["qkv".into()],
        ..Default::default()
    };
    assert!(vis.targets("visual.blocks.0.attn.qkv"));
    let none = LoraConfig {
        target_modules: vec!["nothing".into()],
        ..Default::default()
    };
    let mut fresh: Vec<(String, LoraLinear)> = vec![(
        "model.layers.0.self_attn.q_proj".into(),
        layer(4, 4, false, DType::F32),
    )];
    assert!(apply_lora(fresh.iter_mut().map(|(n, l)| (n.as_str(), l)), &none, 0).is_err());
    assert!(LoraConfig {
        r: 0,
        ..Default::default()
    }
    .validate()
    .is_err());
    assert!(LoraConfig {
        dropout: 1.0,
        ..Default::default()
    }
    .validate()
    .is_err());
}

#[test]
fn frozen_adapter_gets_no_gradient_and_dropout_only_in_training() {
    let mut l = adapted((6, 10, true), DType::F32, &lora(2, 4.0, 0.5), 5, 0.5);
    let x = common::randn(1.0, (64, 10), 107).unwrap();
    let eval = l.forward(&x).unwrap();
    assert_eq!(
        max_abs(&eval, &l.forward(&x).unwrap()),
        0.0,
        "no dropout in eval mode"
    );
    l.set_training(true);
    assert!(
        max_abs(&eval, &l.forward(&x).unwrap()) > 1e-4,
        "dropout active in training mode"
    );
    l.set_training(false);
    let t = Trainable::collect([("x", &l)], None, None);
    assert_eq!(t.len(), 2);
    assert_eq!(t.num_params(), 2 * 10 + 6 * 2);
    let g = square_sum_grads(&l, &x);
    assert!(t.missing_grads(&g).unwrap().is_empty());
    assert!(g.get(&l.weight).is_none(), "the base weight is frozen");
    l.set_frozen(true);
    let g = square_sum_grads(&l, &x);
    assert_eq!(t.missing_grads(&g).unwrap().len(), 2);
    assert!(Trainable::collect([("x", &l)], None, None).is_empty());
}

#[test]
fn gradients_match_finite_differences_f64() {
    let dev = Device::Cpu;
    let l = adapted((5, 7, true), DType::F64, &lora(3, 6.0, 0.0), 11, 0.4);
    let x = common::randn(1.0, (4, 7), 108)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
    let loss = |l: &LoraLinear| -> Tensor {
        l.forward(&x)
            .unwrap()
            .tanh()
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let g = loss(&l).backward().unwrap();
    let ad = l.adapter.clone().unwrap();
    for var in [&ad.a, &ad.b] {
        let grad: Vec<f32> = g
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let shape = var.as_tensor().shape().clone();
        let eps = 1e-3f32;
        for i in 0..base.len() {
            let mut p = base.clone();
            p[i] += eps;
            var.set(&Tensor::from_vec(p.clone(), shape.clone(), &dev).unwrap())
                .unwrap();
            let lp = loss(&l).to_scalar::<f64>().unwrap();
            p[i] -= 2.0 * eps;
            var.set(&Tensor::from_vec(p, shape.clone(), &dev).unwrap())
                .unwrap();
            let lm = loss(&l).to_scalar::<f64>().unwrap();
            var.set(&Tensor::from_vec(base.clone(), shape.clone(), &dev).unwrap())
                .unwrap();
            let fd = (lp - lm) / (2.0 * eps as f64);
            let err = (fd - grad[i] as f64).abs();
            assert!(
                err <= 1e-4 * (1.0 + fd.abs()),
                "coord {i}: grad {} fd {fd}",
                grad[i]
            );
        }
    }
    let _ = Var::zeros(1, DType::F32, &dev);
}
