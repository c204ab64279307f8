//! Vectorised f32 math over slices, shared by the model's fused ops and the VAR tokenizer's
//! kernels: a branch-free `exp` (Cephes' polynomial), SiLU, sums and maxima over 16 lanes,
//! compiled for AVX-512F or AVX2 where the CPU has them, and a strided matrix product (the
//! `gemm` crate on slices). The same bits on every x86-64 CPU: the
//! order of the additions is the code's and no fused multiply-adds are formed.

/// Runs one of the modules' kernel bodies compiled for AVX-512F, AVX2 + FMA or the baseline,
/// whichever the CPU has (the same bits on each: no fused multiply-adds are formed). Defined
/// before the modules, which use it.
macro_rules! dispatch {
    ($body:expr, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f")]
            unsafe fn v4($($arg: $ty),*) -> $ret {
                $body($($arg),*)
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn v3($($arg: $ty),*) -> $ret {
                $body($($arg),*)
            }
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the features the function is compiled for.
                return unsafe { v4($($arg),*) };
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                return unsafe { v3($($arg),*) };
            }
        }
        $body($($arg),*)
    }};
}

mod exp;
mod matmul;
mod reduce;
mod rows;
mod sync_ptr;

pub use exp::{exp_in_place, exp_shifted, exp_shifted_sum};
pub use matmul::{matmul, mul_a_b, mul_a_bt, mul_at_b, Dims};
pub use reduce::{max, sum, sum_squares};
pub use rows::{add_row_into, rope_row_into, silu_in_place, swiglu_bias_in_place, swiglu_in_place};
pub use sync_ptr::SyncPtr;
