//! Classical dense correspondence (the weights-free flow operator).
//!
//! This crate is the classical replacement of DROID-SLAM's learned update operator (spec §5.5,
//! §5.6): coarse-to-fine patch matching on Gaussian image pyramids (ZNCC search at 1/8 resolution,
//! inverse-compositional Lucas-Kanade at 1/4, 1/2 and 1), with a per-coordinate confidence from
//! match correlation, forward-backward consistency and texture per axis.
//!
//! Conventions (spec §2.4, reference convention kept): the tracking image has `H x W` pixels, the
//! coarse grid `h x w = H/8 x W/8`; coarse pixel `(u, v)` is the full-resolution point `(8u, 8v)`
//! (pixel-centre coordinates, pixel index = coordinate of its centre). All flow coordinates
//! (`coords1`, `target`) are in coarse pixels, `x` (column) first.
//!
//! Pure numerics: no I/O, no threads, no global state; identical input gives bit-identical output.
//!
//! Use from the actors:
//! * per frame: `GrayImage::from_rgb8` at the tracking resolution, then [`Pyramid::new`] (keep the
//!   pyramid of every keyframe);
//! * motion filter (spec §3.2): [`flow_between_strided`]`(last_kf, frame, 10,
//!   &FlowParams::motion_filter(), 2)`; it first fits a global rigid image model (roll about the
//!   image centre, ±15°, plus shift; `MotionFlow::{global_angle, global_shift}`), matches every
//!   evaluated pixel from that start, checks each match by a full backward LK chain and by its
//!   distance from a robust affine fit. `mean_magnitude` is the true mean flow in coarse px, larger
//!   than DROID's one-step revision, so the threshold 2.4 may need raising; `valid_fraction` near 0
//!   flags a textureless/dark/blurred frame;
//! * per edge `(i -> j)` and call: [`flow_update`]`(pyr_i, pyr_j, coords1, &FlowParams::default())`
//!   (first call of an edge) or `&FlowParams::refine()` (later calls, cheaper); zero the weights
//!   where the projected depth in `j` is below 0.25 (§5.6 step 5, needs geometry);
//! * per source keyframe: [`eta_from_weights`] over its outgoing edges' weights.

pub mod flow;
pub mod gt;
pub mod image;
pub mod lk;

pub use flow::{
    EdgeShortcuts, EtaParams, FlowParams, FlowResult, GlobalFit, MotionFlow, SourceTemplates,
    coarse_size, eta_from_weights, flow_between, flow_between_strided, flow_update,
    flow_update_edge, flow_update_with, global_fit, identity_coords,
};
pub use image::{GrayImage, Pyramid, tracking_size};

/// Errors of the flow kernel.
#[derive(Debug, thiserror::Error)]
pub enum FlowError {
    /// An image buffer does not match its declared size.
    #[error("{what}: image {width}x{height} does not fit a buffer of {len} values")]
    ImageSize {
        /// The function that rejected the image.
        what: &'static str,
        /// Declared width.
        width: usize,
        /// Declared height.
        height: usize,
        /// Actual buffer length.
        len: usize,
    },
    /// Source and destination pyramids differ in size.
    #[error("flow: source image {0}x{1} and destination image {2}x{3} differ in size")]
    SizeMismatch(usize, usize, usize, usize),
    /// `coords1` (or a weight list) has the wrong length for the coarse grid.
    #[error("flow: {what} has {got} entries, the {w}x{h} coarse grid needs {need}")]
    GridLength {
        /// Which argument.
        what: &'static str,
        /// Its length.
        got: usize,
        /// Required length.
        need: usize,
        /// Coarse width.
        w: usize,
        /// Coarse height.
        h: usize,
    },
    /// Invalid parameters.
    #[error("flow parameters: {0}")]
    Params(String),
    /// Geometry input (camera, pose, depth) is invalid.
    #[error("ground-truth flow: {0}")]
    Geometry(String),
}
