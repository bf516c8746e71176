//! Two-view relative pose from point correspondences (the frontend's bootstrap of
//! initialisation): a robust essential matrix (normalised 8-point inside RANSAC, then a weighted
//! refit on the inliers, decomposed with the cheirality test) against a rotation-only model
//! (weighted Kabsch on bearing vectors), chosen by the parallax the translation explains.
//!
//! Points are **normalised image coordinates** `((u - cx) / fx, (v - cy) / fy)`; the relative
//! pose maps camera `a` to camera `b`: `x_b = R x_a + t` (so `T_cw(b) = [R | t] · T_cw(a)`), with
//! `|t| = 1` for the essential model and `t = 0` for the rotation-only one. Thresholds are in the
//! same normalised units; multiply by a focal length to read them as pixels.

use nalgebra::{DMatrix, Matrix3, SVD, UnitQuaternion, Vector3};

use crate::{Mat3, Vec3};

/// Settings of [`relative_pose`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TwoViewParams {
    /// RANSAC hypotheses (8-point samples).
    pub iterations: usize,
    /// Inlier threshold on the Sampson distance (normalised units).
    pub inlier: f64,
    /// Least parallax ([`TwoView::parallax`], normalised units) that the translation must explain
    /// beyond the rotation-only model for the essential model to be chosen: below it the
    /// translation's direction is not determined and the rotation-only model is returned.
    pub min_parallax: f64,
    /// Least inlier weight share of the essential model.
    pub min_inlier_share: f64,
}

impl Default for TwoViewParams {
    fn default() -> Self {
        TwoViewParams {
            iterations: 200,
            inlier: 0.01,
            min_parallax: 0.01,
            min_inlier_share: 0.5,
        }
    }
}

/// The quantile of the rotation-only residuals that [`TwoView::parallax`] reports.
pub const PARALLAX_QUANTILE: f64 = 0.8;

/// Which model explains a pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TwoViewModel {
    /// Rotation and a translation direction.
    Essential,
    /// Rotation only: the parallax is too small to tell the translation.
    Rotation,
}

/// A relative pose between two views.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TwoView {
    /// `R` of `x_b = R x_a + t`.
    pub rot: UnitQuaternion<f64>,
    /// `t` (unit length for [`TwoViewModel::Essential`], zero for [`TwoViewModel::Rotation`]).
    pub t: Vec3,
    pub model: TwoViewModel,
    /// Weighted [`PARALLAX_QUANTILE`] of each correspondence's distance from where the
    /// rotation-only model puts it (normalised units): the parallax the translation explains.
    pub parallax: f64,
    /// Weight share of the essential model's inliers (1 for the rotation-only fallback when no
    /// essential model was tried).
    pub inlier_share: f64,
}

/// A small deterministic generator (SplitMix64) for the RANSAC samples.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn bearing(p: &[f64; 2]) -> Vec3 {
    Vec3::new(p[0], p[1], 1.0)
}

/// Weighted rotation-only fit: `R` minimising `Σ w |b̂_b - R b̂_a|²` over unit bearings.
pub fn fit_rotation(a: &[[f64; 2]], b: &[[f64; 2]], w: &[f64]) -> Option<UnitQuaternion<f64>> {
    let mut m = Mat3::zeros();
    for ((pa, pb), &wi) in a.iter().zip(b).zip(w) {
        if wi > 0.0 {
            m += wi * bearing(pb).normalize() * bearing(pa).normalize().transpose();
        }
    }
    let svd = SVD::new(m, true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Mat3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    r.iter()
        .all(|v| v.is_finite())
        .then(|| UnitQuaternion::from_matrix(&r))
}

/// Sampson distance of a correspondence under `e` (normalised units).
fn sampson(e: &Mat3, a: &[f64; 2], b: &[f64; 2]) -> f64 {
    let (xa, xb) = (bearing(a), bearing(b));
    let ea = e * xa;
    let etb = e.transpose() * xb;
    let num = xb.dot(&ea);
    let den = ea.x * ea.x + ea.y * ea.y + etb.x * etb.x + etb.y * etb.y;
    if den > 0.0 {
        (num * num / den).sqrt()
    } else {
        f64::INFINITY
    }
}

/// Weighted linear (8-point) essential matrix from the correspondences `idx`, projected onto
/// the essential manifold (two equal singular values, one zero).
fn eight_point(a: &[[f64; 2]], b: &[[f64; 2]], w: &[f64], idx: &[usize]) -> Option<Mat3> {
    let mut m = DMatrix::<f64>::zeros(idx.len().max(9), 9);
    for (r, &k) in idx.iter().enumerate() {
        let (xa, xb) = (bearing(&a[k]), bearing(&b[k]));
        let s = w[k].sqrt();
        let row = [
            xb.x * xa.x,
            xb.x * xa.y,
            xb.x,
            xb.y * xa.x,
            xb.y * xa.y,
            xb.y,
            xa.x,
            xa.y,
            1.0,
        ];
        for (c, v) in row.iter().enumerate() {
            m[(r, c)] = s * v;
        }
    }
    let ata = m.transpose() * &m;
    let eig = nalgebra::SymmetricEigen::new(ata);
    let (mut k_min, mut v_min) = (0usize, f64::INFINITY);
    for (k, &v) in eig.eigenvalues.iter().enumerate() {
        if v < v_min {
            (k_min, v_min) = (k, v);
        }
    }
    let v = eig.eigenvectors.column(k_min);
    let e = Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]);
    let svd = SVD::new(e, true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = 0.5 * (svd.singular_values[0] + svd.singular_values[1]);
    let e = u * Matrix3::from_diagonal(&Vector3::new(s, s, 0.0)) * vt;
    e.iter().all(|x| x.is_finite()).then_some(e)
}

/// Depth of the correspondence in camera `a` for `x_b ~ R x_a z + t` (least squares along both
/// image axes), and in camera `b`.
pub fn triangulate(rot: &Mat3, t: &Vec3, a: &[f64; 2], b: &[f64; 2]) -> Option<(f64, f64)> {
    let ra = rot * bearing(a);
    // b.x (ra.z z + t.z) = ra.x z + t.x  ->  z (ra.x - b.x ra.z) = b.x t.z - t.x
    let (p1, q1) = (ra.x - b[0] * ra.z, b[0] * t.z - t.x);
    let (p2, q2) = (ra.y - b[1] * ra.z, b[1] * t.z - t.y);
    let den = p1 * p1 + p2 * p2;
    if den <= 1e-18 {
        return None;
    }
    let z = (p1 * q1 + p2 * q2) / den;
    let zb = ra.z * z + t.z;
    (z.is_finite() && zb.is_finite()).then_some((z, zb))
}

/// The (R, t) of `e` in front of both cameras for the most inlier weight.
fn decompose(e: &Mat3, a: &[[f64; 2]], b: &[[f64; 2]], w: &[f64], inl: &[usize]) -> (Mat3, Vec3) {
    let svd = SVD::new(*e, true, true);
    let (Some(mut u), Some(mut vt)) = (svd.u, svd.v_t) else {
        return (Mat3::identity(), Vec3::zeros());
    };
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let wm = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let t0: Vec3 = u.column(2).into();
    let mut best = (Mat3::identity(), Vec3::zeros(), f64::NEG_INFINITY);
    for r in [u * wm * vt, u * wm.transpose() * vt] {
        for t in [t0, -t0] {
            let mut score = 0.0;
            for &k in inl {
                if let Some((za, zb)) = triangulate(&r, &t, &a[k], &b[k])
                    && za > 0.0
                    && zb > 0.0
                {
                    score += w[k];
                }
            }
            if score > best.2 {
                best = (r, t, score);
            }
        }
    }
    (best.0, best.1)
}

/// Weighted `q`-quantile of `v` (pairs of value and weight).
fn weighted_quantile(mut v: Vec<(f64, f64)>, q: f64) -> f64 {
    v.retain(|(x, w)| x.is_finite() && *w > 0.0);
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|x, y| x.0.total_cmp(&y.0));
    let total: f64 = v.iter().map(|x| x.1).sum();
    let mut acc = 0.0;
    for (x, w) in &v {
        acc += w;
        if acc >= q * total {
            return *x;
        }
    }
    v[v.len() - 1].0
}

/// Relative pose of camera `b` with respect to camera `a` from correspondences `a[k] ↔ b[k]`
/// (normalised coordinates) with confidences `w[k] >= 0`. `seed` drives the RANSAC samples (same
/// seed, same result). `None` with fewer than 8 weighted correspondences or when no rotation fits.
pub fn relative_pose(
    a: &[[f64; 2]],
    b: &[[f64; 2]],
    w: &[f64],
    seed: u64,
    p: &TwoViewParams,
) -> Option<TwoView> {
    let n = a.len().min(b.len()).min(w.len());
    let valid: Vec<usize> = (0..n)
        .filter(|&k| {
            w[k] > 0.0 && a[k].iter().chain(&b[k]).all(|v| v.is_finite()) && w[k].is_finite()
        })
        .collect();
    if valid.len() < 8 {
        return None;
    }
    let rot = fit_rotation(a, b, w)?;
    let rm = rot.to_rotation_matrix().into_inner();
    // Parallax left after the rotation-only model: its weighted 80th percentile. Under forward
    // motion most confident matches lie near the focus of expansion, where the translation moves
    // little; the periphery carries the parallax.
    let residuals: Vec<(f64, f64)> = valid
        .iter()
        .map(|&k| {
            let x = rm * bearing(&a[k]);
            let (pu, pv) = (x.x / x.z, x.y / x.z);
            (
                ((pu - b[k][0]).powi(2) + (pv - b[k][1]).powi(2)).sqrt(),
                w[k],
            )
        })
        .collect();
    let parallax = weighted_quantile(residuals, PARALLAX_QUANTILE);
    let rotation_only = TwoView {
        rot,
        t: Vec3::zeros(),
        model: TwoViewModel::Rotation,
        parallax,
        inlier_share: 1.0,
    };
    if parallax < p.min_parallax {
        return Some(rotation_only);
    }
    let total: f64 = valid.iter().map(|&k| w[k]).sum();
    let mut rng = Rng(seed);
    let (mut best_e, mut best_score) = (None, 0.0);
    let mut sample = [0usize; 8];
    for _ in 0..p.iterations {
        for s in sample.iter_mut() {
            *s = valid[rng.below(valid.len())];
        }
        let Some(e) = eight_point(a, b, w, &sample) else {
            continue;
        };
        let score: f64 = valid
            .iter()
            .filter(|&&k| sampson(&e, &a[k], &b[k]) < p.inlier)
            .map(|&k| w[k])
            .sum();
        if score > best_score {
            (best_e, best_score) = (Some(e), score);
        }
    }
    let Some(mut e) = best_e else {
        return Some(rotation_only);
    };
    let mut inl: Vec<usize> = Vec::new();
    for _ in 0..2 {
        inl = valid
            .iter()
            .copied()
            .filter(|&k| sampson(&e, &a[k], &b[k]) < p.inlier)
            .collect();
        if inl.len() < 8 {
            break;
        }
        if let Some(e2) = eight_point(a, b, w, &inl) {
            e = e2;
        }
    }
    let share: f64 = inl.iter().map(|&k| w[k]).sum::<f64>() / total.max(1e-300);
    if inl.len() < 8 || share < p.min_inlier_share {
        return Some(TwoView {
            inlier_share: share,
            ..rotation_only
        });
    }
    let (r, t) = decompose(&e, a, b, w, &inl);
    if !r.iter().chain(t.iter()).all(|v| v.is_finite()) || t.norm() < 0.5 {
        return Some(rotation_only);
    }
    Some(TwoView {
        rot: UnitQuaternion::from_matrix(&r),
        t,
        model: TwoViewModel::Essential,
        parallax,
        inlier_share: share,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A random scene seen from two cameras: returns normalised correspondences.
    fn scene(
        rot: &UnitQuaternion<f64>,
        t: &Vec3,
        seed: u64,
        noise: f64,
    ) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let mut r = Rng(seed);
        let mut u = || (r.next() >> 11) as f64 / (1u64 << 53) as f64;
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for _ in 0..400 {
            let p = Vec3::new(2.0 * u() - 1.0, 1.5 * u() - 0.75, 1.0) * (2.0 + 18.0 * u());
            let q = rot * p + t;
            if q.z <= 0.1 {
                continue;
            }
            a.push([p.x / p.z, p.y / p.z]);
            b.push([
                q.x / q.z + noise * (u() - 0.5),
                q.y / q.z + noise * (u() - 0.5),
            ]);
        }
        (a, b)
    }

    #[test]
    fn forward_motion_with_a_turn_is_recovered() {
        let rot = UnitQuaternion::from_euler_angles(0.01, 0.08, 0.0);
        let t = Vec3::new(0.1, 0.0, -1.2); // x_b = R x_a + t: the camera moved forward
        let (a, mut b) = scene(&rot, &t, 1, 0.002);
        // A tenth of the matches are wrong but confident.
        for k in (0..b.len()).step_by(10) {
            b[k][0] += 0.05;
        }
        let w = vec![1.0; a.len()];
        let tv = relative_pose(&a, &b, &w, 7, &TwoViewParams::default()).expect("pose");
        assert_eq!(tv.model, TwoViewModel::Essential);
        assert!(
            rot.angle_to(&tv.rot) < 0.005,
            "rotation off by {}",
            rot.angle_to(&tv.rot)
        );
        let dir = t.normalize();
        assert!(tv.t.dot(&dir) > 0.999, "direction {:?} vs {dir:?}", tv.t);
        // Same seed, same result.
        assert_eq!(
            relative_pose(&a, &b, &w, 7, &TwoViewParams::default()),
            Some(tv)
        );
    }

    #[test]
    fn pure_rotation_gives_the_rotation_model() {
        let rot = UnitQuaternion::from_euler_angles(0.05, -0.1, 0.02);
        let (a, b) = scene(&rot, &Vec3::zeros(), 2, 0.001);
        let w = vec![1.0; a.len()];
        let tv = relative_pose(&a, &b, &w, 7, &TwoViewParams::default()).expect("pose");
        assert_eq!(tv.model, TwoViewModel::Rotation);
        assert_eq!(tv.t, Vec3::zeros());
        assert!(rot.angle_to(&tv.rot) < 1e-3);
        assert!(relative_pose(&a[..5], &b[..5], &w[..5], 7, &TwoViewParams::default()).is_none());
    }

    #[test]
    fn triangulation_inverts_projection() {
        let rot = UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0)
            .to_rotation_matrix()
            .into_inner();
        let t = Vec3::new(0.3, 0.0, -1.0);
        let p = Vec3::new(0.5, -0.2, 7.0);
        let q = rot * p + t;
        let (za, zb) =
            triangulate(&rot, &t, &[p.x / p.z, p.y / p.z], &[q.x / q.z, q.y / q.z]).expect("depth");
        assert!((za - 7.0).abs() < 1e-9 && (zb - q.z).abs() < 1e-9);
    }
}
