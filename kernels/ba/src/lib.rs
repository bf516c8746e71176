//! Dense bundle adjustment (spec §6.4–6.7): Gauss–Newton on SE(3) keyframe poses (world→camera
//! `T_cw`, left update `Exp(ξ)·T`, `ξ = (τ, φ)`) and per-pixel inverse depth on the coarse (1/8)
//! grid, with the depths eliminated by a Schur complement (the depth block is diagonal) and the
//! reduced camera system solved by a dense Cholesky factorisation (faer, f64).
//!
//! State units: coarse pixels for coordinates and intrinsics, inverse depth in 1/world units.
//! Pixel `p = y·w + x` of a keyframe has coordinates `(u, v) = (x, y)`.
//!
//! [`mod@reference`] holds the straightforward solver on the tracking frontend's flat problem layout
//! ([`reference::SchurBa`]), an alternative to [`ba_step`] and its test oracle.

// Small fixed-size index loops (6×6 blocks, 2 coordinates) read more clearly as index loops.
#![allow(clippy::needless_range_loop)]

pub mod distance;
pub mod pgba;
pub mod prior;
pub mod reference;
pub mod reproject;
mod solve;

pub use distance::{frame_distance, frame_distance_directed};
pub use pgba::{
    LoopDetectParams, PgbaError, PgbaOptions, PgbaProblem, PgbaStats, RelPoseFactor,
    loop_candidates, pgba_step, relative_pose_factor, sim3_to_se3,
};
pub use reproject::{
    EdgeGeometry, MIN_DEPTH, PixelJacobian, Sim3PixelJacobian, induced_coords, pixel_jacobian,
    sim3_pixel_jacobian, warp_inverse_depth,
};
pub use solve::{Linearization, SourceBlock, cholesky_solve, huber_weight, linearize};

use hislam_geom::{Se3, Vec6};

/// Pinhole intrinsics of the coarse grid (`K/8`, coarse pixels; spec §0/§2.4).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length along u (coarse pixels).
    pub fx: f64,
    /// Focal length along v (coarse pixels).
    pub fy: f64,
    /// Principal point u (coarse pixels).
    pub cx: f64,
    /// Principal point v (coarse pixels).
    pub cy: f64,
}

impl Intrinsics {
    /// Coarse intrinsics from full-resolution ones: divides all by `factor` (8 in the reference).
    pub fn downscaled(fx: f64, fy: f64, cx: f64, cy: f64, factor: f64) -> Self {
        Intrinsics {
            fx: fx / factor,
            fy: fy / factor,
            cx: cx / factor,
            cy: cy / factor,
        }
    }
}

/// A reprojection factor from keyframe `i` (the source, whose depths are used) into keyframe `j`.
#[derive(Clone, Debug, PartialEq)]
pub struct Edge {
    /// Source keyframe index (into [`BaProblem::poses`]).
    pub i: usize,
    /// Target keyframe index.
    pub j: usize,
    /// Target coordinates in keyframe j (coarse pixels), `h·w`, row-major over i's pixels.
    pub target: Vec<[f32; 2]>,
    /// Confidence per coordinate (u, v), in `[0, 1]`, `h·w`. Non-finite or negative values
    /// switch the pixel off.
    pub weight: Vec<[f32; 2]>,
}

/// The BA state and factors. Poses outside `[t0, t1)` of [`BaOptions`] stay fixed.
#[derive(Clone, Debug, PartialEq)]
pub struct BaProblem {
    /// Grid height (coarse pixels).
    pub h: usize,
    /// Grid width (coarse pixels).
    pub w: usize,
    /// Coarse intrinsics, shared by all keyframes.
    pub intrinsics: Intrinsics,
    /// Keyframe poses, world→camera `T_cw`.
    pub poses: Vec<Se3>,
    /// Inverse depth per keyframe (1/world units), `h·w` each, row-major.
    pub disps: Vec<Vec<f32>>,
    /// Depth damping `η` per keyframe and pixel (`h·w` each), added to the depth block:
    /// use [`damping_from_operator`] on the flow operator's output.
    pub eta: Vec<Vec<f32>>,
    /// Reprojection factors.
    pub edges: Vec<Edge>,
    /// Optional aligned prior inverse depth per keyframe (same units as `disps`; empty, or one
    /// entry per keyframe that is empty or `h·w`; invalid values: no prior at that pixel), used
    /// as the target of the prior term `α (d − a)²` when [`BaOptions::prior_weight`] `> 0`
    /// (sensor depth: the RGB-D mode). Monocular priors go through [`prior::jdsa_step`] instead.
    pub prior: Vec<Vec<f32>>,
}

/// Depth damping `η = 0.2·η_net + 1e-7` from the flow operator's damping output (spec §6.5).
pub fn damping_from_operator(eta_net: f32) -> f32 {
    0.2 * eta_net + 1e-7
}

/// Solver settings. Defaults: the initialisation/frontend damping of spec §6.6 (ε = 0.1, λ = 1e-4,
/// 2 iterations) with only pose 0 fixed (`t0 = 1`, the initialisation gauge); set `t0` per call
/// site (frontend: `max(2, oldest active source + 1)`; global BA: 10).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BaOptions {
    /// First optimised pose; poses `< t0` are fixed (gauge).
    pub t0: usize,
    /// One past the last optimised pose; `None` means all poses from `t0` on.
    pub t1: Option<usize>,
    /// Gauss–Newton iterations per call (Jacobians recomputed each time, targets fixed).
    pub iterations: usize,
    /// Constant added to the diagonal of the reduced system (`ε`).
    pub eps: f64,
    /// Relative damping of the reduced system's diagonal (`λ`).
    pub lambda: f64,
    /// Weight scale: `ω = weight_scale · w` (spec: 0.001).
    pub weight_scale: f64,
    /// Lower bound on inverse depth after each update (spec: 0.001).
    pub disp_min: f32,
    /// Huber threshold on each pixel's reprojection residual (coarse px): residuals beyond it
    /// are down-weighted by `huber / |r|` (iteratively reweighted least squares), so that wrong
    /// matches the flow operator is confident about cannot pull the poses. `0`: plain least
    /// squares, as the reference (whose learned weights are calibrated).
    pub huber: f64,
    /// Optional upper bound on inverse depth (spec: 10 after PGBA; none in local BA).
    pub disp_max: Option<f32>,
    /// Motion-only: depths are fixed, only poses move (trajectory filler).
    pub motion_only: bool,
    /// Reproduce the reference's back-substitution quirk (spec §6.5 [BUG?]): the first free pose's
    /// update is left out of `Eᵀ Δξ`. Off by default; only for comparisons with the reference.
    pub compat_skip_first_pose_backsub: bool,
    /// Weight `α` of the prior term (against `ω = weight_scale·w`); 0: no prior term.
    pub prior_weight: f64,
}

impl Default for BaOptions {
    fn default() -> Self {
        BaOptions {
            t0: 1,
            t1: None,
            iterations: 2,
            eps: 0.1,
            lambda: 1e-4,
            weight_scale: 0.001,
            disp_min: 0.001,
            huber: 0.0,
            disp_max: None,
            motion_only: false,
            compat_skip_first_pose_backsub: false,
            prior_weight: 0.0,
        }
    }
}

/// What one [`ba_step`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BaStats {
    /// Gauss–Newton iterations run.
    pub iterations: usize,
    /// Weighted cost `Σ ω r²` before the first update.
    pub initial_cost: f64,
    /// Weighted cost after the last update.
    pub final_cost: f64,
    /// Pixels (edge × pixel) with `z ≥ MIN_DEPTH` and non-zero weight in the last linearisation.
    pub valid_pixels: usize,
    /// Pixels switched off because their target or weight was not finite.
    pub nonfinite_inputs: usize,
    /// Iterations in which the Cholesky factorisation failed (the pose update was then zero).
    pub solve_failures: usize,
    /// Largest `‖Δξ‖` of a pose in the last iteration.
    pub max_pose_step: f64,
    /// Largest `|Δd|` in the last iteration (before clamping).
    pub max_disp_step: f64,
}

/// Invalid BA input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BaError {
    /// Per-keyframe arrays disagree with the pose count.
    #[error("{what} has {got} keyframes but there are {poses} poses")]
    KeyframeCount {
        what: &'static str,
        got: usize,
        poses: usize,
    },
    /// An array has the wrong number of pixels.
    #[error("{what} of {whose} has {got} entries, expected h·w = {expected}")]
    PixelCount {
        what: &'static str,
        whose: String,
        got: usize,
        expected: usize,
    },
    /// An edge refers to a keyframe that does not exist.
    #[error("edge {edge} ({i} → {j}) refers to a keyframe beyond the {poses} poses")]
    EdgeIndex {
        edge: usize,
        i: usize,
        j: usize,
        poses: usize,
    },
    /// A pose, inverse depth or damping value is not finite (or damping negative).
    #[error("{what} of keyframe {keyframe} is invalid (not finite{extra})")]
    NonFinite {
        what: &'static str,
        keyframe: usize,
        extra: &'static str,
    },
    /// Intrinsics must be finite with positive focal lengths.
    #[error("invalid coarse intrinsics {0:?}")]
    Intrinsics(Intrinsics),
    /// `t0 ≤ t1 ≤ poses` must hold.
    #[error("optimised pose range [{t0}, {t1}) is not within the {poses} poses")]
    Range { t0: usize, t1: usize, poses: usize },
}

impl BaProblem {
    /// Checks sizes, indices and finiteness; called by [`ba_step`].
    pub fn validate(&self, opts: &BaOptions) -> Result<(), BaError> {
        let n = self.poses.len();
        let hw = self.h * self.w;
        check_keyframe_counts(n, self.disps.len(), self.eta.len())?;
        if !self.prior.is_empty() && self.prior.len() != n {
            return Err(BaError::KeyframeCount {
                what: "prior",
                got: self.prior.len(),
                poses: n,
            });
        }
        for (kf, a) in self.prior.iter().enumerate() {
            if !a.is_empty() && a.len() != hw {
                return Err(BaError::PixelCount {
                    what: "prior",
                    whose: format!("keyframe {kf}"),
                    got: a.len(),
                    expected: hw,
                });
            }
        }
        check_intrinsics(&self.intrinsics)?;
        let t1 = opts.t1.unwrap_or(n);
        if opts.t0 > t1 || t1 > n {
            return Err(BaError::Range {
                t0: opts.t0,
                t1,
                poses: n,
            });
        }
        for (kf, p) in self.poses.iter().enumerate() {
            if !p.is_finite() {
                return Err(BaError::NonFinite {
                    what: "pose",
                    keyframe: kf,
                    extra: "",
                });
            }
        }
        check_dense(hw, &self.disps, &self.eta, &self.edges)
    }

    /// Weighted cost `Σ_edges Σ_p Σ_c ω_c r_c²` at the current state (`ω = weight_scale · w`).
    pub fn cost(&self, weight_scale: f64) -> f64 {
        self.robust_cost(weight_scale, 0.0)
    }

    /// Robust cost at the current state: each pixel's weighted squared residual `Σ_c ω_c r_c²`
    /// scaled by `ρ(n) / n²`, with `n` the pixel's residual norm (coarse px) and `ρ` the Huber
    /// loss of threshold `huber` (`n²` up to it, `2·huber·n − huber²` beyond): the objective whose
    /// iteratively reweighted least squares [`ba_step`] runs with [`BaOptions::huber`] (IRLS
    /// weight [`huber_weight`]). `huber <= 0`: [`BaProblem::cost`].
    pub fn robust_cost(&self, weight_scale: f64, huber: f64) -> f64 {
        let k = &self.intrinsics;
        let mut total = 0.0;
        for e in &self.edges {
            if e.i >= self.poses.len() || e.j >= self.poses.len() {
                continue;
            }
            let g = EdgeGeometry::new(&self.poses[e.i], &self.poses[e.j]);
            let disp = &self.disps[e.i];
            // Pixel column and row by counters (no integer division per pixel).
            let (mut pu, mut pv) = (0usize, 0usize);
            for p in 0..(self.h * self.w).min(e.target.len()).min(e.weight.len()) {
                let (u, v) = (pu as f64, pv as f64);
                pu += 1;
                if pu == self.w {
                    (pu, pv) = (0, pv + 1);
                }
                let x = g.transform(k, u, v, disp[p] as f64);
                if x[2].is_nan() || x[2] < MIN_DEPTH {
                    continue;
                }
                let uv = reproject::project(k, &x);
                let (t, w) = (e.target[p], e.weight[p]);
                // Without Huber each coordinate is added on its own (the summation order of
                // `cost`, which the frontend's statistics have always used).
                let r = [t[0] as f64 - uv[0], t[1] as f64 - uv[1]];
                let n = (r[0] * r[0] + r[1] * r[1]).sqrt();
                let scale = if huber > 0.0 && n > huber {
                    Some((2.0 * huber * n - huber * huber) / (n * n))
                } else {
                    None
                };
                let mut px_cost = 0.0;
                for c in 0..2 {
                    let wc = w[c] as f64;
                    if wc > 0.0 && r[c].is_finite() {
                        let v = weight_scale * wc * r[c] * r[c];
                        match scale {
                            None => total += v,
                            Some(_) => px_cost += v,
                        }
                    }
                }
                if let Some(s) = scale {
                    total += px_cost * s;
                }
            }
        }
        total
    }
}

/// Runs `opts.iterations` Gauss–Newton iterations on `problem` in place: linearise, Schur
/// complement onto the free poses, damp (`S += ε + λ·diag S`), Cholesky solve, back-substitute the
/// depths exactly (`Δd = C'⁻¹(b − Eᵀ Δξ)`, spec §6.5 [REC]), left-update the poses and clamp the
/// inverse depths. If the factorisation fails the pose update of that iteration is zero (as the
/// reference) and [`BaStats::solve_failures`] counts it.
pub fn ba_step(problem: &mut BaProblem, opts: &BaOptions) -> Result<BaStats, BaError> {
    problem.validate(opts)?;
    let t1 = opts.t1.unwrap_or(problem.poses.len());
    let mut stats = BaStats::default();
    for it in 0..opts.iterations {
        let lin = solve::linearize_unchecked(
            problem,
            opts.t0,
            t1,
            opts.weight_scale,
            opts.huber,
            opts.motion_only,
            opts.prior_weight,
        );
        if it == 0 {
            stats.initial_cost = lin.cost;
        }
        stats.valid_pixels = lin.valid_pixels;
        stats.nonfinite_inputs = lin.nonfinite_inputs;
        let (dxi, ok) = solve::solve_poses(&lin, opts.eps, opts.lambda);
        if !ok {
            stats.solve_failures += 1;
        }
        stats.max_pose_step = 0.0;
        for (l, k) in (opts.t0..t1).enumerate() {
            let xi = Vec6::from_column_slice(&dxi[6 * l..6 * l + 6]);
            stats.max_pose_step = stats.max_pose_step.max(xi.norm());
            problem.poses[k] = problem.poses[k].retract(&xi);
        }
        stats.max_disp_step = 0.0;
        if !opts.motion_only {
            for sb in &lin.sources {
                let disp = &mut problem.disps[sb.keyframe];
                let step =
                    solve::depth_update(sb, &dxi, lin.hw, opts.compat_skip_first_pose_backsub);
                for (d, dd) in disp.iter_mut().zip(step) {
                    stats.max_disp_step = stats.max_disp_step.max(dd.abs());
                    let mut nd = (*d as f64 + dd) as f32;
                    nd = nd.max(opts.disp_min);
                    if let Some(m) = opts.disp_max {
                        nd = nd.min(m);
                    }
                    *d = nd;
                }
            }
        }
        stats.iterations += 1;
    }
    stats.final_cost = problem.cost(opts.weight_scale);
    if opts.iterations == 0 {
        stats.initial_cost = stats.final_cost;
    }
    Ok(stats)
}

/// Both problems' keyframe counts: one inverse-depth map and one damping map per pose.
pub(crate) fn check_keyframe_counts(n: usize, disps: usize, eta: usize) -> Result<(), BaError> {
    for (what, got) in [("disps", disps), ("eta", eta)] {
        if got != n {
            return Err(BaError::KeyframeCount {
                what,
                got,
                poses: n,
            });
        }
    }
    Ok(())
}

/// Finite coarse intrinsics with positive focal lengths.
pub(crate) fn check_intrinsics(k: &Intrinsics) -> Result<(), BaError> {
    if ![k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite()) || k.fx <= 0.0 || k.fy <= 0.0 {
        return Err(BaError::Intrinsics(*k));
    }
    Ok(())
}

/// The dense part shared by BA and PGBA: per keyframe `hw` finite inverse depths and finite,
/// non-negative damping values; per edge valid keyframe indices and `hw` targets and weights.
/// `disps.len()` is the keyframe count ([`check_keyframe_counts`] first).
pub(crate) fn check_dense(
    hw: usize,
    disps: &[Vec<f32>],
    eta: &[Vec<f32>],
    edges: &[Edge],
) -> Result<(), BaError> {
    let n = disps.len();
    for kf in 0..n {
        for (what, arr) in [("disparity", &disps[kf]), ("eta", &eta[kf])] {
            if arr.len() != hw {
                return Err(BaError::PixelCount {
                    what,
                    whose: format!("keyframe {kf}"),
                    got: arr.len(),
                    expected: hw,
                });
            }
        }
        if disps[kf].iter().any(|d| !d.is_finite()) {
            return Err(BaError::NonFinite {
                what: "inverse depth",
                keyframe: kf,
                extra: "",
            });
        }
        if eta[kf].iter().any(|e| !(e.is_finite() && *e >= 0.0)) {
            return Err(BaError::NonFinite {
                what: "depth damping eta",
                keyframe: kf,
                extra: " or negative",
            });
        }
    }
    for (e, edge) in edges.iter().enumerate() {
        if edge.i >= n || edge.j >= n {
            return Err(BaError::EdgeIndex {
                edge: e,
                i: edge.i,
                j: edge.j,
                poses: n,
            });
        }
        for (what, got) in [("target", edge.target.len()), ("weight", edge.weight.len())] {
            if got != hw {
                return Err(BaError::PixelCount {
                    what,
                    whose: format!("edge {e} ({} → {})", edge.i, edge.j),
                    got,
                    expected: hw,
                });
            }
        }
    }
    Ok(())
}
