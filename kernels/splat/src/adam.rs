//! Adam with per-parameter-group learning rates (spec 10.8), deterministic.

use crate::error::{Result, check_len};
use crate::types::{GaussianGrads, Gaussians};

/// Learning rates and Adam constants. `Default` gives the reference online-mapping values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Means, world units per step (reference `position_lr_init * 6.0`).
    pub lr_means: f32,
    /// Colours. The reference optimises `f_dc = (rgb - 0.5) / 0.28209479` at lr 2.5e-3; Adam's
    /// step is invariant to gradient scale, so the same step in RGB is `2.5e-3 * 0.28209479`.
    pub lr_colors: f32,
    /// Opacity logits.
    pub lr_opacity: f32,
    /// Log-scales (reference `scaling_lr * 6.0`).
    pub lr_scales: f32,
    /// Quaternions.
    pub lr_rotations: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr_means: 9.6e-4,
            lr_colors: 2.5e-3 * 0.282_094_8,
            lr_opacity: 0.05,
            lr_scales: 6e-3,
            lr_rotations: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

/// Adam state over a set of Gaussians (first and second moments per parameter, one shared step
/// count as in PyTorch's per-group state after densification).
#[derive(Clone, Debug, Default)]
pub struct Adam {
    pub config: AdamConfig,
    /// Number of steps taken.
    pub step: u64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

const WIDTHS: [usize; 5] = [3, 4, 3, 1, 3];

impl Adam {
    /// Zero moments for `n` Gaussians.
    pub fn new(config: AdamConfig, n: usize) -> Self {
        Self {
            config,
            step: 0,
            m: WIDTHS.iter().map(|w| vec![0.0; w * n]).collect(),
            v: WIDTHS.iter().map(|w| vec![0.0; w * n]).collect(),
        }
    }

    /// Number of Gaussians tracked.
    pub fn len(&self) -> usize {
        self.m.first().map_or(0, |m| m.len() / 3)
    }

    /// True when no Gaussian is tracked.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends zero moments for `n` new Gaussians.
    pub fn push(&mut self, n: usize) {
        for (k, w) in WIDTHS.iter().enumerate() {
            let (lm, lv) = (self.m[k].len(), self.v[k].len());
            self.m[k].resize(lm + w * n, 0.0);
            self.v[k].resize(lv + w * n, 0.0);
        }
    }

    /// Keeps the moments of Gaussians with `keep[i]`, in order.
    pub fn retain(&mut self, keep: &[bool]) {
        for (k, w) in WIDTHS.iter().enumerate() {
            for buf in [&mut self.m[k], &mut self.v[k]] {
                let mut j = 0;
                for (i, &kp) in keep.iter().enumerate() {
                    if kp && (i + 1) * w <= buf.len() {
                        for c in 0..*w {
                            buf[j * w + c] = buf[i * w + c];
                        }
                        j += 1;
                    }
                }
                buf.truncate(j * w);
            }
        }
    }

    /// Resets the moments of Gaussian `i` (e.g. after an opacity reset).
    pub fn reset(&mut self, i: usize) {
        for (k, w) in WIDTHS.iter().enumerate() {
            for c in 0..*w {
                if let Some(v) = self.m[k].get_mut(i * w + c) {
                    *v = 0.0;
                }
                if let Some(v) = self.v[k].get_mut(i * w + c) {
                    *v = 0.0;
                }
            }
        }
    }

    /// One Adam step on all groups. Non-finite gradient entries are treated as 0.
    pub fn step(&mut self, g: &mut Gaussians, grads: &GaussianGrads) -> Result<()> {
        let n = g.len();
        check_len("Adam moments", n, self.len())?;
        check_len("grads.means", n, grads.means.len())?;
        check_len("grads.rotations", n, grads.rotations.len())?;
        check_len("grads.log_scales", n, grads.log_scales.len())?;
        check_len("grads.opacity_logits", n, grads.opacity_logits.len())?;
        check_len("grads.colors", n, grads.colors.len())?;
        self.step += 1;
        let c = self.config;
        let bc1 = 1.0 - (c.beta1 as f64).powi(self.step.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - (c.beta2 as f64).powi(self.step.min(i32::MAX as u64) as i32);
        let lrs = [
            c.lr_means,
            c.lr_rotations,
            c.lr_scales,
            c.lr_opacity,
            c.lr_colors,
        ];
        let params: [&mut [f32]; 5] = [
            g.means.as_flattened_mut(),
            g.rotations.as_flattened_mut(),
            g.log_scales.as_flattened_mut(),
            &mut g.opacity_logits,
            g.colors.as_flattened_mut(),
        ];
        let gr: [&[f32]; 5] = [
            grads.means.as_flattened(),
            grads.rotations.as_flattened(),
            grads.log_scales.as_flattened(),
            &grads.opacity_logits,
            grads.colors.as_flattened(),
        ];
        for (k, p) in params.into_iter().enumerate() {
            let step = (lrs[k] as f64 / bc1) as f32;
            let sq = (1.0 / bc2.sqrt()) as f32;
            for ((x, &g0), (m, v)) in p
                .iter_mut()
                .zip(gr[k])
                .zip(self.m[k].iter_mut().zip(self.v[k].iter_mut()))
            {
                let gv = if g0.is_finite() { g0 } else { 0.0 };
                *m = c.beta1 * *m + (1.0 - c.beta1) * gv;
                *v = c.beta2 * *v + (1.0 - c.beta2) * gv * gv;
                *x -= step * *m / ((*v).sqrt() * sq + c.eps);
            }
        }
        Ok(())
    }
}
