//! Back-projection of an inverse-depth grid to camera-frame points.

/// Camera-frame points of a row-major inverse-depth grid of `width x height` pixels seen through
/// pinhole intrinsics `[fx, fy, cx, cy]` (pixels of that grid): pixel `(u, v)` with inverse
/// depth `d > 0` becomes `((u - cx) / fx, (v - cy) / fy, 1) / d` in the camera frame (x right,
/// y down, z forward; world units of `1 / d`). Pixels with `d <= 0`, non-finite `d`, or a point
/// that is not finite are left out. Returns the points and, for each, its pixel index
/// `v * width + u`, in row-major order.
///
/// `None` when `inv_depth.len() != width * height` or an intrinsic is not finite or a focal
/// length is zero.
pub fn backproject_inverse_depth(
    inv_depth: &[f32],
    width: usize,
    height: usize,
    [fx, fy, cx, cy]: [f64; 4],
) -> Option<(Vec<[f32; 3]>, Vec<usize>)> {
    if inv_depth.len() != width * height
        || ![fx, fy, cx, cy].iter().all(|x| x.is_finite())
        || fx == 0.0
        || fy == 0.0
    {
        return None;
    }
    let mut points = Vec::with_capacity(inv_depth.len());
    let mut pixels = Vec::with_capacity(inv_depth.len());
    for v in 0..height {
        let ny = (v as f64 - cy) / fy;
        for u in 0..width {
            let i = v * width + u;
            let d = f64::from(inv_depth[i]);
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let nx = (u as f64 - cx) / fx;
            let p = [(nx / d) as f32, (ny / d) as f32, (1.0 / d) as f32];
            if p.iter().all(|x| x.is_finite()) {
                points.push(p);
                pixels.push(i);
            }
        }
    }
    Some((points, pixels))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each point projects back to its pixel with its depth, and invalid pixels are dropped.
    #[test]
    fn points_reproject_to_their_pixels() {
        let (w, h) = (5, 4);
        let intr = [4.0, 5.0, 2.5, 1.5];
        let mut inv: Vec<f32> = (0..w * h).map(|i| 0.2 + 0.05 * i as f32).collect();
        inv[3] = 0.0;
        inv[7] = -1.0;
        inv[11] = f32::NAN;
        let (pts, px) = backproject_inverse_depth(&inv, w, h, intr).unwrap();
        assert_eq!(pts.len(), w * h - 3);
        assert!(!px.contains(&3) && !px.contains(&7) && !px.contains(&11));
        for (p, &i) in pts.iter().zip(&px) {
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let z = f64::from(p[2]);
            assert!((z - 1.0 / f64::from(inv[i])).abs() < 1e-5 * z);
            assert!((intr[0] * f64::from(p[0]) / z + intr[2] - u).abs() < 1e-4);
            assert!((intr[1] * f64::from(p[1]) / z + intr[3] - v).abs() < 1e-4);
        }
        assert!(backproject_inverse_depth(&inv, w, h + 1, intr).is_none());
        assert!(backproject_inverse_depth(&inv, w, h, [0.0, 1.0, 0.0, 0.0]).is_none());
    }
}
