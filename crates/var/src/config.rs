//! Model configurations, read from checkpoint shapes where the checkpoint determines them.

use crate::weights::shape_of;
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// The reference scale schedule at 256 px: `1,2,3,4,5,6,8,10,13,16`.
pub const DEFAULT_PATCH_NUMS: [usize; 10] = [1, 2, 3, 4, 5, 6, 8, 10, 13, 16];

/// Largest side of one scale (the released schedule ends at 16).
pub const MAX_PATCH_NUM: usize = 64;

/// Checks a scale schedule (`--patch-nums`): non-empty, at most 32 scales, each side in
/// `1..=MAX_PATCH_NUM`, strictly increasing. The error names the schedule and the bad entry.
pub fn check_patch_nums(patch_nums: &[usize]) -> Result<()> {
    if patch_nums.is_empty() {
        bail!("patch_nums is empty");
    }
    if patch_nums.len() > 32 {
        bail!("patch_nums has {} scales; at most 32", patch_nums.len());
    }
    if let Some(&p) = patch_nums
        .iter()
        .find(|&&p| !(1..=MAX_PATCH_NUM).contains(&p))
    {
        bail!("patch_nums {patch_nums:?}: scale side {p} is out of range (1..={MAX_PATCH_NUM})");
    }
    if patch_nums.windows(2).any(|w| w[0] >= w[1]) {
        bail!("patch_nums {patch_nums:?} must increase strictly");
    }
    Ok(())
}

/// Configuration of the multi-scale VQ-VAE (`VQVAE` of the reference).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VqVaeConfig {
    /// Codebook size V (4096 for the official tokenizer).
    pub vocab_size: usize,
    /// Latent channels Cvae (32).
    pub z_channels: usize,
    /// Base width `ch` (160 official).
    pub ch: usize,
    /// Width multipliers per resolution level ((1,1,2,2,4) official).
    pub ch_mult: Vec<usize>,
    /// Residual blocks per encoder level (decoder has one more).
    pub num_res_blocks: usize,
    /// Attention blocks at the lowest-resolution level.
    pub using_sa: bool,
    /// Attention block in the middle stage.
    pub using_mid_sa: bool,
    /// Number of partially shared phi convs (4 official).
    pub share_quant_resi: usize,
    /// phi residual ratio (0.5): phi(x) = (1-r)·x + r·conv(x).
    pub quant_resi: f64,
    /// Commitment loss weight (training only).
    pub beta: f64,
    /// Scale sides from coarse to fine; the last equals the latent side.
    pub patch_nums: Vec<usize>,
}

impl Default for VqVaeConfig {
    fn default() -> Self {
        Self {
            vocab_size: 4096,
            z_channels: 32,
            ch: 160,
            ch_mult: vec![1, 1, 2, 2, 4],
            num_res_blocks: 2,
            using_sa: true,
            using_mid_sa: true,
            share_quant_resi: 4,
            quant_resi: 0.5,
            beta: 0.25,
            patch_nums: DEFAULT_PATCH_NUMS.to_vec(),
        }
    }
}

impl VqVaeConfig {
    /// Spatial downsampling factor `2^(levels-1)` (16 official).
    pub fn downsample(&self) -> usize {
        1 << (self.ch_mult.len() - 1)
    }

    /// Image side the schedule is built for: last patch number times the downsampling factor.
    pub fn image_size(&self) -> usize {
        self.patch_nums.last().copied().unwrap_or(16) * self.downsample()
    }

    /// Tokens in the first `k` scales.
    pub fn tokens_upto(&self, k: usize) -> usize {
        self.patch_nums.iter().take(k).map(|p| p * p).sum()
    }

    /// Checks internal consistency (group norm divisibility, schedule monotone, ...).
    pub fn validate(&self) -> Result<()> {
        if self.ch_mult.is_empty() {
            bail!("vqvae config: ch_mult is empty");
        }
        for (field, value, max) in [
            ("ch", self.ch, 1024),
            ("z_channels", self.z_channels, 1024),
            ("num_res_blocks", self.num_res_blocks, 16),
        ] {
            if !(1..=max).contains(&value) {
                bail!("vqvae config: {field} = {value} is out of range (1..={max})");
            }
        }
        if let Some(m) = self.ch_mult.iter().find(|&&m| !(1..=16).contains(&m)) {
            bail!("vqvae config: ch_mult entry {m} is out of range (1..=16)");
        }
        for (i, m) in self.ch_mult.iter().enumerate() {
            if !(self.ch * m).is_multiple_of(32) {
                bail!("vqvae config: width ch*ch_mult[{i}] = {} is not a multiple of 32 (GroupNorm groups)", self.ch * m);
            }
        }
        if self.ch_mult.len() > 8 {
            bail!(
                "vqvae config: {} downsampling levels (ch_mult {:?}); at most 8",
                self.ch_mult.len(),
                self.ch_mult
            );
        }
        check_patch_nums(&self.patch_nums).context("vqvae config")?;
        if self.image_size() > 4096 {
            bail!(
                "vqvae config: image side {} (last scale x 2^{}) is more than 4096",
                self.image_size(),
                self.ch_mult.len() - 1
            );
        }
        if !(self.quant_resi.is_finite() && (0.0..=1.0).contains(&self.quant_resi.abs())) {
            bail!(
                "vqvae config: quant_resi {} must be a finite number in [-1, 1]",
                self.quant_resi
            );
        }
        if self.vocab_size == 0 || self.vocab_size > 4096 * 16 {
            bail!("vqvae config: vocab_size {} out of range", self.vocab_size);
        }
        Ok(())
    }

    /// Reads the configuration from checkpoint shapes (`ch`, `ch_mult`, `num_res_blocks`,
    /// attention, vocab, z channels, number of phi convs); `patch_nums` and `quant_resi` are not
    /// stored in checkpoints and come from the arguments.
    pub fn from_checkpoint(
        map: &HashMap<String, Tensor>,
        file: &Path,
        patch_nums: &[usize],
        quant_resi: f64,
    ) -> Result<Self> {
        let conv_in = shape_of(map, "encoder.conv_in.weight", file)?;
        if conv_in.len() != 4 || conv_in[1] != 3 {
            bail!(
                "{}: key `encoder.conv_in.weight` has shape {conv_in:?}, expected [ch, 3, 3, 3]",
                file.display()
            );
        }
        let ch = conv_in[0];
        let emb = shape_of(map, "quantize.embedding.weight", file)?;
        if emb.len() != 2 {
            bail!(
                "{}: key `quantize.embedding.weight` has shape {emb:?}, expected [vocab, z]",
                file.display()
            );
        }
        let (vocab_size, z_channels) = (emb[0], emb[1]);
        let mut ch_mult = Vec::new();
        while let Some(t) = map.get(&format!(
            "encoder.down.{}.block.0.conv1.weight",
            ch_mult.len()
        )) {
            let out = t.dims()[0];
            if out % ch != 0 {
                bail!(
                    "{}: key `encoder.down.{}.block.0.conv1.weight` has {out} output channels, not a multiple of ch={ch}",
                    file.display(),
                    ch_mult.len()
                );
            }
            ch_mult.push(out / ch);
        }
        if ch_mult.is_empty() {
            bail!(
                "{}: missing key `encoder.down.0.block.0.conv1.weight`",
                file.display()
            );
        }
        let mut num_res_blocks = 0;
        while map.contains_key(&format!(
            "encoder.down.0.block.{num_res_blocks}.conv1.weight"
        )) {
            num_res_blocks += 1;
        }
        let last = ch_mult.len() - 1;
        let using_sa = map.contains_key(&format!("encoder.down.{last}.attn.0.qkv.weight"));
        let using_mid_sa = map.contains_key("encoder.mid.attn_1.qkv.weight");
        let mut share_quant_resi = 0;
        while map.contains_key(&format!(
            "quantize.quant_resi.qresi_ls.{share_quant_resi}.weight"
        )) {
            share_quant_resi += 1;
        }
        if share_quant_resi == 0 {
            if map.contains_key("quantize.quant_resi.qresi.weight")
                || map.contains_key("quantize.quant_resi.0.weight")
            {
                bail!(
                    "{}: only the partially shared phi layout (`quantize.quant_resi.qresi_ls.K.*`) is supported",
                    file.display()
                );
            }
            if quant_resi.abs() > 1e-6 {
                bail!(
                    "{}: missing key `quantize.quant_resi.qresi_ls.0.weight`",
                    file.display()
                );
            }
        }
        let cfg = Self {
            vocab_size,
            z_channels,
            ch,
            ch_mult,
            num_res_blocks,
            using_sa,
            using_mid_sa,
            share_quant_resi: share_quant_resi.max(1),
            quant_resi,
            beta: 0.25,
            patch_nums: patch_nums.to_vec(),
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Configuration of the VAR transformer (`VAR` of the reference).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VarConfig {
    /// Number of blocks.
    pub depth: usize,
    /// Width C (64·depth for the released models).
    pub embed_dim: usize,
    /// Attention heads (depth for the released models).
    pub num_heads: usize,
    /// Number of classes; index `num_classes` is the null class.
    pub num_classes: usize,
    /// FFN hidden width = round(C·mlp_ratio).
    pub mlp_hidden: usize,
    /// LayerNorm epsilon (1e-6).
    pub norm_eps: f64,
    /// Cosine attention with learned per-head scale (true for the released models).
    pub attn_l2_norm: bool,
    /// Shared AdaLN (d36).
    pub shared_aln: bool,
    /// Codebook size of the head.
    pub vocab_size: usize,
    /// VQ latent channels (input of `word_embed`).
    pub cvae: usize,
    /// Scale sides.
    pub patch_nums: Vec<usize>,
}

impl VarConfig {
    /// Total tokens L = Σ pn².
    pub fn seq_len(&self) -> usize {
        self.patch_nums.iter().map(|p| p * p).sum()
    }

    /// Reads the configuration from checkpoint shapes. `num_heads` defaults to `depth` (as in
    /// `build_vae_var`) unless given; `scale_mul_1H11` fixes it when present.
    pub fn from_checkpoint(
        map: &HashMap<String, Tensor>,
        file: &Path,
        patch_nums: &[usize],
        num_heads: Option<usize>,
    ) -> Result<Self> {
        check_patch_nums(patch_nums).with_context(|| format!("loading {}", file.display()))?;
        let we = shape_of(map, "word_embed.weight", file)?;
        if we.len() != 2 {
            bail!(
                "{}: key `word_embed.weight` has shape {we:?}, expected [C, Cvae]",
                file.display()
            );
        }
        let (embed_dim, cvae) = (we[0], we[1]);
        let ce = shape_of(map, "class_emb.weight", file)?;
        if ce.len() != 2 || ce[1] != embed_dim || ce[0] < 2 {
            bail!(
                "{}: key `class_emb.weight` has shape {ce:?}, expected [classes+1, {embed_dim}]",
                file.display()
            );
        }
        let num_classes = ce[0] - 1;
        let mut depth = 0;
        while map.contains_key(&format!("blocks.{depth}.attn.mat_qkv.weight")) {
            depth += 1;
        }
        if depth == 0 {
            bail!(
                "{}: missing key `blocks.0.attn.mat_qkv.weight`",
                file.display()
            );
        }
        let attn_l2_norm = map.contains_key("blocks.0.attn.scale_mul_1H11");
        let heads_ckpt = map
            .get("blocks.0.attn.scale_mul_1H11")
            .map(|t| t.dims().get(1).copied().unwrap_or(0));
        let num_heads = match (num_heads, heads_ckpt) {
            (Some(h), Some(hc)) if h != hc => {
                bail!(
                    "{}: key `blocks.0.attn.scale_mul_1H11` has {hc} heads, but {h} were requested",
                    file.display()
                )
            }
            (Some(h), _) => h,
            (None, Some(hc)) => hc,
            (None, None) => depth,
        };
        if num_heads == 0 || embed_dim % num_heads != 0 {
            bail!(
                "{}: width {embed_dim} is not divisible by {num_heads} heads",
                file.display()
            );
        }
        let fc1 = shape_of(map, "blocks.0.ffn.fc1.weight", file)?;
        let mlp_hidden = fc1[0];
        let head = shape_of(map, "head.weight", file)?;
        if head.len() != 2 || head[1] != embed_dim {
            bail!(
                "{}: key `head.weight` has shape {head:?}, expected [vocab, {embed_dim}]",
                file.display()
            );
        }
        let shared_aln = map.contains_key("shared_ada_lin.1.weight");
        let cfg = Self {
            depth,
            embed_dim,
            num_heads,
            num_classes,
            mlp_hidden,
            norm_eps: 1e-6,
            attn_l2_norm,
            shared_aln,
            vocab_size: head[0],
            cvae,
            patch_nums: patch_nums.to_vec(),
        };
        let l = cfg.seq_len();
        let pos = shape_of(map, "pos_1LC", file)?;
        if pos != [1, l, embed_dim] {
            bail!(
                "{}: key `pos_1LC` has shape {pos:?}, expected [1, {l}, {embed_dim}] for patch_nums {:?}",
                file.display(),
                patch_nums
            );
        }
        Ok(cfg)
    }
}
