//! Adam with per-parameter-group learning rates (spec 10.8), deterministic.

use crate::error::{Result, check_len};
use crate::types::{GaussianGrads, GaussianStep, Gaussians};

/// Learning rates and Adam constants. `Default` gives the reference online-mapping values.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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

    /// Applies one change of the parameter layout to the moments (see [`LayoutChange`]).
    pub fn apply_layout(&mut self, change: &LayoutChange) -> Result<()> {
        match change {
            LayoutChange::Append(n) => self.push(*n),
            LayoutChange::Retain(keep) => {
                check_len("Adam retain mask", self.len(), keep.len())?;
                self.retain(keep)
            }
            LayoutChange::Reset(ids) => {
                for &i in ids {
                    if i >= self.len() {
                        return Err(crate::error::SplatError::Invalid(format!(
                            "Adam reset of Gaussian {i} of {}",
                            self.len()
                        )));
                    }
                    self.reset(i);
                }
            }
        }
        Ok(())
    }

    /// One Adam step on all groups. Non-finite gradient entries are treated as 0.
    pub fn step(&mut self, g: &mut Gaussians, grads: &GaussianGrads) -> Result<()> {
        check_len("Adam parameters", self.len(), g.len())?;
        let d = self.delta(grads, 1.0)?;
        g.apply_step(&d)
    }

    /// One Adam step from the gradients alone: advances the moments and returns the step to add
    /// to the parameters (`x += step`; Adam's update does not depend on `x`). `lr_means_factor`
    /// multiplies the means' learning rate (the refinement's decay schedule, spec 11.3; 1
    /// online). Non-finite gradient entries are treated as 0.
    pub fn delta(&mut self, grads: &GaussianGrads, lr_means_factor: f32) -> Result<GaussianStep> {
        let n = self.len();
        check_len("grads.means", n, grads.means.len())?;
        check_len("grads.rotations", n, grads.rotations.len())?;
        check_len("grads.log_scales", n, grads.log_scales.len())?;
        check_len("grads.opacity_logits", n, grads.opacity_logits.len())?;
        check_len("grads.colors", n, grads.colors.len())?;
        self.step += 1;
        let c = self.config;
        let lrs = [
            c.lr_means * lr_means_factor,
            c.lr_rotations,
            c.lr_scales,
            c.lr_opacity,
            c.lr_colors,
        ];
        let gr: [&[f32]; 5] = [
            grads.means.as_flattened(),
            grads.rotations.as_flattened(),
            grads.log_scales.as_flattened(),
            &grads.opacity_logits,
            grads.colors.as_flattened(),
        ];
        let mut out: [Vec<f32>; 5] = std::array::from_fn(|k| vec![0.0; WIDTHS[k] * n]);
        for k in 0..5 {
            adam_update(
                &c,
                self.step,
                lrs[k],
                gr[k],
                &mut self.m[k],
                &mut self.v[k],
                &mut out[k],
            );
        }
        let [means, rotations, log_scales, opacity_logits, colors] = out;
        Ok(GaussianStep {
            means: chunks(means),
            rotations: chunks(rotations),
            log_scales: chunks(log_scales),
            opacity_logits,
            colors: chunks(colors),
        })
    }
}

fn chunks<const W: usize>(v: Vec<f32>) -> Vec<[f32; W]> {
    v.chunks_exact(W)
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect()
}

/// The Adam update of one parameter array: advances the moments `m`, `v` with the gradients
/// `g` (non-finite entries count as 0) and writes the step `-lr m̂ / (sqrt(v̂) + eps)` to `out`
/// (`step` is the 1-based step count of the bias corrections).
fn adam_update(
    c: &AdamConfig,
    step: u64,
    lr: f32,
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    out: &mut [f32],
) {
    let bc1 = 1.0 - (c.beta1 as f64).powi(step.min(i32::MAX as u64) as i32);
    let bc2 = 1.0 - (c.beta2 as f64).powi(step.min(i32::MAX as u64) as i32);
    let s = (lr as f64 / bc1) as f32;
    let sq = (1.0 / bc2.sqrt()) as f32;
    for ((o, &g0), (m, v)) in out.iter_mut().zip(g).zip(m.iter_mut().zip(v.iter_mut())) {
        let gv = if g0.is_finite() { g0 } else { 0.0 };
        *m = c.beta1 * *m + (1.0 - c.beta1) * gv;
        *v = c.beta2 * *v + (1.0 - c.beta2) * gv * gv;
        *o = -(s * *m / ((*v).sqrt() * sq + c.eps));
    }
}

/// A change of the Gaussians' layout (which Gaussian sits at which index) that an optimiser
/// holding per-Gaussian state must follow, in the order it happened.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Debug, PartialEq)]
pub enum LayoutChange {
    /// `n` Gaussians were appended (zero moments).
    Append(usize),
    /// Only the Gaussians with `keep[i]` remain, in order.
    Retain(Vec<bool>),
    /// The state of these Gaussians restarts from zero (e.g. after an opacity reset).
    Reset(Vec<usize>),
}

/// Adam over a small vector with its own step count and a learning rate per entry (one
/// keyframe's pose increment and exposure in the joint refinement, spec 11.3).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VecAdam {
    pub step: u64,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl VecAdam {
    /// Zero moments for `n` values.
    pub fn new(n: usize) -> Self {
        Self {
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// One step: returns the increment of each value (`lrs[i]` is value `i`'s learning rate;
    /// `c`'s own learning rates are not used).
    pub fn delta(&mut self, c: &AdamConfig, grads: &[f32], lrs: &[f32]) -> Result<Vec<f32>> {
        check_len("VecAdam grads", self.m.len(), grads.len())?;
        check_len("VecAdam learning rates", self.m.len(), lrs.len())?;
        self.step += 1;
        let mut out = vec![0.0; grads.len()];
        for i in 0..grads.len() {
            adam_update(
                c,
                self.step,
                lrs[i],
                &grads[i..=i],
                &mut self.m[i..=i],
                &mut self.v[i..=i],
                &mut out[i..=i],
            );
        }
        Ok(out)
    }
}
