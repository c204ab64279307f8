//! The decoder's KV cache: every layer's keys and values in a growable buffer, with the
//! content fingerprint of each cached position (for prefix reuse) and the M-RoPE delta.

use anyhow::Result;
use candle_core::Tensor;

/// Positions a KV cache buffer keeps free past what it was allocated for.
const KV_HEADROOM: usize = 64;

/// Keys and values of one layer, stored in a growable buffer `(B, kv_heads, cap, head_dim)`.
#[derive(Debug, Clone)]
struct LayerKv {
    k: Tensor,
    v: Tensor,
}

/// The KV cache of all layers plus the content fingerprint of each cached position (for prefix
/// reuse) and the M-RoPE delta of the cached prompt.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<Option<LayerKv>>,
    pub(crate) len: usize,
    /// Fingerprint of each cached position (token id or image row content).
    pub keys: Vec<u64>,
    /// `rope_delta` of the cached sequence.
    pub rope_delta: i64,
}

impl KvCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }
    /// Number of cached positions.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Keeps only the first `n` positions.
    pub fn truncate(&mut self, n: usize) {
        if n < self.len {
            self.len = n;
            self.keys.truncate(n);
        }
    }
    /// Drops everything.
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    /// Appends one layer's new keys and values after the cached positions; returns that layer's
    /// keys and values of all positions.
    pub(crate) fn append(
        &mut self,
        layer: usize,
        k: &Tensor,
        v: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        if self.layers.len() <= layer {
            self.layers.resize(layer + 1, None);
        }
        let (b, h, l, d) = k.dims4()?;
        let past = self.len;
        let need = past + l;
        let slot = &mut self.layers[layer];
        let cap = slot.as_ref().map(|s| s.k.dim(2)).transpose()?.unwrap_or(0);
        if need > cap {
            // Room for the tokens decoded after a prompt: a prefill's buffer would otherwise
            // be reallocated and copied by the first decode step.
            let new_cap = (need + KV_HEADROOM).max(cap * 2);
            let nk = Tensor::zeros((b, h, new_cap, d), k.dtype(), k.device())?;
            let nv = Tensor::zeros((b, h, new_cap, d), v.dtype(), v.device())?;
            if let (Some(old), true) = (slot.as_ref(), past > 0) {
                nk.slice_set(&old.k.narrow(2, 0, past)?.contiguous()?, 2, 0)?;
                nv.slice_set(&old.v.narrow(2, 0, past)?.contiguous()?, 2, 0)?;
            }
            *slot = Some(LayerKv { k: nk, v: nv });
        }
        let s = slot.as_ref().unwrap();
        s.k.slice_set(&k.contiguous()?, 2, past)?;
        s.v.slice_set(&v.contiguous()?, 2, past)?;
        Ok((s.k.narrow(2, 0, need)?, s.v.narrow(2, 0, need)?))
    }
}
