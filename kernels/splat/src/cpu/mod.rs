//! CPU reference kernels: deterministic, structured by tile; the caller picks the thread count
//! ([`Par`]) and the results do not depend on it.

pub mod backward;
pub mod forward;
pub mod math;
pub mod normals;
pub mod par;
mod row;

pub use backward::backward;
pub use backward::backward_with;
pub use forward::{
    ForwardState, Projected, TileBuf, forward, forward_with, project, rasterize_tile, tile_grid,
};
pub use normals::{normals_from_depth, normals_from_depth_backward, normals_from_depth_with};
pub use par::{Par, Spawn};
