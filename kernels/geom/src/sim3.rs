//! Sim(3): similarity transforms `x ↦ s R x + t`, tangent `(τ, φ, σ)`, `s = e^σ`, left retraction.

use crate::{Mat3, Mat7, Se3, Vec3, Vec4, Vec7, hat, so3};
use nalgebra::{Quaternion, SMatrix, UnitQuaternion};
use std::ops::Mul;

/// A similarity transform `x ↦ s R x + t` (`s > 0`, unitless; `t` in world units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim3 {
    /// Rotation `R`.
    pub rot: UnitQuaternion<f64>,
    /// Translation `t`.
    pub t: Vec3,
    /// Scale `s > 0`.
    pub s: f64,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

/// `W(φ, σ) = ∫₀¹ e^{σu} Exp(uφ) du`, the translation Jacobian of the Sim(3) exponential.
/// Computed as a block of the matrix exponential of `[[σI + [φ]×, I], [0, 0]]` (Padé, accurate
/// for all `φ, σ` including the small-angle and small-scale limits).
fn w_matrix(phi: &Vec3, sigma: f64) -> Mat3 {
    let mut g = SMatrix::<f64, 6, 6>::zeros();
    g.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(Mat3::identity() * sigma + hat(phi)));
    g.fixed_view_mut::<3, 3>(0, 3).copy_from(&Mat3::identity());
    g.exp().fixed_view::<3, 3>(0, 3).into_owned()
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Sim3 {
            rot: UnitQuaternion::identity(),
            t: Vec3::zeros(),
            s: 1.0,
        }
    }

    /// From parts; `s` must be positive (not checked here, see [`Sim3::from_data`]).
    pub fn new(rot: UnitQuaternion<f64>, t: Vec3, s: f64) -> Self {
        Sim3 { rot, t, s }
    }

    /// From an SE(3) transform with scale 1 (spec §9.4, before PGBA).
    pub fn from_se3(t: &Se3) -> Self {
        Sim3 {
            rot: t.rot,
            t: t.t,
            s: 1.0,
        }
    }

    /// The rigid part `(R, t)`, dropping the scale.
    pub fn rigid(&self) -> Se3 {
        Se3::new(self.rot, self.t)
    }

    /// From the data layout `[tx, ty, tz, qx, qy, qz, qw, s]`; `None` if non-finite, zero
    /// quaternion or `s ≤ 0`.
    pub fn from_data(d: &[f64; 8]) -> Option<Self> {
        if d.iter().any(|x| !x.is_finite()) || d[7] <= 0.0 {
            return None;
        }
        let q = Quaternion::new(d[6], d[3], d[4], d[5]);
        if q.norm() < 1e-12 {
            return None;
        }
        Some(Sim3 {
            rot: UnitQuaternion::new_normalize(q),
            t: Vec3::new(d[0], d[1], d[2]),
            s: d[7],
        })
    }

    /// To the data layout `[tx, ty, tz, qx, qy, qz, qw, s]`.
    pub fn to_data(&self) -> [f64; 8] {
        let q = self.rot.quaternion();
        [self.t.x, self.t.y, self.t.z, q.i, q.j, q.k, q.w, self.s]
    }

    /// Exponential map of `(τ, φ, σ)`.
    pub fn exp(xi: &Vec7) -> Self {
        let tau = xi.fixed_rows::<3>(0).into_owned();
        let phi = xi.fixed_rows::<3>(3).into_owned();
        let sigma = xi[6];
        Sim3 {
            rot: so3::exp(&phi),
            t: w_matrix(&phi, sigma) * tau,
            s: sigma.exp(),
        }
    }

    /// Logarithm, inverse of [`Sim3::exp`] (rotation angle in `[0, π]`).
    pub fn log(&self) -> Vec7 {
        let phi = so3::log(&self.rot);
        let sigma = self.s.ln();
        let w = w_matrix(&phi, sigma);
        // W is invertible for every angle ≤ π (its eigenvalues are ∫e^{(σ±iθ)u}du ≠ 0 for θ < 2π).
        let tau = w.lu().solve(&self.t).unwrap_or_else(Vec3::zeros);
        let mut xi = Vec7::zeros();
        xi.fixed_rows_mut::<3>(0).copy_from(&tau);
        xi.fixed_rows_mut::<3>(3).copy_from(&phi);
        xi[6] = sigma;
        xi
    }

    /// Inverse: `x ↦ (1/s) Rᵀ (x − t)`.
    pub fn inverse(&self) -> Self {
        let ri = self.rot.inverse();
        let si = 1.0 / self.s;
        Sim3 {
            rot: ri,
            t: -(ri * self.t) * si,
            s: si,
        }
    }

    /// Composition `self · other` (apply `other` first).
    pub fn compose(&self, o: &Sim3) -> Self {
        Sim3 {
            rot: self.rot * o.rot,
            t: self.rot * o.t * self.s + self.t,
            s: self.s * o.s,
        }
    }

    /// Left retraction `Exp(ξ) · self`.
    pub fn retract(&self, xi: &Vec7) -> Self {
        Sim3::exp(xi).compose(self)
    }

    /// Rotation matrix `R`.
    pub fn rotation_matrix(&self) -> Mat3 {
        self.rot.to_rotation_matrix().into_inner()
    }

    /// Adjoint `[[sR, [t]×R, −t], [0, R, 0], [0, 0, 1]]` (spec §9.3, the exact one), so that
    /// `S · Exp(ξ) · S⁻¹ = Exp(Ad ξ)`.
    pub fn adjoint(&self) -> Mat7 {
        let r = self.rotation_matrix();
        let mut a = Mat7::zeros();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * self.s));
        a.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(hat(&self.t) * r));
        a.fixed_view_mut::<3, 1>(0, 6).copy_from(&(-self.t));
        a.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        a[(6, 6)] = 1.0;
        a
    }

    /// Action on a point: `s R x + t`.
    pub fn act(&self, x: &Vec3) -> Vec3 {
        self.rot * x * self.s + self.t
    }

    /// Action on a homogeneous point `[X, d]`: `[s R X + d t, d]`.
    pub fn act_h(&self, x: &Vec4) -> Vec4 {
        let p = self.rot * x.xyz() * self.s + self.t * x.w;
        Vec4::new(p.x, p.y, p.z, x.w)
    }
}

impl Mul for Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: Sim3) -> Sim3 {
        self.compose(&rhs)
    }
}
