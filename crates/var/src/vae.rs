//! Encoder and decoder of the VQ-VAE (`models/basic_vae.py` of the reference). Module paths
//! equal the state-dict keys (`encoder.down.0.block.1.conv2.weight`, ...).
//!
//! Every op here has a backward in candle (composed group norm and softmax), so the same code
//! serves inference and the domain-tokenizer training; CPU inference takes the fused
//! convolution, norm and attention kernels of [`crate::conv`], [`crate::norm`] and
//! [`crate::attn`].

use crate::config::VqVaeConfig;
use crate::conv::{Conv2d, Padding};
use crate::norm::Normalize;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};

/// A `Conv2d` with the given kernel, stride and padding.
pub fn conv(
    vb: VarBuilder,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    padding: usize,
) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        padding,
        stride,
        ..Default::default()
    };
    Ok(Conv2d::new(candle_nn::conv2d(cin, cout, k, cfg, vb)?))
}

/// `Normalize(C)`: GroupNorm with 32 groups, eps 1e-6, affine.
fn normalize(vb: VarBuilder, c: usize) -> Result<Normalize> {
    Normalize::new(vb, c)
}

/// `ResnetBlock`: two GN-SiLU-conv3x3 stages and a 1x1 `nin_shortcut` when widths differ.
#[derive(Clone, Debug)]
pub struct ResnetBlock {
    norm1: Normalize,
    conv1: Conv2d,
    norm2: Normalize,
    conv2: Conv2d,
    nin_shortcut: Option<Conv2d>,
}

impl ResnetBlock {
    /// Loads or creates the block under `vb`.
    pub fn new(vb: VarBuilder, cin: usize, cout: usize) -> Result<Self> {
        Ok(Self {
            norm1: normalize(vb.pp("norm1"), cin)?,
            conv1: conv(vb.pp("conv1"), cin, cout, 3, 1, 1)?,
            norm2: normalize(vb.pp("norm2"), cout)?,
            conv2: conv(vb.pp("conv2"), cout, cout, 3, 1, 1)?,
            nin_shortcut: if cin != cout {
                Some(conv(vb.pp("nin_shortcut"), cin, cout, 1, 1, 0)?)
            } else {
                None
            },
        })
    }
}

impl Module for ResnetBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward_silu(x)?)?;
        let h = self.norm2.forward_silu(&h)?;
        // The skip connection is added inside conv2's kernel on the inference path.
        match &self.nin_shortcut {
            Some(s) => self.conv2.forward_add(&h, &s.forward(x)?),
            None => self.conv2.forward_add(&h, x),
        }
    }
}

/// `AttnBlock`: single-head spatial self-attention with a fused `qkv` 1x1 conv.
#[derive(Clone, Debug)]
pub struct AttnBlock {
    norm: Normalize,
    qkv: Conv2d,
    proj_out: Conv2d,
    c: usize,
}

impl AttnBlock {
    /// Loads or creates the block under `vb`.
    pub fn new(vb: VarBuilder, c: usize) -> Result<Self> {
        Ok(Self {
            norm: normalize(vb.pp("norm"), c)?,
            qkv: conv(vb.pp("qkv"), c, 3 * c, 1, 1, 0)?,
            proj_out: conv(vb.pp("proj_out"), c, c, 1, 1, 0)?,
            c,
        })
    }
}

impl Module for AttnBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let qkv = self.qkv.forward(&self.norm.forward(x)?)?;
        let (b, _, h, w) = qkv.dims4()?;
        let c = self.c;
        if let Some(out) = crate::attn::attention(&qkv.reshape((b, 3 * c, h * w))?, c)? {
            return self.proj_out.forward_add(&out.reshape((b, c, h, w))?, x);
        }
        let qkv = qkv.reshape((b, 3, c, h * w))?;
        let q = qkv
            .narrow(1, 0, 1)?
            .squeeze(1)?
            .transpose(1, 2)?
            .contiguous()?; // B,HW,C
        let k = qkv.narrow(1, 1, 1)?.squeeze(1)?.contiguous()?; // B,C,HW
        let v = qkv.narrow(1, 2, 1)?.squeeze(1)?.contiguous()?; // B,C,HW
        let attn = (q.matmul(&k)? * (c as f64).powf(-0.5))?; // B,HWq,HWk
        let attn = candle_nn::ops::softmax(&attn, 2)?;
        let out = v.matmul(&attn.transpose(1, 2)?.contiguous()?)?; // B,C,HWq
        let out = out.reshape((b, c, h, w))?;
        self.proj_out.forward_add(&out, x)
    }
}

/// `Downsample2x`: zero pad right/bottom by one, then a stride-2 3x3 conv without padding.
#[derive(Clone, Debug)]
pub struct Downsample {
    conv: Conv2d,
}

impl Module for Downsample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let pad = Padding {
            bottom: 1,
            right: 1,
            ..Default::default()
        };
        self.conv.forward_padded(x, pad)
    }
}

/// `Upsample2x`: nearest 2x, then a 3x3 conv.
#[derive(Clone, Debug)]
pub struct Upsample {
    conv: Conv2d,
}

impl Module for Upsample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        self.conv.forward(&x.upsample_nearest2d(2 * h, 2 * w)?)
    }
}

/// The resampler that closes a level: loaded under `vb.<NAME>.conv` at a level's channels.
trait Resampler: Sized {
    /// The checkpoint name (`downsample`, `upsample`).
    const NAME: &'static str;
    /// Loads or creates the resampler's conv for `channels` channels.
    fn load(vb: VarBuilder, channels: usize) -> Result<Self>;
}

impl Resampler for Downsample {
    const NAME: &'static str = "downsample";
    fn load(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Self {
            conv: conv(vb, channels, channels, 3, 2, 0)?,
        })
    }
}

impl Resampler for Upsample {
    const NAME: &'static str = "upsample";
    fn load(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Self {
            conv: conv(vb, channels, channels, 3, 1, 1)?,
        })
    }
}

/// One resolution level: residual blocks, optional attention after each, optional resampler.
#[derive(Clone, Debug)]
struct Level<R> {
    blocks: Vec<ResnetBlock>,
    attns: Vec<AttnBlock>,
    resample: Option<R>,
}

impl<R: Resampler> Level<R> {
    /// Loads or creates one level under `vb`: `count` residual blocks `block.i` from
    /// `*block_in` to `block_out` channels (`*block_in` becomes `block_out` after the first),
    /// attention `attn.i` after each when `with_attn`, then the resampler when `resampled`.
    fn new(
        vb: VarBuilder,
        block_in: &mut usize,
        block_out: usize,
        count: usize,
        with_attn: bool,
        resampled: bool,
    ) -> Result<Self> {
        let mut blocks = Vec::with_capacity(count);
        let mut attns = Vec::new();
        for i in 0..count {
            blocks.push(ResnetBlock::new(
                vb.pp("block").pp(i),
                *block_in,
                block_out,
            )?);
            *block_in = block_out;
            if with_attn {
                attns.push(AttnBlock::new(vb.pp("attn").pp(i), block_out)?);
            }
        }
        let resample = if resampled {
            Some(R::load(vb.pp(R::NAME).pp("conv"), *block_in)?)
        } else {
            None
        };
        Ok(Self {
            blocks,
            attns,
            resample,
        })
    }
}

impl<R: Module> Level<R> {
    fn forward(&self, mut h: Tensor) -> Result<Tensor> {
        for (i, b) in self.blocks.iter().enumerate() {
            h = b.forward(&h)?;
            if let Some(a) = self.attns.get(i) {
                h = a.forward(&h)?;
            }
        }
        match &self.resample {
            Some(r) => r.forward(&h),
            None => Ok(h),
        }
    }
}

/// The middle stage: Res, optional Attn, Res.
#[derive(Clone, Debug)]
struct Mid {
    block_1: ResnetBlock,
    attn_1: Option<AttnBlock>,
    block_2: ResnetBlock,
}

impl Mid {
    fn new(vb: VarBuilder, c: usize, sa: bool) -> Result<Self> {
        Ok(Self {
            block_1: ResnetBlock::new(vb.pp("block_1"), c, c)?,
            attn_1: if sa {
                Some(AttnBlock::new(vb.pp("attn_1"), c)?)
            } else {
                None
            },
            block_2: ResnetBlock::new(vb.pp("block_2"), c, c)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.block_1.forward(x)?;
        if let Some(a) = &self.attn_1 {
            h = a.forward(&h)?;
        }
        self.block_2.forward(&h)
    }
}

/// The encoder: image `[B,3,H,W]` in [-1,1] to latent `[B,z,H/16,W/16]`.
#[derive(Clone, Debug)]
pub struct Encoder {
    conv_in: Conv2d,
    down: Vec<Level<Downsample>>,
    mid: Mid,
    norm_out: Normalize,
    conv_out: Conv2d,
}

impl Encoder {
    /// Loads or creates the encoder under `vb` (normally `encoder`).
    pub fn new(vb: VarBuilder, cfg: &VqVaeConfig) -> Result<Self> {
        let ch = cfg.ch;
        let n = cfg.ch_mult.len();
        let conv_in = conv(vb.pp("conv_in"), 3, ch, 3, 1, 1)?;
        let mut down = Vec::with_capacity(n);
        let mut block_in = ch;
        for lvl in 0..n {
            down.push(Level::new(
                vb.pp("down").pp(lvl),
                &mut block_in,
                ch * cfg.ch_mult[lvl],
                cfg.num_res_blocks,
                lvl == n - 1 && cfg.using_sa,
                lvl != n - 1,
            )?);
        }
        Ok(Self {
            conv_in,
            down,
            mid: Mid::new(vb.pp("mid"), block_in, cfg.using_mid_sa)?,
            norm_out: normalize(vb.pp("norm_out"), block_in)?,
            conv_out: conv(vb.pp("conv_out"), block_in, cfg.z_channels, 3, 1, 1)?,
        })
    }
}

impl Module for Encoder {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.conv_in.forward(x)?;
        for lvl in &self.down {
            h = lvl.forward(h)?;
        }
        let h = self.mid.forward(&h)?;
        self.conv_out.forward(&self.norm_out.forward_silu(&h)?)
    }
}

/// The decoder: latent `[B,z,h,w]` to image `[B,3,16h,16w]` (not clamped).
#[derive(Clone, Debug)]
pub struct Decoder {
    conv_in: Conv2d,
    mid: Mid,
    /// Indexed by level (key index); executed from the last to the first.
    up: Vec<Level<Upsample>>,
    norm_out: Normalize,
    conv_out: Conv2d,
}

impl Decoder {
    /// Loads or creates the decoder under `vb` (normally `decoder`).
    pub fn new(vb: VarBuilder, cfg: &VqVaeConfig) -> Result<Self> {
        let ch = cfg.ch;
        let n = cfg.ch_mult.len();
        let mut block_in = ch * cfg.ch_mult[n - 1];
        let conv_in = conv(vb.pp("conv_in"), cfg.z_channels, block_in, 3, 1, 1)?;
        let mid = Mid::new(vb.pp("mid"), block_in, cfg.using_mid_sa)?;
        let mut up: Vec<Option<Level<Upsample>>> = (0..n).map(|_| None).collect();
        for lvl in (0..n).rev() {
            up[lvl] = Some(Level::new(
                vb.pp("up").pp(lvl),
                &mut block_in,
                ch * cfg.ch_mult[lvl],
                cfg.num_res_blocks + 1,
                lvl == n - 1 && cfg.using_sa,
                lvl != 0,
            )?);
        }
        Ok(Self {
            conv_in,
            mid,
            up: up
                .into_iter()
                .map(|l| l.expect("every level built"))
                .collect(),
            norm_out: normalize(vb.pp("norm_out"), block_in)?,
            conv_out: conv(vb.pp("conv_out"), block_in, 3, 3, 1, 1)?,
        })
    }
}

impl Module for Decoder {
    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let mut h = self.mid.forward(&self.conv_in.forward(z)?)?;
        for lvl in self.up.iter().rev() {
            h = lvl.forward(h)?;
        }
        self.conv_out.forward(&self.norm_out.forward_silu(&h)?)
    }
}
