//! Property tests at the model crate's boundaries: `config.json` with any value in any size
//! field, `preprocessor_config.json`, and decoding over non-finite logits give `Ok` or a clean
//! `Err` naming the field, never a panic (or a division by zero, or an unbounded allocation).

use std::path::Path;

use candle_core::{Device, Tensor};
use proptest::prelude::*;
use qwen25vl::generate::{select_token, Sampling};
use qwen25vl::Config;
use rand::SeedableRng;
use serde_json::Value;

fn base() -> Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_three/config.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

const FIELDS: [&str; 16] = [
    "vocab_size",
    "hidden_size",
    "intermediate_size",
    "num_hidden_layers",
    "num_attention_heads",
    "num_key_value_heads",
    "image_token_id",
    "vision_start_token_id",
    "vision_config.depth",
    "vision_config.hidden_size",
    "vision_config.num_heads",
    "vision_config.patch_size",
    "vision_config.spatial_merge_size",
    "vision_config.temporal_patch_size",
    "vision_config.window_size",
    "vision_config.out_hidden_size",
];

fn set(v: &mut Value, path: &str, x: Value) {
    match path.split_once('.') {
        Some((a, b)) => set(&mut v[a], b, x),
        None => v[path] = x,
    }
}

fn value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::from(0u64)),
        (0u64..5000).prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        (-1e12f64..1e12).prop_map(Value::from),
        Just(Value::from("7")),
        Just(Value::Null),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn configs_parse_or_name_the_field(k in 0usize..FIELDS.len(), x in value()) {
        let mut v = base();
        set(&mut v, FIELDS[k], x);
        match Config::from_value(&v) {
            Ok(c) => {
                let _ = (c.text.head_dim(), c.vision.head_dim(), c.vision.merge_unit(), c.vision.patch_dim());
                prop_assert!(c.vision.window_size / c.vision.spatial_merge_size / c.vision.patch_size > 0);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }

    #[test]
    fn preprocessor_configs_parse_or_err(k in 0usize..6, x in value()) {
        let key = ["min_pixels", "max_pixels", "patch_size", "merge_size", "temporal_patch_size", "image_std"][k];
        let mut v = serde_json::json!({});
        v[key] = x;
        if let Ok(p) = qwen25vl::preprocess::ImageProcessor::from_json(&v) {
            let _ = p.smart_resize(56, 56);
        }
    }

    #[test]
    fn decoding_never_panics(logits in proptest::collection::vec(prop_oneof![-50f32..50.0, Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY)], 1..8), greedy in any::<bool>()) {
        let t = Tensor::new(logits.as_slice(), &Device::Cpu).unwrap();
        let sampling = if greedy { Sampling::Greedy } else { Sampling::Sample { temperature: 1.0, top_p: 0.9, seed: 0 } };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        match select_token(&t, sampling, None, &mut rng) {
            Ok(id) => prop_assert!(logits[id as usize].is_finite()),
            Err(e) => prop_assert!(logits.iter().any(|x| !x.is_finite()), "{}", e),
        }
    }
}

#[test]
fn a_dividing_field_of_zero_is_an_error_naming_it() {
    for field in [
        "vision_config.spatial_merge_size",
        "vision_config.patch_size",
        "num_attention_heads",
        "vision_config.num_heads",
    ] {
        let mut v = base();
        set(&mut v, field, Value::from(0u64));
        let e = format!("{:#}", Config::from_value(&v).unwrap_err());
        let short = field.rsplit('.').next().unwrap();
        assert!(e.contains(short) && e.contains('0'), "{field}: {e}");
    }
    let mut v = base();
    set(&mut v, "vocab_size", Value::from(1u64 << 40));
    let e = format!("{:#}", Config::from_value(&v).unwrap_err());
    assert!(
        e.contains("vocab_size") && e.contains("out of range"),
        "{e}"
    );
}

#[test]
fn non_finite_logits_are_an_error_not_token_zero() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let nan = Tensor::new(&[f32::NAN, 1.0, 2.0], &Device::Cpu).unwrap();
    let e = select_token(&nan, Sampling::Greedy, None, &mut rng).unwrap_err();
    assert!(e.to_string().contains("not finite"), "{e}");
    let none = Tensor::new(&[f32::NEG_INFINITY; 3], &Device::Cpu).unwrap();
    let s = Sampling::Sample {
        temperature: 1.0,
        top_p: 1.0,
        seed: 0,
    };
    assert!(select_token(&none, s, None, &mut rng).is_err());
    // NaN outside the allowed set does not matter.
    let ok = select_token(&nan, Sampling::Greedy, Some(&[1, 2]), &mut rng).unwrap();
    assert_eq!(ok, 2);
}
