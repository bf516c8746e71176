//! Per-frame image quality for the motion filter's robustness gate (docs/tracking.md,
//! "Robustness"): how much texture a frame has and how sharp it is, independent of any other
//! frame. Pure numerics on the frame's pixels.

use hislam_msgs::Frame;

use super::motion_filter::Gray;

/// Texture and sharpness of one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameQuality {
    /// Mean luma, intensities in [0, 1].
    pub mean: f32,
    /// RMS central-difference luma gradient of the coarse (1/8) image, intensity per coarse pixel.
    pub coarse_grad: f32,
    /// RMS central-difference luma gradient at full resolution, intensity per full-res pixel.
    pub fine_grad: f32,
}

impl FrameQuality {
    /// `8 · fine_grad / coarse_grad`: about 1 for an image with no detail finer than the coarse
    /// grid (heavy blur), several times that for a sharp natural image; 0 without texture.
    pub fn sharpness(&self) -> f32 {
        if self.coarse_grad > 0.0 {
            8.0 * self.fine_grad / self.coarse_grad
        } else {
            0.0
        }
    }
}

/// RMS central-difference gradient of a grey image (border pixels skipped).
fn rms_gradient(w: usize, h: usize, at: impl Fn(usize, usize) -> f32) -> f32 {
    if w < 3 || h < 3 {
        return 0.0;
    }
    let mut s = 0.0f64;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let gx = 0.5 * (at(x + 1, y) - at(x - 1, y));
            let gy = 0.5 * (at(x, y + 1) - at(x, y - 1));
            s += (gx * gx + gy * gy) as f64;
        }
    }
    (s / ((w - 2) * (h - 2)) as f64).sqrt() as f32
}

/// The quality of `frame` (RGB8), with `coarse` its coarse grey image
/// ([`super::motion_filter::coarse_gray`]).
pub fn frame_quality(frame: &Frame, coarse: &Gray) -> FrameQuality {
    let (w, h) = (frame.image.width as usize, frame.image.height as usize);
    let px = &frame.image.data;
    let luma: Vec<f32> = px
        .chunks_exact(3)
        .map(|c| (0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32) / 255.0)
        .collect();
    let mean = if luma.is_empty() {
        0.0
    } else {
        (luma.iter().map(|&v| v as f64).sum::<f64>() / luma.len() as f64) as f32
    };
    let fine_grad = if luma.len() == w * h {
        rms_gradient(w, h, |x, y| luma[y * w + x])
    } else {
        0.0
    };
    let coarse_grad = rms_gradient(coarse.w, coarse.h, |x, y| coarse.data[y * coarse.w + x]);
    FrameQuality {
        mean,
        coarse_grad,
        fine_grad,
    }
}
