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
    // Luma of every pixel once (each is read by up to four gradients).
    let lumas: Vec<f32> = px
        .chunks_exact(3)
        .map(|c| (0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32) / 255.0)
        .collect();
    let luma = |x: usize, y: usize| lumas[y * w + x];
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

#[cfg(test)]
mod tests {
    use hislam_msgs::ImageRgb8;

    use super::*;
    use crate::tracking::motion_filter::{MotionFilterParams, coarse_gray};
    use crate::tracking::synthetic::camera;

    /// TUM fr1/rpy frame `k` at 320x240 (2x2 box), with `f` applied to every 640x480 byte.
    fn tum(k: usize, f: &dyn Fn(usize, u8) -> u8) -> Frame {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/tum_fr1_rpy");
        let list = std::fs::read_to_string(dir.join("rgb.txt")).unwrap();
        let name = list
            .lines()
            .filter(|l| !l.starts_with('#'))
            .nth(k)
            .and_then(|l| l.split_whitespace().nth(1))
            .unwrap()
            .to_string();
        let img = image::open(dir.join(name)).unwrap().to_rgb8();
        let src: Vec<u8> = img
            .as_raw()
            .iter()
            .enumerate()
            .map(|(i, &v)| f(i, v))
            .collect();
        let (w, h) = (img.width() as usize / 2, img.height() as usize / 2);
        let mut data = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let s: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                        .iter()
                        .map(|(dx, dy)| src[((2 * y + dy) * 2 * w + 2 * x + dx) * 3 + c] as u32)
                        .sum();
                    data[(y * w + x) * 3 + c] = (s / 4) as u8;
                }
            }
        }
        Frame {
            image: ImageRgb8 {
                width: w as u32,
                height: h as u32,
                data: data.into(),
            },
            camera: camera(),
        }
    }

    fn blur(f: &Frame, r: isize) -> Frame {
        let (w, h) = (f.image.width as isize, f.image.height as isize);
        let mut out = f.clone();
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let (mut s, mut n) = (0u32, 0u32);
                    for dy in -r..=r {
                        for dx in -r..=r {
                            let (xx, yy) = ((x + dx).clamp(0, w - 1), (y + dy).clamp(0, h - 1));
                            s += f.image.data[((yy * w + xx) * 3 + c) as usize] as u32;
                            n += 1;
                        }
                    }
                    out.image.data.make_mut()[((y * w + x) * 3 + c) as usize] = (s / n) as u8;
                }
            }
        }
        out
    }

    /// Real frames pass the default gate; dark, constant, blurred and noise versions fail the
    /// test meant for them.
    #[test]
    fn default_gate_separates_real_frames_from_bad_ones() {
        let p = MotionFilterParams::default();
        let q = |f: &Frame| frame_quality(f, &coarse_gray(f), p.min_grad as f32);
        for k in [0, 40, 80] {
            let good = q(&tum(k, &|_, v| v));
            assert!(good.textured as f64 >= p.min_texture, "frame {k}: {good:?}");
            assert!(
                (p.min_sharpness..=p.max_sharpness).contains(&(good.sharpness as f64)),
                "frame {k}: {good:?}"
            );
            let dark = q(&tum(k, &|_, v| (v as f32 * 0.05).round() as u8));
            assert!((dark.textured as f64) < p.min_texture, "dark {k}: {dark:?}");
            let grey = q(&tum(k, &|_, _| 128));
            assert!(grey.textured == 0.0, "grey {k}: {grey:?}");
            let b = q(&blur(&tum(k, &|_, v| v), 6));
            assert!((b.sharpness as f64) < p.min_sharpness, "blur {k}: {b:?}");
            let noise = q(&tum(k, &|i, _| {
                // splitmix64 of the byte index: white noise.
                let mut z = (i as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                ((z ^ (z >> 31)) >> 56) as u8
            }));
            assert!(
                (noise.sharpness as f64) > p.max_sharpness,
                "noise {k}: {noise:?}"
            );
        }
    }
}
