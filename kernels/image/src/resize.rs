//! Bilinear resize with OpenCV `cv2.resize(..., interpolation=INTER_LINEAR)` semantics.
//!
//! Destination pixel `dx` samples the source at `sx = (dx + 0.5) * (w_src / w_dst) - 0.5`
//! (half-pixel centre mapping), computed in `f32` like OpenCV. Borders are clamped: a coordinate
//! left of the first pixel centre uses column 0 with weight 1, one right of the last centre uses
//! the last column with weight 1. Rows likewise.
//!
//! The `f32` variant reproduces OpenCV's float path to rounding error. The `u8` variant computes in
//! float and rounds to nearest; OpenCV's 8-bit path uses 11-bit fixed-point weights (and IPP where
//! available), so results can differ from `cv2.resize` by one grey level on some pixels (the
//! fixture test bounds this).

use crate::{ImageError, check_buffer};

/// One axis of the interpolation: for each destination index, the first source index and the
/// weight of the second tap (`1 - w` goes to the first). The second tap is `min(i0 + 1, n - 1)`.
#[derive(Clone, Debug)]
struct Taps {
    i0: Vec<usize>,
    w1: Vec<f32>,
}

fn taps(n_src: usize, n_dst: usize) -> Taps {
    let scale = n_src as f64 / n_dst as f64;
    let mut i0 = Vec::with_capacity(n_dst);
    let mut w1 = Vec::with_capacity(n_dst);
    for d in 0..n_dst {
        let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
        let mut s = f.floor();
        let mut a = f - s;
        if s < 0.0 {
            s = 0.0;
            a = 0.0;
        }
        let mut si = s as usize;
        if si >= n_src - 1 {
            si = n_src - 1;
            a = 0.0;
        }
        i0.push(si);
        w1.push(a);
    }
    Taps { i0, w1 }
}

fn resize_generic<T: Copy>(
    src: &[T],
    (w, h, c): (usize, usize, usize),
    (dw, dh): (usize, usize),
    to_f: impl Fn(T) -> f32,
    from_f: impl Fn(f32) -> T,
) -> Result<Vec<T>, ImageError> {
    check_buffer(src.len(), w, h, c)?;
    if dw == 0 || dh == 0 {
        return Err(ImageError::Size(format!("target size {dw}x{dh} is empty")));
    }
    let tx = taps(w, dw);
    let ty = taps(h, dh);
    // Horizontal pass into float rows (each source row is needed by at most a few outputs, so a
    // full intermediate image keeps the code simple and the cost linear).
    let mut rows = vec![0f32; h * dw * c];
    for y in 0..h {
        let srow = &src[y * w * c..(y + 1) * w * c];
        let drow = &mut rows[y * dw * c..(y + 1) * dw * c];
        for dx in 0..dw {
            let x0 = tx.i0[dx];
            let x1 = (x0 + 1).min(w - 1);
            let a = tx.w1[dx];
            for k in 0..c {
                let v0 = to_f(srow[x0 * c + k]);
                let v1 = to_f(srow[x1 * c + k]);
                drow[dx * c + k] = v0 * (1.0 - a) + v1 * a;
            }
        }
    }
    let mut out = Vec::with_capacity(dw * dh * c);
    for dy in 0..dh {
        let y0 = ty.i0[dy];
        let y1 = (y0 + 1).min(h - 1);
        let b = ty.w1[dy];
        let r0 = &rows[y0 * dw * c..(y0 + 1) * dw * c];
        let r1 = &rows[y1 * dw * c..(y1 + 1) * dw * c];
        for i in 0..dw * c {
            out.push(from_f(r0[i] * (1.0 - b) + r1[i] * b));
        }
    }
    Ok(out)
}

/// Resizes an interleaved 8-bit image of `w x h` pixels and `c` channels to `dw x dh`
/// (bilinear, half-pixel centres, clamped borders; values rounded to nearest).
pub fn resize_bilinear_u8(
    src: &[u8],
    w: usize,
    h: usize,
    c: usize,
    dw: usize,
    dh: usize,
) -> Result<Vec<u8>, ImageError> {
    resize_generic(src, (w, h, c), (dw, dh), f32::from, |v| {
        v.round().clamp(0.0, 255.0) as u8
    })
}

/// Resizes an interleaved `f32` image of `w x h` pixels and `c` channels to `dw x dh`
/// (bilinear, half-pixel centres, clamped borders). Units are kept (e.g. metres for depth).
pub fn resize_bilinear_f32(
    src: &[f32],
    w: usize,
    h: usize,
    c: usize,
    dw: usize,
    dh: usize,
) -> Result<Vec<f32>, ImageError> {
    resize_generic(src, (w, h, c), (dw, dh), |v| v, |v| v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_size_is_a_copy() {
        let src: Vec<u8> = (0..5 * 3 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_bilinear_u8(&src, 5, 3, 3, 5, 3).unwrap(), src);
    }

    #[test]
    fn half_pixel_mapping_independent_formula() {
        // 4 -> 2 in x: dst 0 samples src x = 0.5, dst 1 samples 2.5 (average of neighbours).
        let src = [0f32, 10.0, 20.0, 40.0];
        let out = resize_bilinear_f32(&src, 4, 1, 1, 2, 1).unwrap();
        assert_eq!(out, vec![5.0, 30.0]);
        // 2 -> 4 upsampling: x = -0.25 (clamped to 0), 0.25, 0.75, 1.25 (clamped to 1).
        let src = [0f32, 8.0];
        let out = resize_bilinear_f32(&src, 2, 1, 1, 4, 1).unwrap();
        assert_eq!(out, vec![0.0, 2.0, 6.0, 8.0]);
    }

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![77u8; 9 * 7 * 3];
        let out = resize_bilinear_u8(&src, 9, 7, 3, 4, 13).unwrap();
        assert!(out.iter().all(|&v| v == 77));
        assert_eq!(out.len(), 4 * 13 * 3);
    }

    #[test]
    fn bad_sizes_are_errors() {
        assert!(resize_bilinear_u8(&[0u8; 5], 2, 2, 1, 1, 1).is_err());
        assert!(resize_bilinear_u8(&[0u8; 4], 2, 2, 1, 0, 1).is_err());
        assert!(resize_bilinear_u8(&[], 0, 2, 1, 1, 1).is_err());
    }
}
