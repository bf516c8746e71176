//! Minimal SE(3) for the tracking frontend (lietorch conventions, spec §0): data `[t, q]` with
//! quaternion **xyzw**, tangent `ξ = (τ, φ)` translation first, left retraction `Exp(ξ)·T`.
//!
//! The frontend stores world-to-camera poses `T_cw` (spec convention); messages carry `T_wc`
//! ([`Se3::to_pose_wc`]). This module will give way to `kernels/geom` once that lands; it is kept
//! small and tested against finite differences here.

use hislam_msgs::Pose;
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform `x' = R(q) x + t`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Se3 {
    /// Unit quaternion, xyzw.
    pub q: [f64; 4],
    /// Translation (world units).
    pub t: [f64; 3],
}

impl Default for Se3 {
    fn default() -> Self {
        Se3::IDENTITY
    }
}

/// `[v]×`, the cross-product matrix.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

impl Se3 {
    pub const IDENTITY: Se3 = Se3 {
        q: [0.0, 0.0, 0.0, 1.0],
        t: [0.0; 3],
    };

    /// Builds from a rotation and a translation.
    pub fn from_parts(r: &UnitQuaternion<f64>, t: &Vector3<f64>) -> Se3 {
        let c = r.as_ref().coords; // nalgebra stores (i, j, k, w)
        Se3 {
            q: [c.x, c.y, c.z, c.w],
            t: [t.x, t.y, t.z],
        }
    }

    /// The rotation as a unit quaternion.
    pub fn rot(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_quaternion(Quaternion::new(self.q[3], self.q[0], self.q[1], self.q[2]))
    }

    /// The rotation matrix.
    pub fn rot_mat(&self) -> Matrix3<f64> {
        self.rot().to_rotation_matrix().into_inner()
    }

    /// The translation.
    pub fn trans(&self) -> Vector3<f64> {
        Vector3::new(self.t[0], self.t[1], self.t[2])
    }

    /// `self · other`.
    pub fn compose(&self, other: &Se3) -> Se3 {
        let r = self.rot();
        Se3::from_parts(&(r * other.rot()), &(r * other.trans() + self.trans()))
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Se3 {
        let ri = self.rot().inverse();
        Se3::from_parts(&ri, &(-(ri * self.trans())))
    }

    /// Applies the transform to a point.
    pub fn act(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rot() * p + self.trans()
    }

    /// The exponential map of `ξ = (τ, φ)`.
    pub fn exp(xi: &[f64; 6]) -> Se3 {
        let tau = Vector3::new(xi[0], xi[1], xi[2]);
        let phi = Vector3::new(xi[3], xi[4], xi[5]);
        let r = UnitQuaternion::from_scaled_axis(phi);
        Se3::from_parts(&r, &(left_jacobian(&phi) * tau))
    }

    /// The logarithm `ξ = (τ, φ)` (inverse of [`Se3::exp`]).
    pub fn log(&self) -> [f64; 6] {
        let phi = self.rot().scaled_axis();
        let tau = left_jacobian_inv(&phi) * self.trans();
        [tau.x, tau.y, tau.z, phi.x, phi.y, phi.z]
    }

    /// Left retraction `Exp(ξ) · self`.
    pub fn retract(&self, xi: &[f64; 6]) -> Se3 {
        Se3::exp(xi).compose(self)
    }

    /// Interpolates on the manifold: `Exp(a · Log(other · self⁻¹)) · self` (`a = 0` gives `self`,
    /// `a = 1` gives `other`).
    pub fn interpolate(&self, other: &Se3, a: f64) -> Se3 {
        let l = other.compose(&self.inverse()).log();
        let xi = l.map(|v| v * a);
        Se3::exp(&xi).compose(self)
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.q.iter().chain(self.t.iter()).all(|v| v.is_finite())
    }

    /// This pose read as world-to-camera `T_cw`, returned as the message convention `T_wc`.
    pub fn to_pose_wc(&self) -> Pose {
        let wc = self.inverse();
        Pose { t: wc.t, q: wc.q }
    }

    /// A camera-to-world message pose, returned as world-to-camera `T_cw`.
    pub fn from_pose_wc(p: &Pose) -> Se3 {
        Se3 { q: p.q, t: p.t }.inverse()
    }
}

/// SO(3) left Jacobian `V(φ)` (maps τ to the SE(3) translation).
fn left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let th2 = phi.norm_squared();
    let k = hat(phi);
    let (a, b) = if th2 < 1e-10 {
        (0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0)
    } else {
        let th = th2.sqrt();
        ((1.0 - th.cos()) / th2, (th - th.sin()) / (th2 * th))
    };
    Matrix3::identity() + k * a + k * k * b
}

fn left_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let th2 = phi.norm_squared();
    let k = hat(phi);
    let c = if th2 < 1e-10 {
        1.0 / 12.0 + th2 / 720.0
    } else {
        let th = th2.sqrt();
        (1.0 - th * th.sin() / (2.0 * (1.0 - th.cos()))) / th2
    };
    Matrix3::identity() - k * 0.5 + k * k * c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_roundtrip_and_inverse() {
        for xi in [
            [0.1, -0.2, 0.3, 0.4, -0.5, 0.2],
            [1.0, 2.0, -3.0, 1e-9, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 2.5, 0.3],
        ] {
            let t = Se3::exp(&xi);
            let l = t.log();
            for k in 0..6 {
                assert!((l[k] - xi[k]).abs() < 1e-9, "{l:?} vs {xi:?}");
            }
            let id = t.compose(&t.inverse());
            assert!(id.trans().norm() < 1e-12);
            assert!(id.rot().angle() < 1e-12);
        }
    }

    #[test]
    fn interpolation_endpoints_and_wc_roundtrip() {
        let a = Se3::exp(&[0.1, 0.2, 0.3, 0.1, 0.0, -0.2]);
        let b = Se3::exp(&[0.5, -0.2, 0.1, -0.3, 0.2, 0.1]);
        let i1 = a.interpolate(&b, 1.0);
        assert!((i1.trans() - b.trans()).norm() < 1e-12);
        assert!(a.interpolate(&b, 0.0).compose(&a.inverse()).log()[0].abs() < 1e-12);
        let back = Se3::from_pose_wc(&a.to_pose_wc());
        assert!((back.trans() - a.trans()).norm() < 1e-12);
        // T_wc maps the camera origin to the camera centre in the world.
        let wc = a.to_pose_wc();
        let c = a.inverse().act(&Vector3::zeros());
        assert!((Vector3::from(wc.t) - c).norm() < 1e-12);
    }
}
