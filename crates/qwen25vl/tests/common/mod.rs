//! Helpers shared by the qwen25vl integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The upstream-made tiny fixture committed at the repository root (`fixtures/qwen25vl_tiny`,
/// see `fixtures/README.md`); panics naming the path when it is missing.
pub fn upstream_tiny() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/qwen25vl_tiny");
    assert!(
        p.join("expected.safetensors").is_file(),
        "fixture missing: {}",
        p.display()
    );
    p
}

/// The fixtures committed with this crate (`tests/fixtures/*`, made by `tools/qwen25vl_fixtures`);
/// panics naming the folder when it cannot be read.
pub fn own_fixtures() -> Vec<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("fixtures missing: {}: {e}", root.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("expected.safetensors").exists())
        .collect();
    v.sort();
    v
}

/// The named tokens of the tests' vocabulary extension, shaped like a method's (these are
/// FantasyVLN's, whose list `umcot::vocab` owns; here they are only test data).
pub const NAMED_TOKENS: [&str; 15] = [
    "<|stop|>",
    "<|forward|>",
    "<|left|>",
    "<|right|>",
    "<|NAV|>",
    "<think>",
    "</think>",
    "<var>",
    "</var>",
    "<answer>",
    "</answer>",
    "<textual_think>",
    "<visual_think>",
    "<no_textual_think>",
    "<no_visual_think>",
];

/// Code tokens `<|0|>`..`<|4096|>` of the tests' extension.
pub const CODE_TOKENS: usize = 4097;

/// The tests' extension: [`NAMED_TOKENS`] then `<|0|>`..`<|4096|>` (4112 tokens: on the tiny
/// tokenizer ids 600..=4711, `<|k|>` = 615 + k).
pub fn added_tokens() -> Vec<String> {
    let mut v: Vec<String> = NAMED_TOKENS.iter().map(|s| s.to_string()).collect();
    v.extend((0..CODE_TOKENS).map(|k| format!("<|{k}|>")));
    v
}

/// The id of the `k`-th added token (in [`added_tokens`] order) on the tiny tokenizer.
pub fn added_id(k: usize) -> u32 {
    600 + k as u32
}

/// A seeded `N(0, std²)` f32 tensor on the CPU (candle's `Tensor::randn` draws from an
/// unseeded generator: a failure could not be replayed).
pub fn randn<S: Into<candle_core::Shape>>(
    std: f64,
    shape: S,
    seed: u64,
) -> candle_core::Result<candle_core::Tensor> {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let shape = shape.into();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let normal = rand_distr::Normal::new(0.0f32, std as f32).expect("std >= 0");
    let v: Vec<f32> = (0..shape.elem_count())
        .map(|_| normal.sample(&mut rng))
        .collect();
    candle_core::Tensor::from_vec(v, shape, &candle_core::Device::Cpu)
}

/// The largest `|x|` of an f32 tensor (the tests' distance: `abs_max(&(a - b)?)`).
pub fn abs_max(t: &candle_core::Tensor) -> f32 {
    t.abs().unwrap().max_all().unwrap().to_scalar().unwrap()
}

/// The sum of `|x|` over an f32 tensor (zero exactly when every entry is zero).
pub fn abs_sum(t: &candle_core::Tensor) -> f32 {
    t.abs().unwrap().sum_all().unwrap().to_scalar().unwrap()
}
