//! CPU f32 building blocks of the fused ops ([`crate::attention`], [`crate::fused`]) and of the
//! inference forward ([`linear_infer`], [`qkv_heads`]): a strided
//! matrix product over slices, the vectorised `exp` and reductions (from the `vecmath` crate),
//! and access to a tensor's f32 storage without a copy.
//!
//! The files: `storage` (a tensor's f32 storage), `linear` (the inference linear layer),
//! `swiglu` (a SwiGLU MLP's gate and up layers), `heads` (the attention heads with RoPE).

mod heads;
mod linear;
mod storage;
mod swiglu;

pub use heads::{heads_infer, qkv_heads, qkv_heads_biased};
pub(crate) use linear::linear_residual;
pub use linear::{linear_infer, linear_infer_unbiased};
pub(crate) use storage::{f32_slice, with_f32, with_f32s};
pub use swiglu::swiglu_infer;

pub(crate) use vecmath::SyncPtr;
pub(crate) use vecmath::{exp_in_place, exp_shifted, exp_shifted_sum, max, sum};
pub(crate) use vecmath::{matmul, mul_a_b, mul_a_bt, mul_at_b};
