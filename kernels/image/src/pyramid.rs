//! Gaussian pyramid (`cv2.pyrDown` semantics) on single-channel `f32` images.

use crate::{ImageError, check_buffer};

/// Index into `0..n` with OpenCV's `BORDER_REFLECT_101` (`-1 -> 1`, `n -> n - 2`).
pub(crate) fn reflect101(i: i64, n: usize) -> usize {
    let n = n as i64;
    if n == 1 {
        return 0;
    }
    let period = 2 * n - 2;
    let mut i = i.rem_euclid(period);
    if i >= n {
        i = period - i;
    }
    i as usize
}

const K5: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

/// Blurs with the 5x5 binomial kernel `[1 4 6 4 1]^T [1 4 6 4 1] / 256` (reflect-101 borders) and
/// keeps every second pixel: output pixel `(x, y)` is centred on input pixel `(2x, 2y)`. Output
/// size `((w + 1) / 2, (h + 1) / 2)`. Returns `(data, width, height)`.
pub fn pyr_down(src: &[f32], w: usize, h: usize) -> Result<(Vec<f32>, usize, usize), ImageError> {
    check_buffer(src.len(), w, h, 1)?;
    let (dw, dh) = (w.div_ceil(2), h.div_ceil(2));
    // Horizontal pass at output columns, all rows.
    let mut tmp = vec![0f32; h * dw];
    for y in 0..h {
        for x in 0..dw {
            let mut s = 0.0;
            for (i, k) in K5.iter().enumerate() {
                let sx = reflect101(2 * x as i64 + i as i64 - 2, w);
                s += k * src[y * w + sx];
            }
            tmp[y * dw + x] = s;
        }
    }
    let mut out = vec![0f32; dw * dh];
    for y in 0..dh {
        for x in 0..dw {
            let mut s = 0.0;
            for (i, k) in K5.iter().enumerate() {
                let sy = reflect101(2 * y as i64 + i as i64 - 2, h);
                s += k * tmp[sy * dw + x];
            }
            out[y * dw + x] = s;
        }
    }
    Ok((out, dw, dh))
}

/// `levels` images: the input, then repeated [`pyr_down`]. Each entry is `(data, width, height)`.
pub fn gaussian_pyramid(
    src: &[f32],
    w: usize,
    h: usize,
    levels: usize,
) -> Result<Vec<(Vec<f32>, usize, usize)>, ImageError> {
    check_buffer(src.len(), w, h, 1)?;
    let mut out = Vec::with_capacity(levels);
    if levels == 0 {
        return Ok(out);
    }
    out.push((src.to_vec(), w, h));
    for _ in 1..levels {
        let Some((d, pw, ph)) = out.last() else { break };
        let next = pyr_down(d, *pw, *ph)?;
        out.push(next);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect101_indices() {
        let got: Vec<usize> = (-3..8).map(|i| reflect101(i, 5)).collect();
        assert_eq!(got, vec![3, 2, 1, 0, 1, 2, 3, 4, 3, 2, 1]);
        assert_eq!(reflect101(-2, 1), 0);
    }

    #[test]
    fn constant_and_linear_are_preserved() {
        let (out, w, h) = pyr_down(&[3.0; 7 * 5], 7, 5).unwrap();
        assert_eq!((w, h), (4, 3));
        assert!(out.iter().all(|&v| (v - 3.0).abs() < 1e-6));
        // A linear ramp in x is preserved at interior output pixels (symmetric kernel).
        let src: Vec<f32> = (0..9 * 9).map(|i| (i % 9) as f32).collect();
        let (out, w, _) = pyr_down(&src, 9, 9).unwrap();
        assert_eq!(w, 5);
        for x in 1..4 {
            assert!((out[2 * w + x] - 2.0 * x as f32).abs() < 1e-5);
        }
        let p = gaussian_pyramid(&src, 9, 9, 3).unwrap();
        assert_eq!(
            p.iter().map(|l| (l.1, l.2)).collect::<Vec<_>>(),
            vec![(9, 9), (5, 5), (3, 3)]
        );
    }
}
