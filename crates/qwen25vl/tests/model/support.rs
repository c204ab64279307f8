//! The shared fixtures: the tiny upstream fixture's inputs and logits, its model's logits,
//! copies of its checkpoint (renamed, edited, a key left out) and the errors of loading them.

use candle_core::{DType, Device, Tensor};
use qwen25vl::{ForwardInput, ForwardMode, Qwen25VL};
use std::collections::HashMap;
use std::path::Path;

use crate::common;

pub struct Fx {
    pub ids: Tensor,
    pub pv: Tensor,
    pub pos: Tensor,
    pub grids: Vec<[usize; 3]>,
    pub logits: Tensor,
}

pub fn fixture() -> Fx {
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

pub fn logits_of(m: &Qwen25VL, fx: &Fx, mode: ForwardMode) -> Tensor {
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

pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    qwen25vl::check::max_abs_diff(a, b).unwrap() as f32
}

pub fn copy_fixture(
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
pub fn loaded_prompt() -> (Fx, Qwen25VL, Tensor, Vec<u32>) {
    let fx = fixture();
    let m = Qwen25VL::load(&common::upstream_tiny(), DType::F32, &Device::Cpu).unwrap();
    let emb = m
        .encode_images(&fx.pv, &fx.grids, ForwardMode::Inference)
        .unwrap();
    let ids: Vec<u32> = fx.ids.flatten_all().unwrap().to_vec1().unwrap();
    (fx, m, emb, ids)
}

/// A copy of the tiny fixture in a fresh temporary folder, without checkpoint tensor `key`.
pub fn fixture_without(key: &str) -> tempfile::TempDir {
    let t = tempfile::tempdir().unwrap();
    copy_fixture(t.path(), |k| (k != key).then(|| k.to_string()), |_| {});
    t
}

/// The error of loading the checkpoint in `dir`, with its whole context chain.
pub fn load_err(dir: &Path) -> String {
    format!(
        "{:#}",
        Qwen25VL::load(dir, DType::F32, &Device::Cpu).unwrap_err()
    )
}

/// The JSON file at `path`.
pub fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}
