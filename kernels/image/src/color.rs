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
