//! Random weights (for benchmarks and plumbing tests only: a random network predicts nothing).
//!
//! Deterministic from a seed (SplitMix64, no `rand` dependency): uniform weights of scale
//! `1 / sqrt(fan_in)`, norm scales near 1, small biases, and a last bias of +1 so that the final
//! ReLU does not zero the whole output (the same recipe as tools/depth_anything_reference.py,
//! not the same numbers).

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use crate::{Config, Result};

struct SplitMix64(u64);

impl SplitMix64 {
    /// Uniform in `[-1, 1)`.
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Every tensor of `cfg` (original key layout), random, on the CPU.
pub fn random_weights(cfg: &Config, seed: u64) -> Result<HashMap<String, Tensor>> {
    let mut rng = SplitMix64(seed);
    let mut out = HashMap::new();
    for (k, shape) in cfg.weight_shapes() {
        let n: usize = shape.iter().product();
        let mut v: Vec<f32> = (0..n).map(|_| rng.next()).collect();
        let scale_add =
            |v: &mut Vec<f32>, s: f32, a: f32| v.iter_mut().for_each(|x| *x = *x * s + a);
        if k.ends_with("cls_token") || k.ends_with("pos_embed") {
            scale_add(&mut v, 0.5, 0.0);
        } else if k.ends_with(".gamma") {
            scale_add(&mut v, 0.2, 0.5);
        } else if shape.len() == 1 && k.contains("norm") && k.ends_with("weight") {
            scale_add(&mut v, 0.1, 1.0);
        } else if shape.len() == 1 {
            let last = k == "depth_head.scratch.output_conv2.2.bias";
            scale_add(&mut v, 0.1, if last { 1.0 } else { 0.0 });
        } else {
            let fan_in: usize = shape[1..].iter().product();
            scale_add(&mut v, 1.0 / (fan_in as f32).sqrt(), 0.0);
        }
        out.insert(k, Tensor::from_vec(v, shape, &Device::Cpu)?);
    }
    Ok(out)
}
