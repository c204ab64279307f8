//! Checkpoint layouts: a missing key or a wrong shape named, long key names and a sharded
//! index load the same model, a tied LM head, and the linear layers' hub paths.

use candle_core::{DType, Device, Tensor};
use qwen25vl::{ForwardMode, Qwen25VL};
use std::collections::HashMap;

use crate::common;
use crate::support::{
    copy_fixture, fixture, fixture_without, load_err, logits_of, max_diff, read_json,
};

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
