//! Geometry kernels: SE(3)/Sim(3) Lie groups, Umeyama alignment, trajectory error,
//! back-projection of inverse-depth grids.
//!
//! Conventions (spec §0):
//! * Tangent vectors are ordered translation first, rotation second: `ξ = (τ, φ)` for SE(3) and
//!   `(τ, φ, σ)` for Sim(3) with scale `s = e^σ`.
//! * Retraction is a **left** update, `X ← Exp(ξ) · X` ([`Se3::retract`], [`Sim3::retract`]).
//! * The data layout is `[tx, ty, tz, qx, qy, qz, qw]` (quaternion **xyzw**), plus `s` for Sim(3).
//! * Homogeneous points carry inverse depth as fourth coordinate: `[X, d] ↦ [s R X + d t, d]`.
//!
//! Which frame a pose maps between is stated by its user: tracking stores world→camera (`T_cw`),
//! TUM files store camera→world (`T_wc`).

pub mod ate;
pub mod epipolar;
pub mod points;
pub mod se3;
pub mod sim3;
pub mod so3;
pub mod tum;
pub mod umeyama;

pub use ate::{Align, AteError, AteReport, EvalError, associate, evaluate, evaluate_tum};
pub use epipolar::{TwoView, TwoViewModel, TwoViewParams, relative_pose};
pub use points::backproject_inverse_depth;
pub use se3::Se3;
pub use sim3::Sim3;
pub use tum::{StampedPose, TumError};
pub use umeyama::{UmeyamaError, umeyama};

/// 3-vector of `f64`.
pub type Vec3 = nalgebra::Vector3<f64>;
/// 3×3 matrix of `f64`.
pub type Mat3 = nalgebra::Matrix3<f64>;
/// 6-vector of `f64` (an SE(3) tangent `(τ, φ)`).
pub type Vec6 = nalgebra::Vector6<f64>;
/// 6×6 matrix of `f64` (an SE(3) adjoint).
pub type Mat6 = nalgebra::Matrix6<f64>;
/// 7-vector of `f64` (a Sim(3) tangent `(τ, φ, σ)`).
pub type Vec7 = nalgebra::SVector<f64, 7>;
/// 7×7 matrix of `f64` (a Sim(3) adjoint).
pub type Mat7 = nalgebra::SMatrix<f64, 7, 7>;
/// 4-vector of `f64` (a homogeneous point `[X, d]`).
pub type Vec4 = nalgebra::Vector4<f64>;

/// Skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn hat(v: &Vec3) -> Mat3 {
    Mat3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}
