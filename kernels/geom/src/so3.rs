//! SO(3) helpers on unit quaternions (exp/log with small-angle series).

use crate::{Mat3, Vec3, hat};
use nalgebra::{Quaternion, UnitQuaternion};

/// Unit quaternion of the rotation vector `phi` (axis × angle, radians).
pub fn exp(phi: &Vec3) -> UnitQuaternion<f64> {
    let theta2 = phi.norm_squared();
    let theta = theta2.sqrt();
    let half = 0.5 * theta;
    let (w, k) = if theta < 1e-5 {
        // sin(θ/2)/θ = 1/2 − θ²/48 + …
        (1.0 - theta2 / 8.0, 0.5 - theta2 / 48.0)
    } else {
        (half.cos(), half.sin() / theta)
    };
    UnitQuaternion::new_normalize(Quaternion::new(w, k * phi.x, k * phi.y, k * phi.z))
}

/// Rotation vector (radians, angle in `[0, π]`) of a unit quaternion.
pub fn log(q: &UnitQuaternion<f64>) -> Vec3 {
    let q = q.quaternion();
    // q and −q are the same rotation: use the one with w ≥ 0 so the angle is at most π.
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.imag())
    } else {
        (q.w, q.imag())
    };
    let n = v.norm();
    if n < 1e-8 {
        // θ = 2 atan(n/w) ≈ 2 n/w (1 − n²/(3w²))
        let k = 2.0 / w * (1.0 - n * n / (3.0 * w * w));
        v * k
    } else {
        let theta = 2.0 * n.atan2(w);
        v * (theta / n)
    }
}

/// Left Jacobian `V(φ) = I + (1−cosθ)/θ² Φ + (θ−sinθ)/θ³ Φ²` of SO(3), `Φ = [φ]×`.
pub fn left_jacobian(phi: &Vec3) -> Mat3 {
    let t2 = phi.norm_squared();
    let t = t2.sqrt();
    let (a, b) = if t < 1e-4 {
        (0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0)
    } else {
        ((1.0 - t.cos()) / t2, (t - t.sin()) / (t2 * t))
    };
    let p = hat(phi);
    Mat3::identity() + p * a + p * p * b
}

/// Inverse of [`left_jacobian`]: `I − ½Φ + (1/θ²)(1 − θ sinθ / (2(1−cosθ))) Φ²`.
pub fn left_jacobian_inv(phi: &Vec3) -> Mat3 {
    let t2 = phi.norm_squared();
    let t = t2.sqrt();
    let c = if t < 1e-4 {
        1.0 / 12.0 + t2 / 720.0
    } else {
        (1.0 - t * t.sin() / (2.0 * (1.0 - t.cos()))) / t2
    };
    let p = hat(phi);
    Mat3::identity() - p * 0.5 + p * p * c
}
