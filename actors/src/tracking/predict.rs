//! Prediction of a new keyframe's rotation from its image (the frontend's `rotation_prior`).
//!
//! A classical flow operator only corrects a prediction within its search range (a few coarse
//! pixels), so a camera that turns faster than that between keyframes, or the identity poses the
//! initialisation starts from, leave it matching the wrong structure. The global rigid image motion
//! between two keyframes ([`hislam_flow::global_fit`]: shift, magnification and roll of the whole
//! image, by ZNCC) is a rotation estimate that does not depend on the scene's depth: for distant structure a
//! camera rotation `R_ba = Exp(ω)` moves the image centre by `(fx ω_y, -fy ω_x)` and rolls the
//! image by `ω_z`. Translation moves the centre little under forward motion and is left to BA.

use hislam_flow::{GrayImage, Pyramid, global_fit};
use hislam_msgs::Frame;
use nalgebra::{UnitQuaternion, Vector3};

/// The image pyramid of a keyframe (the flow kernel's, built from its RGB image).
pub fn pyramid(f: &Frame) -> Option<Pyramid> {
    let img = &f.image;
    let g = GrayImage::from_rgb8(img.width as usize, img.height as usize, &img.data).ok()?;
    Pyramid::new(&g).ok()
}

/// Magnifications the global model tries: forward motion enlarges the scene about the focus of
/// expansion, which a rigid model would explain by a spurious roll and shift.
const SCALES: [f32; 7] = [1.0, 0.93, 1.08, 1.17, 1.27, 1.38, 1.5];

/// The global model must beat the identity by this ZNCC margin to be used.
const MARGIN: f32 = 0.02;

/// Rolls tried (degrees), and the ZNCC margin a roll must win by over the best roll-free model:
/// forward motion through depth-varying structure is matched almost as well by a spurious roll
/// as by none, so a roll is only believed when the image clearly shows one.
const ROLLS_DEG: [f32; 11] = [
    0.0, -3.0, 3.0, -6.0, 6.0, -9.0, 9.0, -12.0, 12.0, -15.0, 15.0,
];
const ROLL_MARGIN: f32 = 0.03;

/// The rotation `R_ba` (camera `a` to camera `b`, so `R_cw(b) = R_ba R_cw(a)`) that the global
/// image motion from `a` to `b` implies, with coarse intrinsics `intr = [fx, fy, cx, cy]`
/// (coarse px) and a shift search of ±`radius` coarse px. `None` when the images do not fit
/// together, the model explains `b` no better than the identity does (by [`MARGIN`] ZNCC), or
/// the result is not finite.
pub fn image_rotation(
    a: &Pyramid,
    b: &Pyramid,
    intr: [f64; 4],
    radius: i32,
) -> Option<UnitQuaternion<f64>> {
    let flat = global_fit(a, b, radius, &SCALES, &[0.0]).ok()?;
    let rolled = global_fit(a, b, radius, &SCALES, &ROLLS_DEG).ok()?;
    let fit = if rolled.zncc > flat.zncc + ROLL_MARGIN {
        rolled
    } else {
        flat
    };
    if fit.zncc.is_nan() || fit.zncc <= fit.zncc_identity + MARGIN {
        return None;
    }
    let (angle, shift) = (fit.angle, fit.shift);
    let w = Vector3::new(
        -(shift[1] as f64) / intr[1],
        shift[0] as f64 / intr[0],
        angle as f64,
    );
    w.iter()
        .all(|v| v.is_finite())
        .then(|| UnitQuaternion::from_scaled_axis(w))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(dx: f64, dy: f64, s: f64) -> Frame {
        crate::tracking::synthetic::textured(dx, dy, s)
            .as_ref()
            .clone()
    }

    const INTR: [f64; 4] = [32.5, 32.5, 19.94, 14.94];

    /// A pan by two coarse pixels is a yaw of `2 / fx`; the sign follows `R_ba`.
    #[test]
    fn a_pan_is_a_yaw() {
        let a = pyramid(&frame(0.0, 0.0, 1.0)).expect("pyramid");
        let b = pyramid(&frame(16.0, 0.0, 1.0)).expect("pyramid");
        let r = image_rotation(&a, &b, INTR, 10).expect("rotation");
        let w = r.scaled_axis();
        assert!((w.y - 2.0 / INTR[0]).abs() < 0.01, "{w:?}");
        assert!(w.x.abs() < 0.01 && w.z.abs() < 0.01, "{w:?}");
    }

    /// Moving forward magnifies the image: the magnified model explains it without any rotation
    /// (a rigid model would report a spurious roll or shift), and no motion gives no prior.
    #[test]
    fn magnification_is_not_a_rotation() {
        let a = pyramid(&frame(0.0, 0.0, 1.0)).expect("pyramid");
        let b = pyramid(&frame(0.0, 0.0, 1.17)).expect("pyramid");
        if let Some(r) = image_rotation(&a, &b, INTR, 10) {
            assert!(r.angle() < 0.02, "spurious rotation {:?}", r.scaled_axis());
        }
        assert!(image_rotation(&a, &a, INTR, 10).is_none());
    }
}
