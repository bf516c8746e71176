//! Reference dense BA (spec §6.4–6.7) on the flat problem layout of the tracking frontend and its
//! BA requests ([`Problem`]): per-pixel normal equations, the (diagonal) depth block eliminated by
//! a Schur complement, the reduced camera system solved by a dense Cholesky factorisation in f64
//! (nalgebra). It is the straightforward counterpart of [`crate::ba_step`]: the frontend's
//! `ba = "reference"` / `tracking.ba`'s `solver = "reference"`, and the oracle the kernel solver
//! is tested against.
//!
//! Units: poses are world-to-camera `T_cw` ([`Se3`], left update `Exp(ξ)·T`, `ξ = (τ, φ)`);
//! inverse depth `d` in inverse world units on the coarse grid; targets and residuals in coarse
//! pixels with the coarse intrinsics `K/8`.

use hislam_geom::Se3;
#[cfg(test)]
use hislam_geom::{Vec6, hat};
use nalgebra::{DMatrix, DVector, Matrix6, UnitQuaternion, Vector3, Vector6};
#[cfg(test)]
use nalgebra::{Matrix2x3, Matrix3, SMatrix};

use crate::huber_weight;

/// One BA problem in the flat layout, local indices (the frontend gathers it from its keyframe
/// buffer; a BA request carries the same arrays).
#[derive(Clone, Debug, Default)]
pub struct Problem {
    /// Coarse intrinsics `(fx, fy, cx, cy)` in coarse pixels.
    pub intr: [f64; 4],
    /// Coarse grid height and width (coarse pixels).
    pub h: usize,
    pub w: usize,
    /// World-to-camera poses `T_cw`, one per local keyframe.
    pub poses: Vec<Se3>,
    /// Pose `k` is held fixed when `fixed[k]` (gauge, window boundary).
    pub fixed: Vec<bool>,
    /// Inverse depths, `poses.len() * h * w`, keyframe-major then row-major.
    pub disps: Vec<f32>,
    /// Raw operator damping `η` per depth (same layout as `disps`); the BA uses `0.2·η + 1e-7`.
    pub eta: Vec<f32>,
    /// Directed edges `(i, j)`: source `i`'s depth observed in `j`.
    pub edges: Vec<(usize, usize)>,
    /// Targets `p̌` per edge, `edges.len() * h * w * 2`, `(u, v)` interleaved, coarse pixels.
    pub targets: Vec<f32>,
    /// Confidence in `[0, 1]` per target coordinate (same layout as `targets`).
    pub weights: Vec<f32>,
    /// Raw prior inverse depth `ď` per depth (same layout as `disps`; invalid values: no prior
    /// there), or empty when no keyframe has a prior ([`PriorUse`]).
    pub prior: Vec<f32>,
    /// Alignment coefficients `θ`, 4 per keyframe ([`crate::prior::AlignModel`]), or empty.
    pub align: Vec<f64>,
}

/// How the problem's priors enter a BA call (spec §7.3): in the BA iterations as the term
/// `α (d − φ·θ)²` with `θ` fixed (`in_ba`, the RGB-D mode), and/or by one JDSA step after them
/// (`jdsa`, poses fixed, `θ` free; [`crate::prior::jdsa_step`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PriorUse {
    pub model: crate::prior::AlignModel,
    /// `α`, against the reprojection weights `weight_scale · w`.
    pub alpha: f64,
    pub in_ba: bool,
    pub jdsa: bool,
}

impl PriorUse {
    /// No prior term.
    pub const OFF: PriorUse = PriorUse {
        model: crate::prior::AlignModel::Fixed,
        alpha: 0.0,
        in_ba: false,
        jdsa: false,
    };

    /// Whether the call uses the priors at all.
    pub fn active(&self) -> bool {
        (self.in_ba || self.jdsa) && self.alpha > 0.0
    }
}

/// Solver settings of one BA call (spec §6.6).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Params {
    /// Gauss-Newton iterations.
    pub iters: usize,
    /// Added to the diagonal of the reduced camera system.
    pub eps: f64,
    /// Multiplies the diagonal of the reduced camera system and is added to it.
    pub lambda: f64,
    /// Points with transformed depth below this (normalised units) are ignored (0.25).
    pub min_depth: f64,
    /// Multiplies operator weights (0.001, spec §6.4).
    pub weight_scale: f64,
    /// Lower bound on inverse depth after each step (0.001).
    pub min_disp: f32,
    /// Huber threshold on each pixel's reprojection residual (coarse px); 0: least squares.
    pub huber: f64,
    /// The depth priors' part in this call.
    pub prior: PriorUse,
}

impl Params {
    /// The frontend/initialisation setting: 2 iterations, `ε = 0.1`, `λ = 1e-4`.
    pub const FRONTEND: Params = Params {
        iters: 2,
        eps: 0.1,
        lambda: 1e-4,
        min_depth: 0.25,
        weight_scale: 0.001,
        min_disp: 0.001,
        huber: 0.0,
        prior: PriorUse::OFF,
    };
}

/// What one BA call did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    /// Weighted squared residual before the first and after the last iteration.
    pub cost_before: f64,
    pub cost_after: f64,
    /// Iterations whose reduced system could not be factorised (pose update set to zero).
    pub failed_solves: usize,
}

/// A [`Problem`] whose array sizes or edge indices disagree (the message says how).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("BA problem is inconsistent: {0}")]
pub struct ShapeError(pub String);

/// Reference implementation: accumulates normal equations per pixel, eliminates the (diagonal)
/// depth block by Schur complement and solves the reduced camera system with a dense Cholesky in
/// f64 (the window holds at most a few dozen poses). Back-substitution includes every free pose
/// (fixes the `t0` quirk of spec §6.5).
#[derive(Debug, Default)]
pub struct SchurBa {
    h: Vec<f64>,
    g: Vec<f64>,
    c: Vec<f64>,
    b: Vec<f64>,
    /// Pose-depth coupling per (edge, pixel): blocks for source and target poses.
    ei: Vec<Vector6<f64>>,
    ej: Vec<Vector6<f64>>,
}

/// Residual and Jacobians of one observation (spec §6.4): the straightforward form, used by the
/// tests as the reference that the optimised accumulation in `iterate` must match.
#[cfg(test)]
struct Linearised {
    pub r: [f64; 2],
    pub ji: SMatrix<f64, 2, 6>,
    pub jj: SMatrix<f64, 2, 6>,
    pub jd: [f64; 2],
}

/// `x' = R X + d t` for a coarse pixel and its projection; `None` when `z < min_depth`.
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
fn linearise(
    intr: &[f64; 4],
    r_ij: &Matrix3<f64>,
    t_ij: &Vector3<f64>,
    adj: &Matrix6<f64>,
    u: f64,
    v: f64,
    d: f64,
    target: [f64; 2],
    min_depth: f64,
) -> Option<Linearised> {
    let [fx, fy, cx, cy] = *intr;
    let x0 = Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0);
    let x = r_ij * x0 + t_ij * d;
    if x.z < min_depth {
        return None;
    }
    let iz = 1.0 / x.z;
    let pu = fx * x.x * iz + cx;
    let pv = fy * x.y * iz + cy;
    let jp = Matrix2x3::new(
        fx * iz,
        0.0,
        -fx * x.x * iz * iz,
        0.0,
        fy * iz,
        -fy * x.y * iz * iz,
    );
    let mut dj = SMatrix::<f64, 3, 6>::zeros();
    dj.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(Matrix3::identity() * d));
    dj.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-hat(&x)));
    let jj = jp * dj;
    let ji = -(jj * adj);
    let jd = jp * t_ij;
    Some(Linearised {
        r: [target[0] - pu, target[1] - pv],
        ji,
        jj,
        jd: [jd.x, jd.y],
    })
}

impl SchurBa {
    fn check(p: &Problem) -> Result<(), ShapeError> {
        let n = p.poses.len();
        let hw = p.h * p.w;
        let e = p.edges.len();
        if p.fixed.len() != n || p.disps.len() != n * hw || p.eta.len() != n * hw {
            return Err(ShapeError(format!(
                "{} poses, {} fixed flags, {} depths, {} damping values for a {}x{} grid",
                n,
                p.fixed.len(),
                p.disps.len(),
                p.eta.len(),
                p.w,
                p.h
            )));
        }
        if p.targets.len() != e * hw * 2 || p.weights.len() != e * hw * 2 {
            return Err(ShapeError(format!(
                "{} edges but {} targets and {} weights",
                e,
                p.targets.len(),
                p.weights.len()
            )));
        }
        if let Some(&(i, j)) = p.edges.iter().find(|&&(i, j)| i >= n || j >= n || i == j) {
            return Err(ShapeError(format!("edge ({i}, {j}) with {n} poses")));
        }
        Ok(())
    }

    /// The weighted squared residual of the current state.
    pub fn cost(p: &Problem, params: &Params) -> f64 {
        let hw = p.h * p.w;
        let [fx, fy, cx, cy] = p.intr;
        let mut cost = 0.0;
        for (e, &(i, j)) in p.edges.iter().enumerate() {
            let g = p.poses[j].compose(&p.poses[i].inverse());
            let (r, t) = (g.rotation_matrix(), g.t);
            for k in 0..hw {
                let o = (e * hw + k) * 2;
                let (wu, wv) = (p.weights[o] as f64, p.weights[o + 1] as f64);
                if wu <= 0.0 && wv <= 0.0 {
                    continue;
                }
                let (u, v) = ((k % p.w) as f64, (k / p.w) as f64);
                let d = p.disps[i * hw + k] as f64;
                let x = r * Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0) + t * d;
                if x.z < params.min_depth {
                    continue;
                }
                let ru = p.targets[o] as f64 - (fx * x.x / x.z + cx);
                let rv = p.targets[o + 1] as f64 - (fy * x.y / x.z + cy);
                let rw = huber_weight(params.huber, [ru, rv]);
                cost += rw * params.weight_scale * (wu * ru * ru + wv * rv * rv);
            }
        }
        cost
    }

    /// One Gauss-Newton iteration; returns false when the reduced system failed to factorise.
    fn iterate(&mut self, p: &mut Problem, params: &Params) -> bool {
        let n = p.poses.len();
        let hw = p.h * p.w;
        let ne = p.edges.len();
        // Free pose -> column block.
        let mut col = vec![usize::MAX; n];
        let mut nf = 0;
        for k in 0..n {
            if !p.fixed[k] {
                col[k] = nf;
                nf += 1;
            }
        }
        let dim = nf * 6;
        self.h.clear();
        self.h.resize(dim * dim, 0.0);
        self.g.clear();
        self.g.resize(dim, 0.0);
        self.c.clear();
        self.c.resize(n * hw, 0.0);
        self.b.clear();
        self.b.resize(n * hw, 0.0);
        self.ei.clear();
        self.ei.resize(ne * hw, Vector6::zeros());
        self.ej.clear();
        self.ej.resize(ne * hw, Vector6::zeros());

        // Per edge, only the target-pose Jacobian is formed per pixel: with J_i = -J_j Ad(G_ij),
        // H_ii = Adᵀ H_jj Ad, H_ij = -Adᵀ H_jj, g_i = -Adᵀ g_j and E_i = -Adᵀ E_j.
        let [fx, fy, cx, cy] = p.intr;
        for (e, &(i, j)) in p.edges.iter().enumerate() {
            let g = p.poses[j].compose(&p.poses[i].inverse());
            let (r, t) = (g.rotation_matrix(), g.t);
            let adj = g.adjoint();
            let (ci, cj) = (col[i], col[j]);
            // Upper triangle of H_jj, row-major over (a <= b).
            let mut hjj = [0.0f64; 36];
            let mut gj = [0.0f64; 6];
            let disp_i = &p.disps[i * hw..(i + 1) * hw];
            for k in 0..hw {
                let o = (e * hw + k) * 2;
                let wu = params.weight_scale * p.weights[o] as f64;
                let wv = params.weight_scale * p.weights[o + 1] as f64;
                if wu <= 0.0 && wv <= 0.0 {
                    continue;
                }
                let (u, v) = ((k % p.w) as f64, (k / p.w) as f64);
                let d = disp_i[k] as f64;
                let x0 = Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0);
                let x = r * x0 + t * d;
                if x.z < params.min_depth {
                    continue;
                }
                let iz = 1.0 / x.z;
                let (px, py) = (x.x * iz, x.y * iz);
                let ru = p.targets[o] as f64 - (fx * px + cx);
                let rv = p.targets[o + 1] as f64 - (fy * py + cy);
                // J_j rows (left perturbation, (τ, φ)): Jp · [d I | -[x]×].
                let ju = [
                    fx * iz * d,
                    0.0,
                    -fx * px * iz * d,
                    -fx * px * py,
                    fx * (1.0 + px * px),
                    -fx * py,
                ];
                let jv = [
                    0.0,
                    fy * iz * d,
                    -fy * py * iz * d,
                    -fy * (1.0 + py * py),
                    fy * px * py,
                    fy * px,
                ];
                let jdu = fx * iz * (t.x - px * t.z);
                let jdv = fy * iz * (t.y - py * t.z);
                let rw = huber_weight(params.huber, [ru, rv]);
                let (wu, wv) = (rw * wu, rw * wv);
                let mut ejk = Vector6::zeros();
                for a in 0..6 {
                    let (au, av) = (wu * ju[a], wv * jv[a]);
                    for bb in a..6 {
                        hjj[a * 6 + bb] += au * ju[bb] + av * jv[bb];
                    }
                    gj[a] += au * ru + av * rv;
                    ejk[a] = au * jdu + av * jdv;
                }
                self.c[i * hw + k] += wu * jdu * jdu + wv * jdv * jdv;
                self.b[i * hw + k] += wu * jdu * ru + wv * jdv * rv;
                self.ej[e * hw + k] = ejk;
            }
            let mut hj = Matrix6::<f64>::zeros();
            for a in 0..6 {
                for bb in a..6 {
                    hj[(a, bb)] = hjj[a * 6 + bb];
                    hj[(bb, a)] = hjj[a * 6 + bb];
                }
            }
            let gjv = Vector6::from_column_slice(&gj);
            let adt = adj.transpose();
            let hij = -(adt * hj);
            let hii = adt * hj * adj;
            let gi = -(adt * gjv);
            let neg_adt = -adt;
            for k in 0..hw {
                self.ei[e * hw + k] = neg_adt * self.ej[e * hw + k];
            }
            add_block(&mut self.h, dim, ci, ci, &hii);
            add_block(&mut self.h, dim, cj, cj, &hj);
            add_block(&mut self.h, dim, ci, cj, &hij);
            add_block(&mut self.h, dim, cj, ci, &hij.transpose());
            add_vec(&mut self.g, ci, &gi);
            add_vec(&mut self.g, cj, &gjv);
        }
        // Damped depth block.
        for (c, eta) in self.c.iter_mut().zip(&p.eta) {
            *c += 0.2 * (*eta as f64) + 1e-7;
        }

        // Schur complement: per source keyframe, the poses coupled to its depths are the source
        // itself and the targets of its edges (the same for every pixel). Accumulate the 6x6
        // blocks over pixels locally, then add them once.
        let mut by_src: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (e, &(i, _)) in p.edges.iter().enumerate() {
            by_src[i].push(e);
        }
        for (src, es) in by_src.iter().enumerate() {
            if es.is_empty() {
                continue;
            }
            // Involved free poses (column blocks) and, per edge, its target's slot in that list.
            let mut cols: Vec<usize> = Vec::new();
            let mut slot_of_edge: Vec<Option<usize>> = Vec::with_capacity(es.len());
            for &e in es {
                let cj = col[p.edges[e].1];
                if cj == usize::MAX {
                    slot_of_edge.push(None);
                    continue;
                }
                let s = match cols.iter().position(|&c| c == cj) {
                    Some(s) => s,
                    None => {
                        cols.push(cj);
                        cols.len() - 1
                    }
                };
                slot_of_edge.push(Some(s));
            }
            let src_slot = (col[src] != usize::MAX).then(|| {
                cols.push(col[src]);
                cols.len() - 1
            });
            let m = cols.len();
            if m == 0 {
                continue;
            }
            let mut acc = vec![Matrix6::<f64>::zeros(); m * m];
            let mut gacc = vec![Vector6::<f64>::zeros(); m];
            let mut ev = vec![Vector6::<f64>::zeros(); m];
            for k in 0..hw {
                let ck = self.c[src * hw + k];
                let bk = self.b[src * hw + k];
                ev.iter_mut().for_each(|v| *v = Vector6::zeros());
                for (q, &e) in es.iter().enumerate() {
                    if let Some(s) = slot_of_edge[q] {
                        ev[s] += self.ej[e * hw + k];
                    }
                    if let Some(s) = src_slot {
                        ev[s] += self.ei[e * hw + k];
                    }
                }
                let inv_c = 1.0 / ck;
                for a in 0..m {
                    let va = ev[a] * inv_c;
                    gacc[a] += va * bk;
                    for bcol in a..m {
                        acc[a * m + bcol] += va * ev[bcol].transpose();
                    }
                }
            }
            for a in 0..m {
                add_vec(&mut self.g, cols[a], &(-gacc[a]));
                for bcol in a..m {
                    let blk = -acc[a * m + bcol];
                    add_block(&mut self.h, dim, cols[a], cols[bcol], &blk);
                    if bcol != a {
                        add_block(&mut self.h, dim, cols[bcol], cols[a], &blk.transpose());
                    }
                }
            }
        }

        // Damp and solve the reduced camera system.
        let mut dxi = vec![0.0; dim];
        let mut ok = true;
        if dim > 0 {
            let mut s = DMatrix::from_row_slice(dim, dim, &self.h);
            for d in 0..dim {
                let v = s[(d, d)];
                s[(d, d)] = v + params.eps + params.lambda * v;
            }
            let rhs = DVector::from_column_slice(&self.g);
            match s.cholesky() {
                Some(ch) => {
                    let x = ch.solve(&rhs);
                    if x.iter().all(|v| v.is_finite()) {
                        dxi.copy_from_slice(x.as_slice());
                    } else {
                        ok = false;
                    }
                }
                None => ok = false,
            }
        }
        // Back-substitution: Δd = C'^{-1} (b - E^T Δξ), every free pose included.
        let xi_of = |c: usize| -> Option<Vector6<f64>> {
            (c != usize::MAX).then(|| Vector6::from_column_slice(&dxi[c * 6..c * 6 + 6]))
        };
        let mut ed = vec![0.0f64; n * hw];
        for (e, &(i, j)) in p.edges.iter().enumerate() {
            let (xi_i, xi_j) = (xi_of(col[i]), xi_of(col[j]));
            for k in 0..hw {
                let mut s = 0.0;
                if let Some(x) = &xi_i {
                    s += self.ei[e * hw + k].dot(x);
                }
                if let Some(x) = &xi_j {
                    s += self.ej[e * hw + k].dot(x);
                }
                ed[i * hw + k] += s;
            }
        }
        for idx in 0..n * hw {
            if self.b[idx] == 0.0 && ed[idx] == 0.0 {
                continue;
            }
            let dd = (self.b[idx] - ed[idx]) / self.c[idx];
            let nd = (p.disps[idx] as f64 + dd) as f32;
            p.disps[idx] = if nd.is_finite() {
                nd.max(params.min_disp)
            } else {
                p.disps[idx]
            };
        }
        for k in 0..n {
            if let Some(x) = xi_of(col[k]) {
                p.poses[k] = p.poses[k].retract(&x);
            }
        }
        ok
    }
}

fn add_block(h: &mut [f64], dim: usize, a: usize, b: usize, m: &Matrix6<f64>) {
    if a == usize::MAX || b == usize::MAX {
        return;
    }
    for r in 0..6 {
        let row = &mut h[(a * 6 + r) * dim + b * 6..(a * 6 + r) * dim + b * 6 + 6];
        for c in 0..6 {
            row[c] += m[(r, c)];
        }
    }
}

fn add_vec(g: &mut [f64], a: usize, v: &Vector6<f64>) {
    if a == usize::MAX {
        return;
    }
    for r in 0..6 {
        g[a * 6 + r] += v[r];
    }
}

impl SchurBa {
    /// Runs `params.iters` Gauss-Newton iterations in place on `p.poses` and `p.disps`; an
    /// iteration whose reduced system cannot be factorised leaves the poses unchanged and is
    /// counted in [`Stats::failed_solves`]. The poses' quaternions are renormalised first (a
    /// request's may be off unit length by rounding); non-finite input gives non-finite output.
    pub fn solve(&mut self, p: &mut Problem, params: &Params) -> Result<Stats, ShapeError> {
        Self::check(p)?;
        if params.prior.active() {
            return Err(ShapeError(
                "the reference solver has no depth-prior term (use solver = \"kernel\")".into(),
            ));
        }
        for pose in &mut p.poses {
            pose.rot = UnitQuaternion::new_normalize(pose.rot.into_inner());
        }
        let mut stats = Stats {
            cost_before: Self::cost(p, params),
            ..Stats::default()
        };
        for _ in 0..params.iters {
            if !self.iterate(p, params) {
                stats.failed_solves += 1;
            }
        }
        stats.cost_after = Self::cost(p, params);
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Exp(ξ)` of a `(τ, φ)` tangent given as an array.
    fn exp(xi: [f64; 6]) -> Se3 {
        Se3::exp(&Vec6::from_column_slice(&xi))
    }

    fn project(intr: &[f64; 4], ti: &Se3, tj: &Se3, u: f64, v: f64, d: f64) -> [f64; 2] {
        let [fx, fy, cx, cy] = *intr;
        let g = tj.compose(&ti.inverse());
        let x = g.rotation_matrix() * Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0) + g.t * d;
        [fx * x.x / x.z + cx, fy * x.y / x.z + cy]
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let intr = [40.0, 41.0, 20.0, 15.0];
        let ti = exp([0.1, -0.2, 0.05, 0.05, 0.1, -0.02]);
        let tj = exp([-0.1, 0.1, 0.2, -0.03, 0.02, 0.08]);
        let (u, v, d) = (12.0, 9.0, 0.7);
        let g = tj.compose(&ti.inverse());
        let (r, t) = (g.rotation_matrix(), g.t);
        let l = linearise(&intr, &r, &t, &g.adjoint(), u, v, d, [0.0, 0.0], 0.25).unwrap();
        let h = 1e-6;
        for k in 0..6 {
            let mut xi = Vec6::zeros();
            xi[k] = h;
            // Perturb the target pose, then the source pose.
            for (name, jac, moved) in [
                (
                    "J_j",
                    &l.jj,
                    [(ti, tj.retract(&xi)), (ti, tj.retract(&-xi))],
                ),
                (
                    "J_i",
                    &l.ji,
                    [(ti.retract(&xi), tj), (ti.retract(&-xi), tj)],
                ),
            ] {
                let [(i1, j1), (i0, j0)] = moved;
                let (p1, p0) = (
                    project(&intr, &i1, &j1, u, v, d),
                    project(&intr, &i0, &j0, u, v, d),
                );
                for c in 0..2 {
                    let fd = (p1[c] - p0[c]) / (2.0 * h);
                    assert!(
                        (fd - jac[(c, k)]).abs() < 1e-5,
                        "{name}[{c},{k}] {fd} vs {}",
                        jac[(c, k)]
                    );
                }
            }
        }
        let p1 = project(&intr, &ti, &tj, u, v, d + h);
        let p0 = project(&intr, &ti, &tj, u, v, d - h);
        for c in 0..2 {
            let fd = (p1[c] - p0[c]) / (2.0 * h);
            assert!((fd - l.jd[c]).abs() < 1e-5);
        }
    }

    /// A small problem with exact targets from perturbed poses/depths.
    fn small_problem() -> (Problem, Vec<Se3>, Vec<f32>) {
        let (h, w) = (6, 8);
        let intr = [6.0, 6.0, 3.5, 2.5];
        let truth: Vec<Se3> = (0..4)
            .map(|k| {
                let a = k as f64;
                exp([0.1 * a, -0.05 * a, 0.03 * a, 0.02 * a, -0.03 * a, 0.01 * a])
            })
            .collect();
        let disp_true: Vec<f32> = (0..4 * h * w)
            .map(|k| 0.5 + 0.2 * ((k as f32) * 0.37).sin())
            .collect();
        let edges: Vec<(usize, usize)> = (0..4)
            .flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j)))
            .collect();
        let mut targets = Vec::new();
        for &(i, j) in &edges {
            for k in 0..h * w {
                let p = project(
                    &intr,
                    &truth[i],
                    &truth[j],
                    (k % w) as f64,
                    (k / w) as f64,
                    disp_true[i * h * w + k] as f64,
                );
                targets.push(p[0] as f32);
                targets.push(p[1] as f32);
            }
        }
        let mut poses = truth.clone();
        for (k, p) in poses.iter_mut().enumerate().skip(2) {
            *p = p.retract(&Vec6::new(
                0.02,
                -0.01,
                0.015,
                0.01,
                0.005 * k as f64,
                -0.01,
            ));
        }
        let disps: Vec<f32> = disp_true.iter().map(|d| d * 1.1).collect();
        let n = edges.len();
        (
            Problem {
                intr,
                h,
                w,
                fixed: vec![true, true, false, false],
                eta: vec![1e-3; 4 * h * w],
                poses,
                disps,
                targets,
                weights: vec![1.0; n * h * w * 2],
                edges,
                ..Problem::default()
            },
            truth,
            disp_true,
        )
    }

    #[test]
    fn converges_to_exact_solution() {
        let (mut p, truth, disp_true) = small_problem();
        let params = Params {
            iters: 20,
            eps: 1e-4,
            lambda: 1e-6,
            weight_scale: 1.0,
            ..Params::FRONTEND
        };
        let stats = SchurBa::default().solve(&mut p, &params).unwrap();
        assert!(
            stats.cost_after < 1e-8 * stats.cost_before.max(1.0),
            "{stats:?}"
        );
        for k in 2..4 {
            let e = p.poses[k].compose(&truth[k].inverse()).log();
            assert!(e.iter().all(|v| v.abs() < 1e-4), "pose {k}: {e:?}");
        }
        let maxd = p
            .disps
            .iter()
            .zip(&disp_true)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(maxd < 1e-3, "{maxd}");
    }

    /// The Schur step equals a dense solve of the full damped normal equations.
    #[test]
    fn schur_step_matches_dense_solve() {
        let (p0, _, _) = small_problem();
        let params = Params {
            iters: 1,
            eps: 0.0,
            lambda: 0.0,
            weight_scale: 1.0,
            ..Params::FRONTEND
        };
        let mut ps = p0.clone();
        SchurBa::default().solve(&mut ps, &params).unwrap();
        // Dense: unknowns = 2 free poses (12) + all source depths.
        let hw = p0.h * p0.w;
        let nd = 4 * hw;
        let dim = 12 + nd;
        let mut hm = DMatrix::<f64>::zeros(dim, dim);
        let mut g = DVector::<f64>::zeros(dim);
        for (e, &(i, j)) in p0.edges.iter().enumerate() {
            let gg = p0.poses[j].compose(&p0.poses[i].inverse());
            let (r, t) = (gg.rotation_matrix(), gg.t);
            let adj = gg.adjoint();
            for k in 0..hw {
                let o = (e * hw + k) * 2;
                let l = linearise(
                    &p0.intr,
                    &r,
                    &t,
                    &adj,
                    (k % p0.w) as f64,
                    (k / p0.w) as f64,
                    p0.disps[i * hw + k] as f64,
                    [p0.targets[o] as f64, p0.targets[o + 1] as f64],
                    0.25,
                )
                .unwrap();
                for c in 0..2 {
                    let mut row = DVector::<f64>::zeros(dim);
                    if i >= 2 {
                        for q in 0..6 {
                            row[(i - 2) * 6 + q] += l.ji[(c, q)];
                        }
                    }
                    if j >= 2 {
                        for q in 0..6 {
                            row[(j - 2) * 6 + q] += l.jj[(c, q)];
                        }
                    }
                    row[12 + i * hw + k] = l.jd[c];
                    hm += &row * row.transpose();
                    g += &row * l.r[c];
                }
            }
        }
        for q in 0..nd {
            hm[(12 + q, 12 + q)] += 0.2 * 1e-3 + 1e-7;
        }
        let x = hm.cholesky().unwrap().solve(&g);
        for k in 2..4 {
            let xi = Vec6::from_fn(|q, _| x[(k - 2) * 6 + q]);
            let want = p0.poses[k].retract(&xi);
            let e = ps.poses[k].compose(&want.inverse()).log();
            assert!(e.iter().all(|v| v.abs() < 1e-8), "{e:?}");
        }
        for q in 0..nd {
            let want = (p0.disps[q] as f64 + x[12 + q]).max(0.001);
            assert!((ps.disps[q] as f64 - want).abs() < 1e-5, "depth {q}");
        }
    }

    #[test]
    fn shape_errors_are_reported() {
        let (mut p, _, _) = small_problem();
        p.targets.pop();
        assert!(SchurBa::default().solve(&mut p, &Params::FRONTEND).is_err());
    }
}
