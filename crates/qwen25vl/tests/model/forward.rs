//! The differentiable forward matches inference and carries gradients, and a randomly
//! initialised model runs the bench.

use candle_core::{DType, Device, Var};
use qwen25vl::{Config, ForwardMode, Qwen25VL};

use crate::common;
use crate::support::{fixture, logits_of, max_diff};

#[test]
fn differentiable_forward_matches_and_carries_gradients() {
    let fx = fixture();
    let mut m = Qwen25VL::load(&common::upstream_tiny(), DType::F32, &Device::Cpu).unwrap();
    let inf = logits_of(&m, &fx, ForwardMode::Inference);
    let dif = logits_of(&m, &fx, ForwardMode::Differentiable);
    assert!(max_diff(&inf, &dif) <= 1e-5);
    // Make embed_tokens, one LM linear and one vision linear trainable.
    let emb = Var::from_tensor(m.embed_tokens()).unwrap();
    m.set_embed_tokens(emb.as_tensor().clone()).unwrap();
    let mut vars = vec![emb.clone()];
    for (k, lin) in m.linears_mut() {
        if k == "model.layers.0.self_attn.q_proj" || k == "visual.blocks.0.attn.qkv" {
            let v = Var::from_tensor(&lin.weight).unwrap();
            lin.weight = v.as_tensor().clone();
            vars.push(v);
        }
    }
    let logits = logits_of(&m, &fx, ForwardMode::Differentiable);
    let loss = logits.sqr().unwrap().mean_all().unwrap();
    let grads = loss.backward().unwrap();
    for v in &vars {
        let g = grads.get(v.as_tensor()).expect("gradient missing");
        let n = common::abs_sum(g);
        assert!(n > 0.0, "zero gradient for a {:?} variable", v.dims());
    }
}

#[test]
fn random_init_builds_bench_shape() {
    let cfg = Config::from_path(&common::upstream_tiny()).unwrap();
    let m = Qwen25VL::random(&cfg, 1, DType::F32, &Device::Cpu).unwrap();
    let shape = qwen25vl::bench::BenchShape {
        text_before: 5,
        images: 2,
        image_side: 56,
        text_after: 5,
        new_tokens: 2,
        repeats: 1,
    };
    let r = qwen25vl::bench::run(&m, &shape).unwrap();
    assert_eq!(r.prompt_tokens, 5 + 2 * (1 + 4 + 1 + 1) + 5);
    assert!(r.vision_ms > 0.0 && r.prefill_ms > 0.0 && r.decode_tok_per_s > 0.0);
}
