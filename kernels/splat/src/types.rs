//! Data types shared by the CPU and WGSL kernels.

/// A set of Gaussians, structure of arrays. All vectors have length `len()` (times the
/// per-Gaussian width).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gaussians {
    /// Means in world coordinates, `[x, y, z]` per Gaussian.
    pub means: Vec<[f32; 3]>,
    /// Rotations as quaternions **wxyz**, not necessarily normalised.
    pub rotations: Vec<[f32; 4]>,
    /// Natural logarithm of the standard deviations along the local axes.
    pub log_scales: Vec<[f32; 3]>,
    /// Opacity logits (`opacity = sigmoid(logit)`).
    pub opacity_logits: Vec<f32>,
    /// Linear RGB colour in [0, 1] (clamped to >= 0 on use).
    pub colors: Vec<[f32; 3]>,
    /// Id of the keyframe that spawned each Gaussian (its anchor for map deformation).
    pub anchors: Vec<u32>,
}

impl Gaussians {
    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.means.len()
    }

    /// True when there are no Gaussians.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
}

/// A pinhole camera for rendering.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderCamera {
    /// Image size in pixels.
    pub width: u32,
    pub height: u32,
    /// Intrinsics in pixels.
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// World-to-camera rotation, row-major 3x3.
    pub rot_cw: [[f32; 3]; 3],
    /// World-to-camera translation.
    pub t_cw: [f32; 3],
}

/// The images a forward pass produces, row-major, `width * height` pixels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// Blended colour, RGB interleaved (`3 * width * height`), black background.
    pub color: Vec<f32>,
    /// Unbiased ray-Gaussian intersection depth (RaDe-GS), normalised by accumulated alpha where
    /// alpha > 0, along the camera z axis, in world units. 0 where nothing was hit.
    pub depth: Vec<f32>,
    /// Accumulated alpha (1 - final transmittance).
    pub alpha: Vec<f32>,
    /// Normals derived from the rendered depth, camera frame, unit length, xyz interleaved; zero
    /// where undefined.
    pub normal: Vec<f32>,
}
