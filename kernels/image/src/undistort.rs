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
//! taps outside the source read as 0 (black, like `cv2.remap` with `BORDER_CONSTANT`). OpenCV
//! quantises the map to 1/32 pixel; this module samples at full float precision, so results differ
//! from OpenCV by at most `gradient / 32` grey levels.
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
    let xd = x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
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
    /// Per output pixel: the bilinear taps, precomputed from `map`.
    taps: Vec<Tap>,
}

/// Bilinear taps of one output pixel: top-left source pixel and fractional offsets.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Tap {
    x0: i32,
    y0: i32,
    a: f32,
    b: f32,
    /// All four taps lie inside the source.
    inside: bool,
    /// No tap lies inside the source (or the coordinate is not finite): output 0.
    outside: bool,
}

fn tap(su: f32, sv: f32, w: usize, h: usize) -> Tap {
    if !(su.is_finite() && sv.is_finite()) || su.abs() > 1e6 || sv.abs() > 1e6 {
        return Tap {
            x0: 0,
            y0: 0,
            a: 0.0,
            b: 0.0,
            inside: false,
            outside: true,
        };
    }
    let (x0f, y0f) = (su.floor(), sv.floor());
    let (x0, y0) = (x0f as i32, y0f as i32);
    let (w, h) = (w as i32, h as i32);
    Tap {
        x0,
        y0,
        a: su - x0f,
        b: sv - y0f,
        inside: x0 >= 0 && y0 >= 0 && x0 + 1 < w && y0 + 1 < h,
        outside: x0 < -1 || y0 < -1 || x0 >= w || y0 >= h,
    }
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
        for v in 0..height {
            let y = (v as f64 - k.cy) / k.fy;
            for u in 0..width {
                let x = (u as f64 - k.cx) / k.fx;
                let (xd, yd) = distort_normalized(x, y, d);
                map.push([(k.fx * xd + k.cx) as f32, (k.fy * yd + k.cy) as f32]);
            }
        }
        let taps = map.iter().map(|&[u, v]| tap(u, v, width, height)).collect();
        Ok(UndistortMap {
            width,
            height,
            map,
            taps,
        })
    }

    /// Undistorts an interleaved 8-bit image of the map's size with `c` channels (bilinear,
    /// black outside the source, rounded to nearest).
    pub fn apply_u8(&self, src: &[u8], c: usize) -> Result<Vec<u8>, ImageError> {
        check_buffer(src.len(), self.width, self.height, c)?;
        let (w, h) = (self.width as i64, self.height as i64);
        let mut out = vec![0u8; src.len()];
        let mut acc = vec![0f32; c];
        for (t, px) in self.taps.iter().zip(out.chunks_exact_mut(c)) {
            if t.outside {
                continue;
            }
            let (a, b) = (t.a, t.b);
            let weights = [(1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b, a * b];
            if t.inside {
                let i00 = (t.y0 as usize * self.width + t.x0 as usize) * c;
                let i10 = i00 + c;
                let i01 = i00 + self.width * c;
                let i11 = i01 + c;
                for k in 0..c {
                    let v = weights[0] * f32::from(src[i00 + k])
                        + weights[1] * f32::from(src[i10 + k])
                        + weights[2] * f32::from(src[i01 + k])
                        + weights[3] * f32::from(src[i11 + k]);
                    px[k] = v.round().clamp(0.0, 255.0) as u8;
                }
                continue;
            }
            // Border: taps outside the source read as 0.
            acc.iter_mut().for_each(|v| *v = 0.0);
            for (n, (dx, dy)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                let (x, y) = (i64::from(t.x0) + dx, i64::from(t.y0) + dy);
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue;
                }
                let base = (y * w + x) as usize * c;
                for k in 0..c {
                    acc[k] += weights[n] * f32::from(src[base + k]);
                }
            }
            for k in 0..c {
                px[k] = acc[k].round().clamp(0.0, 255.0) as u8;
            }
        }
        Ok(out)
    }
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
}
