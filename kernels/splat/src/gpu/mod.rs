//! The WGSL twin of the Gaussian splatting rasterizer, on wgpu (Vulkan or GL; lavapipe in CI).
//!
//! Pipeline (one WGSL file each in `shaders/`, sharing `splat_common.wgsl`):
//! project (EWA conic, RaDe-GS ray-plane, tile counts) -> exclusive prefix sum of the counts ->
//! emit (tile, depth) keys -> stable LSD radix sort by (tile, depth), 8 bits per pass, ties in
//! emission order (the CPU binning's order, tested equal) -> per-tile ranges -> rasterize 16x16
//! tiles front to back -> normals from the rendered depth.
//! Backward: per (tile, Gaussian) partial gradients summed over the tile's pixels in shared memory
//! in a fixed order, then per Gaussian summed over its tiles in a fixed order and pushed through
//! the projection. There are no float atomics (only the sort's per-block digit histograms count
//! with integer workgroup atomics, whose totals do not depend on the order), so every output is
//! bit-identical across runs.
//!
//! API: the same types as [`crate::cpu`]: `Context::render(&Gaussians, &RenderCamera,
//! &RenderOptions)` (options are kernel uniforms, incl. the background) and
//! `Context::backward(&Forward, &OutputGrads) -> GaussianGrads` (incl. `mean2d_norm` and the
//! se(3) pose gradient). A normal-image gradient is chained into a depth gradient on the CPU
//! (`cpu::normals_from_depth_backward`, O(pixels)) before the WGSL backward.
//! `tests/gpu_vs_cpu.rs` checks both against the CPU reference.
//!
//! Conventions are those of the crate root: camera frame x right, y down, z forward, pixel
//! `(x, y)` is the ray through pixel coordinate `(x, y)` (centres at integers), quaternions wxyz.
//! The z-depth normalisation uses `l_pix = |((x - cx) / fx, (y - cy) / fy, 1)|`, i.e. `(cx, cy)`
//! consistently with that pixel convention (spec 10.4 allows this instead of `(W/2, H/2)`).

mod host;

pub use host::{Context, ContextOptions, Forward, GpuError};

// The gradient types are the crate-level ones, shared with the CPU kernels.
pub use crate::types::{GaussianGrads, OutputGrads};

#[cfg(test)]
mod tests;
