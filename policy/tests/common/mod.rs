//! Helpers shared by the policy crate's integration tests.
#![allow(dead_code)]

use candle_core::{Device, Shape, Tensor};

/// N(0, std²) values from a seeded generator, so a batch is the same on every run.
pub fn randn(seed: u64, shape: impl Into<Shape>, std: f32) -> Tensor {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let shape = shape.into();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let normal = Normal::new(0.0f32, std).unwrap();
    let v: Vec<f32> = (0..shape.elem_count()).map(|_| normal.sample(&mut rng)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}
