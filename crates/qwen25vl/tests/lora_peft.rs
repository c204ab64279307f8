//! PEFT adapter files: Rust round trip, key names, errors, and the round trip with
//! transformers + peft through `tools/peft_roundtrip/` (fixtures under
//! `tools/peft_roundtrip/fixture/`: `from_fantasyvln/` written by `export_fantasyvln_adapter`
//! and checked by `roundtrip.py`; `from_peft/` written by `roundtrip.py` with peft 0.22.0).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use qwen25vl::lora::{apply_lora, LoraConfig, LoraLinear};
use qwen25vl::peft::{self, PeftLayout, TokenRowsRef};
use qwen25vl::vocab::{ExtendedVocab, TokenRows};
use qwen25vl::{ForwardInput, ForwardMode, Qwen25VL};

mod common;

fn fixture_model() -> PathBuf {
    common::upstream_tiny()
}

fn roundtrip_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tools/peft_roundtrip/fixture")
}

fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    qwen25vl::check::max_abs_diff(a, b).unwrap() as f32
}

fn names() -> Vec<String> {
    let mut v = vec!["visual.blocks.0.attn.qkv".to_string()];
    for i in 0..2 {
        for m in [
            "self_attn.q_proj",
            "self_attn.k_proj",
            "self_attn.v_proj",
            "self_attn.o_proj",
            "mlp.gate_proj",
            "mlp.up_proj",
            "mlp.down_proj",
        ] {
            v.push(format!("model.layers.{i}.{m}"));
        }
    }
    v
}

fn layers() -> Vec<(String, LoraLinear)> {
    names()
        .into_iter()
        .enumerate()
        .map(|(k, n)| {
            (
                n,
                LoraLinear::new(
                    common::randn(0.3, (12, 16), 301 + 1000 * k as u64).unwrap(),
                    None,
                ),
            )
        })
        .collect()
}

#[test]
fn save_and_read_round_trip() {
    let dev = Device::Cpu;
    let mut src = layers();
    let cfg = LoraConfig {
        r: 4,
        alpha: 16.0,
        dropout: 0.1,
        ..Default::default()
    };
    apply_lora(src.iter_mut().map(|(n, l)| (n.as_str(), l)), &cfg, 9).unwrap();
    for (k, (_, l)) in src.iter().enumerate() {
        if let Some(ad) = &l.adapter {
            ad.b.set(&common::randn(0.2, (12, 4), 302 + 1000 * k as u64).unwrap())
                .unwrap();
        }
    }
    let w = common::randn(1.0, (600, 16), 303).unwrap();
    let n_new = common::added_tokens().len();
    let embed = TokenRows::extend(&w, 600, 600 + n_new).unwrap();
    embed
        .extra
        .as_ref()
        .unwrap()
        .set(&common::randn(1.0, (n_new, 16), 304).unwrap())
        .unwrap();
    let head = TokenRows::extend(&w, 600, 600 + n_new).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let rows = TokenRowsRef {
        embed_tokens: Some(&embed),
        lm_head: Some(&head),
    };
    let n = peft::save_adapter(
        dir.path(),
        &cfg,
        src.iter().map(|(n, l)| (n.as_str(), l)),
        rows,
        "tiny",
        PeftLayout::Nested,
    )
    .unwrap();
    assert_eq!(n, 14);
    // PEFT key names.
    let st =
        candle_core::safetensors::load(dir.path().join("adapter_model.safetensors"), &dev).unwrap();
    assert_eq!(st.len(), 14 * 2 + 2);
    for k in [
        "base_model.model.model.language_model.layers.0.self_attn.q_proj.lora_A.weight",
        "base_model.model.model.language_model.layers.1.mlp.down_proj.lora_B.weight",
        "base_model.model.model.language_model.embed_tokens.token_adapter.trainable_tokens_delta",
        "base_model.model.lm_head.token_adapter.trainable_tokens_delta",
    ] {
        assert!(st.contains_key(k), "missing {k}");
    }
    let cfg_json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("adapter_config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(cfg_json["peft_type"], "LORA");
    assert_eq!(cfg_json["r"], 4);
    assert_eq!(cfg_json["lora_alpha"], 16.0);
    assert_eq!(
        cfg_json["trainable_token_indices"]["embed_tokens"]
            .as_array()
            .unwrap()
            .len(),
        n_new
    );
    // Read back into fresh layers with the same base weights.
    let loaded = peft::read_adapter(dir.path(), &dev).unwrap();
    assert_eq!(loaded.config.r, 4);
    assert_eq!(loaded.lora.len(), 14);
    let mut dst: Vec<(String, LoraLinear)> = src
        .iter()
        .map(|(n, l)| (n.clone(), LoraLinear::new(l.weight.clone(), None)))
        .collect();
    assert_eq!(
        loaded
            .apply(dst.iter_mut().map(|(n, l)| (n.as_str(), l)))
            .unwrap(),
        14
    );
    let x = common::randn(1.0, (3, 16), 305).unwrap();
    for ((n, a), (_, b)) in src.iter().zip(&dst) {
        assert!(
            max_abs(&a.forward(&x).unwrap(), &b.forward(&x).unwrap()) < 1e-6,
            "{n}"
        );
        assert_eq!(a.adapter.is_some(), b.adapter.is_some(), "{n}");
    }
    let lc = loaded.lora_config();
    assert_eq!(lc.target_modules.len(), 7);
    assert!(!lc.include_vision);
    let e2 = loaded.token_rows("embed_tokens", &w).unwrap().unwrap();
    assert_eq!(
        max_abs(&e2.weight().unwrap(), &embed.weight().unwrap()),
        0.0
    );
    let h2 = loaded.token_rows("lm_head", &w).unwrap().unwrap();
    assert_eq!(max_abs(&h2.weight().unwrap(), &head.weight().unwrap()), 0.0);
    // Legacy layout names are read to the same layers.
    let dir2 = tempfile::tempdir().unwrap();
    peft::save_adapter(
        dir2.path(),
        &cfg,
        src.iter().map(|(n, l)| (n.as_str(), l)),
        TokenRowsRef::default(),
        "tiny",
        PeftLayout::Legacy,
    )
    .unwrap();
    let st = candle_core::safetensors::load(dir2.path().join("adapter_model.safetensors"), &dev)
        .unwrap();
    assert!(st.contains_key("base_model.model.model.layers.0.self_attn.q_proj.lora_A.weight"));
    let l2 = peft::read_adapter(dir2.path(), &dev).unwrap();
    assert_eq!(
        l2.lora.keys().collect::<Vec<_>>(),
        loaded.lora.keys().collect::<Vec<_>>()
    );
    assert_eq!(
        peft::checkpoint_path("base_model.model.model.visual.blocks.0.attn.qkv"),
        "visual.blocks.0.attn.qkv"
    );
    assert_eq!(
        peft::peft_module_name("visual.blocks.0.attn.qkv", PeftLayout::Nested),
        "model.visual.blocks.0.attn.qkv"
    );
}

fn write_adapter(dir: &Path, config: serde_json::Value, tensors: Vec<(&str, Tensor)>) {
    std::fs::write(dir.join("adapter_config.json"), config.to_string()).unwrap();
    let map: std::collections::HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, t)| (k.to_string(), t))
        .collect();
    candle_core::safetensors::save(&map, dir.join("adapter_model.safetensors")).unwrap();
}

#[test]
fn bad_adapters_are_clear_errors() {
    let dev = Device::Cpu;
    let a = Tensor::zeros((4, 16), DType::F32, &dev).unwrap();
    let b = Tensor::zeros((12, 4), DType::F32, &dev).unwrap();
    let key = "base_model.model.model.layers.0.self_attn.q_proj";
    let ka = format!("{key}.lora_A.weight");
    let kb = format!("{key}.lora_B.weight");
    let good = serde_json::json!({"peft_type": "LORA", "r": 4, "lora_alpha": 8});
    let err_of = |config: serde_json::Value, tensors: Vec<(&str, Tensor)>| -> String {
        let d = tempfile::tempdir().unwrap();
        write_adapter(d.path(), config, tensors);
        format!("{:#}", peft::read_adapter(d.path(), &dev).unwrap_err())
    };
    let e = err_of(
        serde_json::json!({"peft_type": "LORA", "lora_alpha": 8}),
        vec![(&ka, a.clone()), (&kb, b.clone())],
    );
    assert!(
        e.contains("adapter_config.json") && e.contains("`r`"),
        "{e}"
    );
    let e = err_of(
        serde_json::json!({"peft_type": "IA3", "r": 4, "lora_alpha": 8}),
        vec![(&ka, a.clone())],
    );
    assert!(e.contains("IA3"), "{e}");
    let e = err_of(
        serde_json::json!({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "use_dora": true}),
        vec![(&ka, a.clone())],
    );
    assert!(e.contains("use_dora"), "{e}");
    let e = err_of(good.clone(), vec![(&ka, a.clone())]);
    assert!(e.contains("no lora_B"), "{e}");
    let e = err_of(
        good.clone(),
        vec![
            (&ka, a.clone()),
            (&kb, b.clone()),
            ("weird.weight", a.clone()),
        ],
    );
    assert!(e.contains("unexpected tensor weird.weight"), "{e}");
    let e = err_of(
        good.clone(),
        vec![
            (&ka, a.clone()),
            (&kb, b.clone()),
            (
                "base_model.model.lm_head.token_adapter.trainable_tokens_delta",
                a.clone(),
            ),
        ],
    );
    assert!(e.contains("trainable_token_indices"), "{e}");
    let missing = tempfile::tempdir().unwrap();
    let e = format!(
        "{:#}",
        peft::read_adapter(missing.path(), &dev).unwrap_err()
    );
    assert!(e.contains("adapter_config.json"), "{e}");
    // Shape mismatch and unknown layer on apply.
    let d = tempfile::tempdir().unwrap();
    write_adapter(
        d.path(),
        good.clone(),
        vec![(&ka, a.clone()), (&kb, b.clone())],
    );
    let ad = peft::read_adapter(d.path(), &dev).unwrap();
    let mut wrong = LoraLinear::new(Tensor::zeros((12, 8), DType::F32, &dev).unwrap(), None);
    let e = format!(
        "{:#}",
        ad.apply([("model.layers.0.self_attn.q_proj", &mut wrong)])
            .unwrap_err()
    );
    assert!(
        e.contains("model.layers.0.self_attn.q_proj") && e.contains("lora_A"),
        "{e}"
    );
    let mut other = LoraLinear::new(Tensor::zeros((12, 16), DType::F32, &dev).unwrap(), None);
    let e = format!(
        "{:#}",
        ad.apply([("model.layers.1.self_attn.q_proj", &mut other)])
            .unwrap_err()
    );
    assert!(e.contains("only 0 exist"), "{e}");
}

/// The tiny fixture model with 15 new token rows (ids 600..615) and LoRA r 4 on the LM.
fn tiny_with_adapter() -> (Qwen25VL, ExtendedVocab, LoraConfig) {
    let dev = Device::Cpu;
    let mut model = Qwen25VL::load(&fixture_model(), DType::F32, &dev).unwrap();
    let vocab = ExtendedVocab {
        embed_tokens: TokenRows::extend(model.embed_tokens(), 600, 615).unwrap(),
        lm_head: Some(TokenRows::extend(&model.lm_head().weight, 600, 615).unwrap()),
    };
    vocab.install(&mut model).unwrap();
    let cfg = LoraConfig {
        r: 4,
        alpha: 8.0,
        dropout: 0.0,
        ..Default::default()
    };
    apply_lora(model.linears_mut(), &cfg, 77).unwrap();
    (model, vocab, cfg)
}

fn text_logits(model: &Qwen25VL, ids: &Tensor) -> Tensor {
    let l = ids.dim(1).unwrap();
    let pos = Tensor::arange(0i64, l as i64, &Device::Cpu)
        .unwrap()
        .reshape((1, 1, l))
        .unwrap()
        .repeat((3, 1, 1))
        .unwrap();
    let inp = ForwardInput {
        input_ids: ids,
        image_embeds: None,
        position_ids: &pos,
        attention_mask: None,
    };
    model.forward(&inp, ForwardMode::Inference).unwrap()
}

#[test]
#[ignore = "writes tools/peft_roundtrip/fixture/from_fantasyvln (then run roundtrip.py)"]
fn export_fantasyvln_adapter() {
    let dev = Device::Cpu;
    let (mut model, vocab, cfg) = tiny_with_adapter();
    // Non-trivial factors and rows, as after training.
    for (k, (_, l)) in model.linears_mut().into_iter().enumerate() {
        if let Some(ad) = &l.adapter {
            let s = ad.b.as_tensor().shape().clone();
            ad.b.set(&common::randn(0.05, s, 306 + 1000 * k as u64).unwrap())
                .unwrap();
        }
    }
    for (k, rows) in [&vocab.embed_tokens, vocab.lm_head.as_ref().unwrap()]
        .into_iter()
        .enumerate()
    {
        let s = rows.extra.as_ref().unwrap().as_tensor().shape().clone();
        rows.extra
            .as_ref()
            .unwrap()
            .set(&common::randn(0.5, s, 307 + 1000 * k as u64).unwrap())
            .unwrap();
    }
    vocab.install(&mut model).unwrap();
    let out = roundtrip_dir().join("from_fantasyvln");
    peft::save_model_adapter(
        &out,
        &mut model,
        &cfg,
        Some(&vocab),
        "fixtures/qwen25vl_tiny",
        PeftLayout::Nested,
    )
    .unwrap();
    let ids: Vec<u32> = vec![
        585, 10, 42, 600, 601, 602, 603, 77, 604, 605, 606, 300, 607, 608, 609, 610, 611, 612, 613,
        614, 5, 586, 614, 600,
    ];
    let ids = Tensor::new(ids.as_slice(), &dev)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let logits = text_logits(&model, &ids);
    let map: std::collections::HashMap<String, Tensor> = [
        ("input_ids".to_string(), ids.to_dtype(DType::I64).unwrap()),
        ("logits".to_string(), logits),
    ]
    .into_iter()
    .collect();
    candle_core::safetensors::save(&map, out.join("logits.safetensors")).unwrap();
}

fn load_and_compare(dir: &Path, tol: f32) -> f32 {
    let dev = Device::Cpu;
    let ad = peft::read_adapter(dir, &dev).unwrap();
    let mut model = Qwen25VL::load(&fixture_model(), DType::F32, &dev).unwrap();
    let vocab = ad
        .load_into(&mut model)
        .unwrap()
        .expect("the adapter has trainable tokens");
    assert_eq!(vocab.embed_tokens.rows(), 615);
    let refs = candle_core::safetensors::load(dir.join("logits.safetensors"), &dev).unwrap();
    let ids = refs["input_ids"].to_dtype(DType::U32).unwrap();
    let got = text_logits(&model, &ids);
    let want = &refs["logits"];
    assert_eq!(got.dims(), want.dims());
    let d = max_abs(&got, want);
    assert!(d <= tol, "{}: max |logits diff| {d} > {tol}", dir.display());
    // Without the adapter the logits differ clearly (the comparison is not vacuous).
    let mut base = Qwen25VL::load(&fixture_model(), DType::F32, &dev).unwrap();
    ExtendedVocab {
        embed_tokens: ad
            .token_rows("embed_tokens", base.embed_tokens())
            .unwrap()
            .unwrap(),
        lm_head: ad.token_rows("lm_head", &base.lm_head().weight).unwrap(),
    }
    .install(&mut base)
    .unwrap();
    assert!(max_abs(&text_logits(&base, &ids), want) > 100.0 * tol);
    d
}

#[test]
fn fantasyvln_adapter_fixture_reproduces() {
    // The adapter that roundtrip.py verified against peft still gives the logits it verified.
    let d = load_and_compare(&roundtrip_dir().join("from_fantasyvln"), 1e-5);
    eprintln!("from_fantasyvln: max |logits diff| {d:.3e}");
}

#[test]
fn peft_saved_adapter_gives_the_same_logits() {
    // Saved by peft 0.22.0 `save_pretrained` (transformers 5.27.0), logits from PeftModel in f32.
    let d = load_and_compare(&roundtrip_dir().join("from_peft"), 1e-4);
    eprintln!("from_peft: max |logits diff| {d:.3e}");
}
