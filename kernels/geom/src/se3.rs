//! SE(3): rigid transforms `x ↦ R x + t`, tangent `ξ = (τ, φ)`, left retraction.

use crate::{Mat3, Mat6, Vec3, Vec4, Vec6, hat, so3};
use nalgebra::{Matrix4, Quaternion, UnitQuaternion};
use std::ops::Mul;

/// A rigid transform `x ↦ R x + t`. Which frames it maps between is up to the user (tracking uses
/// world→camera `T_cw`; TUM files hold camera→world `T_wc`). Translation in world units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se3 {
    /// Rotation `R`.
    pub rot: UnitQuaternion<f64>,
    /// Translation `t` (world units).
    pub t: Vec3,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Se3 {
            rot: UnitQuaternion::identity(),
            t: Vec3::zeros(),
        }
    }

    /// From rotation and translation.
    pub fn new(rot: UnitQuaternion<f64>, t: Vec3) -> Self {
        Se3 { rot, t }
    }

    /// From the lietorch data layout `[tx, ty, tz, qx, qy, qz, qw]`. The quaternion is normalised;
    /// returns `None` if it is not finite or has (near) zero norm, or `t` is not finite.
    pub fn from_data(d: &[f64; 7]) -> Option<Self> {
        if d.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let q = Quaternion::new(d[6], d[3], d[4], d[5]);
        if q.norm() < 1e-12 {
            return None;
        }
        Some(Se3 {
            rot: UnitQuaternion::new_normalize(q),
            t: Vec3::new(d[0], d[1], d[2]),
        })
    }

    /// To the lietorch data layout `[tx, ty, tz, qx, qy, qz, qw]`.
    pub fn to_data(&self) -> [f64; 7] {
        let q = self.rot.quaternion();
        [self.t.x, self.t.y, self.t.z, q.i, q.j, q.k, q.w]
    }

    /// Exponential map of `ξ = (τ, φ)`: `(Exp_SO3(φ), V(φ) τ)`.
    pub fn exp(xi: &Vec6) -> Self {
        let tau = xi.fixed_rows::<3>(0).into_owned();
        let phi = xi.fixed_rows::<3>(3).into_owned();
        Se3 {
            rot: so3::exp(&phi),
            t: so3::left_jacobian(&phi) * tau,
        }
    }

    /// Logarithm, the inverse of [`Se3::exp`] (rotation angle in `[0, π]`).
    pub fn log(&self) -> Vec6 {
        let phi = so3::log(&self.rot);
        let tau = so3::left_jacobian_inv(&phi) * self.t;
        let mut xi = Vec6::zeros();
        xi.fixed_rows_mut::<3>(0).copy_from(&tau);
        xi.fixed_rows_mut::<3>(3).copy_from(&phi);
        xi
    }

    /// Inverse transform.
    pub fn inverse(&self) -> Self {
        let ri = self.rot.inverse();
        Se3 {
            rot: ri,
            t: -(ri * self.t),
        }
    }

    /// Composition `self · other` (apply `other` first).
    pub fn compose(&self, other: &Se3) -> Self {
        Se3 {
            rot: self.rot * other.rot,
            t: self.rot * other.t + self.t,
        }
    }

    /// Left retraction `Exp(ξ) · self` (spec §0).
    pub fn retract(&self, xi: &Vec6) -> Self {
        Se3::exp(xi).compose(self)
    }

    /// Geodesic interpolation `Exp(a · Log(other · self⁻¹)) · self`: `a = 0` gives `self`, `a = 1`
    /// gives `other`, `a > 1` extrapolates along the same motion (the frontend's constant-velocity
    /// model). Both poses must map between the same frames (e.g. both world→camera `T_cw`).
    pub fn interpolate(&self, other: &Se3, a: f64) -> Self {
        let xi = other.compose(&self.inverse()).log() * a;
        Se3::exp(&xi).compose(self)
    }

    /// Rotation matrix `R`.
    pub fn rotation_matrix(&self) -> Mat3 {
        self.rot.to_rotation_matrix().into_inner()
    }

    /// Homogeneous 4×4 matrix `[[R, t], [0, 1]]`.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&self.rotation_matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.t);
        m
    }

    /// Adjoint `Ad = [[R, [t]×R], [0, R]]`, so that `T · Exp(ξ) · T⁻¹ = Exp(Ad ξ)`.
    pub fn adjoint(&self) -> Mat6 {
        let r = self.rotation_matrix();
        let mut a = Mat6::zeros();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        a.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(hat(&self.t) * r));
        a.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        a
    }

    /// Action on a point: `R x + t`.
    pub fn act(&self, x: &Vec3) -> Vec3 {
        self.rot * x + self.t
    }

    /// Action on a homogeneous point `[X, d]` (d = inverse depth): `[R X + d t, d]`.
    pub fn act_h(&self, x: &Vec4) -> Vec4 {
        let p = self.rot * x.xyz() + self.t * x.w;
        Vec4::new(p.x, p.y, p.z, x.w)
    }

    /// Whether all components are finite.
    pub fn is_finite(&self) -> bool {
        self.to_data().iter().all(|x| x.is_finite())
    }
}

impl Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        self.compose(&rhs)
    }
}

impl Mul<&Se3> for &Se3 {
    type Output = Se3;
    fn mul(self, rhs: &Se3) -> Se3 {
        self.compose(rhs)
    }
}
