//! Model-level behaviour: config layouts, weight name layouts and dtypes, bad input, M-RoPE
//! indices, window layout, KV cache with prefix reuse, generation modes, differentiable forward.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use qwen25vl::generate::{select_token, GenerateOptions, Generator, Prompt, Sampling};
use qwen25vl::preprocess::ImageProcessor;
use qwen25vl::rope::get_rope_index;
use qwen25vl::vision::window_layout;
use qwen25vl::{Config, ForwardInput, ForwardMode, Qwen25VL};
use rand::SeedableRng;
use std::collections::HashMap;
use std::path::Path;

struct Fx {
    ids: Tensor,
    pv: Tensor,
    pos: Tensor,
    grids: Vec<[usize; 3]>,
    logits: Tensor,
}

fn fixture() -> Fx {
    let dir = common::upstream_tiny();
    let e = candle_core::safetensors::load(dir.join("expected.safetensors"), &Device::Cpu).unwrap();
    let g = e["image_grid_thw"].to_vec2::<i64>().unwrap();
    Fx {
        ids: e["input_ids"].to_dtype(DType::U32).unwrap(),
        pv: e["pixel_values"].clone(),
        pos: e["position_ids"].clone(),
        grids: g
            .iter()
            .map(|r| [r[0] as usize, r[1] as usize, r[2] as usize])
            .collect(),
        logits: e["logits"].clone(),
    }
}

fn logits_of(m: &Qwen25VL, fx: &Fx, mode: ForwardMode) -> Tensor {
    let emb = m.encode_images(&fx.pv, &fx.grids, mode).unwrap();
    m.forward(
        &ForwardInput {
            input_ids: &fx.ids,
            image_embeds: Some(&emb),
            position_ids: &fx.pos,
            attention_mask: None,
        },
        mode,
    )
    .unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    qwen25vl::check::max_abs_diff(a, b).unwrap() as f32
}

fn copy_fixture(
    to: &Path,
    rename: impl Fn(&str) -> Option<String>,
    edit: impl Fn(&mut HashMap<String, Tensor>),
) {
    let dir = common::upstream_tiny();
    let w = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let mut out: HashMap<String, Tensor> = w
        .into_iter()
        .filter_map(|(k, v)| rename(&k).map(|k| (k, v)))
        .collect();
    edit(&mut out);
    candle_core::safetensors::save(&out, to.join("model.safetensors")).unwrap();
    std::fs::copy(dir.join("config.json"), to.join("config.json")).unwrap();
}

/// The fixture, its model, the embeddings of its images (inference) and its prompt ids.
fn loaded_prompt() -> (Fx, Qwen25VL, Tensor, Vec<u32>) {
    let fx = fixture();
    let m = Qwen25VL::load(&common::upstream_tiny(), DType::F32, &Device::Cpu).unwrap();
    let emb = m
        .encode_images(&fx.pv, &fx.grids, ForwardMode::Inference)
        .unwrap();
    let ids: Vec<u32> = fx.ids.flatten_all().unwrap().to_vec1().unwrap();
    (fx, m, emb, ids)
}

/// A copy of the tiny fixture in a fresh temporary folder, without checkpoint tensor `key`.
fn fixture_without(key: &str) -> tempfile::TempDir {
    let t = tempfile::tempdir().unwrap();
    copy_fixture(t.path(), |k| (k != key).then(|| k.to_string()), |_| {});
    t
}

/// The error of loading the checkpoint in `dir`, with its whole context chain.
fn load_err(dir: &Path) -> String {
    format!(
        "{:#}",
        Qwen25VL::load(dir, DType::F32, &Device::Cpu).unwrap_err()
    )
}

/// The JSON file at `path`.
fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn three_config_layouts_agree() {
    let dir = common::upstream_tiny();
    let hub = Config::from_path(&dir.join("config.json")).unwrap();
    let v5 = Config::from_path(&dir.join("config.transformers5.json")).unwrap();
    // transformers 4.57 layout: nested text_config with rope_scaling, vision in_channels.
    let raw = read_json(&dir.join("config.json"));
    let mut text = serde_json::Map::new();
    let mut top = serde_json::Map::new();
    for (k, v) in raw.as_object().unwrap() {
        match k.as_str() {
            "vision_config" => {
                let mut vc = v.as_object().unwrap().clone();
                let c = vc.remove("in_chans").unwrap();
                vc.insert("in_channels".into(), c);
                top.insert(k.clone(), serde_json::Value::Object(vc));
            }
            "image_token_id"
            | "video_token_id"
            | "vision_start_token_id"
            | "vision_end_token_id"
            | "tie_word_embeddings" => {
                top.insert(k.clone(), v.clone());
            }
            "rope_scaling" => {
                let mut rs = v.as_object().unwrap().clone();
                rs.insert("rope_type".into(), "default".into());
                rs.insert("type".into(), "default".into());
                text.insert(k.clone(), serde_json::Value::Object(rs));
            }
            _ => {
                text.insert(k.clone(), v.clone());
            }
        }
    }
    top.insert("text_config".into(), serde_json::Value::Object(text));
    let v457 = Config::from_value(&serde_json::Value::Object(top)).unwrap();
    assert_eq!(hub.text.mrope_section, vec![2, 3, 3]);
    assert_eq!(hub.vision, v5.vision);
    assert_eq!(hub.vision, v457.vision);
    assert_eq!(hub.text, v457.text);
    let mut t5 = v5.text.clone();
    t5.max_position_embeddings = hub.text.max_position_embeddings;
    assert_eq!(hub.text, t5);
    assert_eq!(hub.image_token_id, v5.image_token_id);
}

#[test]
fn config_missing_field_is_named() {
    let dir = common::upstream_tiny();
    let mut raw = read_json(&dir.join("config.json"));
    raw.as_object_mut().unwrap().remove("num_key_value_heads");
    let err = Config::from_value(&raw).unwrap_err().to_string();
    assert!(err.contains("num_key_value_heads"), "{err}");
    raw = read_json(&dir.join("config.json"));
    raw["vision_config"]
        .as_object_mut()
        .unwrap()
        .remove("window_size");
    let err = Config::from_value(&raw).unwrap_err().to_string();
    assert!(err.contains("window_size"), "{err}");
}

#[test]
fn checkpoint_missing_key_or_wrong_shape_is_named() {
    let t = fixture_without("model.layers.1.mlp.up_proj.weight");
    let err = load_err(t.path());
    assert!(
        err.contains("model.layers.1.mlp.up_proj.weight") && err.contains("missing"),
        "{err}"
    );

    let t = tempfile::tempdir().unwrap();
    copy_fixture(
        t.path(),
        |k| Some(k.to_string()),
        |m| {
            m.insert(
                "visual.blocks.0.attn.qkv.bias".into(),
                Tensor::zeros(95, DType::F32, &Device::Cpu).unwrap(),
            );
        },
    );
    let err = load_err(t.path());
    assert!(
        err.contains("visual.blocks.0.attn.qkv.bias")
            && err.contains("[95]")
            && err.contains("[96]"),
        "{err}"
    );
}

#[test]
fn long_key_names_and_sharded_index_load_the_same_model() {
    let fx = fixture();
    let t = tempfile::tempdir().unwrap();
    copy_fixture(
        t.path(),
        |k| {
            Some(if let Some(r) = k.strip_prefix("visual.") {
                format!("model.visual.{r}")
            } else if let Some(r) = k.strip_prefix("model.") {
                format!("model.language_model.{r}")
            } else {
                k.to_string()
            })
        },
        |_| {},
    );
    // Split into two shards with an index file.
    let all =
        candle_core::safetensors::load(t.path().join("model.safetensors"), &Device::Cpu).unwrap();
    std::fs::remove_file(t.path().join("model.safetensors")).unwrap();
    let (mut a, mut b) = (HashMap::new(), HashMap::new());
    let mut map = serde_json::Map::new();
    for (k, v) in all {
        let shard = if k.contains("visual") {
            "model-00001-of-00002.safetensors"
        } else {
            "model-00002-of-00002.safetensors"
        };
        map.insert(k.clone(), shard.into());
        if k.contains("visual") {
            a.insert(k, v)
        } else {
            b.insert(k, v)
        };
    }
    candle_core::safetensors::save(&a, t.path().join("model-00001-of-00002.safetensors")).unwrap();
    candle_core::safetensors::save(&b, t.path().join("model-00002-of-00002.safetensors")).unwrap();
    std::fs::write(
        t.path().join("model.safetensors.index.json"),
        serde_json::json!({"metadata": {}, "weight_map": map}).to_string(),
    )
    .unwrap();
    let m = Qwen25VL::load(t.path(), DType::F32, &Device::Cpu).unwrap();
    assert!(max_diff(&logits_of(&m, &fx, ForwardMode::Inference), &fx.logits) <= 1e-4);
}

#[test]
fn tied_lm_head_uses_embed_tokens() {
    let t = fixture_without("lm_head.weight");
    let err = load_err(t.path());
    assert!(err.contains("lm_head"), "{err}");
    let mut cfg = read_json(&t.path().join("config.json"));
    cfg["tie_word_embeddings"] = true.into();
    std::fs::write(t.path().join("config.json"), cfg.to_string()).unwrap();
    let mut m = Qwen25VL::load(t.path(), DType::F32, &Device::Cpu).unwrap();
    assert!(m.is_tied());
    assert_eq!(max_diff(&m.lm_head().weight, m.embed_tokens()), 0.0);
    assert!(!m.linears_mut().iter().any(|(k, _)| k == "lm_head"));
}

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

#[test]
fn linears_visit_every_layer_with_hub_paths() {
    let dir = common::upstream_tiny();
    let mut m = Qwen25VL::load(&dir, DType::F32, &Device::Cpu).unwrap();
    let names: Vec<String> = m.linears_mut().into_iter().map(|(k, _)| k).collect();
    // vision: patch_embed + 3 blocks x 5 + merger 2; text: 2 layers x 7; lm_head.
    assert_eq!(names.len(), 1 + 15 + 2 + 14 + 1);
    for k in [
        "model.layers.0.self_attn.q_proj",
        "model.layers.1.mlp.down_proj",
        "visual.blocks.2.attn.qkv",
        "visual.merger.mlp.0",
        "lm_head",
    ] {
        assert!(names.iter().any(|n| n == k), "{k} missing from {names:?}");
    }
    let w = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    for n in &names {
        assert!(
            w.contains_key(&format!("{n}.weight")),
            "{n}.weight is not a checkpoint key"
        );
    }
}

#[test]
fn image_too_small_or_too_elongated_is_an_error() {
    let p = ImageProcessor::default();
    let e = p.smart_resize(10, 300).unwrap_err().to_string();
    assert!(e.contains("too small") && e.contains("10"), "{e}");
    let e = p.smart_resize(30, 6100).unwrap_err().to_string();
    assert!(e.contains("too elongated") && e.contains("200"), "{e}");
    assert_eq!(p.smart_resize(150, 230).unwrap(), (140, 224));
    assert_eq!(p.smart_resize(90, 150).unwrap(), (84, 140));
    // ties to even: 42/28 = 1.5 -> 2, 70/28 = 2.5 -> 2.
    assert_eq!(p.smart_resize(42, 70).unwrap().0 % 28, 0);
    assert_eq!(
        ImageProcessor {
            min_pixels: 0,
            ..p.clone()
        }
        .smart_resize(42, 70)
        .unwrap(),
        (56, 56)
    );
}

#[test]
fn rope_index_worked_example() {
    let dir = common::upstream_tiny();
    let cfg = Config::from_path(&dir).unwrap();
    let mut ids = vec![1, 2, 3, cfg.vision_start_token_id];
    ids.extend(std::iter::repeat_n(cfg.image_token_id, 40));
    ids.extend([cfg.vision_end_token_id, 7, 8, 9]);
    let r = get_rope_index(&ids, None, &[[1, 10, 16]], &cfg).unwrap();
    assert_eq!(&r.pos[0][..4], &[0, 1, 2, 3]);
    assert!(r.pos[0][4..44].iter().all(|&x| x == 4));
    assert_eq!(r.pos[1][4..44].iter().max(), Some(&8));
    assert_eq!(r.pos[2][4..44].iter().max(), Some(&11));
    assert_eq!(r.pos[0][44], 12);
    assert_eq!(*r.pos[2].last().unwrap(), 15);
    assert_eq!(r.rope_delta, -32);
    let e = get_rope_index(&ids, None, &[], &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("image"), "{e}");
}

#[test]
fn window_layout_dedups_empty_windows() {
    let dir = common::upstream_tiny();
    let mut cfg = Config::from_path(&dir).unwrap().vision;
    cfg.window_size = 112;
    let l = window_layout(&[[1, 10, 16]], &cfg);
    // merged 5x8, windows 4x4: rows [4,1] x cols [4,4] (+ an empty padded column, deduplicated).
    assert_eq!(l.cu_window_seqlens, vec![0, 64, 128, 144, 160]);
    assert_eq!(l.cu_seqlens, vec![0, 160]);
    assert_eq!(&l.window_index[..5], &[0, 1, 2, 3, 8]);
    let mut sorted = l.window_index.clone();
    sorted.sort();
    assert_eq!(sorted, (0..40).collect::<Vec<_>>());
}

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
fn constrained_and_sampled_generation() {
    let (fx, m, emb, ids) = loaded_prompt();
    let p = Prompt {
        ids: &ids,
        image_embeds: Some(&emb),
        grids: &fx.grids,
    };
    let allowed = vec![10u32, 20, 30, 40];
    let opts = GenerateOptions {
        max_new_tokens: 5,
        sampling: Sampling::Greedy,
        allowed_tokens: Some(allowed.clone()),
        stop_tokens: vec![],
        ..Default::default()
    };
    let out = Generator::new(&m).generate(&p, &opts).unwrap();
    assert_eq!(out.len(), 5);
    assert!(out.iter().all(|t| allowed.contains(t)), "{out:?}");
    // Seeded sampling is reproducible, for more than one seed.
    for seed in [3, 4] {
        let sample = || {
            let sampling = Sampling::Sample {
                temperature: 1.5,
                top_p: 0.9,
                seed,
            };
            let opts = GenerateOptions {
                sampling,
                max_new_tokens: 6,
                ..Default::default()
            };
            Generator::new(&m).generate(&p, &opts).unwrap()
        };
        assert_eq!(
            sample(),
            sample(),
            "seed {seed}: seeded sampling must be reproducible"
        );
    }
    // top_p tiny => greedy.
    let logits = Tensor::new(&[0.1f32, 2.0, 1.9, -1.0], &Device::Cpu).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for _ in 0..20 {
        let t = select_token(
            &logits,
            Sampling::Sample {
                temperature: 1.0,
                top_p: 1e-6,
                seed: 0,
            },
            None,
            &mut rng,
        )
        .unwrap();
        assert_eq!(t, 1);
    }
    let t = select_token(&logits, Sampling::Greedy, Some(&[0, 3]), &mut rng).unwrap();
    assert_eq!(t, 0);
    assert!(select_token(&logits, Sampling::Greedy, Some(&[9]), &mut rng).is_err());
}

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
