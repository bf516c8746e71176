//! Image kernels: resizing, undistortion, target-size rule, colour conversion, pyramids and
//! gradients (pure numerics: no I/O, no threads, no global state).
//!
//! Conventions (shared with `hislam-msgs`):
//! - Images are row-major slices; multi-channel images are interleaved (`data[(y * w + x) * c + k]`).
//! - Pixel `(u, v)` has its centre at integer coordinates, `u` grows right, `v` down (OpenCV).
//!   Continuous coordinate `u = 0.0` is the centre of the first column, so the image covers
//!   `[-0.5, w - 0.5]`.
//! - Intrinsics `fx, fy, cx, cy` are in pixels of the image they describe.

pub mod color;
pub mod gradient;
pub mod pyramid;
pub mod resize;
pub mod sample;
pub mod size;
pub mod undistort;

pub use color::{IMAGENET_MEAN, IMAGENET_STD, normalize_imagenet_chw, rgb_to_gray};
pub use gradient::{Gradients, sobel};
pub use pyramid::{gaussian_pyramid, pyr_down};
pub use resize::{
    ResizeScratch, resize_bilinear_f32, resize_bilinear_u8, resize_bilinear_u8_into,
    resize_nearest_f32,
};
pub use sample::{Border, sample_bilinear};
pub use size::{
    Intrinsics, MAX_PIXELS, RES_PIXELS, crop_border, crop_intrinsics, scale_intrinsics, target_size,
};
pub use undistort::{Distortion, UndistortMap, distort_normalized, undistort_normalized};

/// Errors of the image kernels (bad sizes or parameters; never raised for valid input).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    /// `data.len()` does not match `width * height * channels`.
    #[error("image buffer has {len} values, expected {width}x{height}x{channels} = {}", width * height * channels)]
    BufferSize {
        len: usize,
        width: usize,
        height: usize,
        channels: usize,
    },
    /// A zero-sized image or a size that does not fit.
    #[error("invalid image size: {0}")]
    Size(String),
    /// Intrinsics or distortion coefficients that are NaN, infinite, zero or negative.
    #[error("invalid camera parameters: {0}")]
    Camera(String),
}

/// Checks that `len == width * height * channels` and that the image is not empty.
pub fn check_buffer(
    len: usize,
    width: usize,
    height: usize,
    channels: usize,
) -> Result<(), ImageError> {
    if width == 0 || height == 0 || channels == 0 {
        return Err(ImageError::Size(format!(
            "{width}x{height}x{channels} is empty"
        )));
    }
    let want = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels));
    if want != Some(len) {
        return Err(ImageError::BufferSize {
            len,
            width,
            height,
            channels,
        });
    }
    Ok(())
}
