//! The VQ-VAE tokenizer (`VQVAE`, `models/vqvae.py`): encoder, `quant_conv`, the multi-scale
//! quantizer, `post_quant_conv`, decoder; and the batched image API used by the data pipeline.

use crate::config::{VqVaeConfig, DEFAULT_PATCH_NUMS};
use crate::conv::Conv2d;
use crate::image_io::{images_to_tensor, preprocess, tensor_to_images, Preprocess};
use crate::quant::Quantizer;
use crate::vae::{conv, Decoder, Encoder};
use crate::weights::{read_checkpoint, read_safetensors_bytes};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

/// Options for [`VqVae::load_with`].
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Compute dtype of the encoder/decoder convs (F32; BF16/F16 where the device supports
    /// them). The quantizer and f_hat always stay f32, as upstream.
    pub dtype: DType,
    /// Scale schedule (not stored in checkpoints).
    pub patch_nums: Vec<usize>,
    /// phi residual ratio (not stored in checkpoints).
    pub quant_resi: f64,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            dtype: DType::F32,
            patch_nums: DEFAULT_PATCH_NUMS.to_vec(),
            quant_resi: 0.5,
        }
    }
}

/// Images per forward batch inside the image API.
const BATCH: usize = 8;

/// The multi-scale VQ-VAE.
#[derive(Clone, Debug)]
pub struct VqVae {
    /// Configuration (from the checkpoint shapes).
    pub cfg: VqVaeConfig,
    /// `encoder.*`.
    pub encoder: Encoder,
    /// `decoder.*`.
    pub decoder: Decoder,
    /// `quantize.*`.
    pub quantize: Quantizer,
    quant_conv: Conv2d,
    post_quant_conv: Conv2d,
    dtype: DType,
    device: Device,
}

impl VqVae {
    /// Builds the model under `vb` (root of the state dict). Used for loading (tensor-backed
    /// VarBuilder) and training (VarMap-backed). The quantizer is kept in f32.
    pub fn new(vb: VarBuilder, cfg: &VqVaeConfig) -> candle_core::Result<Self> {
        let z = cfg.z_channels;
        Ok(Self {
            encoder: Encoder::new(vb.pp("encoder"), cfg)?,
            decoder: Decoder::new(vb.pp("decoder"), cfg)?,
            quantize: Quantizer::new(vb.pp("quantize").set_dtype(DType::F32), cfg)?,
            quant_conv: conv(vb.pp("quant_conv"), z, z, 3, 1, 1)?,
            post_quant_conv: conv(vb.pp("post_quant_conv"), z, z, 3, 1, 1)?,
            cfg: cfg.clone(),
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    /// Loads a checkpoint (`.pth` state dict or `.safetensors`, chosen by extension) in f32 with
    /// the default 10-scale schedule.
    pub fn load(path: &Path, device: &Device) -> Result<VqVae> {
        Self::load_with(path, device, &LoadOptions::default())
    }

    /// Loads a checkpoint with explicit options. The configuration is read from the tensor
    /// shapes; a missing key or a wrong shape is an error naming the key.
    pub fn load_with(path: &Path, device: &Device, opts: &LoadOptions) -> Result<VqVae> {
        let map = read_checkpoint(path, DType::F32, device)?;
        Self::from_tensors(map, path, device, opts)
    }

    /// Loads a safetensors checkpoint held in memory (e.g. built into a binary) with explicit
    /// options; `name` stands for the file in error messages.
    pub fn load_safetensors_bytes(
        bytes: &[u8],
        name: &Path,
        device: &Device,
        opts: &LoadOptions,
    ) -> Result<VqVae> {
        let map = read_safetensors_bytes(bytes, name, DType::F32, device)?;
        Self::from_tensors(map, name, device, opts)
    }

    /// Builds the model from a checkpoint's tensors (`path` names it in errors).
    fn from_tensors(
        mut map: HashMap<String, Tensor>,
        path: &Path,
        device: &Device,
        opts: &LoadOptions,
    ) -> Result<VqVae> {
        let cfg = VqVaeConfig::from_checkpoint(&map, path, &opts.patch_nums, opts.quant_resi)?;
        map.remove("quantize.ema_vocab_hit_SV");
        let vb = VarBuilder::from_tensors(map, opts.dtype, device);
        Self::new(vb, &cfg).with_context(|| format!("{}: loading VQ-VAE weights", path.display()))
    }

    /// Device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Image side expected by the tokenizer (256 for the default schedule).
    pub fn image_size(&self) -> usize {
        self.cfg.image_size()
    }

    /// `f = quant_conv(encoder(x))` for `x` `[B,3,S,S]` in [-1,1]; returned in f32.
    pub fn encode_f(&self, x: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        let s = self.image_size();
        if c != 3 || h != s || w != s {
            bail!(
                "input tensor is {:?}, the tokenizer expects [B, 3, {s}, {s}]",
                x.dims()
            );
        }
        let f = self
            .quant_conv
            .forward(&self.encoder.forward(&x.to_dtype(self.dtype)?)?)?;
        Ok(f.to_dtype(DType::F32)?)
    }

    /// Token ids of the first `upto` scales for a batch tensor, as `[B, pn²]` u32 tensors.
    ///
    /// On the CPU with several rayon threads the batch is split into one sub-batch per thread,
    /// each encoded start to finish on its thread ([`crate::threads`]): every op runs on all
    /// threads this way, candle's element-wise ones included, with no barrier between them. An
    /// image's ids do not depend on the split (each kernel computes an image alone).
    pub fn encode_tensor(&self, x: &Tensor, upto: usize) -> Result<Vec<Tensor>> {
        // Anything but a batch of images goes straight on (and gets encode_f's error).
        let &[b, _, _, _] = x.dims() else {
            return self.encode_tensor_here(x, upto);
        };
        let parts = crate::threads::available().min(b);
        if parts <= 1 || !self.device.is_cpu() {
            return self.encode_tensor_here(x, upto);
        }
        let bounds: Vec<(usize, usize)> = (0..parts)
            .map(|p| (p * b / parts, (p + 1) * b / parts - p * b / parts))
            .collect();
        let outs = bounds
            .par_iter()
            .map(|&(start, len)| {
                crate::threads::serial(|| self.encode_tensor_here(&x.narrow(0, start, len)?, upto))
            })
            .collect::<Result<Vec<_>>>()?;
        (0..outs[0].len())
            .map(|si| {
                let scale: Vec<&Tensor> = outs.iter().map(|o| &o[si]).collect();
                Ok(Tensor::cat(&scale, 0)?)
            })
            .collect()
    }

    /// [`VqVae::encode_tensor`] on the calling thread's share of the threads.
    fn encode_tensor_here(&self, x: &Tensor, upto: usize) -> Result<Vec<Tensor>> {
        let f = self.encode_f(x)?;
        Ok(self.quantize.encode_idx(&f, upto)?)
    }

    /// `fhat_to_img`: `decoder(post_quant_conv(f_hat)).clamp(-1,1)`.
    pub fn fhat_to_img(&self, f_hat: &Tensor) -> Result<Tensor> {
        let h = self.post_quant_conv.forward(&f_hat.to_dtype(self.dtype)?)?;
        Ok(self
            .decoder
            .forward(&h)?
            .to_dtype(DType::F32)?
            .clamp(-1f32, 1f32)?)
    }

    /// Tokens of every scale for each image (per image, per scale, raster-order ids), with
    /// VAR's evaluation preprocessing ([`Preprocess::VarEval`]: shorter side to 288 with
    /// Lanczos, center crop 256, [-1,1]).
    pub fn encode_images(&self, images: &[RgbImage]) -> Result<Vec<Vec<Vec<u32>>>> {
        self.encode_images_with(images, self.cfg.patch_nums.len(), Preprocess::VarEval)
    }

    /// Tokens of the first `upto` scales for each image, with the given preprocessing.
    /// Images are preprocessed in parallel (rayon) and encoded in batches.
    pub fn encode_images_with(
        &self,
        images: &[RgbImage],
        upto: usize,
        mode: Preprocess,
    ) -> Result<Vec<Vec<Vec<u32>>>> {
        let size = self.image_size() as u32;
        let prepped: Vec<RgbImage> = images
            .par_iter()
            .enumerate()
            .map(|(i, img)| preprocess(img, size, mode).with_context(|| format!("image {i}")))
            .collect::<Result<_>>()?;
        let mut out = Vec::with_capacity(images.len());
        for chunk in prepped.chunks(BATCH) {
            let x = images_to_tensor(chunk, &self.device)?;
            let idx = self.encode_tensor(&x, upto)?;
            let per_scale: Vec<Vec<u32>> = idx
                .iter()
                .map(|t| t.flatten_all()?.to_vec1::<u32>())
                .collect::<candle_core::Result<_>>()?;
            for b in 0..chunk.len() {
                out.push(
                    per_scale
                        .iter()
                        .enumerate()
                        .map(|(si, v)| {
                            let l = self.cfg.patch_nums[si].pow(2);
                            v[b * l..(b + 1) * l].to_vec()
                        })
                        .collect(),
                );
            }
        }
        Ok(out)
    }

    /// Validates one image's tokens for the first `upto` scales and stacks a batch of them into
    /// `[B, pn²]` u32 tensors per scale.
    pub fn tokens_to_tensors(&self, tokens: &[Vec<Vec<u32>>], upto: usize) -> Result<Vec<Tensor>> {
        let sn = self.cfg.patch_nums.len();
        if upto == 0 || upto > sn {
            bail!("upto_scale {upto} is outside 1..={sn}");
        }
        if tokens.is_empty() {
            bail!("no token sets given");
        }
        let v = self.cfg.vocab_size as u32;
        let mut per_scale = Vec::with_capacity(upto);
        for si in 0..upto {
            let l = self.cfg.patch_nums[si].pow(2);
            let mut flat = Vec::with_capacity(l * tokens.len());
            for (b, t) in tokens.iter().enumerate() {
                let Some(s) = t.get(si) else {
                    bail!("image {b}: has {} scales of tokens, {upto} needed", t.len());
                };
                if s.len() != l {
                    bail!(
                        "image {b}, scale {}: {} tokens, expected {l}",
                        si + 1,
                        s.len()
                    );
                }
                if let Some((j, bad)) = s.iter().enumerate().find(|(_, &x)| x >= v) {
                    bail!("image {b}, scale {}, token {j}: id {bad} is outside the vocabulary (size {v})", si + 1);
                }
                flat.extend_from_slice(s);
            }
            per_scale.push(Tensor::from_vec(flat, (tokens.len(), l), &self.device)?);
        }
        Ok(per_scale)
    }

    /// Decodes the tokens of the first `upto_scale` scales (straight from f_hat) to images
    /// `[B,3,S,S]` in [-1,1].
    pub fn decode_tokens_tensor(
        &self,
        tokens: &[Vec<Vec<u32>>],
        upto_scale: usize,
    ) -> Result<Tensor> {
        let idx = self.tokens_to_tensors(tokens, upto_scale)?;
        let f_hat = self.quantize.idx_to_fhat(&idx)?;
        self.fhat_to_img(&f_hat)
    }

    /// Decodes the tokens of the first `upto_scale` scales of each image to an RGB image, in
    /// batches.
    pub fn decode_tokens(
        &self,
        tokens: &[Vec<Vec<u32>>],
        upto_scale: usize,
    ) -> Result<Vec<RgbImage>> {
        let mut out = Vec::with_capacity(tokens.len());
        for chunk in tokens.chunks(BATCH) {
            out.extend(tensor_to_images(
                &self.decode_tokens_tensor(chunk, upto_scale)?,
            )?);
        }
        Ok(out)
    }

    /// Reconstructions of a batch `[B,3,S,S]` from each cumulative f_hat of the scales listed in
    /// `upto` (1-based prefix lengths), as images in [-1,1].
    pub fn reconstruct_prefixes(&self, x: &Tensor, upto: &[usize]) -> Result<Vec<Tensor>> {
        let f = self.encode_f(x)?;
        let max = upto.iter().copied().max().unwrap_or(0);
        let (_, fhats) = self.quantize.encode(&f, max)?;
        upto.iter()
            .map(|&k| {
                if k == 0 || k > fhats.len() {
                    bail!("scale prefix {k} is outside 1..={}", fhats.len());
                }
                self.fhat_to_img(&fhats[k - 1])
            })
            .collect()
    }

    /// Training forward (`VQVAE.forward`): reconstruction (not clamped), VQ loss, and the
    /// codes used per scale (for codebook-usage statistics).
    pub fn forward_train(&self, x: &Tensor) -> Result<(Tensor, Tensor, Vec<Vec<u32>>)> {
        let f = self.quant_conv.forward(&self.encoder.forward(x)?)?;
        let (f_hat, vq_loss, used) = self.quantize.forward_train(&f, self.cfg.beta)?;
        let rec = self
            .decoder
            .forward(&self.post_quant_conv.forward(&f_hat)?)?;
        Ok((rec, vq_loss, used))
    }
}
