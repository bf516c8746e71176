//! 3D Gaussian splatting kernels: the CPU reference rasterizer with gradients, losses, Adam and PLY
//! I/O (module `cpu` and friends), and the WGSL twin on wgpu (module `gpu`, feature `gpu`).
//!
//! Conventions (state them once, use them everywhere):
//! - World frame: the SLAM world. Camera pose `T_cw` maps world to camera (OpenCV axes: x right,
//!   y down, z forward). Units: metres (or the run's monocular scale).
//! - Quaternions of Gaussians are **wxyz** (real part first), stored unnormalised and normalised on
//!   use. (Tracking code uses xyzw; conversions happen only at the boundary, in one function.)
//! - Scales are stored as natural logarithms, opacity as a logit, colour as linear RGB in [0, 1]
//!   (no spherical harmonics; the PLY export writes `f_dc = (rgb - 0.5) / 0.28209479`).
//! - Pixel `(x, y)` of a rendered image is the ray through pixel coordinate `(x, y)` in the
//!   tracking convention (pixel centres at integers): the projected mean is `fx x/z + cx` (no
//!   `-0.5` of the reference, spec 2.4 / 10.4), the depth-to-distance factor uses `(cx, cy)` (not
//!   `(W/2, H/2)`), the depth normals back-project with `(x, y)` and `(cx, cy)`, and the RGB-D
//!   initialisation back-projects integer pixels: one convention on every side.
//! - Camera pose gradients are for the left-perturbation twist `T_cw <- Exp(xi) T_cw`,
//!   `xi = (tau, phi)`, translation first (lietorch order).
//!
//! Modules: [`cpu`] (forward, backward, normals; per-tile functions so a caller can distribute
//! tiles), [`loss`] (L1 + exposure, SSIM, inverse-depth L1, normal cosine, scale regulariser,
//! PSNR), [`adam`], [`ply`] (INRIA 3DGS layout), [`init`] (RGB-D keyframe initialisation) and
//! [`train`] (`Trainer::step`, `fit_map`, the library entry of `hislam fit-map`).
//!
//! Differences from the reference rasterizer, each deliberate and tested:
//! - INRIA's screen-space low-pass filter, `Σ₂ + 0.3 I` px² without opacity compensation
//!   ([`RenderOptions::dilation_px2`], 0 gives the HI-SLAM2 reference), so that a map trained
//!   here renders the same in INRIA-convention viewers given its PLY and `T_cw`, `K`. For an
//!   INRIA camera built from the field of view only (principal point at the centre), hislam's
//!   pixel convention agrees exactly when `cx = (W - 1) / 2`, `cy = (H - 1) / 2` (Replica).
//! - The screen radius is where alpha falls below `alpha_min`
//!   (`sqrt(2 ln(opacity / alpha_min) λ_max)`) instead of `3 sqrt(λ_max)`: tile binning then drops
//!   nothing the per-pixel rule would blend, so the tiled result equals a brute-force renderer.
//! - The RaDe-GS plane normal uses `Σ⁻¹ ∝ R diag(s_min²/s²) Rᵀ` from the scale factorisation: no
//!   eigen-solver, no 1e-8 flat-Gaussian threshold, no overflow for flat Gaussians.
//! - Normals are zero (no loss gradient) where a neighbour has no depth, not only on the border.
//! - The 2D covariance is built from the columns of `M = J W R S` with its determinant by
//!   Cauchy-Binet, and the backward chains through `Σ₂⁻¹ M` (no `-C G C`): f32-sound for
//!   needle-shaped Gaussians (`cpu::forward::cov2`, same form in WGSL).
//!
//! CPU threads: the crate creates none. [`cpu::forward()`] / [`cpu::backward()`] run on the
//! calling thread; `forward_with` / `backward_with` take a [`cpu::Par`] whose
//! [`cpu::par::Spawn`] the caller supplies (the `hislam` binary passes scoped threads); work
//! items own disjoint outputs, so every result is bit-identical for any count. The per-pixel weight uses `cpu::math::exp_fast`
//! (within 2 ulp of `e^x`), not libm.

// Numeric kernels: index loops over small fixed-size arrays read like the maths, and negated
// comparisons (`!(x > y)`) are deliberate: they are also true for NaN, which must be rejected.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

pub mod adam;
pub mod cpu;
pub mod deform;
pub mod error;
pub mod init;
pub mod loss;
pub mod online;
pub mod ply;
pub mod synthetic;
pub mod train;
pub mod types;

pub use error::{Result, SplatError};

pub use types::{
    GaussianGrads, GaussianStep, Gaussians, OutputGrads, RenderCamera, RenderOptions, RenderOutput,
    TILE_SIZE,
};

#[cfg(feature = "gpu")]
pub mod gpu;
