//! Bilinear resize with OpenCV `cv2.resize(..., interpolation=INTER_LINEAR)` semantics.
//!
//! Destination pixel `dx` samples the source at `sx = (dx + 0.5) * (w_src / w_dst) - 0.5`
//! (half-pixel centre mapping), computed in `f32` like OpenCV. Borders are clamped: a coordinate
//! left of the first pixel centre uses column 0 with weight 1, one right of the last centre uses
//! the last column with weight 1. Rows likewise.
//!
//! The `f32` variant reproduces OpenCV's float path to rounding error. The `u8` variant reproduces
//! OpenCV's 8-bit fixed-point path bit for bit (checked against `cv2.resize` of OpenCV 5.1 in
//! `tests/opencv.rs`): weights are rounded to multiples of 1/2048, the horizontal pass sums in
//! integers, and the vertical pass combines two rows as
//! `((r0 >> 4) * b0 >> 16) + ((r1 >> 4) * b1 >> 16) + 2 >> 2`. In y, OpenCV does not clamp the
//! weight at the borders, it clamps the row index (both taps read the same row), which is also
//! what happens here.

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
/// (bilinear, half-pixel centres, clamped borders), bit-exact with OpenCV's `INTER_LINEAR`.
pub fn resize_bilinear_u8(
    src: &[u8],
    w: usize,
    h: usize,
    c: usize,
    dw: usize,
    dh: usize,
) -> Result<Vec<u8>, ImageError> {
    let mut out = Vec::new();
    resize_bilinear_u8_into(
        src,
        (w, h, c),
        (dw, dh),
        &mut ResizeScratch::default(),
        &mut out,
    )?;
    Ok(out)
}

/// Buffers and taps of [`resize_bilinear_u8_into`], kept between calls of the same geometry
/// (no allocation per frame).
#[derive(Clone, Debug, Default)]
pub struct ResizeScratch {
    /// `(w, h, c, dw, dh)` the taps below were computed for.
    key: (usize, usize, usize, usize, usize),
    /// Per destination column: byte offsets (`x * c`) of both taps and their fixed-point weights.
    xs: Vec<(usize, usize, i32, i32)>,
    /// Per destination row: both source rows and their fixed-point weights.
    ys: Vec<(usize, usize, i32, i32)>,
    /// Source rows some destination row reads.
    used: Vec<bool>,
    /// Horizontal pass: `h` rows of `dw * c` values (source value times 2048).
    rows: Vec<i32>,
}

const ONE: f32 = 2048.0;

fn fixed(a: f32) -> (i32, i32) {
    (
        ((1.0 - a) * ONE).round_ties_even() as i32,
        (a * ONE).round_ties_even() as i32,
    )
}

impl ResizeScratch {
    fn prepare(&mut self, (w, h, c): (usize, usize, usize), (dw, dh): (usize, usize)) {
        if self.key == (w, h, c, dw, dh) && !self.xs.is_empty() {
            return;
        }
        self.key = (w, h, c, dw, dh);
        let tx = taps(w, dw);
        self.xs = tx
            .i0
            .iter()
            .zip(&tx.w1)
            .map(|(&x0, &a)| {
                let (a0, a1) = fixed(a);
                (x0 * c, (x0 + 1).min(w - 1) * c, a0, a1)
            })
            .collect();
        let scale = h as f64 / dh as f64;
        self.used = vec![false; h];
        self.ys = (0..dh)
            .map(|dy| {
                // Unclamped weight, clamped rows (OpenCV's vertical setup).
                let f = ((dy as f64 + 0.5) * scale - 0.5) as f32;
                let sy = f.floor();
                let (b0, b1) = fixed(f - sy);
                let sy = sy as i64;
                let clip = |v: i64| v.clamp(0, h as i64 - 1) as usize;
                let (y0, y1) = (clip(sy), clip(sy + 1));
                self.used[y0] = true;
                self.used[y1] = true;
                (y0, y1, b0, b1)
            })
            .collect();
        self.rows.clear();
        self.rows.resize(h * dw * c, 0);
    }
}

/// [`resize_bilinear_u8`] with `scratch` reused between calls and the result in `out` (resized
/// to `dw * dh * c`). Same integer arithmetic, same bytes; only the source rows some output row
/// reads go through the horizontal pass.
pub fn resize_bilinear_u8_into(
    src: &[u8],
    (w, h, c): (usize, usize, usize),
    (dw, dh): (usize, usize),
    scratch: &mut ResizeScratch,
    out: &mut Vec<u8>,
) -> Result<(), ImageError> {
    check_buffer(src.len(), w, h, c)?;
    if dw == 0 || dh == 0 {
        return Err(ImageError::Size(format!("target size {dw}x{dh} is empty")));
    }
    scratch.prepare((w, h, c), (dw, dh));
    // The same code with the channel count as a constant (the inner loops unroll).
    match c {
        1 => horizontal::<1>(src, w, dw, scratch),
        3 => horizontal3(src, w, dw, scratch),
        4 => horizontal::<4>(src, w, dw, scratch),
        _ => horizontal_any(src, w, c, dw, scratch),
    }
    let n = dw * c;
    out.clear();
    out.resize(n * dh, 0);
    for (orow, &(y0, y1, b0, b1)) in out.chunks_exact_mut(n).zip(&scratch.ys) {
        let r0 = &scratch.rows[y0 * n..(y0 + 1) * n];
        let r1 = &scratch.rows[y1 * n..(y1 + 1) * n];
        for ((o, &v0), &v1) in orow.iter_mut().zip(r0).zip(r1) {
            let v = (((v0 >> 4) * b0) >> 16) + (((v1 >> 4) * b1) >> 16);
            *o = ((v + 2) >> 2).clamp(0, 255) as u8;
        }
    }
    Ok(())
}

/// Horizontal pass of the used rows, `C` channels.
fn horizontal<const C: usize>(src: &[u8], w: usize, dw: usize, s: &mut ResizeScratch) {
    let n = dw * C;
    for (y, (drow, &used)) in s.rows.chunks_exact_mut(n).zip(&s.used).enumerate() {
        if !used {
            continue;
        }
        let srow = &src[y * w * C..(y + 1) * w * C];
        for (d, &(o0, o1, a0, a1)) in drow.chunks_exact_mut(C).zip(&s.xs) {
            let (s0, s1) = (&srow[o0..o0 + C], &srow[o1..o1 + C]);
            for k in 0..C {
                d[k] = i32::from(s0[k]) * a0 + i32::from(s1[k]) * a1;
            }
        }
    }
}

/// Horizontal pass of the used rows, 3 channels: on x86-64 a destination pixel whose taps are
/// adjacent source pixels goes through SSE2 (`_mm_madd_epi16` of the tap pairs: exact `i32`
/// products and sums of values below 2^8 and weights at most 2^11, so the same integers), its four
/// `i32` lanes stored at once (the fourth is the next pixel's first channel, written next).
fn horizontal3(src: &[u8], w: usize, dw: usize, s: &mut ResizeScratch) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        let n = dw * 3;
        for (y, (drow, &used)) in s.rows.chunks_exact_mut(n).zip(&s.used).enumerate() {
            if !used {
                continue;
            }
            let srow = &src[y * w * 3..(y + 1) * w * 3];
            for (j, &(o0, o1, a0, a1)) in s.xs.iter().enumerate() {
                if o1 == o0 + 3 && o0 + 8 <= srow.len() && j + 1 < dw {
                    let b = &srow[o0..o0 + 8];
                    let v = u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
                    let wp = ((a1 as u32) << 16) | (a0 as u32 & 0xffff);
                    let d = &mut drow[j * 3..j * 3 + 4];
                    // SAFETY: SSE2 is part of the x86-64 baseline; the store writes the
                    // bounds-checked 4-element slice `d`.
                    unsafe {
                        let v16 =
                            _mm_unpacklo_epi8(_mm_cvtsi64_si128(v as i64), _mm_setzero_si128());
                        // [c0 c1 c2 d0 d1 d2 . .] -> [c0 d0 c1 d1 c2 d2 . .].
                        let t = _mm_unpacklo_epi16(v16, _mm_srli_si128::<6>(v16));
                        let r = _mm_madd_epi16(t, _mm_set1_epi32(wp as i32));
                        _mm_storeu_si128(d.as_mut_ptr().cast(), r);
                    }
                } else {
                    let (s0, s1) = (&srow[o0..o0 + 3], &srow[o1..o1 + 3]);
                    let d = &mut drow[j * 3..j * 3 + 3];
                    for k in 0..3 {
                        d[k] = i32::from(s0[k]) * a0 + i32::from(s1[k]) * a1;
                    }
                }
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    horizontal::<3>(src, w, dw, s);
}

/// Horizontal pass of the used rows, any channel count.
fn horizontal_any(src: &[u8], w: usize, c: usize, dw: usize, s: &mut ResizeScratch) {
    let n = dw * c;
    for (y, (drow, &used)) in s.rows.chunks_exact_mut(n).zip(&s.used).enumerate() {
        if !used {
            continue;
        }
        let srow = &src[y * w * c..(y + 1) * w * c];
        for (d, &(o0, o1, a0, a1)) in drow.chunks_exact_mut(c).zip(&s.xs) {
            for k in 0..c {
                d[k] = i32::from(srow[o0 + k]) * a0 + i32::from(srow[o1 + k]) * a1;
            }
        }
    }
}

/// The original formulation of [`resize_bilinear_u8`] (test reference: same bytes).
#[cfg(test)]
fn resize_u8_reference(
    src: &[u8],
    w: usize,
    h: usize,
    c: usize,
    dw: usize,
    dh: usize,
) -> Result<Vec<u8>, ImageError> {
    check_buffer(src.len(), w, h, c)?;
    if dw == 0 || dh == 0 {
        return Err(ImageError::Size(format!("target size {dw}x{dh} is empty")));
    }
    const ONE: f32 = 2048.0;
    let fixed = |a: f32| -> (i32, i32) {
        (
            ((1.0 - a) * ONE).round_ties_even() as i32,
            (a * ONE).round_ties_even() as i32,
        )
    };
    let tx = taps(w, dw);
    let xw: Vec<(i32, i32)> = tx.w1.iter().map(|&a| fixed(a)).collect();
    // Horizontal pass in integers (source value times 2048).
    let mut rows = vec![0i32; h * dw * c];
    for y in 0..h {
        let srow = &src[y * w * c..(y + 1) * w * c];
        let drow = &mut rows[y * dw * c..(y + 1) * dw * c];
        for dx in 0..dw {
            let x0 = tx.i0[dx];
            let x1 = (x0 + 1).min(w - 1);
            let (a0, a1) = xw[dx];
            for k in 0..c {
                drow[dx * c + k] =
                    i32::from(srow[x0 * c + k]) * a0 + i32::from(srow[x1 * c + k]) * a1;
            }
        }
    }
    let scale = h as f64 / dh as f64;
    let mut out = Vec::with_capacity(dw * dh * c);
    for dy in 0..dh {
        // Unclamped weight, clamped rows (OpenCV's vertical setup).
        let f = ((dy as f64 + 0.5) * scale - 0.5) as f32;
        let sy = f.floor();
        let (b0, b1) = fixed(f - sy);
        let sy = sy as i64;
        let clip = |v: i64| v.clamp(0, h as i64 - 1) as usize;
        let (y0, y1) = (clip(sy), clip(sy + 1));
        let r0 = &rows[y0 * dw * c..(y0 + 1) * dw * c];
        let r1 = &rows[y1 * dw * c..(y1 + 1) * dw * c];
        for (&v0, &v1) in r0.iter().zip(r1) {
            let v = (((v0 >> 4) * b0) >> 16) + (((v1 >> 4) * b1) >> 16);
            out.push(((v + 2) >> 2).clamp(0, 255) as u8);
        }
    }
    Ok(out)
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

/// Nearest-neighbour resize of an interleaved `f32` image with half-pixel centres
/// (`cv2.INTER_NEAREST_EXACT`: destination `dx` reads source `floor((dx + 0.5) * w / dw)`).
/// For maps whose invalid value must not be blended (depth in metres, 0 = invalid).
pub fn resize_nearest_f32(
    src: &[f32],
    w: usize,
    h: usize,
    c: usize,
    dw: usize,
    dh: usize,
) -> Result<Vec<f32>, ImageError> {
    check_buffer(src.len(), w, h, c)?;
    if dw == 0 || dh == 0 {
        return Err(ImageError::Size(format!("target size {dw}x{dh} is empty")));
    }
    let pick = |d: usize, n: usize, nd: usize| (((2 * d + 1) * n) / (2 * nd)).min(n - 1);
    let xs: Vec<usize> = (0..dw).map(|x| pick(x, w, dw)).collect();
    let mut out = Vec::with_capacity(dw * dh * c);
    for dy in 0..dh {
        let row = &src[pick(dy, h, dh) * w * c..][..w * c];
        for &sx in &xs {
            out.extend_from_slice(&row[sx * c..(sx + 1) * c]);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reused-scratch path gives the reference bytes for down- and upsampling, odd ratios,
    /// 1 to 5 channels, and a scratch reused across geometries.
    #[test]
    fn into_matches_the_reference() {
        let mut s = 5u32;
        let mut scratch = ResizeScratch::default();
        let mut out = vec![0xAAu8; 3];
        for (w, h, dw, dh) in [
            (640, 480, 320, 240),
            (64, 48, 16, 8),
            (37, 23, 11, 17),
            (9, 7, 40, 3),
            (1200, 680, 616, 344),
            (5, 3, 5, 3),
            (1, 1, 3, 2),
        ] {
            for c in 1..=5 {
                let src: Vec<u8> = (0..w * h * c)
                    .map(|_| {
                        s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                        (s >> 24) as u8
                    })
                    .collect();
                let want = resize_u8_reference(&src, w, h, c, dw, dh).unwrap();
                resize_bilinear_u8_into(&src, (w, h, c), (dw, dh), &mut scratch, &mut out).unwrap();
                assert!(out == want, "{w}x{h}x{c} -> {dw}x{dh}");
                assert!(resize_bilinear_u8(&src, w, h, c, dw, dh).unwrap() == want);
            }
        }
    }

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
    fn nearest_half_pixel() {
        // 4 -> 2: dst 0 covers src [0, 2), its centre 1.0 lies in src pixel 1; dst 1 in pixel 3.
        let src = [0f32, 1.0, 2.0, 3.0];
        assert_eq!(
            resize_nearest_f32(&src, 4, 1, 1, 2, 1).unwrap(),
            vec![1.0, 3.0]
        );
        // 2 -> 4 upsampling repeats each pixel twice.
        let src = [5f32, 0.0];
        assert_eq!(
            resize_nearest_f32(&src, 2, 1, 1, 4, 1).unwrap(),
            vec![5.0, 5.0, 0.0, 0.0]
        );
        // 3 -> 2: centres at 0.75 and 2.25 -> pixels 0 and 2; never blends values.
        let src = [1f32, 0.0, 7.0];
        assert_eq!(
            resize_nearest_f32(&src, 3, 1, 1, 2, 1).unwrap(),
            vec![1.0, 7.0]
        );
    }

    #[test]
    fn bad_sizes_are_errors() {
        assert!(resize_bilinear_u8(&[0u8; 5], 2, 2, 1, 1, 1).is_err());
        assert!(resize_bilinear_u8(&[0u8; 4], 2, 2, 1, 0, 1).is_err());
        assert!(resize_bilinear_u8(&[], 0, 2, 1, 1, 1).is_err());
    }
}
