//! The flow-operator contract as the frontend calls it (spec §5.5), so that the classical operator
//! of `kernels/flow`, a learned one, or a test oracle plug in without touching BA.

use std::sync::Arc;

use hislam_geom::Se3;
use hislam_msgs::Frame;

/// What the operator may read of one keyframe.
#[derive(Clone, Copy, Debug)]
pub struct KeyframeView<'a> {
    /// Index of the keyframe's input frame (stable id across slot shifts).
    pub frame: u64,
    /// The keyframe image at full (preprocessed) resolution; `None` for slots that fell out of the
    /// window (the frontend drops old images to bound memory; the operator is never asked about
    /// them).
    pub image: Option<&'a Arc<Frame>>,
    /// Current world-to-camera pose.
    pub pose: &'a Se3,
    /// Current coarse inverse depth, row-major `h * w`.
    pub disp: &'a [f32],
}

/// One operator call's inputs and outputs. Layouts: per edge `h * w * 2`, `(u, v)` interleaved,
/// coarse pixels (coarse pixel `u` is full-resolution pixel `8u`).
#[derive(Debug)]
pub struct FlowCall<'a> {
    /// Coarse grid size.
    pub h: usize,
    pub w: usize,
    /// Coarse intrinsics `K/8`.
    pub intr: [f64; 4],
    /// Directed edges `(i, j)` as indices into `keyframes`; `i` is the source.
    pub edges: &'a [(usize, usize)],
    /// Current reprojection of each source pixel into the target.
    pub coords1: &'a [f32],
    /// In: the previous target (equal to `coords1` for a fresh edge). Out: the revised target.
    pub targets: &'a mut [f32],
    /// Out: confidence per coordinate in `[0, 1]`, 0 = ignore.
    pub weights: &'a mut [f32],
    /// Source keyframes of the edges, sorted and unique (indices into `keyframes`).
    pub sources: &'a [usize],
    /// Out: depth damping `η > 0` per source in `sources`, `sources.len() * h * w`.
    pub eta: &'a mut [f32],
}

/// Errors of a flow operator.
#[derive(Debug, thiserror::Error)]
pub enum FlowError {
    #[error("flow operator: {0}")]
    Failed(String),
}

/// A flow operator (the role of DROID's update operator).
pub trait Correspondence: Send {
    /// Revises `call.targets`, fills `call.weights` and `call.eta`.
    fn update(&mut self, keyframes: &[KeyframeView], call: FlowCall) -> Result<(), FlowError>;

    /// Forgets any cache for the keyframe of input frame `frame` (removed or out of the window).
    fn forget(&mut self, _frame: u64) {}

    /// Caches the image of input frame `frame` as 8-bit grey (`width * height` row-major, the
    /// preprocessed resolution), so that later calls may pass views of it with `image: None`
    /// (the trajectory filler keeps frames in this compact form). Operators that do not read
    /// pixels ignore it.
    fn cache_gray8(
        &mut self,
        _frame: u64,
        _width: usize,
        _height: usize,
        _gray: &[u8],
    ) -> Result<(), FlowError> {
        Ok(())
    }
}
