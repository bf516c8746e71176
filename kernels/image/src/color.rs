//! Colour conversion.

use crate::{ImageError, check_buffer};

/// RGB (interleaved, 8 bits) to grey in grey levels `[0, 255]` as `f32`, with the ITU-R BT.601
/// weights OpenCV uses for `COLOR_RGB2GRAY`: `0.299 R + 0.587 G + 0.114 B` (not rounded).
pub fn rgb_to_gray(src: &[u8], w: usize, h: usize) -> Result<Vec<f32>, ImageError> {
    check_buffer(src.len(), w, h, 3)?;
    Ok(src
        .chunks_exact(3)
        .map(|p| 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_and_order() {
        let g = rgb_to_gray(&[255, 0, 0, 0, 255, 0, 0, 0, 255, 10, 10, 10], 4, 1).unwrap();
        let want = [76.245, 149.685, 29.07, 10.0];
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < 1e-3, "{a} {b}");
        }
        assert!(rgb_to_gray(&[0; 5], 1, 2).is_err());
    }
}

/// ImageNet channel means (RGB) used by the DROID networks (spec §2.3).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Network input normalisation (spec §2.3): interleaved RGB8 to planar (CHW) `f32`,
/// `(v / 255 - mean[c]) / std[c]` per channel, channel order kept (RGB, as HI-SLAM2 feeds it).
pub fn normalize_imagenet_chw(src: &[u8], w: usize, h: usize) -> Result<Vec<f32>, ImageError> {
    check_buffer(src.len(), w, h, 3)?;
    let n = w * h;
    let mut out = vec![0f32; 3 * n];
    for (i, p) in src.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * n + i] = (f32::from(p[c]) / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    Ok(out)
}

#[cfg(test)]
mod norm_tests {
    use super::*;

    #[test]
    fn planar_and_normalised() {
        let src = [255u8, 0, 128, 0, 255, 0];
        let out = normalize_imagenet_chw(&src, 2, 1).unwrap();
        assert_eq!(out.len(), 6);
        assert!((out[0] - (1.0 - 0.485) / 0.229).abs() < 1e-6);
        assert!((out[1] - (0.0 - 0.485) / 0.229).abs() < 1e-6);
        assert!((out[2] - (0.0 - 0.456) / 0.224).abs() < 1e-6);
        assert!((out[3] - (1.0 - 0.456) / 0.224).abs() < 1e-6);
        assert!((out[4] - (128.0 / 255.0 - 0.406) / 0.225).abs() < 1e-6);
        assert!(normalize_imagenet_chw(&src, 1, 1).is_err());
    }
}
