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
//!   tracking convention (pixel centres at integers); see `docs/` for the half-pixel note of the
//!   reference (spec section 2.4 / 10.4).

pub mod types;

pub use types::{Gaussians, RenderCamera, RenderOutput};

#[cfg(feature = "gpu")]
pub mod gpu;
