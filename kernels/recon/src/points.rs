//! The keyframes' coloured point cloud: every coarse pixel with an inverse depth becomes a world
//! point, kept when neighbouring keyframes see the same depth there (the filter of DROID-SLAM's
//! visualiser, stated in depth ratios).
//!
//! Keyframe `i`'s pixel `(u, v)` with inverse depth `d` is `X = T_wc,i ((u - cx) / fx, (v - cy) /
//! fy, 1) / d`. For each of the `neighbours` keyframes before and after `i` (in the order given),
//! `X` goes into that keyframe's camera (depth `z_j > 0`) and onto its nearest grid pixel; the
//! view is consistent when that pixel's depth `1 / d_j` is within `rel_depth z_j` of `z_j`. The
//! point is kept when at least `min_consistent` views are consistent.

use hislam_geom::Se3;

use crate::tsdf::Pinhole;
use crate::{ReconError, check_size};

/// One keyframe's coarse depth.
#[derive(Clone, Copy, Debug)]
pub struct KeyframeDepth<'a> {
    /// Camera-to-world pose `T_wc`.
    pub t_wc: Se3,
    /// Intrinsics of the inverse-depth grid.
    pub camera: Pinhole,
    /// Inverse depth per grid pixel (row-major, 1 / world units); `<= 0` or non-finite: none.
    pub inv_depth: &'a [f32],
    /// 8-bit RGB per grid pixel.
    pub colors: &'a [[u8; 3]],
}

/// Parameters of [`consistent_points`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConsistencyParams {
    /// Keyframes compared on each side.
    pub neighbours: usize,
    /// Largest relative depth difference of a consistent view.
    pub rel_depth: f64,
    /// Consistent views a point needs (0 keeps every point with a depth).
    pub min_consistent: usize,
}

impl Default for ConsistencyParams {
    fn default() -> Self {
        ConsistencyParams {
            neighbours: 2,
            rel_depth: 0.05,
            min_consistent: 1,
        }
    }
}

/// A coloured point cloud and how many candidates it was filtered from.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// World points (units of the poses).
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    /// Pixels with a valid inverse depth before the filter.
    pub candidates: usize,
}

/// The filtered points of `kfs`, keyframe by keyframe, row-major within each.
pub fn consistent_points(
    kfs: &[KeyframeDepth],
    p: &ConsistencyParams,
) -> Result<PointCloud, ReconError> {
    if !(p.rel_depth.is_finite() && p.rel_depth >= 0.0) {
        return Err(ReconError::Param {
            name: "rel_depth",
            reason: format!("must be finite and >= 0, got {}", p.rel_depth),
        });
    }
    for k in kfs {
        let c = k.camera;
        let n = c.width as usize * c.height as usize;
        check_size("inv_depth", k.inv_depth.len(), n)?;
        check_size("colors", k.colors.len(), n)?;
    }
    let t_cw: Vec<Se3> = kfs.iter().map(|k| k.t_wc.inverse()).collect();
    let mut out = PointCloud::default();
    for (i, k) in kfs.iter().enumerate() {
        let c = k.camera;
        let (w, h) = (c.width as usize, c.height as usize);
        let lo = i.saturating_sub(p.neighbours);
        let hi = (i + p.neighbours).min(kfs.len().saturating_sub(1));
        for v in 0..h {
            for u in 0..w {
                let d = k.inv_depth[v * w + u] as f64;
                if !(d.is_finite() && d > 0.0) {
                    continue;
                }
                out.candidates += 1;
                let xc = hislam_geom::Vec3::new(
                    (u as f64 - c.cx) / c.fx / d,
                    (v as f64 - c.cy) / c.fy / d,
                    1.0 / d,
                );
                let xw = k.t_wc.act(&xc);
                let mut agree = 0usize;
                for j in (lo..=hi).filter(|&j| j != i) {
                    let kj = &kfs[j];
                    let cj = kj.camera;
                    let xj = t_cw[j].act(&xw);
                    if xj.z <= 0.0 {
                        continue;
                    }
                    let uj = (cj.fx * xj.x / xj.z + cj.cx + 0.5).floor();
                    let vj = (cj.fy * xj.y / xj.z + cj.cy + 0.5).floor();
                    if !(uj >= 0.0 && vj >= 0.0 && uj < cj.width as f64 && vj < cj.height as f64) {
                        continue;
                    }
                    let dj = kj.inv_depth[vj as usize * cj.width as usize + uj as usize] as f64;
                    if dj.is_finite() && dj > 0.0 && (1.0 / dj - xj.z).abs() <= p.rel_depth * xj.z {
                        agree += 1;
                    }
                }
                if agree >= p.min_consistent {
                    out.points.push([xw.x as f32, xw.y as f32, xw.z as f32]);
                    out.colors.push(k.colors[v * w + u]);
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_geom::Vec3;

    fn cam() -> Pinhole {
        Pinhole {
            width: 8,
            height: 6,
            fx: 8.0,
            fy: 8.0,
            cx: 3.5,
            cy: 2.5,
        }
    }

    fn at(x: f64) -> Se3 {
        Se3::from_data(&[x, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap()
    }

    #[test]
    fn a_plane_seen_by_two_keyframes_survives_and_an_outlier_does_not() {
        // A fronto-parallel plane at z = 2 seen from x = 0 and x = 0.1.
        let d = vec![0.5f32; 48];
        let mut d2 = d.clone();
        d2[20] = 0.25; // one wrong depth in the second keyframe
        let col = vec![[7u8, 8, 9]; 48];
        let kfs = [
            KeyframeDepth {
                t_wc: at(0.0),
                camera: cam(),
                inv_depth: &d,
                colors: &col,
            },
            KeyframeDepth {
                t_wc: at(0.1),
                camera: cam(),
                inv_depth: &d2,
                colors: &col,
            },
        ];
        let pc = consistent_points(&kfs, &ConsistencyParams::default()).unwrap();
        assert_eq!(pc.candidates, 96);
        // Every kept point lies on the plane; the outlier pixel is gone.
        assert!(pc.points.iter().all(|p| (p[2] - 2.0).abs() < 1e-5));
        let outlier = Vec3::new((4.0 - 3.5) / 8.0 * 4.0 + 0.1, (2.0 - 2.5) / 8.0 * 4.0, 4.0);
        assert!(
            pc.points.iter().all(
                |p| (Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64) - outlier).norm() > 1e-3
            )
        );
        // The outlier and the first keyframe's pixel that lands on it are the only ones dropped
        // (the views are 0.4 px apart, so every other pixel finds its twin).
        assert_eq!(pc.points.len(), 94);
        assert_eq!(pc.colors[0], [7, 8, 9]);
        // With no requirement every depth is a point.
        let all = ConsistencyParams {
            min_consistent: 0,
            ..Default::default()
        };
        assert_eq!(consistent_points(&kfs, &all).unwrap().points.len(), 96);
    }
}
