//! Loop closure numerics (spec §8, §9): loop candidates by frame distance, relative-pose factors
//! from an edge's final flow targets (§9.1), the Sim(3) pose-graph bundle adjustment with dense
//! reprojection terms (§9.2, exact Sim(3) Jacobians of §9.3) and the Sim(3) → SE(3) conversion
//! with depth rescaling (§9.4).
//!
//! Conventions as in the rest of the crate: poses are world→camera (`T_cw`, `S_cw`), tangents are
//! `(τ, φ)` for SE(3) and `(τ, φ, σ)` for Sim(3) with scale `e^σ`, updates are left
//! (`S ← Exp(ξ)·S`), coordinates in coarse pixels, inverse depth in 1/world units.

use crate::reproject::{EdgeGeometry, MIN_DEPTH, pixel_jacobian, sim3_pixel_jacobian};
use crate::solve::cholesky_solve;
use crate::{BaError, Edge, Intrinsics, frame_distance};
use hislam_geom::{Mat3, Mat7, Se3, Sim3, Vec3, Vec6, Vec7, hat, so3};
use nalgebra::SMatrix;

/// Relative-pose extraction: damping added to the 6×6 Hessian before inversion (spec §6.6).
pub const REL_POSE_DAMPING: f64 = 1e-4;
/// Relative-pose extraction: Gauss–Newton iterations (spec §9.1).
pub const REL_POSE_ITERATIONS: usize = 4;
/// Relative-pose extraction: an edge is kept when more than this fraction of its (pixel, channel)
/// weights exceed [`REL_POSE_MIN_WEIGHT`] (spec §9.1: 0.01).
pub const REL_POSE_MIN_VALID: f64 = 0.01;
/// Relative-pose extraction: weights above this count as valid (spec §9.1: 0.1).
pub const REL_POSE_MIN_WEIGHT: f32 = 0.1;

/// A relative-pose factor `(i, j, T̃_ij, diag Σ)` from an edge that left the active window
/// (spec §9.1): the measured motion camera i → camera j, `T̃_ij ≈ T_j · T_i⁻¹` (world→camera
/// poses), with the diagonal of its covariance in `(τ, φ)` order (world units², rad²).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelPoseFactor {
    /// Source keyframe index.
    pub i: usize,
    /// Target keyframe index.
    pub j: usize,
    /// Measured relative pose `T̃_ij` (camera i → camera j).
    pub rel: Se3,
    /// Diagonal of `Σ_rel = σ² H⁻¹` (paper Eq. 5), `(τ, φ)` order.
    pub var: [f64; 6],
    /// Fraction of (pixel, channel) weights above [`REL_POSE_MIN_WEIGHT`].
    pub valid: f64,
}

impl RelPoseFactor {
    /// Information `Λ = pw · diag(1/σ²_τ, 1/σ²_φ, min_k 1/σ²_k)` (spec §9.2); the 7th (log-scale)
    /// entry reuses the smallest of the six; non-finite entries become 0.
    pub fn information(&self, pose_weight: f64) -> [f64; 7] {
        let mut inf = [0.0; 7];
        for (o, v) in inf.iter_mut().zip(self.var.iter()) {
            let x = 1.0 / v;
            *o = if x.is_finite() { x } else { 0.0 };
        }
        inf[6] = inf[..6].iter().copied().fold(f64::INFINITY, f64::min);
        if !inf[6].is_finite() {
            inf[6] = 0.0;
        }
        inf.map(|x| {
            let y = pose_weight * x;
            if y.is_finite() { y } else { 0.0 }
        })
    }

    /// §9.4: after a PGBA, the stored translation is expressed in the rescaled frame of its
    /// source: `t̃_ij ← t̃_ij / s_i`.
    pub fn rescaled(&self, s_i: f64) -> Self {
        let mut f = *self;
        f.rel.t /= s_i;
        f
    }
}

/// Extracts a relative-pose factor from edge `i → j`'s final targets and weights (spec §9.1 with
/// its [REC]): starting from `T̃_ij = T_j T_i⁻¹`, [`REL_POSE_ITERATIONS`] Gauss–Newton steps on
/// `T̃_ij` alone, each re-projecting keyframe i's pixels (inverse depth `disp_i` fixed) with the
/// current `T̃_ij`; then the variance of paper Eq. 5 from the last step (`V = JΔ − r`,
/// `σ² = Vᵀ W V`, `Σ = σ² H⁻¹`). `None` when too few weights are valid (`v ≤ 0.01`), no pixel
/// projects in front of camera j, or the result is not finite. Sizes are the coarse grid's
/// (`h·w` per array); non-finite weights count as 0.
#[allow(clippy::too_many_arguments)]
pub fn relative_pose_factor(
    i: usize,
    j: usize,
    ti: &Se3,
    tj: &Se3,
    disp_i: &[f32],
    target: &[[f32; 2]],
    weight: &[[f32; 2]],
    k: &Intrinsics,
    h: usize,
    w: usize,
) -> Option<RelPoseFactor> {
    let hw = h * w;
    if disp_i.len() != hw || target.len() != hw || weight.len() != hw || hw == 0 {
        return None;
    }
    let clean = |x: f32| if x.is_finite() && x > 0.0 { x } else { 0.0 };
    let above = weight
        .iter()
        .map(|wc| {
            (clean(wc[0]) > REL_POSE_MIN_WEIGHT) as usize
                + (clean(wc[1]) > REL_POSE_MIN_WEIGHT) as usize
        })
        .sum::<usize>();
    let valid = above as f64 / (2 * hw) as f64;
    if valid <= REL_POSE_MIN_VALID {
        return None;
    }
    let mut rel = tj.compose(&ti.inverse());
    let ident = Se3::identity();
    let mut last: Option<(Vec6, SMatrix<f64, 6, 6>, f64)> = None;
    for _ in 0..REL_POSE_ITERATIONS {
        let g = EdgeGeometry::new(&ident, &rel);
        let mut hm = SMatrix::<f64, 6, 6>::zeros();
        let mut gv = Vec6::zeros();
        let mut rows: Vec<([f64; 6], f64, f64)> = Vec::new();
        let mut n = 0usize;
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let Some(pj) = pixel_jacobian(&g, k, x as f64, y as f64, disp_i[p] as f64) else {
                    continue;
                };
                for c in 0..2 {
                    let wc = 0.001 * clean(weight[p][c]) as f64;
                    let r = target[p][c] as f64 - pj.uv[c];
                    if wc == 0.0 || !r.is_finite() {
                        continue;
                    }
                    let jr = Vec6::from_row_slice(&pj.jj[c]);
                    hm += jr * jr.transpose() * wc;
                    gv += jr * (wc * r);
                    rows.push((pj.jj[c], r, wc));
                }
                n += 1;
            }
        }
        if n == 0 {
            return None;
        }
        hm += SMatrix::<f64, 6, 6>::identity() * REL_POSE_DAMPING;
        let hinv = hm.try_inverse()?;
        let delta = hinv * gv;
        // V = J Δ − r, σ² = Vᵀ W V (not divided by the redundancy, as the reference).
        let sigma2: f64 = rows
            .iter()
            .map(|(jr, r, wc)| {
                let v: f64 = jr.iter().zip(delta.iter()).map(|(a, b)| a * b).sum::<f64>() - r;
                wc * v * v
            })
            .sum();
        rel = Se3::exp(&delta).compose(&rel);
        last = Some((delta, hinv, sigma2));
    }
    let (_, hinv, sigma2) = last?;
    let mut var = [0.0; 6];
    for (a, v) in var.iter_mut().enumerate() {
        *v = sigma2 * hinv[(a, a)];
    }
    if !rel.is_finite() || var.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(RelPoseFactor {
        i,
        j,
        rel,
        var,
        valid,
    })
}

/// `ad(ξ)` of sim(3), `ξ = (τ, φ, σ)`: `[[[φ]× + σI, [τ]×, −τ], [0, [φ]×, 0], [0, 0, 0]]`, so that
/// `ad(ξ₁) ξ₂` is the Lie bracket `[ξ₁, ξ₂]`.
pub fn sim3_ad(xi: &Vec7) -> Mat7 {
    let tau = Vec3::new(xi[0], xi[1], xi[2]);
    let phi = Vec3::new(xi[3], xi[4], xi[5]);
    let mut a = Mat7::zeros();
    a.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(hat(&phi) + Mat3::identity() * xi[6]));
    a.fixed_view_mut::<3, 3>(0, 3).copy_from(&hat(&tau));
    a.fixed_view_mut::<3, 1>(0, 6).copy_from(&(-tau));
    a.fixed_view_mut::<3, 3>(3, 3).copy_from(&hat(&phi));
    a
}

/// Left Jacobian of Sim(3), `J_l(ξ) = Σ_n ad(ξ)ⁿ/(n+1)!`, so that
/// `Exp(ξ + δ) ≈ Exp(J_l(ξ) δ) · Exp(ξ)`. Evaluated exactly (no series truncation) as a block of
/// the matrix exponential of `[[ad ξ, I], [0, 0]]` (Padé, as the Sim(3) `W` matrix).
pub fn sim3_left_jacobian(xi: &Vec7) -> Mat7 {
    let mut g = SMatrix::<f64, 14, 14>::zeros();
    g.fixed_view_mut::<7, 7>(0, 0).copy_from(&sim3_ad(xi));
    g.fixed_view_mut::<7, 7>(0, 7).copy_from(&Mat7::identity());
    g.exp().fixed_view::<7, 7>(0, 7).into_owned()
}

/// Residual `e = Log_Sim3(T̃_ij · S_i · S_j⁻¹)` of a relative-pose factor (`T̃_ij` lifted with
/// scale 1) and its analytic Jacobians with respect to left perturbations `Exp(δ)·S_i` and
/// `Exp(δ)·S_j`: `∂e/∂δ_i = J_l(e)⁻¹ Ad(T̃_ij)`, `∂e/∂δ_j = −J_l(e)⁻¹ Ad(E)` with
/// `E = T̃_ij S_i S_j⁻¹`. `None` if `J_l(e)` is singular (never for rotation angles below π).
pub fn rel_pose_residual(rel: &Se3, si: &Sim3, sj: &Sim3) -> Option<(Vec7, Mat7, Mat7)> {
    let tr = Sim3::from_se3(rel);
    let e_g = tr.compose(si).compose(&sj.inverse());
    let e = e_g.log();
    let jinv = sim3_left_jacobian(&e).try_inverse()?;
    let ji = jinv * tr.adjoint();
    let jj = -(jinv * e_g.adjoint());
    Some((e, ji, jj))
}

/// The Sim(3) PGBA state and factors (spec §9.2). Poses `< t0` of [`PgbaOptions`] are fixed.
#[derive(Clone, Debug, PartialEq)]
pub struct PgbaProblem {
    /// Grid height (coarse pixels).
    pub h: usize,
    /// Grid width (coarse pixels).
    pub w: usize,
    /// Coarse intrinsics, shared by all keyframes.
    pub intrinsics: Intrinsics,
    /// Keyframe poses, world→camera similarities `S_cw` (start from [`Sim3::from_se3`]).
    pub poses: Vec<Sim3>,
    /// Inverse depth per keyframe (1/world units), `h·w` each; only sources of `edges` move.
    pub disps: Vec<Vec<f32>>,
    /// Depth damping `η` per keyframe and pixel (`h·w` each; see [`crate::damping_from_operator`]).
    pub eta: Vec<Vec<f32>>,
    /// Reprojection factors (loop edges both ways, active and selected inactive edges).
    pub edges: Vec<Edge>,
    /// Relative-pose factors.
    pub rel: Vec<RelPoseFactor>,
}

/// PGBA settings (spec §6.6: ε = 1e-3, λ = 1e-5, 2 iterations; pw = 1e-3; depth in [0.001, 10]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PgbaOptions {
    /// First optimised pose; poses `< t0` are fixed (spec: `max(8, min edge endpoint + 1)`).
    pub t0: usize,
    /// Gauss–Newton iterations per call (targets fixed).
    pub iterations: usize,
    /// Constant added to the reduced system's diagonal.
    pub eps: f64,
    /// Relative damping of the reduced system's diagonal.
    pub lambda: f64,
    /// Reprojection weight scale `ω = weight_scale · w` (0.001).
    pub weight_scale: f64,
    /// Relative-pose information scale `pw` (1e-3).
    pub pose_weight: f64,
    /// Inverse-depth lower bound after each update.
    pub disp_min: f32,
    /// Inverse-depth upper bound after each update.
    pub disp_max: f32,
    /// A call whose final cost exceeds its initial cost by more than this fraction is rejected.
    pub max_cost_rise: f64,
}

impl Default for PgbaOptions {
    fn default() -> Self {
        PgbaOptions {
            t0: 1,
            iterations: 2,
            eps: 1e-3,
            lambda: 1e-5,
            weight_scale: 0.001,
            pose_weight: 1e-3,
            disp_min: 0.001,
            disp_max: 10.0,
            max_cost_rise: 1e-6,
        }
    }
}

/// What one [`pgba_step`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PgbaStats {
    /// Iterations run.
    pub iterations: usize,
    /// Total cost (reprojection + relative pose) before the first update.
    pub initial_cost: f64,
    /// Total cost after the last update.
    pub final_cost: f64,
    /// Reprojection part of `final_cost`.
    pub reprojection_cost: f64,
    /// Relative-pose part of `final_cost`.
    pub rel_pose_cost: f64,
    /// Largest `‖Δξ‖` of a pose in the last iteration.
    pub max_pose_step: f64,
}

/// Why a PGBA was refused or rolled back. In every case the problem is left as it was given.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PgbaError {
    /// Sizes, indices or values of the input are invalid.
    #[error("invalid PGBA input: {0}")]
    Invalid(#[from] BaError),
    /// A relative-pose factor refers to a keyframe that does not exist.
    #[error(
        "relative-pose factor {factor} ({i} → {j}) refers to a keyframe beyond the {poses} poses"
    )]
    FactorIndex {
        factor: usize,
        i: usize,
        j: usize,
        poses: usize,
    },
    /// The reduced system could not be factorised.
    #[error("PGBA iteration {iteration}: the reduced system is not positive definite")]
    Solve { iteration: usize },
    /// An update produced a non-finite pose, scale or inverse depth.
    #[error("PGBA iteration {iteration}: non-finite {what} at keyframe {keyframe}")]
    NonFinite {
        iteration: usize,
        keyframe: usize,
        what: &'static str,
    },
    /// The cost rose.
    #[error("PGBA iteration {iteration}: cost rose from {before} to {after}")]
    CostRose {
        iteration: usize,
        before: f64,
        after: f64,
    },
}

impl PgbaProblem {
    /// Checks sizes, indices and finiteness.
    pub fn validate(&self, opts: &PgbaOptions) -> Result<(), PgbaError> {
        let n = self.poses.len();
        let hw = self.h * self.w;
        crate::check_keyframe_counts(n, self.disps.len(), self.eta.len())?;
        crate::check_intrinsics(&self.intrinsics)?;
        if opts.t0 > n {
            return Err(BaError::Range {
                t0: opts.t0,
                t1: n,
                poses: n,
            }
            .into());
        }
        for (kf, p) in self.poses.iter().enumerate() {
            if !p.to_data().iter().all(|x| x.is_finite()) || p.s <= 0.0 {
                return Err(BaError::NonFinite {
                    what: "Sim(3) pose",
                    keyframe: kf,
                    extra: " or scale ≤ 0",
                }
                .into());
            }
        }
        crate::check_dense(hw, &self.disps, &self.eta, &self.edges)?;
        for (f, r) in self.rel.iter().enumerate() {
            if r.i >= n || r.j >= n {
                return Err(PgbaError::FactorIndex {
                    factor: f,
                    i: r.i,
                    j: r.j,
                    poses: n,
                });
            }
        }
        Ok(())
    }

    /// Costs `(reprojection, relative pose)` at the current state: `Σ ω r²` over valid pixels
    /// (`ω = weight_scale · w`, non-finite or negative weights off, `z ≥` [`MIN_DEPTH`]) and
    /// `Σ eᵀ Λ e` over the relative-pose factors.
    pub fn cost(&self, opts: &PgbaOptions) -> (f64, f64) {
        let k = &self.intrinsics;
        let mut repro = 0.0;
        for e in &self.edges {
            let (si, sj) = (&self.poses[e.i], &self.poses[e.j]);
            let g = sj.compose(&si.inverse());
            let disp = &self.disps[e.i];
            for y in 0..self.h {
                for x in 0..self.w {
                    let p = y * self.w + x;
                    let xh = g.act_h(&hislam_geom::Vec4::new(
                        (x as f64 - k.cx) / k.fx,
                        (y as f64 - k.cy) / k.fy,
                        1.0,
                        disp[p] as f64,
                    ));
                    if xh.z.is_nan() || xh.z < MIN_DEPTH {
                        continue;
                    }
                    let uv = [k.fx * xh.x / xh.z + k.cx, k.fy * xh.y / xh.z + k.cy];
                    for c in 0..2 {
                        let wc = e.weight[p][c];
                        let r = e.target[p][c] as f64 - uv[c];
                        if wc.is_finite() && wc > 0.0 && r.is_finite() {
                            repro += opts.weight_scale * wc as f64 * r * r;
                        }
                    }
                }
            }
        }
        let mut relc = 0.0;
        for f in &self.rel {
            let tr = Sim3::from_se3(&f.rel);
            let e = tr
                .compose(&self.poses[f.i])
                .compose(&self.poses[f.j].inverse())
                .log();
            let inf = f.information(opts.pose_weight);
            for a in 0..7 {
                relc += inf[a] * e[a] * e[a];
            }
        }
        (repro, relc)
    }
}

/// Runs `opts.iterations` Gauss–Newton iterations of the Sim(3) PGBA (spec §9.2) on a copy of
/// `problem`, and writes the result back only if every iteration stayed finite, the reduced system
/// could be factorised and the final cost did not rise above the initial one by more than
/// [`PgbaOptions::max_cost_rise`]; otherwise `problem` is left untouched and the error says which
/// iteration (and keyframe) failed.
///
/// Each iteration: reprojection terms with [`sim3_pixel_jacobian`] (exact adjoint) and
/// relative-pose terms with the analytic Jacobians of [`rel_pose_residual`] build
/// `[[H, E], [Eᵀ, C]]` over the free poses `[t0, n)` (7 each) and the inverse depths of all edge
/// sources (`C` diagonal, `C' = C + η`); the depths are eliminated (`S = H − E C'⁻¹ Eᵀ`), the
/// reduced system is damped (`S += ε + λ diag S`) and solved by Cholesky; then
/// `Δd = C'⁻¹(b − Eᵀ Δξ)`, `S_k ← Exp(Δξ_k) S_k`, `d ← clamp(d + Δd, disp_min, disp_max)`.
pub fn pgba_step(problem: &mut PgbaProblem, opts: &PgbaOptions) -> Result<PgbaStats, PgbaError> {
    problem.validate(opts)?;
    let mut work = problem.clone();
    let n = work.poses.len();
    let t0 = opts.t0;
    let np = n - t0;
    let dim = 7 * np;
    let hw = work.h * work.w;
    let k = work.intrinsics;
    let (r0, p0) = work.cost(opts);
    let mut stats = PgbaStats {
        initial_cost: r0 + p0,
        ..Default::default()
    };
    // Sources in index order (deterministic), with a slot per source.
    let mut sources: Vec<usize> = work.edges.iter().map(|e| e.i).collect();
    sources.sort_unstable();
    sources.dedup();
    let slot_of = |kf: usize| sources.binary_search(&kf).ok();
    let free = |kf: usize| (kf >= t0).then(|| kf - t0);
    for it in 0..opts.iterations {
        let mut hmat = vec![0.0f64; dim * dim];
        let mut grad = vec![0.0f64; dim];
        // Per source: depth diagonal C, rhs b, and the coupling E_{k,p} (7-vector per free pose k
        // that shares a factor with the pixel), stored per (source, pose) as h·w × 7.
        let mut cdiag = vec![vec![0.0f64; hw]; sources.len()];
        let mut bvec = vec![vec![0.0f64; hw]; sources.len()];
        let mut coupling: Vec<Vec<(usize, Vec<[f64; 7]>)>> = vec![Vec::new(); sources.len()];
        for e in &work.edges {
            let (si, sj) = (work.poses[e.i], work.poses[e.j]);
            let Some(s) = slot_of(e.i) else { continue };
            let (fi, fj) = (free(e.i), free(e.j));
            let mut ci = fi.map(|l| coupling_index(&mut coupling[s], l, hw));
            let mut cj = fj.map(|l| coupling_index(&mut coupling[s], l, hw));
            if e.i == e.j {
                (ci, cj) = (None, None);
            }
            let disp = &work.disps[e.i];
            for y in 0..work.h {
                for x in 0..work.w {
                    let p = y * work.w + x;
                    let Some(jac) =
                        sim3_pixel_jacobian(&si, &sj, &k, x as f64, y as f64, disp[p] as f64)
                    else {
                        continue;
                    };
                    for c in 0..2 {
                        let wraw = e.weight[p][c];
                        let r = e.target[p][c] as f64 - jac.uv[c];
                        if !(wraw.is_finite() && wraw > 0.0 && r.is_finite()) {
                            continue;
                        }
                        let wc = opts.weight_scale * wraw as f64;
                        let (ja, jb, jd) = (&jac.ji[c], &jac.jj[c], jac.jd[c]);
                        if e.i != e.j {
                            add_block(&mut hmat, &mut grad, dim, fi, fi, ja, ja, wc, r);
                            add_block(&mut hmat, &mut grad, dim, fj, fj, jb, jb, wc, r);
                            add_cross(&mut hmat, dim, fi, fj, ja, jb, wc);
                        }
                        cdiag[s][p] += wc * jd * jd;
                        bvec[s][p] += wc * jd * r;
                        if let Some(ci) = ci {
                            let row = &mut coupling[s][ci].1[p];
                            for a in 0..7 {
                                row[a] += wc * ja[a] * jd;
                            }
                        }
                        if let Some(cj) = cj {
                            let row = &mut coupling[s][cj].1[p];
                            for a in 0..7 {
                                row[a] += wc * jb[a] * jd;
                            }
                        }
                    }
                }
            }
        }
        for f in &work.rel {
            let Some((res, ji, jj)) = rel_pose_residual(&f.rel, &work.poses[f.i], &work.poses[f.j])
            else {
                return Err(PgbaError::NonFinite {
                    iteration: it,
                    keyframe: f.j,
                    what: "relative-pose Jacobian",
                });
            };
            let inf = f.information(opts.pose_weight);
            let blocks = [(free(f.i), ji), (free(f.j), jj)];
            for (fa, ja) in &blocks {
                let Some(a) = *fa else { continue };
                for (fb, jb) in &blocks {
                    let Some(b) = *fb else { continue };
                    for r in 0..7 {
                        for c in 0..7 {
                            let mut v = 0.0;
                            for m in 0..7 {
                                v += ja[(m, r)] * inf[m] * jb[(m, c)];
                            }
                            hmat[(7 * a + r) * dim + 7 * b + c] += v;
                        }
                    }
                }
                for r in 0..7 {
                    let mut v = 0.0;
                    for m in 0..7 {
                        v += ja[(m, r)] * inf[m] * res[m];
                    }
                    grad[7 * a + r] -= v;
                }
            }
        }
        // Schur complement of the depths (fixed order: sources, then pose pairs, then pixels).
        let mut cinv = vec![vec![0.0f64; hw]; sources.len()];
        for (s, &kf) in sources.iter().enumerate() {
            let eta = &work.eta[kf];
            for p in 0..hw {
                cinv[s][p] = 1.0 / (cdiag[s][p] + eta[p] as f64 + 1e-12);
            }
            for (la, ea) in &coupling[s] {
                for p in 0..hw {
                    let q = cinv[s][p] * bvec[s][p];
                    for r in 0..7 {
                        grad[7 * la + r] -= ea[p][r] * q;
                    }
                }
                for (lb, eb) in &coupling[s] {
                    for p in 0..hw {
                        let ci = cinv[s][p];
                        if ci == 0.0 {
                            continue;
                        }
                        for r in 0..7 {
                            let er = ea[p][r] * ci;
                            if er == 0.0 {
                                continue;
                            }
                            for c in 0..7 {
                                hmat[(7 * la + r) * dim + 7 * lb + c] -= er * eb[p][c];
                            }
                        }
                    }
                }
            }
        }
        for a in 0..dim {
            let d = hmat[a * dim + a];
            hmat[a * dim + a] = d + opts.eps + opts.lambda * d;
        }
        let dxi = if dim == 0 {
            Vec::new()
        } else {
            cholesky_solve(dim, &hmat, &grad).ok_or(PgbaError::Solve { iteration: it })?
        };
        stats.max_pose_step = 0.0;
        for l in 0..np {
            let xi = Vec7::from_column_slice(&dxi[7 * l..7 * l + 7]);
            stats.max_pose_step = stats.max_pose_step.max(xi.norm());
            let kf = t0 + l;
            let np_ = work.poses[kf].retract(&xi);
            if !np_.to_data().iter().all(|x| x.is_finite()) || np_.s <= 0.0 {
                return Err(PgbaError::NonFinite {
                    iteration: it,
                    keyframe: kf,
                    what: "Sim(3) pose",
                });
            }
            work.poses[kf] = np_;
        }
        for (s, &kf) in sources.iter().enumerate() {
            for p in 0..hw {
                let mut rhs = bvec[s][p];
                for (l, ea) in &coupling[s] {
                    for r in 0..7 {
                        rhs -= ea[p][r] * dxi[7 * l + r];
                    }
                }
                let nd = work.disps[kf][p] as f64 + cinv[s][p] * rhs;
                if !nd.is_finite() {
                    return Err(PgbaError::NonFinite {
                        iteration: it,
                        keyframe: kf,
                        what: "inverse depth",
                    });
                }
                work.disps[kf][p] = (nd as f32).clamp(opts.disp_min, opts.disp_max);
            }
        }
        stats.iterations += 1;
    }
    let (rc, pc) = work.cost(opts);
    stats.reprojection_cost = rc;
    stats.rel_pose_cost = pc;
    stats.final_cost = rc + pc;
    if !stats.final_cost.is_finite() {
        return Err(PgbaError::NonFinite {
            iteration: stats.iterations,
            keyframe: n.saturating_sub(1),
            what: "cost",
        });
    }
    if stats.final_cost > stats.initial_cost * (1.0 + opts.max_cost_rise) {
        return Err(PgbaError::CostRose {
            iteration: stats.iterations,
            before: stats.initial_cost,
            after: stats.final_cost,
        });
    }
    *problem = work;
    Ok(stats)
}

/// Index of free pose `l` in a source's coupling list (appended in first-use order, which follows
/// the edge order: deterministic).
fn coupling_index(list: &mut Vec<(usize, Vec<[f64; 7]>)>, l: usize, hw: usize) -> usize {
    if let Some(ix) = list.iter().position(|(m, _)| *m == l) {
        return ix;
    }
    list.push((l, vec![[0.0; 7]; hw]));
    list.len() - 1
}

/// Block `H_ab += ω J_aᵀ J_b` and gradient `g_a += ω J_aᵀ r` (used with `a = b`, a diagonal block).
#[allow(clippy::too_many_arguments)]
fn add_block(
    hmat: &mut [f64],
    grad: &mut [f64],
    dim: usize,
    fa: Option<usize>,
    fb: Option<usize>,
    ja: &[f64; 7],
    jb: &[f64; 7],
    wc: f64,
    r: f64,
) {
    let (Some(a), Some(b)) = (fa, fb) else {
        return;
    };
    for rr in 0..7 {
        let v = wc * ja[rr];
        for c in 0..7 {
            hmat[(7 * a + rr) * dim + 7 * b + c] += v * jb[c];
        }
        grad[7 * a + rr] += v * r;
    }
}

/// Off-diagonal blocks `H_ab += ω J_aᵀ J_b` and `H_ba` (its transpose) for free poses `a ≠ b`.
fn add_cross(
    hmat: &mut [f64],
    dim: usize,
    fa: Option<usize>,
    fb: Option<usize>,
    ja: &[f64; 7],
    jb: &[f64; 7],
    wc: f64,
) {
    let (Some(a), Some(b)) = (fa, fb) else {
        return;
    };
    for rr in 0..7 {
        for c in 0..7 {
            let v = wc * ja[rr] * jb[c];
            hmat[(7 * a + rr) * dim + 7 * b + c] += v;
            hmat[(7 * b + c) * dim + 7 * a + rr] += v;
        }
    }
}

/// Spec §9.4: converts optimised Sim(3) poses back to SE(3), `T_k = (R_k, t_k / s_k)`, and
/// rescales each keyframe's inverse depth `d_k ← s_k · d_k` (its depth scales by `1/s_k`), so
/// that every pixel's world point `R_kᵀ(X_c − t_k)/s_k` is unchanged. Returns the SE(3) poses and
/// the scales `s_k`. `disps` must have one entry per pose (extra entries are left alone).
pub fn sim3_to_se3(poses: &[Sim3], disps: &mut [Vec<f32>]) -> (Vec<Se3>, Vec<f64>) {
    let mut out = Vec::with_capacity(poses.len());
    let mut scales = Vec::with_capacity(poses.len());
    for (kf, p) in poses.iter().enumerate() {
        out.push(Se3::new(p.rot, p.t / p.s));
        scales.push(p.s);
        if let Some(d) = disps.get_mut(kf) {
            for v in d.iter_mut() {
                *v = (*v as f64 * p.s) as f32;
            }
        }
    }
    (out, scales)
}

/// Loop-closure detection parameters (spec §8), in keyframe counts of this frontend.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopDetectParams {
    /// A candidate must be at least this many keyframes older than the query keyframe (`τ_temp`).
    pub min_age: usize,
    /// Bidirectional frame distance threshold (coarse px, spec `pgba_thresh` = 22).
    pub max_distance: f64,
    /// Largest geodesic relative rotation angle (degrees, spec: 120).
    pub max_angle_deg: f64,
    /// At most this many candidates per query, the oldest (spec: 10).
    pub max_candidates: usize,
}

impl Default for LoopDetectParams {
    fn default() -> Self {
        LoopDetectParams {
            min_age: 20,
            max_distance: 22.0,
            max_angle_deg: 120.0,
            max_candidates: 10,
        }
    }
}

/// Loop candidates for keyframe `kx` (spec §8 steps 2–5): keyframes `i ≤ kx − min_age`, in index
/// order, with bidirectional [`frame_distance`] `D(i, kx) <` `max_distance` under the current
/// world→camera poses and inverse depths, and geodesic angle `‖Log(R_kx R_iᵀ)‖ <` `max_angle_deg`
/// (the spec's [REC] in place of the reference's Euler-angle norm); at most `max_candidates`, the
/// oldest.
pub fn loop_candidates(
    poses: &[Se3],
    disps: &[Vec<f32>],
    k: &Intrinsics,
    h: usize,
    w: usize,
    kx: usize,
    p: &LoopDetectParams,
) -> Vec<usize> {
    let mut out = Vec::new();
    if kx >= poses.len() || kx >= disps.len() || kx < p.min_age {
        return out;
    }
    for i in 0..=(kx - p.min_age) {
        if out.len() >= p.max_candidates {
            break;
        }
        let rel = poses[kx].rot * poses[i].rot.inverse();
        let angle = so3::log(&rel).norm().to_degrees();
        if angle.is_nan() || angle >= p.max_angle_deg {
            continue;
        }
        let d = frame_distance(
            &poses[i],
            &poses[kx],
            &disps[i],
            &disps[kx],
            k,
            h,
            w,
            crate::distance::BETA,
        );
        if d < p.max_distance {
            out.push(i);
        }
    }
    out
}
