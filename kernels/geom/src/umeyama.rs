//! Umeyama (1991) least-squares alignment `min Σ ‖y_k − (s R x_k + t)‖²` (spec §12.3), written to
//! match `evo`'s `geometry.umeyama_alignment` step for step.

use crate::{Mat3, Sim3, Vec3};
use nalgebra::UnitQuaternion;

/// Why an alignment could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UmeyamaError {
    /// The two point sets have different lengths.
    #[error("point sets differ in length ({0} vs {1})")]
    LengthMismatch(usize, usize),
    /// Fewer points than the alignment needs (3 for a rotation).
    #[error("need at least 3 point pairs for an alignment, got {0}")]
    TooFewPoints(usize),
    /// The source points are all at one place, so scale and rotation are undefined.
    #[error("source points are degenerate (variance {0:e}), cannot align")]
    Degenerate(f64),
    /// A coordinate is NaN or infinite.
    #[error("non-finite coordinate in point {0}")]
    NonFinite(usize),
    /// The SVD did not converge.
    #[error("SVD of the cross-covariance did not converge")]
    Svd,
}

/// Returns the similarity `S = (R, t, s)` with `y ≈ s R x + t` (least squares over all pairs).
/// With `with_scale = false`, `s = 1` (SE(3) alignment). Units: those of the points.
pub fn umeyama(x: &[Vec3], y: &[Vec3], with_scale: bool) -> Result<Sim3, UmeyamaError> {
    if x.len() != y.len() {
        return Err(UmeyamaError::LengthMismatch(x.len(), y.len()));
    }
    let n = x.len();
    if n < 3 {
        return Err(UmeyamaError::TooFewPoints(n));
    }
    for (k, (a, b)) in x.iter().zip(y).enumerate() {
        if !(a.iter().all(|v| v.is_finite()) && b.iter().all(|v| v.is_finite())) {
            return Err(UmeyamaError::NonFinite(k));
        }
    }
    let nf = n as f64;
    let mx = x.iter().fold(Vec3::zeros(), |a, b| a + b) / nf;
    let my = y.iter().fold(Vec3::zeros(), |a, b| a + b) / nf;
    let sigma_x = x.iter().map(|p| (p - mx).norm_squared()).sum::<f64>() / nf;
    if sigma_x <= 1e-300 || !sigma_x.is_finite() {
        return Err(UmeyamaError::Degenerate(sigma_x));
    }
    let mut cov = Mat3::zeros();
    for (a, b) in x.iter().zip(y) {
        cov += (b - my) * (a - mx).transpose();
    }
    cov /= nf;
    let svd = cov
        .try_svd(true, true, 1e-15, 1000)
        .ok_or(UmeyamaError::Svd)?;
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => return Err(UmeyamaError::Svd),
    };
    let mut sdiag = Vec3::new(1.0, 1.0, 1.0);
    if u.determinant() * vt.determinant() < 0.0 {
        sdiag.z = -1.0;
    }
    let r = u * Mat3::from_diagonal(&sdiag) * vt;
    let s = if with_scale {
        svd.singular_values.component_mul(&sdiag).sum() / sigma_x
    } else {
        1.0
    };
    let t = my - r * mx * s;
    let rot = UnitQuaternion::from_matrix(&r);
    Ok(Sim3::new(rot, t, s))
}
