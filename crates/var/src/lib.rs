//! VAR (Visual AutoRegressive modeling, Tian et al. 2024) in candle: the multi-scale VQ-VAE
//! tokenizer and the next-scale transformer of FoundationVision/VAR, loading the official
//! `.pth` checkpoints directly (or safetensors), plus the fixture check, a domain-tokenizer
//! trainer and the image API used by the FantasyVLN data pipeline (CompV-CoT tokens).
//!
//! Entry points: [`VqVae::load`], [`VqVae::encode_images`], [`VqVae::decode_tokens`],
//! [`Var::load`], [`generate::generate`], [`check::run_check`], [`train::train`].

pub mod attn;
pub mod bench;
pub mod check;
pub mod config;
pub mod conv;
mod direct;
pub mod generate;
pub mod image_io;
pub mod norm;
pub mod quant;
pub mod recon;
pub mod resample;
pub mod sample;
pub mod threads;
pub mod train;
pub mod transformer;
pub mod vae;
pub mod vqvae;
pub mod weights;
mod winograd;

pub use config::{VarConfig, VqVaeConfig, DEFAULT_PATCH_NUMS};
pub use image_io::Preprocess;
pub use transformer::Var;
pub use vqvae::{LoadOptions, VqVae};
