//! Sub-pixel sampling of single-channel `f32` images (for warping, flow and residuals).

/// What a sample outside the image returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Border {
    /// Coordinates are clamped to the image (edge pixels repeat).
    Clamp,
    /// Taps outside the image read as this value (e.g. 0).
    Constant(f32),
}

/// Bilinear sample of a row-major `w x h` image at pixel coordinates `(x, y)` (pixel centres at
/// integers). Returns `None` for a non-finite coordinate. `data.len()` must be `w * h` (checked
/// in debug builds; the caller validates once per image).
pub fn sample_bilinear(
    data: &[f32],
    w: usize,
    h: usize,
    x: f32,
    y: f32,
    border: Border,
) -> Option<f32> {
    debug_assert_eq!(data.len(), w * h);
    if !(x.is_finite() && y.is_finite()) || w == 0 || h == 0 {
        return None;
    }
    let (wi, hi) = (w as i64, h as i64);
    let (x, y) = match border {
        Border::Clamp => (x.clamp(0.0, (w - 1) as f32), y.clamp(0.0, (h - 1) as f32)),
        Border::Constant(_) => (x.clamp(-2.0, w as f32 + 1.0), y.clamp(-2.0, h as f32 + 1.0)),
    };
    let (x0f, y0f) = (x.floor(), y.floor());
    let (a, b) = (x - x0f, y - y0f);
    let (x0, y0) = (x0f as i64, y0f as i64);
    let at = |xx: i64, yy: i64| -> f32 {
        match border {
            Border::Clamp => data[(yy.clamp(0, hi - 1) * wi + xx.clamp(0, wi - 1)) as usize],
            Border::Constant(c) => {
                if xx < 0 || yy < 0 || xx >= wi || yy >= hi {
                    c
                } else {
                    data[(yy * wi + xx) as usize]
                }
            }
        }
    };
    let top = at(x0, y0) * (1.0 - a) + at(x0 + 1, y0) * a;
    let bot = at(x0, y0 + 1) * (1.0 - a) + at(x0 + 1, y0 + 1) * a;
    Some(top * (1.0 - b) + bot * b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_is_exact_on_planes_and_borders_behave() {
        let (w, h) = (5, 4);
        let img: Vec<f32> = (0..w * h)
            .map(|i| (i % w) as f32 * 2.0 + (i / w) as f32 * 3.0)
            .collect();
        let v = sample_bilinear(&img, w, h, 1.25, 2.5, Border::Clamp).unwrap();
        assert!((v - (2.5 + 7.5)).abs() < 1e-6);
        // Clamp: outside repeats the edge.
        assert_eq!(
            sample_bilinear(&img, w, h, -3.0, 0.0, Border::Clamp),
            Some(0.0)
        );
        // Constant: half a pixel outside blends with the constant.
        let v = sample_bilinear(&img, w, h, -0.5, 0.0, Border::Constant(0.0)).unwrap();
        assert!((v - 0.0).abs() < 1e-6);
        let v = sample_bilinear(&img, w, h, 4.5, 0.0, Border::Constant(0.0)).unwrap();
        assert!((v - 4.0).abs() < 1e-6);
        assert_eq!(
            sample_bilinear(&img, w, h, 100.0, 1.0, Border::Constant(-1.0)),
            Some(-1.0)
        );
        assert_eq!(
            sample_bilinear(&img, w, h, f32::NAN, 1.0, Border::Clamp),
            None
        );
    }
}
