//! Ground-truth flow from depth and poses, for evaluation only (never used by tracking).
//!
//! Frames: poses are **camera-to-world** `T_wc` (TUM `groundtruth.txt`, Replica `traj.txt`), camera
//! axes OpenCV (x right, y down, z forward). Depth in metres, 0 = invalid.
//! Images are used **as recorded** (TUM frames are not undistorted): projection applies the
//! radial-tangential model of the calibration, back-projection inverts it iteratively. The flow
//! estimators run on the same raw images resized to the tracking resolution, so the comparison is
//! consistent.

use crate::FlowError;

/// Pinhole camera with OpenCV radial-tangential distortion `(k1, k2, p1, p2, k3)`, raw image size.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px (pixel-centre convention).
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// `k1 k2 p1 p2 k3` (zeros = no distortion).
    pub dist: [f64; 5],
    /// Raw image width, px.
    pub width: usize,
    /// Raw image height, px.
    pub height: usize,
}

impl Camera {
    /// Parses a calibration line `fx fy cx cy [k1 k2 p1 p2 [k3]]` (spec §2.1).
    pub fn from_calib(text: &str, width: usize, height: usize) -> Result<Self, FlowError> {
        let v: Vec<f64> = text
            .split_whitespace()
            .map(|s| s.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| FlowError::Geometry(format!("calibration: {e}")))?;
        if !(v.len() == 4 || v.len() == 8 || v.len() == 9) || v.iter().any(|x| !x.is_finite()) {
            return Err(FlowError::Geometry(format!(
                "calibration needs 4, 8 or 9 finite numbers, got {}",
                v.len()
            )));
        }
        let mut dist = [0.0; 5];
        for (d, x) in dist.iter_mut().zip(v.iter().skip(4)) {
            *d = *x;
        }
        Ok(Self {
            fx: v[0],
            fy: v[1],
            cx: v[2],
            cy: v[3],
            dist,
            width,
            height,
        })
    }

    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        (
            x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Projects a camera-frame point (metres) to raw pixel coordinates; `None` if `z <= 1e-6`.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        if p[2] <= 1e-6 {
            return None;
        }
        let (xd, yd) = self.distort(p[0] / p[2], p[1] / p[2]);
        Some([self.fx * xd + self.cx, self.fy * yd + self.cy])
    }

    /// Normalised ray `(x/z, y/z)` of raw pixel `(u, v)` (fixed-point undistortion, 20 iterations).
    pub fn unproject(&self, u: f64, v: f64) -> [f64; 2] {
        let xd = (u - self.cx) / self.fx;
        let yd = (v - self.cy) / self.fy;
        let (mut x, mut y) = (xd, yd);
        if self.dist.iter().all(|d| *d == 0.0) {
            return [x, y];
        }
        for _ in 0..20 {
            let (dx, dy) = self.distort(x, y);
            x += xd - dx;
            y += yd - dy;
        }
        [x, y]
    }
}

/// Rigid transform, camera-to-world when used as a pose: `p_w = r * p_c + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Rotation (row-major).
    pub r: [[f64; 3]; 3],
    /// Translation, metres.
    pub t: [f64; 3],
}

impl Pose {
    /// From a translation and a unit quaternion `(qx, qy, qz, qw)` (normalised here).
    pub fn from_tq(t: [f64; 3], q: [f64; 4]) -> Self {
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        let [x, y, z, w] = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
        let r = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        Self { r, t }
    }

    /// Applies the transform to a point.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.r;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + self.t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + self.t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + self.t[2],
        ]
    }

    /// Inverse transform.
    pub fn inverse(&self) -> Self {
        let r = &self.r;
        let rt = [
            [r[0][0], r[1][0], r[2][0]],
            [r[0][1], r[1][1], r[2][1]],
            [r[0][2], r[1][2], r[2][2]],
        ];
        let t = self.t;
        let ti = [
            -(rt[0][0] * t[0] + rt[0][1] * t[1] + rt[0][2] * t[2]),
            -(rt[1][0] * t[0] + rt[1][1] * t[1] + rt[1][2] * t[2]),
            -(rt[2][0] * t[0] + rt[2][1] * t[1] + rt[2][2] * t[2]),
        ];
        Self { r: rt, t: ti }
    }

    /// Composition `self * other` (apply `other` first).
    pub fn compose(&self, o: &Pose) -> Self {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = (0..3).map(|k| self.r[i][k] * o.r[k][j]).sum();
            }
        }
        Self {
            r,
            t: self.apply(o.t),
        }
    }
}

/// A TUM trajectory sample: timestamp (s), translation, quaternion `(qx, qy, qz, qw)`.
pub type TumSample = (f64, [f64; 3], [f64; 4]);

/// Parses a TUM trajectory (`timestamp tx ty tz qx qy qz qw`, `#` comments). Errors name the line.
pub fn parse_tum_trajectory(text: &str) -> Result<Vec<TumSample>, FlowError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = l
            .split_whitespace()
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|e| FlowError::Geometry(format!("trajectory line {}: {e}", i + 1)))?;
        if v.len() != 8 || v.iter().any(|x| !x.is_finite()) {
            return Err(FlowError::Geometry(format!(
                "trajectory line {}: need 8 finite numbers",
                i + 1
            )));
        }
        out.push((v[0], [v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]]));
    }
    Ok(out)
}

/// Pose at time `t` by linear interpolation of the translation and slerp of the rotation between
/// the two bracketing samples (sorted by time). `None` if `t` is outside the trajectory or the
/// bracketing samples are more than `max_gap` seconds apart.
pub fn interpolate_tum(traj: &[TumSample], t: f64, max_gap: f64) -> Option<Pose> {
    let i = traj.partition_point(|s| s.0 <= t);
    if i == 0 || i >= traj.len() {
        return None;
    }
    let (a, b) = (&traj[i - 1], &traj[i]);
    if b.0 - a.0 > max_gap {
        return None;
    }
    let s = if b.0 > a.0 {
        (t - a.0) / (b.0 - a.0)
    } else {
        0.0
    };
    let tr = [
        a.1[0] + s * (b.1[0] - a.1[0]),
        a.1[1] + s * (b.1[1] - a.1[1]),
        a.1[2] + s * (b.1[2] - a.1[2]),
    ];
    let (qa, mut qb) = (a.2, b.2);
    let mut dot: f64 = (0..4).map(|k| qa[k] * qb[k]).sum();
    if dot < 0.0 {
        qb = qb.map(|x| -x);
        dot = -dot;
    }
    let q = if dot > 0.9995 {
        [0, 1, 2, 3].map(|k| qa[k] + s * (qb[k] - qa[k]))
    } else {
        let th = dot.clamp(-1.0, 1.0).acos();
        let (wa, wb) = (((1.0 - s) * th).sin() / th.sin(), (s * th).sin() / th.sin());
        [0, 1, 2, 3].map(|k| wa * qa[k] + wb * qb[k])
    };
    Some(Pose::from_tq(tr, q))
}

/// Parses a Replica/NICE-SLAM `traj.txt`: one row-major 4x4 camera-to-world matrix per line.
pub fn parse_replica_traj(text: &str) -> Result<Vec<Pose>, FlowError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|e| FlowError::Geometry(format!("traj.txt line {}: {e}", i + 1)))?;
        if v.len() != 16 || v.iter().any(|x| !x.is_finite()) {
            return Err(FlowError::Geometry(format!(
                "traj.txt line {}: need 16 finite numbers",
                i + 1
            )));
        }
        out.push(Pose {
            r: [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]],
            t: [v[3], v[7], v[11]],
        });
    }
    Ok(out)
}

/// Re-renders a depth map (metres, raw resolution of `cam`) captured at pose `t_wd` into the same
/// camera at pose `t_wc` by forward splatting with a z-buffer (nearest pixel). Used to bring a TUM
/// depth frame to the time of an RGB frame (they are up to 20 ms apart). Holes are 0.
pub fn warp_depth(
    depth: &[f32],
    cam: &Camera,
    t_wd: &Pose,
    t_wc: &Pose,
) -> Result<Vec<f32>, FlowError> {
    let (w, h) = (cam.width, cam.height);
    if depth.len() != w * h {
        return Err(FlowError::Geometry(format!(
            "depth has {} values, camera is {w}x{h}",
            depth.len()
        )));
    }
    let rel = t_wc.inverse().compose(t_wd);
    let mut out = vec![f32::INFINITY; w * h];
    for y in 0..h {
        for x in 0..w {
            let z = f64::from(depth[y * w + x]);
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            let [rx, ry] = cam.unproject(x as f64, y as f64);
            let p = rel.apply([rx * z, ry * z, z]);
            let Some([u, v]) = cam.project(p) else {
                continue;
            };
            let (ui, vi) = (u.round(), v.round());
            if ui < 0.0 || vi < 0.0 || ui > (w - 1) as f64 || vi > (h - 1) as f64 {
                continue;
            }
            let k = vi as usize * w + ui as usize;
            let zc = p[2] as f32;
            if zc < out[k] {
                out[k] = zc;
            }
        }
    }
    for d in &mut out {
        if !d.is_finite() {
            *d = 0.0;
        }
    }
    Ok(out)
}

/// A depth map (raw resolution, metres, 0 = invalid) and the camera-to-world pose it is seen from.
#[derive(Clone, Copy, Debug)]
pub struct DepthView<'a> {
    /// Depth, row-major.
    pub depth: &'a [f32],
    /// Camera-to-world pose.
    pub t_wc: Pose,
}

/// Ground-truth flow on the coarse grid of the tracking resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct GtFlow {
    /// Flow per coarse pixel (coarse px of the tracking resolution), row-major `h x w`.
    pub flow: Vec<[f32; 2]>,
    /// True where the flow is defined: valid depth, not at a depth edge, inside frame b, and not
    /// occluded in b (depth test).
    pub valid: Vec<bool>,
}

/// Ground-truth flow from frame a to frame b at the coarse pixels of the tracking resolution
/// `track_w x track_h` (coarse `(u, v)` = tracking pixel `(8u, 8v)`, mapped to raw pixels with the
/// OpenCV resize rule `raw = (x + 0.5) * w0 / w1 - 0.5`).
///
/// `a.depth`, `b.depth`: raw-resolution depth (metres) seen from the poses `a.t_wc`, `b.t_wc` (use
/// [`warp_depth`] first when depth and RGB timestamps differ). A point is occluded when its depth
/// in b differs from b's depth map by more than `occl_rel * Z + 0.02 m`.
pub fn gt_flow_coarse(
    cam: &Camera,
    a: &DepthView<'_>,
    b: &DepthView<'_>,
    (track_w, track_h): (usize, usize),
    occl_rel: f64,
) -> Result<GtFlow, FlowError> {
    let (depth_a, depth_b, t_wa, t_wb) = (a.depth, b.depth, &a.t_wc, &b.t_wc);
    let (w0, h0) = (cam.width, cam.height);
    if depth_a.len() != w0 * h0 || depth_b.len() != w0 * h0 {
        return Err(FlowError::Geometry(format!(
            "depth maps must have {w0}x{h0} values"
        )));
    }
    if track_w < 8 || track_h < 8 {
        return Err(FlowError::Geometry("tracking size below 8x8".into()));
    }
    let sx = w0 as f64 / track_w as f64;
    let sy = h0 as f64 / track_h as f64;
    let (cw, ch) = (track_w / 8, track_h / 8);
    let rel = t_wb.inverse().compose(t_wa);
    let at = |d: &[f32], x: isize, y: isize| -> f64 {
        if x < 0 || y < 0 || x >= w0 as isize || y >= h0 as isize {
            0.0
        } else {
            f64::from(d[y as usize * w0 + x as usize])
        }
    };
    let mut flow = Vec::with_capacity(cw * ch);
    let mut valid = Vec::with_capacity(cw * ch);
    for v in 0..ch {
        for u in 0..cw {
            let xr = (8.0 * u as f64 + 0.5) * sx - 0.5;
            let yr = (8.0 * v as f64 + 0.5) * sy - 0.5;
            let (xi, yi) = (xr.round() as isize, yr.round() as isize);
            let z = at(depth_a, xi, yi);
            // Reject depth edges: all 3x3 neighbours valid and within 5 %.
            let mut ok = z > 0.0;
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let zn = at(depth_a, xi + dx, yi + dy);
                    ok &= zn > 0.0 && (zn - z).abs() <= 0.05 * z;
                }
            }
            let mut f = [0.0f32; 2];
            if ok {
                let [rx, ry] = cam.unproject(xr, yr);
                let pb = rel.apply([rx * z, ry * z, z]);
                match cam.project(pb) {
                    Some([ub, vb]) => {
                        let xt = (ub + 0.5) / sx - 0.5;
                        let yt = (vb + 0.5) / sy - 0.5;
                        f = [(xt / 8.0 - u as f64) as f32, (yt / 8.0 - v as f64) as f32];
                        let inside = ub >= 0.0
                            && vb >= 0.0
                            && ub <= (w0 - 1) as f64
                            && vb <= (h0 - 1) as f64;
                        let zb = at(depth_b, ub.round() as isize, vb.round() as isize);
                        ok = inside && zb > 0.0 && (zb - pb[2]).abs() <= occl_rel * pb[2] + 0.02;
                    }
                    None => ok = false,
                }
            }
            flow.push(f);
            valid.push(ok);
        }
    }
    Ok(GtFlow { flow, valid })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distortion_roundtrip() {
        let cam = Camera::from_calib(
            "517.306408 516.469215 318.643040 255.313989 0.262383 -0.953104 -0.005358 0.002628 1.163314",
            640,
            480,
        )
        .unwrap();
        for &(u, v) in &[(0.0, 0.0), (320.0, 240.0), (639.0, 479.0), (100.0, 400.0)] {
            let [x, y] = cam.unproject(u, v);
            let [u2, v2] = cam.project([x, y, 1.0]).unwrap();
            assert!(
                (u - u2).abs() < 1e-3 && (v - v2).abs() < 1e-3,
                "{u} {v} -> {u2} {v2}"
            );
        }
    }

    #[test]
    fn pose_inverse_and_slerp() {
        let p = Pose::from_tq([1.0, 2.0, 3.0], [0.1, 0.2, 0.3, 0.9]);
        let q = p.compose(&p.inverse());
        for i in 0..3 {
            assert!((q.t[i]).abs() < 1e-12);
            assert!((q.r[i][i] - 1.0).abs() < 1e-12);
        }
        let traj = vec![
            (0.0, [0.0; 3], [0.0, 0.0, 0.0, 1.0]),
            (1.0, [2.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]),
        ];
        let m = interpolate_tum(&traj, 0.5, 2.0).unwrap();
        assert!((m.t[0] - 1.0).abs() < 1e-12);
        // Half of a 180 degree yaw is 90 degrees.
        assert!((m.r[0][0]).abs() < 1e-9 && (m.r[1][0] - 1.0).abs() < 1e-9);
        assert!(interpolate_tum(&traj, 1.5, 2.0).is_none());
        assert!(parse_tum_trajectory("1 2 3\n").is_err());
    }

    #[test]
    fn gt_flow_of_pure_translation() {
        // Fronto-parallel plane at 2 m, camera moves 0.1 m along +x: image moves by -fx*0.1/2 px.
        let cam = Camera::from_calib("100 100 31.5 23.5", 64, 48).unwrap();
        let d = vec![2.0f32; 64 * 48];
        let a = Pose::from_tq([0.0; 3], [0.0, 0.0, 0.0, 1.0]);
        let b = Pose::from_tq([0.1, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]);
        let va = DepthView { depth: &d, t_wc: a };
        let vb = DepthView { depth: &d, t_wc: b };
        let g = gt_flow_coarse(&cam, &va, &vb, (64, 48), 0.05).unwrap();
        let k = 2 * 8 + 4;
        assert!(g.valid[k]);
        assert!((g.flow[k][0] + 5.0 / 8.0).abs() < 1e-6 && g.flow[k][1].abs() < 1e-6);
        // Occluded if b sees something nearer.
        let near = vec![1.0f32; 64 * 48];
        let vn = DepthView {
            depth: &near,
            t_wc: b,
        };
        let g2 = gt_flow_coarse(&cam, &va, &vn, (64, 48), 0.05).unwrap();
        assert!(!g2.valid[k]);
        // Splatting the depth to pose b keeps the plane at 2 m.
        let wd = warp_depth(&d, &cam, &a, &b).unwrap();
        assert!((wd[24 * 64 + 20] - 2.0).abs() < 1e-6);
    }
}
