//! The gate and up layers of a SwiGLU MLP in inference on CPU f32, with the biases and the
//! SiLU product in one pass.

use super::linear::linear_vec;
use super::with_f32;
use candle_core::{Result, Tensor};

/// `silu(x Gᵀ + bg) * (x Uᵀ + bu)` for the gate and up layers of a SwiGLU MLP in inference on
/// CPU f32 (see [`linear_infer`]): both products written without a filled destination, then
/// one pass that adds the biases and computes the product into the gate's buffer, with no
/// buffer for the sigmoid. The same arithmetic per element as [`crate::fused::swiglu`] on
/// the two layers' outputs. `None` where [`linear_infer`] does not apply.
///
/// [`linear_infer`]: super::linear_infer
pub fn swiglu_infer(
    gate: &crate::lora::LoraLinear,
    up: &crate::lora::LoraLinear,
    x: &Tensor,
) -> Result<Option<Tensor>> {
    use rayon::prelude::*;
    let Some((mut g, shape)) = linear_vec(gate, x, None, false)? else {
        return Ok(None);
    };
    let Some((u, ushape)) = linear_vec(up, x, None, false)? else {
        return Ok(None);
    };
    if shape != ushape {
        candle_core::bail!("swiglu: gate {shape:?} and up {ushape:?} differ");
    }
    let width = *shape.last().expect("a linear output has a last dimension");
    let biases = swiglu_biases(gate, up, width)?;
    // Whole rows per task (the biases repeat per row), about 2^14 elements each.
    let rows = (1usize << 14).div_ceil(width.max(1)).max(1);
    g.par_chunks_mut(rows * width)
        .zip(u.par_chunks(rows * width))
        .for_each(|(gc, uc)| match &biases {
            Some((bg, bu)) => {
                for (gr, ur) in gc.chunks_mut(width).zip(uc.chunks(width)) {
                    vecmath::swiglu_bias_in_place(gr, ur, bg, bu);
                }
            }
            None => vecmath::swiglu_in_place(gc, uc),
        });
    Ok(Some(Tensor::from_vec(g, shape, x.device())?))
}

/// The gate's and up's biases as host rows of `width` (a missing one as zeros), or `None`
/// when neither layer has one.
fn swiglu_biases(
    gate: &crate::lora::LoraLinear,
    up: &crate::lora::LoraLinear,
    width: usize,
) -> Result<Option<(Vec<f32>, Vec<f32>)>> {
    if gate.bias.is_none() && up.bias.is_none() {
        return Ok(None);
    }
    let host = |b: &Option<Tensor>| -> Result<Vec<f32>> {
        match b {
            Some(b) if b.elem_count() == width => with_f32(b, "swiglu bias", |s| s.to_vec()),
            Some(b) => candle_core::bail!("swiglu: bias {:?} for {width} outputs", b.dims()),
            None => Ok(vec![0f32; width]),
        }
    };
    Ok(Some((host(&gate.bias)?, host(&up.bias)?)))
}
