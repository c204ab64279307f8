//! Seeded random f32 tensors on the CPU for the unit tests (candle's `Tensor::randn` draws from
//! an unseeded generator: a failure could not be replayed).

use candle_core::{Device, Shape, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::Distribution;

/// A tensor of `shape` whose entries, in row-major order, are `draw`'s draws from a ChaCha8
/// generator seeded with `seed`.
fn seeded(
    shape: impl Into<Shape>,
    seed: u64,
    mut draw: impl FnMut(&mut ChaCha8Rng) -> f32,
) -> Tensor {
    let shape = shape.into();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..shape.elem_count()).map(|_| draw(&mut rng)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("the values fill the shape")
}

/// A seeded tensor uniform on `[-half, half)`.
pub(crate) fn uniform(half: f32, shape: impl Into<Shape>, seed: u64) -> Tensor {
    seeded(shape, seed, |rng| rng.random_range(-half..half))
}

/// A seeded `N(0, std²)` tensor.
pub(crate) fn normal(std: f32, shape: impl Into<Shape>, seed: u64) -> Tensor {
    let normal = rand_distr::Normal::new(0.0f32, std).expect("std >= 0");
    seeded(shape, seed, |rng| normal.sample(rng))
}
