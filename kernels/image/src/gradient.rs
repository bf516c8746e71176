//! Image gradients.

use crate::pyramid::reflect101;
use crate::{ImageError, check_buffer};

/// Horizontal and vertical derivatives of a single-channel image, row-major, same size as the
/// input, in input units per pixel (`+x` right, `+y` down).
#[derive(Clone, Debug, PartialEq)]
pub struct Gradients {
    pub gx: Vec<f32>,
    pub gy: Vec<f32>,
}

/// 3x3 Sobel derivatives with reflect-101 borders, normalised by 1/8 so that a ramp of slope `s`
/// per pixel gives `s` (this is `cv2.Sobel(img, CV_32F, 1, 0, ksize=3) / 8`).
pub fn sobel(src: &[f32], w: usize, h: usize) -> Result<Gradients, ImageError> {
    check_buffer(src.len(), w, h, 1)?;
    let at = |x: i64, y: i64| src[reflect101(y, h) * w + reflect101(x, w)];
    let mut gx = vec![0f32; w * h];
    let mut gy = vec![0f32; w * h];
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let dx = (at(x + 1, y - 1) - at(x - 1, y - 1))
                + 2.0 * (at(x + 1, y) - at(x - 1, y))
                + (at(x + 1, y + 1) - at(x - 1, y + 1));
            let dy = (at(x - 1, y + 1) - at(x - 1, y - 1))
                + 2.0 * (at(x, y + 1) - at(x, y - 1))
                + (at(x + 1, y + 1) - at(x + 1, y - 1));
            let i = y as usize * w + x as usize;
            gx[i] = dx / 8.0;
            gy[i] = dy / 8.0;
        }
    }
    Ok(Gradients { gx, gy })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_has_its_slope() {
        let (w, h) = (6, 5);
        let src: Vec<f32> = (0..w * h)
            .map(|i| 2.0 * (i % w) as f32 - 3.0 * (i / w) as f32)
            .collect();
        let g = sobel(&src, w, h).unwrap();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                assert!((g.gx[y * w + x] - 2.0).abs() < 1e-6);
                assert!((g.gy[y * w + x] + 3.0).abs() < 1e-6);
            }
        }
        // Reflect-101 borders give zero derivative across the edge.
        assert_eq!(g.gx[2 * w], 0.0);
    }
}
