//! The vision tower `Qwen2_5_VisionTransformerPretrainedModel` (checkpoint prefix `visual.`):
//! patch embedding (Conv3d with kernel == stride, computed as a matmul), 2-D rotary embedding,
//! window attention with the window reordering and `cu_window_seqlens`, full-attention blocks,
//! RMSNorm, SwiGLU MLP with bias, and the PatchMerger (exact-erf GELU).

use crate::attention::{self, AttnSpans};
use crate::config::VisionConfig;
use crate::lora::{linear, LoraLinear};
use crate::ops::{self, ForwardMode};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

/// One image's grid in patches: `[t, h, w]` (`image_grid_thw` row).
pub type Grid = [usize; 3];

/// Window layout of a set of images, in patch units, exactly as HF `get_window_index`.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowLayout {
    /// Merged-token order after reordering: entry k is the raster index of the k-th token.
    pub window_index: Vec<usize>,
    /// Window boundaries in patches (deduplicated), starting at 0.
    pub cu_window_seqlens: Vec<usize>,
    /// Per-frame full-attention boundaries in patches, starting at 0.
    pub cu_seqlens: Vec<usize>,
}

/// Computes the window index, window boundaries and per-frame boundaries for `grids`.
pub fn window_layout(grids: &[Grid], cfg: &VisionConfig) -> WindowLayout {
    let merge = cfg.spatial_merge_size;
    let unit = cfg.merge_unit();
    let ws = cfg.window_size / merge / cfg.patch_size;
    let mut window_index = Vec::new();
    let mut cu_win = vec![0usize];
    let mut cu_full = vec![0usize];
    let mut offset = 0usize;
    for &[t, h, w] in grids {
        let (lh, lw) = (h / merge, w / merge);
        let (ph, pw) = (ws - lh % ws, ws - lw % ws);
        let (nwh, nww) = ((lh + ph) / ws, (lw + pw) / ws);
        for tt in 0..t {
            for wh in 0..nwh {
                for ww in 0..nww {
                    let mut count = 0;
                    for i in 0..ws {
                        for j in 0..ws {
                            let (r, c) = (wh * ws + i, ww * ws + j);
                            if r < lh && c < lw {
                                window_index.push(offset + tt * lh * lw + r * lw + c);
                                count += 1;
                            }
                        }
                    }
                    let last = *cu_win.last().unwrap();
                    cu_win.push(last + count * unit);
                }
            }
            let last = *cu_full.last().unwrap();
            cu_full.push(last + h * w);
        }
        offset += t * lh * lw;
    }
    cu_win.dedup();
    WindowLayout {
        window_index,
        cu_window_seqlens: cu_win,
        cu_seqlens: cu_full,
    }
}

/// Per-patch `(h, w)` rotary coordinates in the processor's row order (merge blocks contiguous).
pub fn rot_pos_ids(grids: &[Grid], merge: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for &[t, h, w] in grids {
        for _ in 0..t {
            for br in 0..h / merge {
                for bc in 0..w / merge {
                    for i in 0..merge {
                        for j in 0..merge {
                            out.push((br * merge + i, bc * merge + j));
                        }
                    }
                }
            }
        }
    }
    out
}

/// One vision block's attention (`visual.blocks.{i}.attn`).
#[derive(Debug, Clone)]
pub struct VisionAttention {
    /// `attn.qkv`.
    pub qkv: LoraLinear,
    /// `attn.proj`.
    pub proj: LoraLinear,
    num_heads: usize,
}

/// One vision block's SwiGLU MLP (with bias).
#[derive(Debug, Clone)]
pub struct VisionMlp {
    /// `mlp.gate_proj`.
    pub gate_proj: LoraLinear,
    /// `mlp.up_proj`.
    pub up_proj: LoraLinear,
    /// `mlp.down_proj`.
    pub down_proj: LoraLinear,
}

/// One vision block (`visual.blocks.{i}`).
#[derive(Debug, Clone)]
pub struct VisionBlock {
    /// `norm1.weight`.
    pub norm1: Tensor,
    /// `norm2.weight`.
    pub norm2: Tensor,
    /// `attn`.
    pub attn: VisionAttention,
    /// `mlp`.
    pub mlp: VisionMlp,
}

/// The PatchMerger (`visual.merger`).
#[derive(Debug, Clone)]
pub struct PatchMerger {
    /// `ln_q.weight`.
    pub ln_q: Tensor,
    /// `mlp.0`.
    pub mlp0: LoraLinear,
    /// `mlp.2`.
    pub mlp2: LoraLinear,
}

/// The vision tower.
#[derive(Debug, Clone)]
pub struct VisionModel {
    /// `patch_embed.proj` as a linear layer `[hidden, C*T*P*P]` (no bias).
    pub patch_embed: LoraLinear,
    /// `blocks.{i}`.
    pub blocks: Vec<VisionBlock>,
    /// `merger`.
    pub merger: PatchMerger,
    cfg: VisionConfig,
    inv_freq: Vec<f32>,
}

const EPS: f64 = 1e-6;

impl VisionModel {
    /// Loads the tower from `vb` at the checkpoint's `visual` prefix (`patch_embed.proj`,
    /// `blocks.{i}.*`, `merger.*`).
    pub fn load(vb: &VarBuilder, cfg: &VisionConfig) -> Result<Self> {
        let hid = cfg.hidden_size;
        let pe = vb.pp("patch_embed").pp("proj").get(
            (
                hid,
                cfg.in_channels,
                cfg.temporal_patch_size,
                cfg.patch_size,
                cfg.patch_size,
            ),
            "weight",
        )?;
        let patch_embed = LoraLinear::new(pe.reshape((hid, cfg.patch_dim()))?, None);
        let inter = cfg.intermediate_size;
        let mut blocks = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let b = vb.pp("blocks").pp(i);
            let (attn, mlp) = (b.pp("attn"), b.pp("mlp"));
            blocks.push(VisionBlock {
                norm1: b.pp("norm1").get(hid, "weight")?,
                norm2: b.pp("norm2").get(hid, "weight")?,
                attn: VisionAttention {
                    qkv: linear(&attn.pp("qkv"), 3 * hid, hid, true)?,
                    proj: linear(&attn.pp("proj"), hid, hid, true)?,
                    num_heads: cfg.num_heads,
                },
                mlp: VisionMlp {
                    gate_proj: linear(&mlp.pp("gate_proj"), inter, hid, true)?,
                    up_proj: linear(&mlp.pp("up_proj"), inter, hid, true)?,
                    down_proj: linear(&mlp.pp("down_proj"), hid, inter, true)?,
                },
            });
        }
        let mhid = hid * cfg.merge_unit();
        let m = vb.pp("merger");
        let merger = PatchMerger {
            ln_q: m.pp("ln_q").get(hid, "weight")?,
            mlp0: linear(&m.pp("mlp").pp(0), mhid, mhid, true)?,
            mlp2: linear(&m.pp("mlp").pp(2), cfg.out_hidden_size, mhid, true)?,
        };
        let dim = cfg.head_dim() / 2;
        let inv_freq = (0..dim)
            .step_by(2)
            .map(|i| 1.0 / 10000f32.powf(i as f32 / dim as f32))
            .collect();
        Ok(Self {
            patch_embed,
            blocks,
            merger,
            cfg: cfg.clone(),
            inv_freq,
        })
    }

    /// The tower's config.
    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// All linear layers with their hub key paths (`visual.blocks.0.attn.qkv`, ...).
    pub fn linears_mut(&mut self) -> Vec<(String, &mut LoraLinear)> {
        let mut v: Vec<(String, &mut LoraLinear)> =
            vec![("visual.patch_embed.proj".into(), &mut self.patch_embed)];
        for (i, b) in self.blocks.iter_mut().enumerate() {
            let p = format!("visual.blocks.{i}");
            v.push((format!("{p}.attn.qkv"), &mut b.attn.qkv));
            v.push((format!("{p}.attn.proj"), &mut b.attn.proj));
            v.push((format!("{p}.mlp.gate_proj"), &mut b.mlp.gate_proj));
            v.push((format!("{p}.mlp.up_proj"), &mut b.mlp.up_proj));
            v.push((format!("{p}.mlp.down_proj"), &mut b.mlp.down_proj));
        }
        v.push(("visual.merger.mlp.0".into(), &mut self.merger.mlp0));
        v.push(("visual.merger.mlp.2".into(), &mut self.merger.mlp2));
        v
    }

    /// Number of merged tokens an image of grid `g` produces.
    pub fn merged_tokens(&self, g: &Grid) -> usize {
        g[0] * g[1] * g[2] / self.cfg.merge_unit()
    }

    fn check_grids(&self, pixel_values: &Tensor, grids: &[Grid]) -> Result<()> {
        let (rows, cols) = pixel_values
            .dims2()
            .context("pixel_values must be 2-D [patches, C*T*P*P]")?;
        if cols != self.cfg.patch_dim() {
            bail!(
                "pixel_values has {cols} columns, expected {} (C*T*P*P)",
                self.cfg.patch_dim()
            );
        }
        let m = self.cfg.spatial_merge_size;
        let mut total = 0;
        for g in grids {
            if g[0] == 0 || g[1] == 0 || g[2] == 0 || g[1] % m != 0 || g[2] % m != 0 {
                bail!("image_grid_thw row {g:?}: h and w must be positive multiples of {m}");
            }
            total += g[0] * g[1] * g[2];
        }
        if total != rows {
            bail!("pixel_values has {rows} rows but image_grid_thw {grids:?} needs {total}");
        }
        Ok(())
    }

    /// Encodes one image (`pixel_values` `[t*h*w, C*T*P*P]`) into its merged embeddings
    /// `[t*h*w/4, out_hidden]` in raster order. Results per image are independent, so callers
    /// may cache them per frame.
    pub fn encode_image(
        &self,
        pixel_values: &Tensor,
        grid: Grid,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        self.forward(pixel_values, &[grid], mode)
    }

    /// Encodes several images at once (rows of `pixel_values` concatenated in `grids` order);
    /// returns all merged embeddings concatenated, image after image.
    pub fn forward(
        &self,
        pixel_values: &Tensor,
        grids: &[Grid],
        mode: ForwardMode,
    ) -> Result<Tensor> {
        self.check_grids(pixel_values, grids)?;
        let dev = pixel_values.device().clone();
        let unit = self.cfg.merge_unit();
        let dtype = self.patch_embed.weight.dtype();
        let x = pixel_values.to_dtype(dtype)?;
        let x = lin(&self.patch_embed, &x, None, mode)?; // (seq, hid)
        let seq = x.dim(0)?;
        let layout = window_layout(grids, &self.cfg);
        // Patch permutation at merge-unit granularity.
        let perm: Vec<u32> = layout
            .window_index
            .iter()
            .flat_map(|&m| (0..unit).map(move |k| (m * unit + k) as u32))
            .collect();
        let perm_t = Tensor::from_vec(perm.clone(), seq, &dev)?;
        let mut h = x.index_select(&perm_t, 0)?;
        let (cos, sin) = self.rotary(grids, &perm, &dev)?;
        let full = Segments::new(&layout.cu_seqlens, &h);
        let windows = Segments::new(&layout.cu_window_seqlens, &h);
        for (i, blk) in self.blocks.iter().enumerate() {
            let segs = if self.cfg.fullatt_block_indexes.contains(&i) {
                &full
            } else {
                &windows
            };
            h = blk.forward(&h, &cos, &sin, segs, mode)?;
        }
        let merged = self.merger.forward(&h, unit, mode)?;
        // Un-reorder: merged[argsort(window_index)].
        let mut inv = vec![0u32; layout.window_index.len()];
        for (k, &m) in layout.window_index.iter().enumerate() {
            inv[m] = k as u32;
        }
        let inv_t = Tensor::from_vec(inv, layout.window_index.len(), &dev)?;
        Ok(merged.index_select(&inv_t, 0)?)
    }

    /// cos/sin `(seq, 1, head_dim)` in f32 for the reordered patches.
    fn rotary(&self, grids: &[Grid], perm: &[u32], dev: &Device) -> Result<(Tensor, Tensor)> {
        let pos = rot_pos_ids(grids, self.cfg.spatial_merge_size);
        let nf = self.inv_freq.len();
        let hd = self.cfg.head_dim();
        // cos/sin of `c * f` for every coordinate value `c` (rows and columns share them):
        // a few hundred values instead of four per patch, frequency and half.
        let side = pos.iter().map(|&(h, w)| h.max(w) + 1).max().unwrap_or(0);
        let table = |trig: fn(f32) -> f32| -> Vec<f32> {
            (0..side)
                .flat_map(|c| self.inv_freq.iter().map(move |&f| trig(c as f32 * f)))
                .collect()
        };
        let (tc, ts) = (table(f32::cos), table(f32::sin));
        let mut cos = vec![0f32; perm.len() * hd];
        let mut sin = vec![0f32; perm.len() * hd];
        for (row, &p) in perm.iter().enumerate() {
            let (ph, pw) = pos[p as usize];
            let (h, w) = (ph * nf..(ph + 1) * nf, pw * nf..(pw + 1) * nf);
            for half in 0..2 {
                let base = row * hd + half * 2 * nf;
                cos[base..base + nf].copy_from_slice(&tc[h.clone()]);
                sin[base..base + nf].copy_from_slice(&ts[h.clone()]);
                cos[base + nf..base + 2 * nf].copy_from_slice(&tc[w.clone()]);
                sin[base + nf..base + 2 * nf].copy_from_slice(&ts[w.clone()]);
            }
        }
        Ok((
            Tensor::from_vec(cos, (perm.len(), 1, hd), dev)?,
            Tensor::from_vec(sin, (perm.len(), 1, hd), dev)?,
        ))
    }
}

/// The attention segments of one kind of block (windows or whole frames): their boundaries in
/// patches, and the same as key spans for the fused attention where it serves (CPU f32).
struct Segments<'a> {
    cu: &'a [usize],
    spans: Option<AttnSpans>,
}

impl<'a> Segments<'a> {
    fn new(cu: &'a [usize], like: &Tensor) -> Self {
        let spans = crate::fused::enabled(like).then(|| {
            let lengths: Vec<usize> = cu.windows(2).map(|w| w[1] - w[0]).collect();
            AttnSpans::windows(&lengths)
        });
        Self { cu, spans }
    }
}

impl VisionBlock {
    fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        segs: &Segments,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let n = ops::rms_norm(x, &self.norm1, EPS, mode)?;
        let x = match &segs.spans {
            Some(spans) => self.attn.forward_fused(&n, x, cos, sin, spans, mode)?,
            None => (x + self.attn.forward(&n, cos, sin, segs.cu, mode)?)?,
        };
        let n = ops::rms_norm(&x, &self.norm2, EPS, mode)?;
        let gu = ops::swiglu(&self.mlp.gate_proj, &self.mlp.up_proj, &n, mode, |l| {
            lin(l, &n, None, mode)
        })?;
        lin(&self.mlp.down_proj, &gu, Some(&x), mode)
    }
}

/// `residual + l(x)` (or `l(x)`): the bias and residual fused into the product in inference
/// on CPU f32 ([`crate::kernels::linear_infer`]), [`LoraLinear::forward`] elsewhere.
fn lin(l: &LoraLinear, x: &Tensor, residual: Option<&Tensor>, mode: ForwardMode) -> Result<Tensor> {
    Ok(crate::kernels::linear_residual(
        l,
        x,
        residual,
        mode,
        || l.forward(x),
    )?)
}

impl VisionAttention {
    /// `residual` plus the attention on CPU f32: RoPE with the head split and the window
    /// attention as the fused ops (no score matrix per window, no per-window copies), the heads
    /// merged back in one node.
    fn forward_fused(
        &self,
        x: &Tensor,
        residual: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        spans: &AttnSpans,
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let (seq, hid) = x.dims2()?;
        let nh = self.num_heads;
        let hd = hid / nh;
        if mode == ForwardMode::Inference {
            // One pass from the product's rows to the rotated heads, the bias added there (no
            // copies of the parts, no bias-filled destination for the product).
            let [q, k, v] = match crate::kernels::linear_infer_unbiased(&self.qkv, x)? {
                Some(qkv) => {
                    crate::kernels::qkv_heads_biased(&qkv, self.qkv.bias.as_ref(), nh, cos, sin)?
                }
                None => crate::kernels::qkv_heads(&lin(&self.qkv, x, None, mode)?, nh, cos, sin)?,
            };
            let scale = 1.0 / (hd as f64).sqrt();
            let o = attention::attention_merged_infer(&q, &k, &v, spans, scale)?;
            return lin(&self.proj, &o.squeeze(0)?, Some(residual), mode);
        }
        let qkv = lin(&self.qkv, x, None, mode)?.unsqueeze(0)?; // (1, seq, 3 * hid)
        let (cos, sin) = (cos.reshape((1, seq, hd))?, sin.reshape((1, seq, hd))?);
        let part = |i: usize| qkv.narrow(2, i * hid, hid);
        let q = crate::fused::rope_heads(&part(0)?, nh, &cos, &sin)?;
        let k = crate::fused::rope_heads(&part(1)?, nh, &cos, &sin)?;
        let v = crate::fused::split_heads(&part(2)?, nh)?;
        let o = attention::attention_merged(&q, &k, &v, spans, 1.0 / (hd as f64).sqrt())?;
        lin(&self.proj, &o.squeeze(0)?, Some(residual), mode)
    }

    fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        cu: &[usize],
        mode: ForwardMode,
    ) -> Result<Tensor> {
        let (seq, hid) = x.dims2()?;
        let nh = self.num_heads;
        let hd = hid / nh;
        let dtype = x.dtype();
        let qkv = self.qkv.forward(x)?.reshape((seq, 3, nh, hd))?;
        let rope = |t: Tensor| -> Result<Tensor> {
            let t32 = t.to_dtype(DType::F32)?;
            Ok(ops::apply_rotary(&t32, cos, sin)?.to_dtype(dtype)?)
        };
        let q = rope(qkv.narrow(1, 0, 1)?.squeeze(1)?)?;
        let k = rope(qkv.narrow(1, 1, 1)?.squeeze(1)?)?;
        let v = qkv.narrow(1, 2, 1)?.squeeze(1)?;
        let scale = 1.0 / (hd as f64).sqrt();
        // Group consecutive segments of equal length into one batched attention.
        let mut outs = Vec::new();
        let mut i = 0;
        while i + 1 < cu.len() {
            let len = cu[i + 1] - cu[i];
            let mut j = i + 1;
            while j + 1 < cu.len() && cu[j + 1] - cu[j] == len {
                j += 1;
            }
            let n = j - i;
            let start = cu[i];
            let take = |t: &Tensor| -> Result<Tensor> {
                Ok(t.narrow(0, start, n * len)?
                    .reshape((n, len, nh, hd))?
                    .transpose(1, 2)?
                    .contiguous()?)
            };
            let (qs, ks, vs) = (take(&q)?, take(&k)?, take(&v)?);
            let att = (qs.matmul(&ks.t()?)? * scale)?;
            let att =
                ops::softmax_last(&att.to_dtype(ops::upcast(dtype))?, mode)?.to_dtype(dtype)?;
            let o = att.matmul(&vs)?.transpose(1, 2)?.reshape((n * len, hid))?;
            outs.push(o);
            i = j;
        }
        let o = if outs.len() == 1 {
            outs.pop().unwrap()
        } else {
            Tensor::cat(&outs, 0)?
        };
        Ok(self.proj.forward(&o)?)
    }
}

impl PatchMerger {
    fn forward(&self, x: &Tensor, unit: usize, mode: ForwardMode) -> Result<Tensor> {
        let (seq, hid) = x.dims2()?;
        let x = ops::rms_norm(x, &self.ln_q, EPS, mode)?.reshape((seq / unit, hid * unit))?;
        let x = lin(&self.mlp0, &x, None, mode)?.gelu_erf()?;
        lin(&self.mlp2, &x, None, mode)
    }
}

/// Splits concatenated merged embeddings back into per-image tensors.
pub fn split_per_image(embeds: &Tensor, grids: &[Grid], merge_unit: usize) -> Result<Vec<Tensor>> {
    let mut out = Vec::with_capacity(grids.len());
    let mut off = 0;
    for g in grids {
        let n = g[0] * g[1] * g[2] / merge_unit;
        out.push(embeds.narrow(0, off, n)?);
        off += n;
    }
    Ok(out)
}
