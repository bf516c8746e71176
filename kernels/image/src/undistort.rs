//! Radial-tangential (OpenCV "plumb bob") distortion and image undistortion like
//! `cv2.undistort(image, K, dist)` with the new camera matrix equal to `K`.
//!
//! Model, on normalised coordinates `(x, y) = ((u - cx)/fx, (v - cy)/fy)` of the undistorted
//! (ideal pinhole) image, `r² = x² + y²`:
//! `x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²)`,
//! `y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y`.
//!
//! Undistorting an image needs, for every output pixel, the place to sample in the distorted
//! source: that is the forward model above applied to the output pixel's ray (what
//! `cv2.initUndistortRectifyMap` computes), so the map needs no iteration. Sampling is bilinear;
//! taps outside the source read as 0 (black, like `cv2.remap` with `BORDER_CONSTANT`).
//!
//! To match `cv2.undistort` bit for bit (checked in `tests/opencv.rs`), the 8-bit path follows
//! OpenCV's fixed-point remap: source coordinates are rounded to 1/32 pixel, and the four bilinear
//! weights come from a 32x32 table of 15-bit integers that sum exactly to 32768.
//!
//! Moving single points from distorted to ideal coordinates (`cv2.undistortPoints`) needs the
//! inverse model, computed by fixed-point iteration in [`undistort_normalized`].

use crate::{ImageError, Intrinsics, check_buffer};

/// Radial-tangential coefficients (OpenCV order `k1 k2 p1 p2 k3`), dimensionless.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// From a coefficient list as stored in a calibration: empty (no distortion), `k1 k2 p1 p2`,
    /// or `k1 k2 p1 p2 k3`. Other lengths and non-finite values are errors.
    pub fn from_coeffs(c: &[f64]) -> Result<Distortion, ImageError> {
        if c.iter().any(|v| !v.is_finite()) {
            return Err(ImageError::Camera(format!(
                "distortion coefficients must be finite, got {c:?}"
            )));
        }
        match c.len() {
            0 => Ok(Distortion::default()),
            4 | 5 => Ok(Distortion {
                k1: c[0],
                k2: c[1],
                p1: c[2],
                p2: c[3],
                k3: c.get(4).copied().unwrap_or(0.0),
            }),
            n => Err(ImageError::Camera(format!(
                "expected 0, 4 or 5 distortion coefficients (k1 k2 p1 p2 [k3]), got {n}"
            ))),
        }
    }

    /// True when every coefficient is zero.
    pub fn is_zero(&self) -> bool {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
            .iter()
            .all(|&v| v == 0.0)
    }
}

/// Applies the distortion model to normalised ideal coordinates `(x, y)`, giving normalised
/// distorted coordinates.
pub fn distort_normalized(x: f64, y: f64, d: &Distortion) -> (f64, f64) {
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
    // Same operation order as OpenCV's initUndistortRectifyMap (matters for bit-exact maps).
    let xy2 = 2.0 * x * y;
    let xd = x * radial + d.p1 * xy2 + d.p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + d.p2 * xy2;
    (xd, yd)
}

/// Inverts [`distort_normalized`] by fixed-point iteration (as `cv2.undistortPoints`), stopping
/// when the step is below `1e-12` or after `max_iters` iterations. Converges for the moderate
/// distortion of real lenses inside the image; returns the last iterate otherwise.
pub fn undistort_normalized(xd: f64, yd: f64, d: &Distortion, max_iters: usize) -> (f64, f64) {
    let (mut x, mut y) = (xd, yd);
    for _ in 0..max_iters {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
        let dx = 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
        let dy = d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
        let nx = (xd - dx) / radial;
        let ny = (yd - dy) / radial;
        let step = (nx - x).abs().max((ny - y).abs());
        x = nx;
        y = ny;
        if step < 1e-12 {
            break;
        }
    }
    (x, y)
}

/// A precomputed undistortion map for one camera: for each output pixel (row-major), the source
/// pixel coordinate to sample in the distorted image.
#[derive(Clone, Debug, PartialEq)]
pub struct UndistortMap {
    pub width: usize,
    pub height: usize,
    /// Source coordinates `(u, v)` in pixels of the distorted image, per output pixel.
    pub map: Vec<[f32; 2]>,
    /// Per output pixel: the bilinear taps.
    taps: Vec<Tap>,
    /// Per output pixel, for 3-channel images: the byte offset of the top-left tap and the
    /// weight pairs `(w0, w1)`, `(w2, w3)` packed as `i16` halves, for inside pixels with a
    /// non-zero offset whose 8-byte loads stay in the image ([`FAST3_NONE`] otherwise).
    fast3: Vec<(u32, u32, u32)>,
    /// Fixed-point weights by sub-pixel offset.
    weights: Vec<[i32; 4]>,
}

/// Sub-pixel resolution of the map (OpenCV's `INTER_BITS = 5`).
const TAB: i32 = 32;
/// Fixed-point scale of the remap weights (OpenCV's `INTER_REMAP_COEF_SCALE`).
const COEF_SCALE: i32 = 1 << 15;

/// Bilinear taps of one output pixel: top-left source pixel and the index of its weights in the
/// fixed-point table.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Tap {
    x0: i32,
    y0: i32,
    /// `(fy * 32 + fx)` with `fx, fy` in 1/32 pixel.
    frac: u16,
    /// All four taps lie inside the source.
    inside: bool,
    /// No tap lies inside the source (or the coordinate is not finite): output 0.
    outside: bool,
}

const OUTSIDE: Tap = Tap {
    x0: 0,
    y0: 0,
    frac: 0,
    inside: false,
    outside: true,
};

fn tap(su: f64, sv: f64, w: usize, h: usize) -> Tap {
    if !(su.is_finite() && sv.is_finite()) || su.abs() > 1e6 || sv.abs() > 1e6 {
        return OUTSIDE;
    }
    let iu = (su * f64::from(TAB)).round_ties_even() as i32;
    let iv = (sv * f64::from(TAB)).round_ties_even() as i32;
    let (x0, y0) = (iu >> 5, iv >> 5);
    let (w, h) = (w as i32, h as i32);
    Tap {
        x0,
        y0,
        frac: ((iv & (TAB - 1)) * TAB + (iu & (TAB - 1))) as u16,
        inside: x0 >= 0 && y0 >= 0 && x0 + 1 < w && y0 + 1 < h,
        outside: x0 < -1 || y0 < -1 || x0 >= w || y0 >= h,
    }
}

/// OpenCV's bilinear weight table: for each 1/32-pixel offset `(fy, fx)`, the weights of the
/// taps `[top-left, top-right, bottom-left, bottom-right]` in units of 2^-15, products rounded
/// and corrected so that they sum to exactly 2^15.
fn weight_table() -> Vec<[i32; 4]> {
    let mut tab = Vec::with_capacity((TAB * TAB) as usize);
    for iy in 0..TAB {
        for ix in 0..TAB {
            let fx = ix as f32 / TAB as f32;
            let fy = iy as f32 / TAB as f32;
            let vx = [1.0 - fx, fx];
            let vy = [1.0 - fy, fy];
            let mut t = [0i32; 4];
            for a in 0..2 {
                for b in 0..2 {
                    t[a * 2 + b] = (vy[a] * vx[b] * COEF_SCALE as f32).round_ties_even() as i32;
                }
            }
            let diff: i32 = t.iter().sum::<i32>() - COEF_SCALE;
            if diff != 0 {
                let (mut mk, mut big) = (0, 0);
                for k in 0..4 {
                    if t[k] < t[mk] {
                        mk = k;
                    } else if t[k] > t[big] {
                        big = k;
                    }
                }
                if diff < 0 {
                    t[big] -= diff;
                } else {
                    t[mk] -= diff;
                }
            }
            tab.push(t);
        }
    }
    tab
}

impl UndistortMap {
    /// Builds the map for a `width x height` image with intrinsics `k` (kept for the output) and
    /// distortion `d`.
    pub fn new(
        k: Intrinsics,
        d: &Distortion,
        width: usize,
        height: usize,
    ) -> Result<UndistortMap, ImageError> {
        k.validate()?;
        if width == 0 || height == 0 {
            return Err(ImageError::Size(format!(
                "image size {width}x{height} is empty"
            )));
        }
        let mut map = Vec::with_capacity(width * height);
        let mut taps = Vec::with_capacity(width * height);
        for v in 0..height {
            let y = (v as f64 - k.cy) / k.fy;
            for u in 0..width {
                let x = (u as f64 - k.cx) / k.fx;
                let (xd, yd) = distort_normalized(x, y, d);
                let (su, sv) = (k.fx * xd + k.cx, k.fy * yd + k.cy);
                map.push([su as f32, sv as f32]);
                taps.push(tap(su, sv, width, height));
            }
        }
        let weights = weight_table();
        let fast3 = fast3_taps(&taps, &weights, width, height);
        Ok(UndistortMap {
            width,
            height,
            map,
            taps,
            fast3,
            weights,
        })
    }

    /// The smallest margin `c` (pixels, the same on every side) such that every output pixel of
    /// `[c, width - c) x [c, height - c)` is interpolated from four source pixels: none of them
    /// is blended with the black outside the source. 0 when the map never samples outside (no
    /// distortion, or barrel distortion that pulls the corners inwards); at least half the
    /// smaller side when nothing is valid.
    pub fn valid_margin(&self) -> usize {
        // A pixel is blended only from source pixels when its sample point lies within the
        // source's pixel centres, `[0, w - 1] x [0, h - 1]` (half a 1/32-px step of tolerance for
        // the fixed-point taps).
        let (w, h) = (self.width, self.height);
        let tol = 0.5 / TAB as f32;
        let (wmax, hmax) = ((w - 1) as f32 + tol, (h - 1) as f32 + tol);
        let mut c = 0;
        for (i, &[su, sv]) in self.map.iter().enumerate() {
            let valid = su >= -tol && sv >= -tol && su <= wmax && sv <= hmax;
            if !valid {
                let (u, v) = (i % w, i / w);
                c = c.max(u.min(v).min(w - 1 - u).min(h - 1 - v) + 1);
            }
        }
        c
    }

    /// Undistorts an interleaved 8-bit image of the map's size with `c` channels (bilinear,
    /// black outside the source, rounded to nearest).
    /// Undistorts an interleaved `f32` map (e.g. depth in metres, 0 = invalid) of the map's size
    /// with nearest-neighbour sampling (no blending of invalid values); 0 outside the source.
    pub fn apply_nearest_f32(&self, src: &[f32], c: usize) -> Result<Vec<f32>, ImageError> {
        check_buffer(src.len(), self.width, self.height, c)?;
        let (w, h) = (self.width as f64, self.height as f64);
        let mut out = vec![0f32; src.len()];
        for (&[su, sv], px) in self.map.iter().zip(out.chunks_exact_mut(c)) {
            let (x, y) = (f64::from(su).round(), f64::from(sv).round());
            if !(x >= 0.0 && y >= 0.0 && x < w && y < h) {
                continue;
            }
            let base = (y as usize * self.width + x as usize) * c;
            px.copy_from_slice(&src[base..base + c]);
        }
        Ok(out)
    }

    pub fn apply_u8(&self, src: &[u8], c: usize) -> Result<Vec<u8>, ImageError> {
        let mut out = Vec::new();
        self.apply_u8_into(src, c, &mut out)?;
        Ok(out)
    }

    /// [`UndistortMap::apply_u8`] into `out` (resized to the image; its allocation is reused from
    /// call to call). Same bytes.
    pub fn apply_u8_into(&self, src: &[u8], c: usize, out: &mut Vec<u8>) -> Result<(), ImageError> {
        check_buffer(src.len(), self.width, self.height, c)?;
        match c {
            // Writes every byte: no zero fill needed.
            3 => {
                out.resize(src.len(), 0);
                self.apply_u8_3(src, out);
            }
            1 => {
                out.clear();
                out.resize(src.len(), 0);
                self.apply_u8_n::<1>(src, out);
            }
            _ => *out = self.apply_u8_any(src, c)?,
        }
        Ok(())
    }

    /// [`UndistortMap::apply_u8`] for `C` channels known at compile time (same integer
    /// arithmetic, same bits; the channel loop unrolls). `out` holds zeros.
    fn apply_u8_n<const C: usize>(&self, src: &[u8], out: &mut [u8]) {
        let round = 1i32 << 14;
        let wc = self.width * C;
        for (t, px) in self.taps.iter().zip(out.chunks_exact_mut(C)) {
            if !t.inside {
                if !t.outside {
                    self.border_px(t, src, C, px);
                }
                continue;
            }
            let wt = self.weights[usize::from(t.frac)];
            let i00 = (t.y0 as usize * self.width + t.x0 as usize) * C;
            let (r0, r1) = (&src[i00..i00 + 2 * C], &src[i00 + wc..i00 + wc + 2 * C]);
            for k in 0..C {
                let v = wt[0] * i32::from(r0[k])
                    + wt[1] * i32::from(r0[C + k])
                    + wt[2] * i32::from(r1[k])
                    + wt[3] * i32::from(r1[C + k]);
                px[k] = ((v + round) >> 15).clamp(0, 255) as u8;
            }
        }
    }

    /// Three channels, writing every byte of `out`: on x86-64 the inside pixels of
    /// [`UndistortMap::fast3`] go through SSE2 ([`remap3_sse2`]: the same integer sums, which
    /// are exact, so the same bytes); elsewhere [`Self::apply_u8_n`].
    fn apply_u8_3(&self, src: &[u8], out: &mut [u8]) {
        #[cfg(target_arch = "x86_64")]
        {
            let wc = self.width * 3;
            let n = self.taps.len();
            for (i, (t, &(o, w01, w23))) in self.taps.iter().zip(&self.fast3).enumerate() {
                if o != FAST3_NONE {
                    let o = o as usize;
                    let v = remap3_sse2(&src[o..o + 8], &src[o + wc..o + wc + 8], w01, w23);
                    // A 4-byte store: its last byte is the next pixel's first, which that
                    // pixel writes next (every branch below writes all its bytes).
                    if i + 1 < n {
                        out[i * 3..i * 3 + 4].copy_from_slice(&v);
                    } else {
                        out[i * 3..i * 3 + 3].copy_from_slice(&v[..3]);
                    }
                    continue;
                }
                let px = &mut out[i * 3..i * 3 + 3];
                if t.outside {
                    px.fill(0);
                } else if !t.inside {
                    px.fill(0);
                    self.border_px(t, src, 3, px);
                } else {
                    let i00 = (t.y0 as usize * self.width + t.x0 as usize) * 3;
                    let wt = self.weights[usize::from(t.frac)];
                    let (r0, r1) = (&src[i00..i00 + 6], &src[i00 + wc..i00 + wc + 6]);
                    for k in 0..3 {
                        let v = wt[0] * i32::from(r0[k])
                            + wt[1] * i32::from(r0[3 + k])
                            + wt[2] * i32::from(r1[k])
                            + wt[3] * i32::from(r1[3 + k]);
                        px[k] = ((v + (1i32 << 14)) >> 15).clamp(0, 255) as u8;
                    }
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            out.fill(0);
            self.apply_u8_n::<3>(src, out);
        }
    }

    /// One output pixel whose taps are partly outside the source (those read as 0).
    fn border_px(&self, t: &Tap, src: &[u8], c: usize, px: &mut [u8]) {
        let (w, h) = (self.width as i64, self.height as i64);
        let wt = self.weights[usize::from(t.frac)];
        for k in 0..c {
            let mut acc = 0i32;
            for (n, (dx, dy)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                let (x, y) = (i64::from(t.x0) + dx, i64::from(t.y0) + dy);
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue;
                }
                acc += wt[n] * i32::from(src[(y * w + x) as usize * c + k]);
            }
            px[k] = ((acc + (1i32 << 14)) >> 15).clamp(0, 255) as u8;
        }
    }

    /// [`UndistortMap::apply_u8`] for any channel count (the reference formulation).
    fn apply_u8_any(&self, src: &[u8], c: usize) -> Result<Vec<u8>, ImageError> {
        check_buffer(src.len(), self.width, self.height, c)?;
        let (w, h) = (self.width as i64, self.height as i64);
        let round = 1i32 << 14;
        let mut out = vec![0u8; src.len()];
        let mut acc = vec![0i32; c];
        for (t, px) in self.taps.iter().zip(out.chunks_exact_mut(c)) {
            if t.outside {
                continue;
            }
            let wt = self.weights[usize::from(t.frac)];
            if t.inside {
                let i00 = (t.y0 as usize * self.width + t.x0 as usize) * c;
                let i10 = i00 + c;
                let i01 = i00 + self.width * c;
                let i11 = i01 + c;
                for k in 0..c {
                    let v = wt[0] * i32::from(src[i00 + k])
                        + wt[1] * i32::from(src[i10 + k])
                        + wt[2] * i32::from(src[i01 + k])
                        + wt[3] * i32::from(src[i11 + k]);
                    px[k] = ((v + round) >> 15).clamp(0, 255) as u8;
                }
                continue;
            }
            // Border: taps outside the source read as 0.
            acc.iter_mut().for_each(|v| *v = 0);
            for (n, (dx, dy)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                let (x, y) = (i64::from(t.x0) + dx, i64::from(t.y0) + dy);
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue;
                }
                let base = (y * w + x) as usize * c;
                for k in 0..c {
                    acc[k] += wt[n] * i32::from(src[base + k]);
                }
            }
            for k in 0..c {
                px[k] = ((acc[k] + round) >> 15).clamp(0, 255) as u8;
            }
        }
        Ok(out)
    }
}

/// [`UndistortMap::fast3`] entry of a pixel that takes the general path.
const FAST3_NONE: u32 = u32::MAX;

/// The [`UndistortMap::fast3`] entries of `taps` for a `w x h` 3-channel image.
fn fast3_taps(taps: &[Tap], weights: &[[i32; 4]], w: usize, h: usize) -> Vec<(u32, u32, u32)> {
    let len = w * h * 3;
    let pair = |a: i32, b: i32| ((b as u32) << 16) | (a as u32 & 0xffff);
    taps.iter()
        .map(|t| {
            let wt = weights[usize::from(t.frac)];
            let fits = wt.iter().all(|&v| i16::try_from(v).is_ok());
            if !(t.inside && t.frac != 0 && fits) {
                return (FAST3_NONE, 0, 0);
            }
            // Inside: x0, y0 >= 0.
            let o = (t.y0 as usize * w + t.x0 as usize) * 3;
            if o + w * 3 + 8 <= len && o < FAST3_NONE as usize {
                (o as u32, pair(wt[0], wt[1]), pair(wt[2], wt[3]))
            } else {
                (FAST3_NONE, 0, 0)
            }
        })
        .collect()
}

/// One inside output pixel of a 3-channel remap: `r0`, `r1` are 8 source bytes from the
/// top-left tap of the top and bottom rows (pixels `[x0, x0 + 1]` and 2 bytes beyond), `w01`,
/// `w23` the fixed-point weights as `i16` pairs (low half for the left tap). Returns the 3
/// rounded channel values in bytes 0..3 (byte 3 is meaningless).
///
/// `_mm_madd_epi16` forms `a * w0 + b * w1` of each channel in exact `i32` arithmetic, so the sum
/// `w0 tl + w1 tr + w2 bl + w3 br + 2^14 >> 15` equals the scalar one (integer addition is exact
/// and associative here: at most 255 * 2^15 + 2^14), and `packus` clamps to 0..=255 as `clamp`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn remap3_sse2(r0: &[u8], r1: &[u8], w01: u32, w23: u32) -> [u8; 4] {
    use std::arch::x86_64::*;
    let top = u64::from_le_bytes([r0[0], r0[1], r0[2], r0[3], r0[4], r0[5], r0[6], r0[7]]);
    let bot = u64::from_le_bytes([r1[0], r1[1], r1[2], r1[3], r1[4], r1[5], r1[6], r1[7]]);
    // SAFETY: SSE2 is part of the x86-64 baseline; no memory is accessed.
    let v = unsafe {
        let z = _mm_setzero_si128();
        let t16 = _mm_unpacklo_epi8(_mm_cvtsi64_si128(top as i64), z);
        let b16 = _mm_unpacklo_epi8(_mm_cvtsi64_si128(bot as i64), z);
        // [c0 c1 c2 d0 d1 d2 . .] -> [c0 d0 c1 d1 c2 d2 . .] (tap pairs per channel).
        let t = _mm_unpacklo_epi16(t16, _mm_srli_si128::<6>(t16));
        let b = _mm_unpacklo_epi16(b16, _mm_srli_si128::<6>(b16));
        let st = _mm_madd_epi16(t, _mm_set1_epi32(w01 as i32));
        let sb = _mm_madd_epi16(b, _mm_set1_epi32(w23 as i32));
        let s = _mm_srai_epi32::<15>(_mm_add_epi32(
            _mm_add_epi32(st, sb),
            _mm_set1_epi32(1 << 14),
        ));
        let p = _mm_packus_epi16(_mm_packs_epi32(s, s), z);
        _mm_cvtsi128_si32(p)
    };
    v.to_le_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    const TUM: Distortion = Distortion {
        k1: 0.262383,
        k2: -0.953104,
        p1: -0.005358,
        p2: 0.002628,
        k3: 1.163314,
    };

    #[test]
    fn inverse_iteration_inverts_model() {
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.55, 0.4), (0.6, 0.45)] {
            let (xd, yd) = distort_normalized(x, y, &TUM);
            let (xu, yu) = undistort_normalized(xd, yd, &TUM, 100);
            assert!((xu - x).abs() < 1e-9 && (yu - y).abs() < 1e-9, "{x} {y}");
        }
    }

    /// The fixed-channel paths give the general path's bytes (TUM distortion: border pixels,
    /// outside pixels and inside pixels all occur).
    #[test]
    fn fixed_channel_undistort_matches_the_general_path() {
        let k = Intrinsics {
            fx: 517.3,
            fy: 516.5,
            cx: 318.6,
            cy: 255.3,
        };
        let m = UndistortMap::new(k, &TUM, 640, 480).unwrap();
        let mut s = 7u32;
        for c in [1usize, 3] {
            let src: Vec<u8> = (0..640 * 480 * c)
                .map(|_| {
                    s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (s >> 24) as u8
                })
                .collect();
            let fast = m.apply_u8(&src, c).unwrap();
            let slow = m.apply_u8_any(&src, c).unwrap();
            assert!(fast == slow, "{c} channels");
            assert!(
                m.taps.iter().any(|t| t.outside) && m.taps.iter().any(|t| !t.inside && !t.outside)
            );
        }
    }

    /// Every weight except the zero offset's 2^15 fits the `i16` lanes of the SSE2 remap.
    #[test]
    fn nonzero_offset_weights_fit_i16() {
        let t = weight_table();
        assert!(t[1..].iter().flatten().all(|&w| i16::try_from(w).is_ok()));
    }

    /// The reused-buffer path writes every byte (outside pixels included) and gives the reference
    /// bytes, also for maps whose inside taps reach the last source pixel (the 8-byte-load
    /// fallback) and a small shift (border, copy and blend pixels).
    #[test]
    fn into_reused_buffer_matches_the_general_path() {
        let k = Intrinsics {
            fx: 517.3,
            fy: 516.5,
            cx: 318.6,
            cy: 255.3,
        };
        let small = Intrinsics {
            fx: 30.0,
            fy: 30.0,
            cx: 8.3,
            cy: 6.1,
        };
        let mild = Distortion {
            k1: -0.02,
            p1: 0.001,
            ..Default::default()
        };
        // The last output pixel of the fourth map blends the last 2x2 source pixels.
        let mut last = UndistortMap::new(small, &Distortion::default(), 17, 13).unwrap();
        let n = last.taps.len();
        last.taps[n - 1] = tap(15.3, 11.6, 17, 13);
        assert!(last.taps[n - 1].inside && last.taps[n - 1].frac != 0);
        let maps = [
            UndistortMap::new(k, &TUM, 640, 480).unwrap(),
            UndistortMap::new(small, &mild, 17, 13).unwrap(),
            UndistortMap::new(small, &Distortion::default(), 17, 13).unwrap(),
            last,
        ];
        let mut s = 99u32;
        let mut out = vec![0xABu8; 7];
        for m in &maps {
            for c in [1usize, 2, 3] {
                let src: Vec<u8> = (0..m.width * m.height * c)
                    .map(|_| {
                        s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                        (s >> 24) as u8
                    })
                    .collect();
                out.iter_mut().for_each(|v| *v = 0xAB);
                m.apply_u8_into(&src, c, &mut out).unwrap();
                assert!(out == m.apply_u8_any(&src, c).unwrap(), "{c} channels");
            }
        }
    }

    #[test]
    fn zero_distortion_map_is_identity() {
        let k = Intrinsics {
            fx: 50.0,
            fy: 40.0,
            cx: 4.0,
            cy: 3.0,
        };
        let m = UndistortMap::new(k, &Distortion::default(), 9, 7).unwrap();
        let src: Vec<u8> = (0..9 * 7 * 3).map(|i| (i * 13 % 251) as u8).collect();
        assert_eq!(m.apply_u8(&src, 3).unwrap(), src);
    }

    #[test]
    fn coefficient_lists() {
        assert!(Distortion::from_coeffs(&[]).unwrap().is_zero());
        assert_eq!(
            Distortion::from_coeffs(&[1.0, 2.0, 3.0, 4.0]).unwrap().k3,
            0.0
        );
        assert_eq!(
            Distortion::from_coeffs(&[1.0, 2.0, 3.0, 4.0, 5.0])
                .unwrap()
                .k3,
            5.0
        );
        assert!(Distortion::from_coeffs(&[1.0, 2.0, 3.0]).is_err());
        assert!(Distortion::from_coeffs(&[1.0, f64::NAN, 3.0, 4.0]).is_err());
    }

    #[test]
    fn nearest_f32_never_blends() {
        let k = Intrinsics {
            fx: 20.0,
            fy: 20.0,
            cx: 10.0,
            cy: 7.0,
        };
        let m = UndistortMap::new(k, &TUM, 21, 15).unwrap();
        let src: Vec<f32> = (0..21 * 15)
            .map(|i| if i % 3 == 0 { 0.0 } else { 2.5 })
            .collect();
        let out = m.apply_nearest_f32(&src, 1).unwrap();
        assert!(out.iter().all(|&v| v == 0.0 || v == 2.5));
        // The centre maps (almost) to itself.
        assert_eq!(out[7 * 21 + 10], src[7 * 21 + 10]);
        let ident = UndistortMap::new(k, &Distortion::default(), 21, 15).unwrap();
        assert_eq!(ident.apply_nearest_f32(&src, 1).unwrap(), src);
    }

    #[test]
    fn weight_table_sums_to_one() {
        let t = weight_table();
        assert_eq!(t.len(), 1024);
        assert!(t.iter().all(|w| w.iter().sum::<i32>() == COEF_SCALE));
        assert_eq!(t[0], [COEF_SCALE, 0, 0, 0]);
        assert_eq!(t[16 * 32 + 16], [8192; 4]);
    }

    #[test]
    fn outside_is_black() {
        // Strong barrel distortion pulls samples from outside the source at the corners.
        let k = Intrinsics {
            fx: 10.0,
            fy: 10.0,
            cx: 10.0,
            cy: 10.0,
        };
        let d = Distortion {
            k1: 2.0,
            ..Default::default()
        };
        let m = UndistortMap::new(k, &d, 21, 21).unwrap();
        let src = vec![200u8; 21 * 21];
        let out = m.apply_u8(&src, 1).unwrap();
        assert_eq!(out[0], 0);
        assert_eq!(out[10 * 21 + 10], 200);
    }

    /// The valid margin: 0 without distortion and for barrel distortion (the corners sample
    /// inside the source); for TUM fr1's pincushion-like coefficients at 640x480 the smallest
    /// margin whose inner image never blends in the black outside, and the image it leaves is
    /// lit to its border.
    #[test]
    fn valid_margin_removes_the_black_border_and_nothing_else() {
        let k = Intrinsics {
            fx: 517.306408,
            fy: 516.469215,
            cx: 318.643040,
            cy: 255.313989,
        };
        let none = UndistortMap::new(k, &Distortion::default(), 640, 480).unwrap();
        assert_eq!(none.valid_margin(), 0);
        let barrel = Distortion {
            k1: -0.28,
            k2: 0.07,
            ..Default::default()
        };
        assert_eq!(
            UndistortMap::new(k, &barrel, 640, 480)
                .unwrap()
                .valid_margin(),
            0
        );
        let d =
            Distortion::from_coeffs(&[0.262383, -0.953104, -0.005358, 0.002628, 1.163314]).unwrap();
        let m = UndistortMap::new(k, &d, 640, 480).unwrap();
        let c = m.valid_margin();
        assert!((10..=30).contains(&c), "margin {c}");
        let out = m.apply_u8(&vec![200u8; 640 * 480], 1).unwrap();
        let lit = |c: usize| (c..480 - c).all(|v| (c..640 - c).all(|u| out[v * 640 + u] == 200));
        assert!(
            lit(c),
            "a pixel inside the margin {c} is blended with black"
        );
        assert!(!lit(c - 1), "margin {c} is not the smallest");
    }
}
