//! Small image helpers for the flow kernel: grayscale conversion, OpenCV-compatible bilinear resize,
//! Gaussian pyramid and central-difference gradients.
//!
//! Pixel convention (all levels): pixel index `x` has its centre at coordinate `x` (OpenCV / tracking
//! convention of spec §2.4). Pyramid level `l` is the level-`l-1` image blurred with the binomial
//! kernel `[1 4 6 4 1]/16` and decimated at **even** pixels, so a level-0 coordinate `x` is the
//! level-`l` coordinate `x / 2^l` exactly (no half-pixel shift).

use crate::FlowError;

/// A single-channel `f32` image, row-major, `data[y * width + x]`. Intensities are in `[0, 1]` for
/// images built by [`GrayImage::from_rgb8`] / [`GrayImage::from_gray8`].
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major intensities.
    pub data: Vec<f32>,
}

impl GrayImage {
    /// Wraps `data` (row-major, `width * height` values). Non-finite values are replaced by 0 so that
    /// garbage input cannot produce NaN flow.
    pub fn new(width: usize, height: usize, mut data: Vec<f32>) -> Result<Self, FlowError> {
        if width == 0 || height == 0 || data.len() != width * height {
            return Err(FlowError::ImageSize {
                what: "GrayImage::new",
                width,
                height,
                len: data.len(),
            });
        }
        for v in &mut data {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Luma (BT.601: `0.299 R + 0.587 G + 0.114 B`, as OpenCV's RGB2GRAY) of interleaved RGB8 pixels,
    /// scaled to `[0, 1]`.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self, FlowError> {
        if width == 0 || height == 0 || rgb.len() != width * height * 3 {
            return Err(FlowError::ImageSize {
                what: "GrayImage::from_rgb8",
                width,
                height,
                len: rgb.len(),
            });
        }
        let data = rgb
            .chunks_exact(3)
            .map(|p| {
                (0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
                    / 255.0
            })
            .collect();
        Self::new(width, height, data)
    }

    /// 8-bit grayscale pixels scaled to `[0, 1]`.
    pub fn from_gray8(width: usize, height: usize, gray: &[u8]) -> Result<Self, FlowError> {
        let data = gray.iter().map(|&g| f32::from(g) / 255.0).collect();
        Self::new(width, height, data)
    }

    /// Pixel at integer position, clamped to the border.
    #[inline]
    pub fn at_clamped(&self, x: isize, y: isize) -> f32 {
        let xc = x.clamp(0, self.width as isize - 1) as usize;
        let yc = y.clamp(0, self.height as isize - 1) as usize;
        self.data[yc * self.width + xc]
    }

    /// Bilinear sample at `(x, y)` (pixel-centre convention), border clamped.
    pub fn sample(&self, x: f32, y: f32) -> f32 {
        let x0 = crate::lk::floor(x);
        let y0 = crate::lk::floor(y);
        let ax = x - x0;
        let ay = y - y0;
        let xi = x0 as isize;
        let yi = y0 as isize;
        let a = self.at_clamped(xi, yi);
        let b = self.at_clamped(xi + 1, yi);
        let c = self.at_clamped(xi, yi + 1);
        let d = self.at_clamped(xi + 1, yi + 1);
        (a + (b - a) * ax) + ((c + (d - c) * ax) - (a + (b - a) * ax)) * ay
    }

    /// Bilinear resize with OpenCV `INTER_LINEAR` semantics (`src = (dst + 0.5) * scale - 0.5`,
    /// border replicated), as used by the reference preprocessing (spec §2.2).
    pub fn resize_bilinear(&self, new_width: usize, new_height: usize) -> Result<Self, FlowError> {
        if new_width == 0 || new_height == 0 {
            return Err(FlowError::ImageSize {
                what: "GrayImage::resize_bilinear",
                width: new_width,
                height: new_height,
                len: 0,
            });
        }
        let sx = self.width as f32 / new_width as f32;
        let sy = self.height as f32 / new_height as f32;
        let xs: Vec<(usize, usize, f32)> = (0..new_width)
            .map(|x| axis_tap((x as f32 + 0.5) * sx - 0.5, self.width))
            .collect();
        let mut out = Vec::with_capacity(new_width * new_height);
        for y in 0..new_height {
            let (y0, y1, ay) = axis_tap((y as f32 + 0.5) * sy - 0.5, self.height);
            let r0 = &self.data[y0 * self.width..(y0 + 1) * self.width];
            let r1 = &self.data[y1 * self.width..(y1 + 1) * self.width];
            for &(x0, x1, ax) in &xs {
                let top = r0[x0] + (r0[x1] - r0[x0]) * ax;
                let bot = r1[x0] + (r1[x1] - r1[x0]) * ax;
                out.push(top + (bot - top) * ay);
            }
        }
        Self::new(new_width, new_height, out)
    }
}

/// Two taps and the weight of the second one for source coordinate `s` on an axis of length `n`.
fn axis_tap(s: f32, n: usize) -> (usize, usize, f32) {
    let s = s.max(0.0);
    let i0 = (s.floor() as usize).min(n - 1);
    let i1 = (i0 + 1).min(n - 1);
    let a = if i0 == i1 { 0.0 } else { s - i0 as f32 };
    (i0, i1, a)
}

/// Tracking resolution of spec §2.2: scale `(h0, w0)` to about `341 * 640` pixels, keeping the aspect
/// ratio, then round each side down to a multiple of 8. Returns `(height, width)`.
/// Replica 680x1200 -> 344x616, TUM 480x640 -> 400x536.
pub fn tracking_size(h0: usize, w0: usize) -> (usize, usize) {
    const RES: f64 = 341.0 * 640.0;
    let s = (RES / (h0 as f64 * w0 as f64)).sqrt();
    let h1 = (h0 as f64 * s).floor() as usize;
    let w1 = (w0 as f64 * s).floor() as usize;
    (h1 - h1 % 8, w1 - w1 % 8)
}

/// One pyramid level: intensities and their central-difference gradients (intensity per level
/// pixel; one-sided at the border).
#[derive(Clone, Debug)]
pub struct Level {
    /// Intensities.
    pub img: GrayImage,
    /// `dI/dx` in intensity per pixel of this level.
    pub gx: GrayImage,
    /// `dI/dy` in intensity per pixel of this level.
    pub gy: GrayImage,
}

impl Level {
    fn new(img: GrayImage) -> Self {
        let (w, h) = (img.width, img.height);
        let d = &img.data;
        let mut gx = vec![0.0; w * h];
        let mut gy = vec![0.0; w * h];
        for y in 0..h {
            let row = &d[y * w..(y + 1) * w];
            let gxr = &mut gx[y * w..(y + 1) * w];
            // Central differences inside, one-sided at the two ends.
            for x in 1..w.saturating_sub(1) {
                gxr[x] = 0.5 * (row[x + 1] - row[x - 1]);
            }
            if w > 1 {
                gxr[0] = row[1] - row[0];
                gxr[w - 1] = row[w - 1] - row[w - 2];
            }
            let ym = y.saturating_sub(1);
            let yp = (y + 1).min(h - 1);
            let scale = if yp - ym == 2 { 0.5 } else { 1.0 };
            let (rm, rp) = (&d[ym * w..(ym + 1) * w], &d[yp * w..(yp + 1) * w]);
            for ((g, a), b) in gy[y * w..(y + 1) * w].iter_mut().zip(rp).zip(rm) {
                *g = scale * (a - b);
            }
        }
        let g = |data| GrayImage {
            width: w,
            height: h,
            data,
        };
        Self {
            gx: g(gx),
            gy: g(gy),
            img,
        }
    }

    /// Width in pixels of this level.
    pub fn width(&self) -> usize {
        self.img.width
    }

    /// Height in pixels of this level.
    pub fn height(&self) -> usize {
        self.img.height
    }
}

/// Gaussian pyramid of a keyframe at the tracking resolution. `levels[0]` is full (tracking)
/// resolution, `levels[l]` has `ceil(size / 2^l)` pixels per side. Build once per frame and reuse it
/// for every edge.
#[derive(Clone, Debug)]
pub struct Pyramid {
    /// Levels, finest first.
    pub levels: Vec<Level>,
}

/// Number of pyramid levels built by [`Pyramid::new`] (1, 1/2, 1/4, 1/8).
pub const PYRAMID_LEVELS: usize = 4;

impl Pyramid {
    /// Builds [`PYRAMID_LEVELS`] levels. Level 0 is `img` lightly smoothed with `[1 2 1]/4`
    /// (suppresses JPEG noise in the gradients); each further level is blurred with `[1 4 6 4 1]/16`
    /// and decimated at even pixels. Fails if the image is smaller than 16x16.
    pub fn new(img: &GrayImage) -> Result<Self, FlowError> {
        if img.width < 16 || img.height < 16 || img.data.len() != img.width * img.height {
            return Err(FlowError::ImageSize {
                what: "Pyramid::new (need at least 16x16)",
                width: img.width,
                height: img.height,
                len: img.data.len(),
            });
        }
        let mut levels = Vec::with_capacity(PYRAMID_LEVELS);
        levels.push(Level::new(separable(img, &[0.25, 0.5, 0.25], 1)));
        for _ in 1..PYRAMID_LEVELS {
            let prev = &levels[levels.len() - 1].img;
            let next = separable(
                prev,
                &[1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0],
                2,
            );
            levels.push(Level::new(next));
        }
        Ok(Self { levels })
    }

    /// Full (tracking) resolution width.
    pub fn width(&self) -> usize {
        self.levels[0].width()
    }

    /// Full (tracking) resolution height.
    pub fn height(&self) -> usize {
        self.levels[0].height()
    }
}

/// Separable convolution with a symmetric odd kernel (border replicated), then decimation by `step`
/// keeping pixels `0, step, 2 step, ...`.
pub(crate) fn separable(img: &GrayImage, k: &[f32], step: usize) -> GrayImage {
    let (w, h) = (img.width, img.height);
    let r = (k.len() / 2) as isize;
    let ow = w.div_ceil(step);
    let oh = h.div_ceil(step);
    // Horizontal pass on the rows we keep vertically later needs all rows; do it on all rows but only
    // the kept columns.
    let mut tmp = vec![0.0f32; ow * h];
    for y in 0..h {
        let row = &img.data[y * w..(y + 1) * w];
        for ox in 0..ow {
            let x = (ox * step) as isize;
            let mut acc = 0.0;
            if x >= r && x + r < w as isize {
                let x0 = (x - r) as usize;
                for (&kv, &p) in k.iter().zip(&row[x0..x0 + k.len()]) {
                    acc += kv * p;
                }
            } else {
                for (t, &kv) in k.iter().enumerate() {
                    let xx = (x + t as isize - r).clamp(0, w as isize - 1) as usize;
                    acc += kv * row[xx];
                }
            }
            tmp[y * ow + ox] = acc;
        }
    }
    let mut out = vec![0.0f32; ow * oh];
    for oy in 0..oh {
        let y = (oy * step) as isize;
        for (t, &kv) in k.iter().enumerate() {
            let yy = (y + t as isize - r).clamp(0, h as isize - 1) as usize;
            let src = &tmp[yy * ow..(yy + 1) * ow];
            let dst = &mut out[oy * ow..(oy + 1) * ow];
            for (o, &s) in dst.iter_mut().zip(src) {
                *o += kv * s;
            }
        }
    }
    GrayImage {
        width: ow,
        height: oh,
        data: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracking_sizes_match_spec() {
        assert_eq!(tracking_size(680, 1200), (344, 616));
        assert_eq!(tracking_size(480, 640), (400, 536));
    }

    #[test]
    fn pyramid_keeps_coordinates() {
        // A linear ramp I = x/100 stays a ramp with I = 2^l x_l / 100 at level l (inside the image).
        let (w, h) = (128, 40);
        let data = (0..w * h).map(|i| (i % w) as f32 / 100.0).collect();
        let img = GrayImage::new(w, h, data).unwrap();
        let p = Pyramid::new(&img).unwrap();
        for (l, lev) in p.levels.iter().enumerate() {
            let s = (1 << l) as f32;
            let x = 48.0 / s;
            let v = lev.img.sample(x, 3.0);
            assert!((v - 0.48).abs() < 1e-5, "level {l}: {v}");
            let gx = lev.gx.data[3 * lev.width() + (x as usize)];
            assert!((gx - s / 100.0).abs() < 1e-5);
        }
    }

    #[test]
    fn resize_matches_opencv_corner_rule() {
        // Downscale by 2 of a ramp: dst x maps to src 2x + 0.5.
        let (w, h) = (8, 4);
        let data = (0..w * h).map(|i| (i % w) as f32).collect();
        let img = GrayImage::new(w, h, data).unwrap();
        let r = img.resize_bilinear(4, 2).unwrap();
        assert_eq!(r.data[..4], [0.5, 2.5, 4.5, 6.5]);
    }

    #[test]
    fn bad_sizes_are_errors() {
        assert!(GrayImage::new(3, 3, vec![0.0; 8]).is_err());
        assert!(GrayImage::from_rgb8(2, 2, &[0; 11]).is_err());
        let small = GrayImage::new(8, 8, vec![0.0; 64]).unwrap();
        assert!(Pyramid::new(&small).is_err());
    }
}
