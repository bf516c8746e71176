//! Geometry a run exports for viewers: a coloured triangle mesh fused from depth images
//! ([`tsdf`]: TSDF integration; [`mcubes`]: marching cubes), the keyframes' coloured point cloud
//! filtered by multi-view depth consistency ([`points`]), and their binary PLY encodings
//! ([`ply`]).
//!
//! Pure numerics: no files, threads or clocks; results depend only on the inputs (sparse voxel
//! blocks are kept in a `BTreeMap`, every loop runs in a fixed order), so they are bit-identical
//! across runs.
//!
//! Conventions: world units are the caller's (the run's SLAM scale); poses are [`Se3`]s stated
//! per field (`T_cw` world-to-camera for depth views, `T_wc` camera-to-world for keyframes);
//! cameras are pinhole with OpenCV axes (x right, y down, z forward) and pixel centres at integer
//! coordinates: pixel `(u, v)` is the ray through `((u - cx) / fx, (v - cy) / fy, 1)`.

pub mod mcubes;
pub mod ply;
pub mod points;
pub mod tsdf;

pub use hislam_geom::Se3;
pub use mcubes::Mesh;
pub use points::{ConsistencyParams, KeyframeDepth, consistent_points};
pub use tsdf::{DepthView, Pinhole, TsdfParams, TsdfVolume};

/// Errors of the reconstruction kernels.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReconError {
    /// A parameter is out of range.
    #[error("{name}: {reason}")]
    Param { name: &'static str, reason: String },
    /// An input buffer has the wrong size.
    #[error("{what}: {got} values, expected {expected}")]
    Size {
        what: &'static str,
        got: usize,
        expected: usize,
    },
}

pub(crate) fn check_size(
    what: &'static str,
    got: usize,
    expected: usize,
) -> Result<(), ReconError> {
    if got == expected {
        Ok(())
    } else {
        Err(ReconError::Size {
            what,
            got,
            expected,
        })
    }
}
