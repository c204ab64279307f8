//! Qwen2.5-VL in candle, faithful to transformers and ready for LoRA training.
//!
//! - [`config`]: `config.json` in the hub flat, transformers 4.57 and transformers 5 layouts.
//! - [`weights`]: safetensors (single or sharded with the index), hub and long key names.
//! - [`preprocess`]: the hub processor (`smart_resize`, PIL bicubic, CLIP normalisation, patches).
//! - [`vision`]: the vision tower with window attention and the PatchMerger.
//! - [`text`], [`rope`]: the Qwen2 decoder with GQA, M-RoPE, `get_rope_index` and a KV cache.
//! - [`model`]: the full model (splice of image embeddings, logits); [`generate`]: greedy,
//!   sampled and constrained decoding with prefix reuse.
//! - [`tokenizer`], [`chat`], [`vocab`]: the tokenizer, the chat template and the vocabulary
//!   extension by a method's own tokens.
//! - [`lora`], [`trainable`], [`peft`], [`ops`]: LoRA, the trainable parameter set, PEFT adapter
//!   files, and the differentiable forward mode.
//! - [`check`], [`bench`]: `fantasyvln model check` and `fantasyvln model bench`.
//! - [`device`]: `cpu` / `cuda` / `cuda:N`, parsed and opened the same way everywhere.
#![warn(missing_docs)]

pub mod attention;
pub mod bench;
pub mod chat;
pub mod check;
pub mod config;
pub mod device;
pub mod fused;
pub mod generate;
pub mod kernels;
pub mod kv_cache;
pub mod lora;
pub mod model;
pub mod ops;
pub mod peft;
pub mod preprocess;
pub mod rope;
pub mod runtime;
#[cfg(test)]
pub(crate) mod test_util;
pub mod text;
pub mod tokenizer;
pub mod trainable;
pub mod vision;
pub mod vocab;
pub mod weights;

pub use config::{Config, TextConfig, VisionConfig};
pub use model::{ForwardInput, Qwen25VL};
pub use ops::ForwardMode;
pub use text::KvCache;
pub use vision::Grid;
pub use weights::Weights;
