//! Frame-distance metric of spec §6.2: the mean optical flow (coarse pixels) that the current
//! poses and inverse depths induce between two keyframes, mixing full and translation-only flow.

use crate::Intrinsics;
use crate::reproject::{EdgeGeometry, MIN_DEPTH, project};
use hislam_geom::Se3;

/// Weight of the full flow against the translation-only flow (spec: β = 0.3).
pub const BETA: f64 = 0.3;
/// Distance returned when too few pixels are valid.
pub const INVALID_DISTANCE: f64 = 1000.0;
/// Minimum weighted fraction of valid pixels.
pub const MIN_VALID_FRACTION: f64 = 0.75;

/// Directed distance `D(i→j)` in coarse pixels from keyframe i's inverse depth `disp_i` (h·w,
/// row-major) and world→camera poses `T_i`, `T_j`. Returns [`INVALID_DISTANCE`] when the weighted
/// fraction of pixels in front of camera j is below [`MIN_VALID_FRACTION`].
pub fn frame_distance_directed(
    ti: &Se3,
    tj: &Se3,
    disp_i: &[f32],
    k: &Intrinsics,
    h: usize,
    w: usize,
    beta: f64,
) -> f64 {
    let g = EdgeGeometry::new(ti, tj);
    let mut num = 0.0;
    let mut den = 0.0;
    for y in 0..h {
        for x in 0..w {
            let d = match disp_i.get(y * w + x) {
                Some(&d) if d.is_finite() => d as f64,
                _ => continue,
            };
            let (u, v) = (x as f64, y as f64);
            let full = g.transform(k, u, v, d);
            if full[2] > MIN_DEPTH {
                let p = project(k, &full);
                num += beta * ((p[0] - u).powi(2) + (p[1] - v).powi(2)).sqrt();
                den += beta;
            }
            let tr = [
                (u - k.cx) / k.fx + d * g.t[0],
                (v - k.cy) / k.fy + d * g.t[1],
                1.0 + d * g.t[2],
            ];
            if tr[2] > MIN_DEPTH {
                let p = project(k, &tr);
                num += (1.0 - beta) * ((p[0] - u).powi(2) + (p[1] - v).powi(2)).sqrt();
                den += 1.0 - beta;
            }
        }
    }
    if h * w == 0 || den / ((h * w) as f64) < MIN_VALID_FRACTION {
        return INVALID_DISTANCE;
    }
    num / den
}

/// Bidirectional distance `½ (D(i→j) + D(j→i))` (spec §6.2, the one the frontend uses).
#[allow(clippy::too_many_arguments)]
pub fn frame_distance(
    ti: &Se3,
    tj: &Se3,
    disp_i: &[f32],
    disp_j: &[f32],
    k: &Intrinsics,
    h: usize,
    w: usize,
    beta: f64,
) -> f64 {
    0.5 * (frame_distance_directed(ti, tj, disp_i, k, h, w, beta)
        + frame_distance_directed(tj, ti, disp_j, k, h, w, beta))
}
