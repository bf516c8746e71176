//! Per-frame image quality for the motion filter's robustness gate (docs/tracking.md,
//! "Robustness"): how much texture a frame has and how sharp it is, independent of any other
//! frame. Pure numerics on the frame's pixels.

use hislam_msgs::Frame;

use super::motion_filter::Gray;

/// Texture and sharpness of one frame. Both are robust to the few sharp edges that undistortion
/// leaves at the black image border (they are fractions and medians, not means).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameQuality {
    /// Fraction of interior coarse pixels whose coarse luma gradient magnitude (central
    /// differences on the 1/8 image, intensity in [0, 1] per coarse pixel) exceeds `min_grad`.
    pub textured: f32,
    /// Median over those textured coarse pixels of `8 · mean |fine gradient| / |coarse gradient|`
    /// (fine = full resolution, per pixel, over the pixel's 8x8 block): about 1 when the block
    /// has no detail finer than the coarse grid (heavy blur), larger for sharp texture. 0 when no
    /// pixel is textured.
    pub sharpness: f32,
}

/// The quality of `frame` (RGB8), with `coarse` its coarse grey image
/// ([`super::motion_filter::coarse_gray`]).
pub fn frame_quality(frame: &Frame, coarse: &Gray, min_grad: f32) -> FrameQuality {
    let (w, h) = (frame.image.width as usize, frame.image.height as usize);
    let px = &frame.image.data;
    if px.len() != w * h * 3 || coarse.w < 3 || coarse.h < 3 || coarse.w * 8 > w || coarse.h * 8 > h
    {
        return FrameQuality {
            textured: 0.0,
            sharpness: 0.0,
        };
    }
    let luma = |x: usize, y: usize| {
        let c = &px[(y * w + x) * 3..(y * w + x) * 3 + 3];
        (0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32) / 255.0
    };
    let (cw, ch) = (coarse.w, coarse.h);
    let at = |x: usize, y: usize| coarse.data[y * cw + x];
    let mut ratios = Vec::new();
    let mut interior = 0usize;
    for cy in 1..ch - 1 {
        for cx in 1..cw - 1 {
            interior += 1;
            let gx = 0.5 * (at(cx + 1, cy) - at(cx - 1, cy));
            let gy = 0.5 * (at(cx, cy + 1) - at(cx, cy - 1));
            let gc = (gx * gx + gy * gy).sqrt();
            if gc <= min_grad {
                continue;
            }
            let mut fsum = 0.0f32;
            for y in 8 * cy..8 * cy + 8 {
                for x in 8 * cx..8 * cx + 8 {
                    let fx = 0.5 * (luma((x + 1).min(w - 1), y) - luma(x.saturating_sub(1), y));
                    let fy = 0.5 * (luma(x, (y + 1).min(h - 1)) - luma(x, y.saturating_sub(1)));
                    fsum += (fx * fx + fy * fy).sqrt();
                }
            }
            ratios.push(8.0 * fsum / 64.0 / gc);
        }
    }
    let textured = ratios.len() as f32 / interior.max(1) as f32;
    let sharpness = if ratios.is_empty() {
        0.0
    } else {
        let m = ratios.len() / 2;
        *ratios.select_nth_unstable_by(m, f32::total_cmp).1
    };
    FrameQuality {
        textured,
        sharpness,
    }
}
