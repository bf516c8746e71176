//! Dense bundle adjustment as the frontend sees it: the [`BundleAdjuster`] trait over the flat
//! problem of `kernels/ba` ([`BaProblem`], [`BaParams`], [`BaStats`], re-exported from
//! [`hislam_ba::reference`]). The solvers are kernels: [`hislam_ba::ba_step`] through
//! [`super::kernel_ba::KernelBa`], and the reference [`SchurBa`] (spec §6.4-6.7).
//!
//! Units: poses are world-to-camera `T_cw`; inverse depth `d` in inverse world units on the
//! coarse grid; targets and residuals in coarse pixels with the coarse intrinsics `K/8`.

pub use hislam_ba::reference::{
    Params as BaParams, Problem as BaProblem, SchurBa, Stats as BaStats,
};

/// Errors of a BA call.
#[derive(Debug, thiserror::Error)]
pub enum BaError {
    #[error("BA problem is inconsistent: {0}")]
    Shape(String),
}

/// A dense BA solver over poses and per-pixel inverse depths.
pub trait BundleAdjuster: Send {
    /// Runs `params.iters` Gauss-Newton iterations in place on `p.poses` and `p.disps`.
    fn solve(&mut self, p: &mut BaProblem, params: &BaParams) -> Result<BaStats, BaError>;
}

impl BundleAdjuster for SchurBa {
    fn solve(&mut self, p: &mut BaProblem, params: &BaParams) -> Result<BaStats, BaError> {
        SchurBa::solve(self, p, params).map_err(|e| BaError::Shape(e.0))
    }
}
