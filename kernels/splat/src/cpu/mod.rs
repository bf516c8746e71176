//! CPU reference kernels: deterministic, single-threaded, structured by tile.

pub mod backward;
pub mod forward;
pub mod math;
pub mod normals;

pub use backward::backward;
pub use forward::{ForwardState, Projected, TileBuf, forward, project, rasterize_tile, tile_grid};
pub use normals::{normals_from_depth, normals_from_depth_backward};
