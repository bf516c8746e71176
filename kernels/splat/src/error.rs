//! Error type of the splatting kernels.

/// Errors of the splatting kernels: bad inputs are reported, never panicked on.
#[derive(Debug, thiserror::Error)]
pub enum SplatError {
    /// Input arrays disagree in length.
    #[error("{what}: expected {expected} elements, got {got}")]
    Length {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// Camera intrinsics or image size are unusable.
    #[error("bad camera: {0}")]
    Camera(String),
    /// The forward state does not belong to these inputs.
    #[error("forward state does not match the inputs: {0}")]
    State(String),
    /// A PLY file could not be read or written.
    #[error("PLY: {0}")]
    Ply(String),
    /// The WGSL rasterizer failed (no adapter, device error; feature `gpu`).
    #[error("WGSL rasterizer: {0}")]
    Gpu(String),
    /// Other invalid input (e.g. an empty view set, a bad configuration value).
    #[error("invalid input: {0}")]
    Invalid(String),
}

/// Result alias of the crate.
pub type Result<T> = std::result::Result<T, SplatError>;

pub(crate) fn check_len(what: &'static str, expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(SplatError::Length {
            what,
            expected,
            got,
        })
    }
}
