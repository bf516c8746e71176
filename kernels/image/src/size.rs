//! The HI-SLAM2 preprocessing size rule (spec §2.2): border crop, target pixel count, sides
//! rounded down to multiples of 8, intrinsics scaled anisotropically.

use crate::{ImageError, check_buffer};

/// HI-SLAM2's target pixel count `341 * 640` (not DROID-SLAM's demo `384 * 512`).
pub const RES_PIXELS: usize = 341 * 640;

/// Largest output image the size rule produces (2^28 pixels); larger targets are errors, not
/// allocation failures.
pub const MAX_PIXELS: usize = 1 << 28;

/// Pinhole intrinsics in pixels of the image they describe (pixel centres at integers).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Checks that all values are finite and the focal lengths positive.
    pub fn validate(&self) -> Result<(), ImageError> {
        let v = [self.fx, self.fy, self.cx, self.cy];
        if v.iter().any(|x| !x.is_finite()) {
            return Err(ImageError::Camera(format!(
                "intrinsics must be finite, got fx {} fy {} cx {} cy {}",
                self.fx, self.fy, self.cx, self.cy
            )));
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(ImageError::Camera(format!(
                "focal lengths must be positive, got fx {} fy {}",
                self.fx, self.fy
            )));
        }
        Ok(())
    }
}

/// Output size `(width, height)` for an input of `w0 x h0` pixels: both sides scaled by
/// `sqrt(target_pixels / (w0 * h0))`, floored, then rounded down to a multiple of 8.
/// Replica 1200x680 gives 616x344, TUM 640x480 gives 536x400.
pub fn target_size(
    w0: usize,
    h0: usize,
    target_pixels: usize,
) -> Result<(usize, usize), ImageError> {
    if w0 == 0 || h0 == 0 {
        return Err(ImageError::Size(format!("input size {w0}x{h0} is empty")));
    }
    let s = (target_pixels as f64 / (w0 as f64 * h0 as f64)).sqrt();
    let h1 = (h0 as f64 * s).floor() as usize;
    let w1 = (w0 as f64 * s).floor() as usize;
    let (h1, w1) = (h1 - h1 % 8, w1 - w1 % 8);
    if w1.saturating_mul(h1) > MAX_PIXELS {
        return Err(ImageError::Size(format!(
            "target of {target_pixels} pixels gives {w1}x{h1}, more than {MAX_PIXELS} pixels"
        )));
    }
    if h1 == 0 || w1 == 0 {
        return Err(ImageError::Size(format!(
            "target of {target_pixels} pixels gives an empty image for input {w0}x{h0}"
        )));
    }
    Ok((w1, h1))
}

/// Scales intrinsics from an image of `from = (w0, h0)` to `to = (w1, h1)` pixels the way the
/// reference does: `fx, cx *= w1/w0`, `fy, cy *= h1/h0`, with no half-pixel correction
/// (spec §2.2 [CODE]; the exact rule for half-pixel-centred resizing would be
/// `cx' = (cx + 0.5) * w1/w0 - 0.5`, a difference of under half a pixel).
pub fn scale_intrinsics(k: Intrinsics, from: (usize, usize), to: (usize, usize)) -> Intrinsics {
    let sx = to.0 as f64 / from.0 as f64;
    let sy = to.1 as f64 / from.1 as f64;
    Intrinsics {
        fx: k.fx * sx,
        fy: k.fy * sy,
        cx: k.cx * sx,
        cy: k.cy * sy,
    }
}

/// Removes `c` pixels on every side of an interleaved `w x h x ch` image (`image[c:-c, c:-c]`).
/// Returns the cropped data, its width and height; intrinsics shift by `cx -= c`, `cy -= c`
/// (see [`crop_intrinsics`]).
pub fn crop_border<T: Copy>(
    src: &[T],
    w: usize,
    h: usize,
    ch: usize,
    c: usize,
) -> Result<(Vec<T>, usize, usize), ImageError> {
    check_buffer(src.len(), w, h, ch)?;
    if c.saturating_mul(2) >= w || c.saturating_mul(2) >= h {
        return Err(ImageError::Size(format!(
            "crop of {c} pixels per side leaves nothing of a {w}x{h} image"
        )));
    }
    let (nw, nh) = (w - 2 * c, h - 2 * c);
    let mut out = Vec::with_capacity(nw * nh * ch);
    for y in c..h - c {
        out.extend_from_slice(&src[(y * w + c) * ch..(y * w + c + nw) * ch]);
    }
    Ok((out, nw, nh))
}

/// Intrinsics after [`crop_border`] of `c` pixels per side.
pub fn crop_intrinsics(k: Intrinsics, c: usize) -> Intrinsics {
    Intrinsics {
        cx: k.cx - c as f64,
        cy: k.cy - c as f64,
        ..k
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_table_sizes() {
        assert_eq!(target_size(1200, 680, RES_PIXELS).unwrap(), (616, 344));
        assert_eq!(target_size(640, 480, RES_PIXELS).unwrap(), (536, 400));
        // ScanNet after the 12-pixel crop: 1272x944 -> 536x400.
        assert_eq!(target_size(1272, 944, RES_PIXELS).unwrap(), (536, 400));
        assert!(target_size(0, 10, RES_PIXELS).is_err());
        assert!(target_size(100, 100, 10).is_err());
        assert!(target_size(100, 100, usize::MAX).is_err());
    }

    #[test]
    fn spec_table_intrinsics_replica() {
        let k = Intrinsics {
            fx: 600.0,
            fy: 600.0,
            cx: 599.5,
            cy: 339.5,
        };
        let s = scale_intrinsics(k, (1200, 680), (616, 344));
        assert!((s.fx - 308.0).abs() < 1e-9);
        assert!((s.fy - 303.53).abs() < 5e-3, "{}", s.fy);
        assert!((s.cx - 307.74).abs() < 5e-3, "{}", s.cx);
        assert!((s.cy - 171.75).abs() < 5e-3, "{}", s.cy);
    }

    #[test]
    fn scannet_crop_then_scale_matches_spec() {
        let k = Intrinsics {
            fx: 1169.621094,
            fy: 1167.105103,
            cx: 646.295044,
            cy: 489.927032,
        };
        let kc = crop_intrinsics(k, 12);
        let s = scale_intrinsics(kc, (1272, 944), (536, 400));
        assert!((s.fx - 492.86).abs() < 1e-2, "{}", s.fx);
        assert!((s.fy - 494.54).abs() < 1e-2, "{}", s.fy);
        assert!((s.cx - 267.28).abs() < 1e-2, "{}", s.cx);
        assert!((s.cy - 202.51).abs() < 1e-2, "{}", s.cy);
    }

    #[test]
    fn crop_removes_borders() {
        let src: Vec<u8> = (0..5 * 4).map(|i| i as u8).collect();
        let (out, w, h) = crop_border(&src, 5, 4, 1, 1).unwrap();
        assert_eq!((w, h), (3, 2));
        assert_eq!(out, vec![6, 7, 8, 11, 12, 13]);
        assert!(crop_border(&src, 5, 4, 1, 2).is_err());
    }

    #[test]
    fn intrinsics_validation() {
        let ok = Intrinsics {
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
        };
        assert!(ok.validate().is_ok());
        assert!(Intrinsics { fx: 0.0, ..ok }.validate().is_err());
        assert!(Intrinsics { fy: -2.0, ..ok }.validate().is_err());
        assert!(Intrinsics { cx: f64::NAN, ..ok }.validate().is_err());
    }
}
