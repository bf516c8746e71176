//! Data types shared by the CPU and WGSL kernels.

/// A set of Gaussians, structure of arrays. All vectors have length `len()` (times the
/// per-Gaussian width).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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

    /// Adds an optimiser step to the parameters (`x += step`, anchors unchanged).
    pub fn apply_step(&mut self, d: &GaussianStep) -> crate::Result<()> {
        let n = self.len();
        crate::error::check_len("step.means", n, d.means.len())?;
        crate::error::check_len("step.rotations", n, d.rotations.len())?;
        crate::error::check_len("step.log_scales", n, d.log_scales.len())?;
        crate::error::check_len("step.opacity_logits", n, d.opacity_logits.len())?;
        crate::error::check_len("step.colors", n, d.colors.len())?;
        fn add<const W: usize>(x: &mut [[f32; W]], d: &[[f32; W]]) {
            for (a, b) in x.iter_mut().zip(d) {
                for k in 0..W {
                    a[k] += b[k];
                }
            }
        }
        add(&mut self.means, &d.means);
        add(&mut self.rotations, &d.rotations);
        add(&mut self.log_scales, &d.log_scales);
        for (a, b) in self.opacity_logits.iter_mut().zip(&d.opacity_logits) {
            *a += b;
        }
        add(&mut self.colors, &d.colors);
        Ok(())
    }

    /// Keeps the Gaussians with `keep[i]`, in order (a shorter mask keeps the rest).
    pub fn retain(&mut self, keep: &[bool]) {
        fn filt<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut it = keep.iter();
            v.retain(|_| it.next().copied().unwrap_or(true));
        }
        filt(&mut self.means, keep);
        filt(&mut self.rotations, keep);
        filt(&mut self.log_scales, keep);
        filt(&mut self.opacity_logits, keep);
        filt(&mut self.colors, keep);
        filt(&mut self.anchors, keep);
    }

    /// Appends all of `other`.
    pub fn extend(&mut self, other: Gaussians) {
        self.means.extend(other.means);
        self.rotations.extend(other.rotations);
        self.log_scales.extend(other.log_scales);
        self.opacity_logits.extend(other.opacity_logits);
        self.colors.extend(other.colors);
        self.anchors.extend(other.anchors);
    }
}

/// An optimiser's step for every Gaussian parameter (same layout as [`Gaussians`], without
/// anchors): the parameters become `x + step`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianStep {
    pub means: Vec<[f32; 3]>,
    pub rotations: Vec<[f32; 4]>,
    pub log_scales: Vec<[f32; 3]>,
    pub opacity_logits: Vec<f32>,
    pub colors: Vec<[f32; 3]>,
}

impl GaussianStep {
    /// The zero step for `n` Gaussians.
    pub fn zeros(n: usize) -> Self {
        Self {
            means: vec![[0.0; 3]; n],
            rotations: vec![[0.0; 4]; n],
            log_scales: vec![[0.0; 3]; n],
            opacity_logits: vec![0.0; n],
            colors: vec![[0.0; 3]; n],
        }
    }
}

/// A pinhole camera for rendering.
///
/// Pixel convention (both CPU and WGSL kernels): the pixel with integer index `(x, y)` is the
/// ray through `((x - cx) / fx, (y - cy) / fy, 1)` in camera coordinates, i.e. pixel centres sit at
/// integer coordinates, as in the tracking code (spec section 2.4). The reference 3DGS rasterizer's
/// extra half-pixel shift (section 10.4) is not reproduced; the same convention is used by the
/// normals-from-depth, the depth-to-distance factor and the RGB-D initialisation.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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

/// Side length of a rasterizer tile in pixels (tiles are `TILE_SIZE x TILE_SIZE`).
pub const TILE_SIZE: u32 = 16;

/// Rasterizer constants. `Default` gives the reference values (spec section 10.4), except
/// [`RenderOptions::dilation_px2`], which defaults to INRIA's 0.3 px² (see there).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Gaussians whose camera-frame z is `<= near` are culled (world units; reference 0.2).
    pub near: f32,
    /// Upper clamp of a Gaussian's alpha at a pixel (reference 0.99).
    pub alpha_max: f32,
    /// Contributions with alpha below this are skipped (reference 1/255).
    pub alpha_min: f32,
    /// A pixel stops when its transmittance would fall below this (reference 1e-4).
    pub transmittance_min: f32,
    /// The EWA Jacobian clamps `x/z` and `y/z` to `fov_clamp * tan(fov/2)` (reference 1.3).
    pub fov_clamp: f32,
    /// Background colour, linear RGB (reference black).
    pub background: [f32; 3],
    /// Screen-space low-pass filter, px²: `dilation_px2 · I` is added to every 2D covariance
    /// before it is inverted (and to its determinant and radius), with no opacity compensation.
    /// 0.3 is INRIA's 3DGS (`cov2D + 0.3 I` in diff-gaussian-rasterization) and so what
    /// standard splat viewers render; a map trained with 0.3 renders the same there. 0 is the
    /// HI-SLAM2 reference rasterizer (spec 10.4, "no +0.3 low-pass dilation"). Must be `>= 0`.
    pub dilation_px2: f32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            near: 0.2,
            alpha_max: 0.99,
            alpha_min: 1.0 / 255.0,
            transmittance_min: 1e-4,
            fov_clamp: 1.3,
            background: [0.0; 3],
            dilation_px2: 0.3,
        }
    }
}

/// Gradients of a scalar loss with respect to the rendered images (same layout as
/// [`RenderOutput`]). An empty vector means "no gradient through this output".
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OutputGrads {
    /// dL/dcolor, RGB interleaved, `3 * width * height` (or empty).
    pub color: Vec<f32>,
    /// dL/ddepth, `width * height` (or empty).
    pub depth: Vec<f32>,
    /// dL/dalpha, `width * height` (or empty).
    pub alpha: Vec<f32>,
    /// dL/dnormal, xyz interleaved, `3 * width * height` (or empty); flows into the depth through
    /// the finite-difference normals.
    pub normal: Vec<f32>,
}

/// Gradients of a scalar loss with respect to every Gaussian parameter (same layout as
/// [`Gaussians`], without anchors) and the camera pose.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianGrads {
    /// dL/dmean, world frame.
    pub means: Vec<[f32; 3]>,
    /// dL/dquaternion (wxyz, w.r.t. the stored unnormalised quaternion).
    pub rotations: Vec<[f32; 4]>,
    /// dL/dlog-scale.
    pub log_scales: Vec<[f32; 3]>,
    /// dL/dopacity-logit.
    pub opacity_logits: Vec<f32>,
    /// dL/dcolour.
    pub colors: Vec<[f32; 3]>,
    /// `|dL/dmean2d|` in pixels (the densification statistic of 3DGS), per Gaussian.
    pub mean2d_norm: Vec<f32>,
    /// dL/dxi for the left-perturbation twist of the world-to-camera pose,
    /// `T_cw <- Exp(xi) * T_cw`, `xi = (tau, phi)`: translation first, then rotation.
    pub pose: [f32; 6],
}

impl GaussianGrads {
    /// All-zero gradients for `n` Gaussians.
    pub fn zeros(n: usize) -> Self {
        Self {
            means: vec![[0.0; 3]; n],
            rotations: vec![[0.0; 4]; n],
            log_scales: vec![[0.0; 3]; n],
            opacity_logits: vec![0.0; n],
            colors: vec![[0.0; 3]; n],
            mean2d_norm: vec![0.0; n],
            pose: [0.0; 6],
        }
    }
}
