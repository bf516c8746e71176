//! Depth priors (spec §4, §7): how a keyframe's prior inverse depth `ď` is aligned to the map
//! ([`AlignModel`]), the prior term inside BA (sensor depth, RGB-D mode) and JDSA, the joint depth
//! and scale alignment that runs after BA with the poses fixed (spec §7.1–7.4).
//!
//! Units: inverse depth in the run's inverse world units on the coarse grid; `ď` in the prior's own
//! units (metric for sensor depth, arbitrary for a monocular network); `θ` converts one to the
//! other: the aligned prior is `a(p) = φ(p)·θ` with the basis `φ` of the model.
//!
//! A pixel has a prior when `ď(p)` is finite and `> 0`; every other value means "no prior there".

use crate::solve::{cholesky_solve, linearize_unchecked};
use crate::{BaError, BaOptions, BaProblem};

/// How a prior inverse depth maps onto the map's inverse depth: `a(p) = φ(p)·θ`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AlignModel {
    /// `a = θ₀·ď` with `θ₀` held fixed (a metric prior: sensor depth).
    Fixed,
    /// `a = θ₀·ď`, one scale per keyframe (the ablation's single-scale baseline).
    Scale,
    /// `a = θ₀·ď + θ₁`, scale and shift per keyframe (how relative-depth networks are aligned).
    ScaleShift,
    /// JDSA: `a = ď·B(p; s)`, a 2×2 grid of scales `θ = (s₀₀, s₀₁, s₁₀, s₁₁)` (row, column) at
    /// the image corners, bilinear in between (spec §7.1; x along `u`, y along `v`).
    Grid2x2,
}

impl AlignModel {
    /// Number of free alignment coefficients (0 for [`AlignModel::Fixed`]).
    pub fn free(self) -> usize {
        match self {
            AlignModel::Fixed => 0,
            AlignModel::Scale => 1,
            AlignModel::ScaleShift => 2,
            AlignModel::Grid2x2 => 4,
        }
    }

    /// The basis `φ(p)` at coarse pixel `(u, v)` of a `w × h` grid with prior value `ď`:
    /// `a = Σ φᵢ θᵢ`. Unused entries are 0. Also the Jacobian `∂a/∂θ`.
    pub fn basis(self, u: f64, v: f64, w: usize, h: usize, prior: f64) -> [f64; 4] {
        match self {
            AlignModel::Fixed | AlignModel::Scale => [prior, 0.0, 0.0, 0.0],
            AlignModel::ScaleShift => [prior, 1.0, 0.0, 0.0],
            AlignModel::Grid2x2 => {
                // Spec §7.1: x = u (1 − 1e-6) / (w − 1), y likewise; s₀₀ s₀₁ s₁₀ s₁₁.
                let x = if w > 1 {
                    u * (1.0 - 1e-6) / (w - 1) as f64
                } else {
                    0.0
                };
                let y = if h > 1 {
                    v * (1.0 - 1e-6) / (h - 1) as f64
                } else {
                    0.0
                };
                [
                    prior * (1.0 - x) * (1.0 - y),
                    prior * x * (1.0 - y),
                    prior * (1.0 - x) * y,
                    prior * x * y,
                ]
            }
        }
    }

    /// `θ` such that the aligned prior's median matches the map's: every scale set to
    /// `median(d) / median(ď)` over the pixels with both (spec §7.4), the shift 0. `None` when
    /// fewer than 16 pixels have both.
    pub fn initial(self, disp: &[f32], prior: &[f32]) -> Option<[f64; 4]> {
        let (mut a, mut b): (Vec<f32>, Vec<f32>) = disp
            .iter()
            .zip(prior)
            .filter(|(d, p)| valid(**p) && d.is_finite() && **d > 0.0)
            .map(|(d, p)| (*d, *p))
            .unzip();
        if a.len() < 16 {
            return None;
        }
        let r = median(&mut a) / median(&mut b);
        if !(r.is_finite() && r > 0.0) {
            return None;
        }
        Some(match self {
            AlignModel::Fixed | AlignModel::Scale => [r, 0.0, 0.0, 0.0],
            AlignModel::ScaleShift => [r, 0.0, 0.0, 0.0],
            AlignModel::Grid2x2 => [r; 4],
        })
    }

    /// `θ` after the map's inverse depths were multiplied by `f` (scale normalisation: `f = 1/s`;
    /// a Sim(3) update: `1/s`): every coefficient scales by `f`.
    pub fn rescaled(self, theta: [f64; 4], f: f64) -> [f64; 4] {
        theta.map(|t| t * f)
    }
}

/// Whether a prior value is usable (finite and positive).
#[inline]
pub fn valid(prior: f32) -> bool {
    prior.is_finite() && prior > 0.0
}

fn median(v: &mut [f32]) -> f64 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2] as f64
}

/// The aligned prior `a(p) = φ(p)·θ` of a `w × h` grid, 0 where there is no prior (row-major).
pub fn aligned(model: AlignModel, theta: &[f64; 4], prior: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; prior.len()];
    for (px, (o, &pr)) in out.iter_mut().zip(prior).enumerate() {
        if !valid(pr) {
            continue;
        }
        let phi = model.basis((px % w) as f64, (px / w) as f64, w, h, pr as f64);
        let a: f64 = phi.iter().zip(theta).map(|(p, t)| p * t).sum();
        if a.is_finite() && a > 0.0 {
            *o = a as f32;
        }
    }
    out
}

/// One keyframe's prior in a [`jdsa_step`].
#[derive(Clone, Debug, PartialEq)]
pub struct KeyframePrior {
    /// Index into [`BaProblem::poses`] / `disps`.
    pub keyframe: usize,
    /// Raw prior inverse depth `ď` on the coarse grid (`h·w`; invalid values: no prior).
    pub prior: Vec<f32>,
    /// Alignment coefficients `θ` (updated in place; the first [`AlignModel::free`] move).
    pub theta: [f64; 4],
}

/// Settings of a [`jdsa_step`] (defaults: spec §7.2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JdsaOptions {
    pub model: AlignModel,
    /// Weight `α` of the prior residual against `ω = weight_scale·w` of the reprojection terms
    /// (`mono_depth_alpha`: 0.001 Replica, 0.01 other data).
    pub alpha: f64,
    /// Damping of the alignment block: `H_s += diag(eps + lambda·diag H_s)` (0.1, 1e-4).
    pub eps: f64,
    pub lambda: f64,
    /// Reprojection weighting and robustness, as in the BA call before ([`BaOptions`]).
    pub weight_scale: f64,
    pub huber: f64,
    /// Bounds on inverse depth after the step (spec: 0.001 and 10).
    pub disp_min: f32,
    pub disp_max: f32,
}

impl Default for JdsaOptions {
    fn default() -> Self {
        JdsaOptions {
            model: AlignModel::Grid2x2,
            alpha: 0.01,
            eps: 0.1,
            lambda: 1e-4,
            weight_scale: 0.001,
            huber: 0.0,
            disp_min: 0.001,
            disp_max: 10.0,
        }
    }
}

/// What a [`jdsa_step`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JdsaStats {
    /// `α Σ m r_prior²` over all priors before and after the step.
    pub prior_cost_before: f64,
    pub prior_cost_after: f64,
    /// Keyframes with a prior that took part, and pixels with a prior among them.
    pub keyframes: usize,
    pub prior_pixels: usize,
    /// Alignment systems that could not be factorised (their `θ` kept, depths stepped alone).
    pub solve_failures: usize,
}

/// `α Σ m (d − a)²` of one keyframe.
fn prior_cost(
    model: AlignModel,
    kp: &KeyframePrior,
    disp: &[f32],
    w: usize,
    h: usize,
    alpha: f64,
) -> f64 {
    let a = aligned(model, &kp.theta, &kp.prior, w, h);
    disp.iter()
        .zip(&a)
        .filter(|(_, a)| **a > 0.0)
        .map(|(d, a)| {
            let r = *d as f64 - *a as f64;
            alpha * r * r
        })
        .sum()
}

/// One damped Gauss–Newton step of JDSA (spec §7.2) on the source keyframes of `problem`'s edges,
/// poses fixed: per source keyframe `k` the depth-only reprojection normal equations (`C_p`,
/// `b_p`, with the keyframe's damping `η` only where it has no prior), plus, where a prior is
/// given for `k`, the prior residual `r = d − φ·θ` weighted by `α`, with the alignment block
/// eliminated by a per-keyframe Schur complement (the reduced system is block-diagonal; blocks
/// are keyed by keyframe index, not by `k − k_min` as in the reference, spec §7.2 [REC]). Then
/// `d += Δd`, `θ += Δθ`, and `d` is clamped to `[disp_min, disp_max]` (the reference instead
/// resets `d > 10` to the minimum, i.e. sends a near pixel to infinity).
///
/// A prior whose keyframe is not a source of any edge is left alone. Errors only on an
/// inconsistent problem or priors of the wrong size / keyframe index.
pub fn jdsa_step(
    problem: &mut BaProblem,
    priors: &mut [KeyframePrior],
    opts: &JdsaOptions,
) -> Result<JdsaStats, BaError> {
    let n = problem.poses.len();
    let hw = problem.h * problem.w;
    problem.validate(&BaOptions {
        t0: n,
        t1: Some(n),
        ..BaOptions::default()
    })?;
    for kp in priors.iter() {
        if kp.keyframe >= n {
            return Err(BaError::KeyframeCount {
                what: "prior",
                got: kp.keyframe + 1,
                poses: n,
            });
        }
        if kp.prior.len() != hw {
            return Err(BaError::PixelCount {
                what: "prior",
                whose: format!("keyframe {}", kp.keyframe),
                got: kp.prior.len(),
                expected: hw,
            });
        }
    }
    let (w, h) = (problem.w, problem.h);
    let mut stats = JdsaStats::default();
    for kp in priors.iter() {
        stats.prior_cost_before += prior_cost(
            opts.model,
            kp,
            &problem.disps[kp.keyframe],
            w,
            h,
            opts.alpha,
        );
    }
    let lin = linearize_unchecked(problem, n, n, opts.weight_scale, opts.huber, false, 0.0);
    let nf = opts.model.free();
    for sb in &lin.sources {
        let k = sb.keyframe;
        let kp = priors.iter_mut().find(|p| p.keyframe == k);
        let disp = &mut problem.disps[k];
        let Some(kp) = kp else {
            for px in 0..hw {
                if sb.c[px] > 1e-300 {
                    let nd = disp[px] as f64 + sb.b[px] / sb.c[px];
                    disp[px] = (nd as f32).clamp(opts.disp_min, opts.disp_max);
                }
            }
            continue;
        };
        stats.keyframes += 1;
        let eta = &problem.eta[k];
        // Per pixel: C', w', and the coupling E_p = −α m φ (nf entries).
        let mut cp = vec![0.0f64; hw];
        let mut wp = vec![0.0f64; hw];
        let mut phis = vec![[0.0f64; 4]; hw];
        let mut hs = [[0.0f64; 4]; 4];
        let mut vs = [0.0f64; 4];
        for px in 0..hw {
            let pr = kp.prior[px];
            let (c, b) = (sb.c[px], sb.b[px]);
            if !valid(pr) {
                cp[px] = c;
                wp[px] = b;
                continue;
            }
            stats.prior_pixels += 1;
            let phi = opts
                .model
                .basis((px % w) as f64, (px / w) as f64, w, h, pr as f64);
            let a: f64 = phi.iter().zip(&kp.theta).map(|(p, t)| p * t).sum();
            let r = disp[px] as f64 - a;
            // The operator's damping (already in `c`) applies only where there is no prior
            // (spec §7.2).
            cp[px] = c - eta[px] as f64 + opts.alpha;
            wp[px] = b - opts.alpha * r;
            for i in 0..nf {
                vs[i] += opts.alpha * phi[i] * r;
                for j in 0..nf {
                    hs[i][j] += opts.alpha * phi[i] * phi[j];
                }
            }
            phis[px] = phi;
        }
        // Damp the alignment block, then reduce: A = H_s − Σ E Eᵀ / C', rhs = v_s − Σ E w' / C'.
        let mut dtheta = [0.0f64; 4];
        if nf > 0 {
            for i in 0..nf {
                hs[i][i] += opts.eps + opts.lambda * hs[i][i];
            }
            let mut a = vec![0.0f64; nf * nf];
            let mut rhs = vec![0.0f64; nf];
            for i in 0..nf {
                rhs[i] = vs[i];
                for j in 0..nf {
                    a[i * nf + j] = hs[i][j];
                }
            }
            for px in 0..hw {
                if !valid(kp.prior[px]) || cp[px] <= 1e-300 {
                    continue;
                }
                let q = 1.0 / cp[px];
                let e: [f64; 4] = phis[px].map(|p| -opts.alpha * p);
                for i in 0..nf {
                    rhs[i] -= e[i] * q * wp[px];
                    for j in 0..nf {
                        a[i * nf + j] -= e[i] * q * e[j];
                    }
                }
            }
            match cholesky_solve(nf, &a, &rhs) {
                Some(x) if x.iter().all(|v| v.is_finite()) => dtheta[..nf].copy_from_slice(&x),
                _ => stats.solve_failures += 1,
            }
        }
        for px in 0..hw {
            if cp[px] <= 1e-300 {
                continue;
            }
            let mut num = wp[px];
            if valid(kp.prior[px]) {
                for i in 0..nf {
                    // Eᵀ Δθ with E = −α m φ.
                    num += opts.alpha * phis[px][i] * dtheta[i];
                }
            }
            let nd = disp[px] as f64 + num / cp[px];
            if nd.is_finite() {
                disp[px] = (nd as f32).clamp(opts.disp_min, opts.disp_max);
            }
        }
        for i in 0..nf {
            kp.theta[i] += dtheta[i];
        }
    }
    for kp in priors.iter() {
        stats.prior_cost_after += prior_cost(
            opts.model,
            kp,
            &problem.disps[kp.keyframe],
            w,
            h,
            opts.alpha,
        );
    }
    Ok(stats)
}
