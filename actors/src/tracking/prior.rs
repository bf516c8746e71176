//! The frontend's side of the depth-prior contract (docs/priors.md): resampling a
//! [`PriorReply`] to the coarse grid as inverse depth, and the choice of alignment model.
//!
//! Coordinates: coarse pixel `(u, v)` is full-resolution pixel `(8u, 8v)` of the keyframe image
//! (the coarse intrinsics are `K/8`, spec §2.4); a prior of another size covers the same image,
//! pixel centres scaled (`x' = (x + 0.5) · W'/W − 0.5`).

use hislam_ba::prior::AlignModel;
use hislam_msgs::{PriorKind, PriorReply};

use super::graph::Grid;

/// The alignment of the frontend param `prior_align` for a reply of kind `kind`: `"auto"` is
/// [`AlignModel::Fixed`] for metric depth (the RGB-D mode: the prior fixes the scale) and JDSA's
/// [`AlignModel::Grid2x2`] otherwise.
pub fn align_model(param: &str, kind: PriorKind) -> Option<AlignModel> {
    Some(match param {
        "auto" => match kind {
            PriorKind::MetricDepth => AlignModel::Fixed,
            _ => AlignModel::Grid2x2,
        },
        "fixed" => AlignModel::Fixed,
        "scale" => AlignModel::Scale,
        "scale_shift" => AlignModel::ScaleShift,
        "grid" => AlignModel::Grid2x2,
        _ => return None,
    })
}

/// The known values of `prior_align`.
pub const ALIGN_NAMES: &[&str] = &["auto", "fixed", "scale", "scale_shift", "grid"];

/// The prior of `reply` as inverse depth `ď` on the coarse grid (`grid.h · grid.w`, 0 where
/// unknown), for a keyframe image of `image_w × image_h` pixels: each coarse pixel averages the
/// valid prior values (inverse depth; confidence `>= min_confidence`) whose centres fall in its
/// 8x8 footprint, and is unknown when fewer than half of them are valid. An error (the reply is
/// unusable: sizes, aspect ratio, too few valid pixels) says why.
pub fn coarse_prior(
    reply: &PriorReply,
    image_w: usize,
    image_h: usize,
    grid: &Grid,
    min_confidence: f32,
) -> Result<Vec<f32>, String> {
    let d = &reply.depth;
    let (pw, ph) = (d.width as usize, d.height as usize);
    if pw == 0 || ph == 0 {
        return Err("the prior actor has no prior for it".into());
    }
    if d.data.len() != pw * ph {
        return Err(format!("a {pw}x{ph} prior with {} values", d.data.len()));
    }
    if !reply.confidence.is_empty() && reply.confidence.len() != pw * ph {
        return Err(format!(
            "{} confidence values for a {pw}x{ph} prior",
            reply.confidence.len()
        ));
    }
    if !reply.normals.is_empty() && reply.normals.len() != 3 * pw * ph {
        return Err(format!(
            "{} normal values for a {pw}x{ph} prior (need 3 per pixel)",
            reply.normals.len()
        ));
    }
    let (ar_p, ar_i) = (pw as f64 / ph as f64, image_w as f64 / image_h as f64);
    if (ar_p / ar_i - 1.0).abs() > 0.03 {
        return Err(format!(
            "a {pw}x{ph} prior does not cover the {image_w}x{image_h} image (aspect ratio differs by more than 3 %)"
        ));
    }
    let (sx, sy) = (pw as f64 / image_w as f64, ph as f64 / image_h as f64);
    let inv = |v: f32| -> Option<f64> {
        if !(v.is_finite() && v > 0.0) {
            return None;
        }
        Some(match reply.kind {
            PriorKind::MetricDepth | PriorKind::RelativeDepth => 1.0 / v as f64,
            PriorKind::RelativeInverseDepth => v as f64,
        })
    };
    // Prior pixel index range whose centres fall in [a, b) of image coordinates.
    let range = |a: f64, b: f64, s: f64, n: usize| -> (usize, usize) {
        let lo = ((a + 0.5) * s - 0.5).ceil().max(0.0) as usize;
        let hi = (((b + 0.5) * s - 0.5).ceil().max(0.0) as usize).min(n);
        if lo >= hi {
            // A footprint smaller than one prior pixel: its nearest pixel.
            let c = (((a + b) * 0.5 + 0.5) * s - 0.5)
                .round()
                .clamp(0.0, (n - 1) as f64) as usize;
            (c, c + 1)
        } else {
            (lo.min(n - 1), hi)
        }
    };
    let mut out = vec![0.0f32; grid.h * grid.w];
    let mut valid = 0usize;
    for v in 0..grid.h {
        let (y0, y1) = range(8.0 * v as f64 - 4.0, 8.0 * v as f64 + 4.0, sy, ph);
        for u in 0..grid.w {
            let (x0, x1) = range(8.0 * u as f64 - 4.0, 8.0 * u as f64 + 4.0, sx, pw);
            let (mut sum, mut n, mut total) = (0.0f64, 0usize, 0usize);
            for y in y0..y1 {
                for x in x0..x1 {
                    total += 1;
                    let i = y * pw + x;
                    if reply
                        .confidence
                        .get(i)
                        .is_some_and(|&c| c.is_nan() || c < min_confidence)
                    {
                        continue;
                    }
                    if let Some(id) = inv(d.data[i]) {
                        sum += id;
                        n += 1;
                    }
                }
            }
            if n > 0 && 2 * n >= total {
                let m = sum / n as f64;
                if m.is_finite() && m > 0.0 {
                    out[v * grid.w + u] = m as f32;
                    valid += 1;
                }
            }
        }
    }
    if valid * 20 < out.len() {
        return Err(format!(
            "only {valid} of {} coarse pixels have a valid prior value",
            out.len()
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_msgs::{F32s, ImageF32};

    fn reply(kind: PriorKind, w: u32, h: u32, f: impl Fn(usize, usize) -> f32) -> PriorReply {
        let data: Vec<f32> = (0..(w * h) as usize)
            .map(|i| f(i % w as usize, i / w as usize))
            .collect();
        PriorReply {
            frame: 3,
            kind,
            depth: ImageF32 {
                width: w,
                height: h,
                data: data.into(),
            },
            normals: F32s::new(),
            confidence: F32s::new(),
        }
    }

    fn grid() -> Grid {
        Grid {
            h: 30,
            w: 40,
            intr: [30.0, 30.0, 20.0, 15.0],
        }
    }

    #[test]
    fn resamples_any_resolution_to_coarse_inverse_depth() {
        // Depth 2 m left of the image centre, 4 m right, at the image's size and at half of it.
        for (w, h) in [(320u32, 240u32), (160, 120), (640, 480)] {
            let r = reply(PriorKind::MetricDepth, w, h, |x, _| {
                if (x as f64 + 0.5) / (w as f64) < 0.5 {
                    2.0
                } else {
                    4.0
                }
            });
            let c = coarse_prior(&r, 320, 240, &grid(), 0.5).unwrap();
            assert!((c[5 * 40 + 3] - 0.5).abs() < 1e-6, "{w}: {}", c[5 * 40 + 3]);
            assert!(
                (c[5 * 40 + 36] - 0.25).abs() < 1e-6,
                "{w}: {}",
                c[5 * 40 + 36]
            );
        }
        // Inverse depth passes as it is.
        let r = reply(PriorKind::RelativeInverseDepth, 320, 240, |_, _| 3.0);
        let c = coarse_prior(&r, 320, 240, &grid(), 0.5).unwrap();
        assert!(c.iter().all(|&v| (v - 3.0).abs() < 1e-6));
    }

    #[test]
    fn holes_and_low_confidence_are_unknown_and_bad_replies_refused() {
        // Holes (0) over the left half: unknown there, valid on the right.
        let mut r = reply(PriorKind::MetricDepth, 320, 240, |x, _| {
            if x < 160 { 0.0 } else { 2.0 }
        });
        let c = coarse_prior(&r, 320, 240, &grid(), 0.5).unwrap();
        assert_eq!(c[10 * 40 + 5], 0.0);
        assert!((c[10 * 40 + 30] - 0.5).abs() < 1e-6);
        // Low confidence on the right too: nothing valid left, refused.
        r.confidence = vec![0.1f32; 320 * 240].into();
        assert!(coarse_prior(&r, 320, 240, &grid(), 0.5).is_err());
        let nan = reply(PriorKind::MetricDepth, 320, 240, |_, _| f32::NAN);
        assert!(coarse_prior(&nan, 320, 240, &grid(), 0.5).is_err());
        let neg = reply(PriorKind::MetricDepth, 320, 240, |_, _| -1.0);
        assert!(coarse_prior(&neg, 320, 240, &grid(), 0.5).is_err());
        // Wrong aspect ratio or sizes.
        let wide = reply(PriorKind::MetricDepth, 400, 240, |_, _| 1.0);
        let e = coarse_prior(&wide, 320, 240, &grid(), 0.5).unwrap_err();
        assert!(e.contains("aspect"), "{e}");
        let mut short = reply(PriorKind::MetricDepth, 320, 240, |_, _| 1.0);
        short.depth.width = 321;
        assert!(coarse_prior(&short, 320, 240, &grid(), 0.5).is_err());
        let empty = crate::prior::no_prior(3);
        assert!(coarse_prior(&empty, 320, 240, &grid(), 0.5).is_err());
    }

    #[test]
    fn auto_alignment_follows_the_kind() {
        assert_eq!(
            align_model("auto", PriorKind::MetricDepth),
            Some(AlignModel::Fixed)
        );
        assert_eq!(
            align_model("auto", PriorKind::RelativeDepth),
            Some(AlignModel::Grid2x2)
        );
        assert_eq!(
            align_model("scale", PriorKind::MetricDepth),
            Some(AlignModel::Scale)
        );
        assert_eq!(align_model("nope", PriorKind::MetricDepth), None);
    }
}
