//! Fused CPU f32 ops with a backward, for the differentiable forward of the language model:
//! the linear layer with its LoRA adapter, RMSNorm, SwiGLU and the rotary embedding.
//!
//! Why: candle's autograd computes the gradient of *both* operands of every product, so each
//! frozen base weight got a full-size weight gradient that was then thrown away, and every op
//! of a composition (RMSNorm is six, RoPE five) adds a node whose gradient is allocated,
//! zeroed and summed. Each op here is one node whose backward computes only the gradients
//! that training uses (the frozen weights, norms and rotary tables are held by the op, not
//! passed as tensors), on slices through `gemm` and the vectorised [`crate::kernels::exp_in_place`].
//!
//! [`enabled`] says when they apply (CPU, f32, `FANTASYVLN_FUSED` not `off`); elsewhere the
//! callers keep the composed candle ops, which the tests compare these against.
//!
//! One file per op family: `linear` (the frozen linear layer and LoRA), `norm` (RMSNorm),
//! `swiglu`, `cross_entropy` (log-softmax and the cross-entropies) and `heads` (split, merge
//! and the rotary embedding); this file holds the switch and what they share.

use crate::kernels::with_f32;
use candle_core::{DType, Result, Tensor};

mod cross_entropy;
mod heads;
mod linear;
mod norm;
mod swiglu;

pub use cross_entropy::{cross_entropy, cross_entropy_composed, linear_cross_entropy, log_softmax};
pub use heads::{merge_heads, rope_heads, rope_heads_composed, split_heads};
pub use linear::{frozen_linear, lora_linear};
pub use norm::{rms_norm, rms_norm_composed};
pub use swiglu::swiglu;

/// Rows per rayon task of the row-wise ops (enough work to pay for a task).
const ROWS_PER_TASK: usize = 64;

/// Elements per rayon task of the element-wise ops.
const ELEMS_PER_TASK: usize = 1 << 14;

/// Whether the fused ops serve a forward on `x` (differentiable or inference): CPU f32, not
/// switched off by `FANTASYVLN_FUSED=off` (for A/B measurements and bisecting). Elsewhere
/// (CUDA, bf16) the composed candle ops run: the fused kernels are CPU-only.
pub fn enabled(x: &Tensor) -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let off = *OFF.get_or_init(|| std::env::var("FANTASYVLN_FUSED").is_ok_and(|v| v == "off"));
    !off && x.device().is_cpu() && x.dtype() == DType::F32
}

fn host_vec(t: &Tensor, what: &str) -> Result<Vec<f32>> {
    with_f32(t, what, |s| s.to_vec())
}

fn out_tensor(v: Vec<f32>, shape: &[usize], like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, shape, like.device())
}

/// What the op files' tests share: the fused-vs-composed and finite-difference checks of an
/// op's values and gradients (their random inputs come from [`crate::test_util`]).
#[cfg(test)]
mod test_util {
    use crate::test_util::uniform;
    use candle_core::{Device, Result, Tensor, Var};

    pub(super) fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        crate::check::max_abs_diff(a, b).unwrap() as f32
    }

    /// Values and the gradients of `sum(w * f(vars))` for each var, through `f`.
    fn run(
        vars: &[Var],
        w: &Tensor,
        f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    ) -> (Tensor, Vec<Tensor>) {
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = f(&ts).unwrap();
        let loss = (&y * w).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let grads = vars
            .iter()
            .map(|v| g.get(v.as_tensor()).expect("a gradient").clone())
            .collect();
        (y, grads)
    }

    /// Fused vs composed: values and every gradient within `tol`, and the gradients carry signal.
    pub(super) fn compare(
        inputs: &[Tensor],
        fused: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        composed: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        tol: f32,
    ) {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let y = composed(
            &vars
                .iter()
                .map(|v| v.as_tensor().clone())
                .collect::<Vec<_>>(),
        )
        .unwrap();
        let w = uniform(1.5, y.dims(), 99);
        let (yf, gf) = run(&vars, &w, fused);
        let (yc, gc) = run(&vars, &w, composed);
        assert_eq!(yf.dims(), yc.dims());
        let d = max_diff(&yf, &yc);
        assert!(d < tol, "values differ by {d}");
        for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
            let d = max_diff(a, b);
            assert!(d < tol, "gradient {i} differs by {d}");
            let size = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            assert!(
                size.to_scalar::<f32>().unwrap() > 1e-3,
                "gradient {i} is zero"
            );
        }
    }

    /// The fused backward of `f` against central finite differences in f64 of its forward, at
    /// every element of every input; `seed` draws the weights of the loss `sum(w * f(inputs))`.
    pub(super) fn finite_differences(
        inputs: &[Tensor],
        f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        seed: u64,
    ) {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let y = f(&vars
            .iter()
            .map(|v| v.as_tensor().clone())
            .collect::<Vec<_>>())
        .unwrap();
        let wt = uniform(1.5, y.dims(), seed);
        let (_, grads) = run(&vars, &wt, f);
        let loss_at = |ts: &[Tensor]| -> f64 {
            (f(ts).unwrap() * &wt)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        for (vi, v) in inputs.iter().enumerate() {
            let base: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
            let got: Vec<f32> = grads[vi].flatten_all().unwrap().to_vec1().unwrap();
            for e in 0..base.len() {
                let h = 1e-2f32;
                let at = |delta: f32| {
                    let mut p = base.clone();
                    p[e] += delta;
                    let mut ts = inputs.to_vec();
                    ts[vi] = Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap();
                    loss_at(&ts)
                };
                let fd = (at(h) - at(-h)) / (2.0 * h as f64);
                let g = got[e] as f64;
                assert!(
                    (fd - g).abs() < 2e-2 * (1.0 + fd.abs()),
                    "seed {seed}, input {vi}, element {e}: finite difference {fd} vs backward {g}"
                );
            }
        }
    }
}
