//! The KV cache: prefix reuse and one decode step match the full forward, and the chunked
//! causal attention of a long prompt (after a cached prefix too) matches the plain path.

use candle_core::{DType, Device, Tensor};
use qwen25vl::generate::{Generator, Prompt};
use qwen25vl::{ForwardInput, ForwardMode, Qwen25VL};

use crate::common;
use crate::support::{loaded_prompt, max_diff};

#[test]
fn kv_cache_prefix_reuse_matches_full_forward() {
    let (fx, m, emb, ids) = loaded_prompt();
    let l = ids.len();
    // Prefills `ids` with image embeddings `emb` into `g`: (last logits, reused positions).
    let prefill = |g: &mut Generator, ids: &[u32], emb: &Tensor| {
        g.prefill(&Prompt {
            ids,
            image_embeds: Some(emb),
            grids: &fx.grids,
        })
        .unwrap()
    };
    let mut g = Generator::new(&m);
    let (full_last, reused0) = prefill(&mut g, &ids, &emb);
    assert_eq!(reused0, 0);
    let want = fx.logits.get(0).unwrap().get(l - 1).unwrap();
    assert!(max_diff(&full_last, &want) <= 1e-4);
    // Same prompt with a different tail: everything before the change is reused.
    let mut ids2 = ids.clone();
    ids2[l - 2] = (ids2[l - 2] + 1) % 500;
    let (last2, reused) = prefill(&mut g, &ids2, &emb);
    assert_eq!(reused, l - 2);
    let (want2, r0) = prefill(&mut Generator::new(&m), &ids2, &emb);
    assert_eq!(r0, 0);
    assert!(max_diff(&last2, &want2) <= 1e-5);
    // Different image embeddings invalidate the cache from the first image token on.
    let emb3 = (&emb * 1.5).unwrap();
    let (_, reused3) = prefill(&mut g, &ids2, &emb3);
    let first_img = ids
        .iter()
        .position(|&t| t == m.config().image_token_id)
        .unwrap();
    assert_eq!(reused3, first_img);
    // Decoding one step equals the full forward over the extended sequence.
    let mut g = Generator::new(&m);
    prefill(&mut g, &ids, &emb);
    let step = g.step(42).unwrap();
    let mut ext = ids.clone();
    ext.push(42);
    let (pos, _) = m.position_ids(&ext, &fx.grids).unwrap();
    let ext_t = Tensor::from_vec(ext.clone(), (1, ext.len()), &Device::Cpu).unwrap();
    let full = m
        .forward(
            &ForwardInput {
                input_ids: &ext_t,
                image_embeds: Some(&emb),
                position_ids: &pos,
                attention_mask: None,
            },
            ForwardMode::Inference,
        )
        .unwrap();
    assert!(max_diff(&step, &full.get(0).unwrap().get(l).unwrap()) <= 1e-4);
}

#[test]
fn chunked_causal_attention_matches_the_plain_path() {
    let m = Qwen25VL::load(&common::upstream_tiny(), DType::F32, &Device::Cpu).unwrap();
    let n = 2 * qwen25vl::text::CAUSAL_CHUNK + 137;
    let ids: Vec<u32> = (0..n).map(|i| ((i * 37 + 11) % 590) as u32).collect();
    let ids_t = Tensor::from_vec(ids.clone(), (1, n), &Device::Cpu).unwrap();
    let (pos, _) = m.position_ids(&ids, &[]).unwrap();
    let inp = ForwardInput {
        input_ids: &ids_t,
        image_embeds: None,
        position_ids: &pos,
        attention_mask: None,
    };
    // Inference chunks the attention of this long prompt; the differentiable path never does.
    let chunked = m.forward(&inp, ForwardMode::Inference).unwrap();
    let plain = m.forward(&inp, ForwardMode::Differentiable).unwrap();
    let d = max_diff(&chunked, &plain);
    assert!(d <= 1e-4, "chunked vs plain attention: {d}");
    // A long suffix after a cached prefix is chunked too (keys = cached + new positions).
    let mut g = Generator::new(&m);
    g.prefill(&Prompt {
        ids: &ids[..100],
        image_embeds: None,
        grids: &[],
    })
    .unwrap();
    let (last, reused) = g
        .prefill(&Prompt {
            ids: &ids,
            image_embeds: None,
            grids: &[],
        })
        .unwrap();
    assert_eq!(reused, 100);
    let d = max_diff(&last, &plain.get(0).unwrap().get(n - 1).unwrap());
    assert!(d <= 1e-4, "cached chunked prefill vs plain: {d}");
}
