//! Per-pixel reprojection of a keyframe's coarse grid into another keyframe, with the Jacobians of
//! spec §6.4. State units: coarse pixels (1/8 resolution), inverse depth in 1/world units.

use crate::Intrinsics;
use hislam_geom::{Mat6, Se3};

/// Points closer than this (camera-`j` z, world units after normalisation) are not used (spec §6.1).
pub const MIN_DEPTH: f64 = 0.25;

/// The relative pose `G_ij = T_j · T_i⁻¹` (camera i → camera j) in the form the per-pixel kernel
/// needs (row-major rotation, translation, adjoint).
#[derive(Clone, Copy, Debug)]
pub struct EdgeGeometry {
    /// Rotation of `G_ij`, row-major.
    pub r: [[f64; 3]; 3],
    /// Translation of `G_ij`.
    pub t: [f64; 3],
    /// Adjoint of `G_ij` (maps a left perturbation of `T_i` to one of `G_ij`, up to sign).
    pub ad: Mat6,
}

impl EdgeGeometry {
    /// From the world→camera poses `T_i` and `T_j`.
    pub fn new(ti: &Se3, tj: &Se3) -> Self {
        let g = tj.compose(&ti.inverse());
        let m = g.rotation_matrix();
        let mut r = [[0.0; 3]; 3];
        for (a, row) in r.iter_mut().enumerate() {
            for (b, v) in row.iter_mut().enumerate() {
                *v = m[(a, b)];
            }
        }
        EdgeGeometry {
            r,
            t: [g.t.x, g.t.y, g.t.z],
            ad: g.adjoint(),
        }
    }

    /// Transforms the homogeneous point of coarse pixel `(u, v)` with inverse depth `d`:
    /// `x' = R X₀:₃ + d t` with `X₀:₃ = ((u−cx)/fx, (v−cy)/fy, 1)`.
    #[inline(always)]
    pub fn transform(&self, k: &Intrinsics, u: f64, v: f64, d: f64) -> [f64; 3] {
        let x0 = [(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0];
        let r = &self.r;
        [
            r[0][0] * x0[0] + r[0][1] * x0[1] + r[0][2] + d * self.t[0],
            r[1][0] * x0[0] + r[1][1] * x0[1] + r[1][2] + d * self.t[1],
            r[2][0] * x0[0] + r[2][1] * x0[1] + r[2][2] + d * self.t[2],
        ]
    }
}

/// Projection `π(x) = (fx x/z + cx, fy y/z + cy)` in coarse pixels.
#[inline(always)]
pub fn project(k: &Intrinsics, x: &[f64; 3]) -> [f64; 2] {
    [k.fx * x[0] / x[2] + k.cx, k.fy * x[1] / x[2] + k.cy]
}

/// Linearisation of one pixel's reprojection `π(G_ij X_i(p))`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelJacobian {
    /// Projected coordinates in image j (coarse pixels).
    pub uv: [f64; 2],
    /// Depth `z` of the point in camera j (world units).
    pub z: f64,
    /// `∂π/∂ξ_j` (2×6, rows u, v), left perturbation `Exp(ξ)·T_j`, `ξ = (τ, φ)`.
    pub jj: [[f64; 6]; 2],
    /// `∂π/∂d_i(p)` (2×1).
    pub jd: [f64; 2],
}

/// Reprojection and Jacobians of coarse pixel `(u, v)` of keyframe i with inverse depth `d` into
/// keyframe j. `None` if the point's depth in camera j is below [`MIN_DEPTH`]. The Jacobian with
/// respect to `T_i` is `J_i = −J_j · Ad(G_ij)` (see [`jacobian_i`]).
#[inline(always)]
pub fn pixel_jacobian(
    g: &EdgeGeometry,
    k: &Intrinsics,
    u: f64,
    v: f64,
    d: f64,
) -> Option<PixelJacobian> {
    let p = g.transform(k, u, v, d);
    let (x, y, z) = (p[0], p[1], p[2]);
    if z.is_nan() || z < MIN_DEPTH {
        return None;
    }
    let iz = 1.0 / z;
    // Jp = [[a, 0, c], [0, b, e]]
    let a = k.fx * iz;
    let c = -k.fx * x * iz * iz;
    let b = k.fy * iz;
    let e = -k.fy * y * iz * iz;
    // [d I | −[x']×], with −[x']× = [[0, z, −y], [−z, 0, x], [y, −x, 0]].
    let jj = [
        [d * a, 0.0, d * c, c * y, a * z - c * x, -a * y],
        [0.0, d * b, d * e, -b * z + e * y, -e * x, b * x],
    ];
    let jd = [a * g.t[0] + c * g.t[2], b * g.t[1] + e * g.t[2]];
    Some(PixelJacobian {
        uv: [a * x + k.cx, b * y + k.cy],
        z,
        jj,
        jd,
    })
}

/// `J_i = −J_j · Ad(G_ij)` (2×6) for a perturbation `Exp(ξ)·T_i` of the source pose.
pub fn jacobian_i(jj: &[[f64; 6]; 2], ad: &Mat6) -> [[f64; 6]; 2] {
    let mut out = [[0.0; 6]; 2];
    for (row, o) in jj.iter().zip(out.iter_mut()) {
        for (c, oc) in o.iter_mut().enumerate() {
            let mut s = 0.0;
            for (kk, rk) in row.iter().enumerate() {
                s += rk * ad[(kk, c)];
            }
            *oc = -s;
        }
    }
    out
}

/// The coordinates induced in keyframe j by keyframe i's inverse depth (`c_ij` of spec §6.1), one
/// per coarse pixel in row-major order, with a validity flag (`z ≥` [`MIN_DEPTH`]). Invalid pixels
/// keep their own coordinates `(u, v)` (zero flow). This is what the flow actor revises.
pub fn induced_coords(
    ti: &Se3,
    tj: &Se3,
    disp_i: &[f32],
    k: &Intrinsics,
    h: usize,
    w: usize,
) -> (Vec<[f32; 2]>, Vec<bool>) {
    let g = EdgeGeometry::new(ti, tj);
    let mut coords = Vec::with_capacity(h * w);
    let mut valid = Vec::with_capacity(h * w);
    for y in 0..h {
        for x in 0..w {
            let d = disp_i.get(y * w + x).copied().unwrap_or(0.0) as f64;
            let p = g.transform(k, x as f64, y as f64, d);
            if p[2] >= MIN_DEPTH {
                let uv = project(k, &p);
                coords.push([uv[0] as f32, uv[1] as f32]);
                valid.push(true);
            } else {
                coords.push([x as f32, y as f32]);
                valid.push(false);
            }
        }
    }
    (coords, valid)
}

/// Linearisation of one pixel's reprojection under Sim(3) poses (spec §9.3, PGBA).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim3PixelJacobian {
    /// Projected coordinates in image j (coarse pixels).
    pub uv: [f64; 2],
    /// Depth of the point in camera j.
    pub z: f64,
    /// `∂π/∂ξ_j`, `ξ = (τ, φ, σ)`, left perturbation `Exp(ξ)·S_j` (2×7; the σ column is 0 for a
    /// pinhole, since projection ignores a uniform scaling of the point).
    pub jj: [[f64; 7]; 2],
    /// `∂π/∂ξ_i = −J_j · Ad_Sim3(G_ij)` with the **exact** adjoint (2×7). Its σ column is
    /// `d·Jp·t_ij`, not the zero of the reference kernel (spec §9.3 [BUG?]).
    pub ji: [[f64; 7]; 2],
    /// `∂π/∂d_i(p) = Jp · t_ij`.
    pub jd: [f64; 2],
}

/// Reprojection and Jacobians of coarse pixel `(u, v)` with inverse depth `d` of keyframe i into
/// keyframe j, for world→camera similarities `S_i`, `S_j`: `x' = s_ij R_ij X₀:₃ + d t_ij` with
/// `G_ij = S_j S_i⁻¹`. `None` below [`MIN_DEPTH`].
pub fn sim3_pixel_jacobian(
    si: &hislam_geom::Sim3,
    sj: &hislam_geom::Sim3,
    k: &Intrinsics,
    u: f64,
    v: f64,
    d: f64,
) -> Option<Sim3PixelJacobian> {
    let g = sj.compose(&si.inverse());
    let xh = g.act_h(&hislam_geom::Vec4::new(
        (u - k.cx) / k.fx,
        (v - k.cy) / k.fy,
        1.0,
        d,
    ));
    let (x, y, z) = (xh.x, xh.y, xh.z);
    if z.is_nan() || z < MIN_DEPTH {
        return None;
    }
    let iz = 1.0 / z;
    let (a, c) = (k.fx * iz, -k.fx * x * iz * iz);
    let (b, e) = (k.fy * iz, -k.fy * y * iz * iz);
    let jj = [
        [
            d * a,
            0.0,
            d * c,
            c * y,
            a * z - c * x,
            -a * y,
            a * x + c * z,
        ],
        [
            0.0,
            d * b,
            d * e,
            -b * z + e * y,
            -e * x,
            b * x,
            b * y + e * z,
        ],
    ];
    let ad = g.adjoint();
    let mut ji = [[0.0; 7]; 2];
    for (row, o) in jj.iter().zip(ji.iter_mut()) {
        for (col, oc) in o.iter_mut().enumerate() {
            let mut s = 0.0;
            for (kk, rk) in row.iter().enumerate() {
                s += rk * ad[(kk, col)];
            }
            *oc = -s;
        }
    }
    let jd = [a * g.t.x + c * g.t.z, b * g.t.y + e * g.t.z];
    Some(Sim3PixelJacobian {
        uv: [a * x + k.cx, b * y + k.cy],
        z,
        jj,
        ji,
        jd,
    })
}

/// Keyframe `i`'s inverse depth carried into camera `j` (the initial depth of a new keyframe,
/// predicted at `T_j`, from its predecessor `i`): every coarse pixel of `i` with inverse depth
/// `d > 0` is moved by `G_ij` and lands on the nearest coarse pixel of `j` with inverse depth
/// `d / z'` (`z'` the homogeneous depth `x'_z` of [`EdgeGeometry::transform`], so `1 / depth` in
/// camera j, same world units); where several land on one pixel the nearest point (largest inverse
/// depth) wins. Points behind camera j (`x'_z ≤ 0`) are dropped. Pixels of `j` that receive no
/// point are filled by rounds of the mean of their already-filled 8-neighbours (each round reads
/// the previous round only, so the result does not depend on the scan order); pixels that no round
/// reaches (nothing landed at all) get `fallback`. Returns the fraction of `j`'s pixels that a point
/// landed on.
///
/// Inverse depths are in `1 / world units`; `k` and the grid are the coarse grid's (`h * w` pixels,
/// row-major); `out` has `h * w` values.
pub fn warp_inverse_depth(
    g: &EdgeGeometry,
    k: &Intrinsics,
    h: usize,
    w: usize,
    disp_i: &[f32],
    fallback: f32,
    out: &mut [f32],
) -> f64 {
    let hw = h * w;
    out[..hw].fill(0.0);
    let mut hit = 0usize;
    for y in 0..h {
        for x in 0..w {
            let d = disp_i[y * w + x] as f64;
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let p = g.transform(k, x as f64, y as f64, d);
            if p[2].is_nan() || p[2] <= 1e-9 {
                continue;
            }
            let uv = project(k, &p);
            let (u, v) = (uv[0].round(), uv[1].round());
            if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                continue;
            }
            let q = v as usize * w + u as usize;
            let dj = (d / p[2]) as f32;
            if dj.is_finite() {
                if out[q] == 0.0 {
                    hit += 1;
                }
                out[q] = out[q].max(dj);
            }
        }
    }
    if hit == 0 {
        out[..hw].fill(fallback);
        return 0.0;
    }
    let mut filled: Vec<bool> = out[..hw].iter().map(|&v| v > 0.0).collect();
    let mut left = hw - hit;
    while left > 0 {
        let (prev, prev_filled) = (out[..hw].to_vec(), filled.clone());
        for y in 0..h {
            for x in 0..w {
                let q = y * w + x;
                if prev_filled[q] {
                    continue;
                }
                let (mut s, mut n) = (0.0f64, 0u32);
                for (dx, dy) in [
                    (-1, -1),
                    (0, -1),
                    (1, -1),
                    (-1, 0),
                    (1, 0),
                    (-1, 1),
                    (0, 1),
                    (1, 1),
                ] {
                    let (xx, yy) = (x as isize + dx, y as isize + dy);
                    if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                        continue;
                    }
                    let r = yy as usize * w + xx as usize;
                    if prev_filled[r] {
                        s += prev[r] as f64;
                        n += 1;
                    }
                }
                if n > 0 {
                    out[q] = (s / n as f64) as f32;
                    filled[q] = true;
                    left -= 1;
                }
            }
        }
    }
    hit as f64 / hw as f64
}

#[cfg(test)]
mod warp_tests {
    use super::*;
    use hislam_geom::{Se3, Vec3};
    use nalgebra::UnitQuaternion;

    const K: Intrinsics = Intrinsics {
        fx: 30.0,
        fy: 30.0,
        cx: 19.5,
        cy: 14.5,
    };

    /// A fronto-parallel wall at depth 4 seen from camera i, camera j 1 unit closer: every pixel
    /// of j that sees the wall has inverse depth 1/3, the warp fills the rest from neighbours.
    #[test]
    fn forward_motion_towards_a_wall() {
        let (h, w) = (30, 40);
        let disp = vec![0.25f32; h * w];
        let ti = Se3::identity();
        // T_cw of j: the camera moved +1 along its z axis, so world points are 1 closer.
        let tj = Se3::new(UnitQuaternion::identity(), Vec3::new(0.0, 0.0, -1.0));
        let g = EdgeGeometry::new(&ti, &tj);
        let mut out = vec![0.0; h * w];
        let hit = warp_inverse_depth(&g, &K, h, w, &disp, 9.0, &mut out);
        // Magnification 4/3: the wall points spread over the whole image with gaps between them.
        assert!(hit > 0.4 && hit < 0.8, "hit fraction {hit}");
        for v in &out {
            assert!((v - 1.0 / 3.0).abs() < 1e-5, "{v}");
        }
    }

    /// Identity motion copies, the nearest point wins where two land on one pixel, and a warp
    /// where every point lands behind camera j gives the fallback.
    #[test]
    fn nearest_point_wins_and_fallback() {
        let (h, w) = (30, 40);
        let ti = Se3::identity();
        let g = EdgeGeometry::new(&ti, &ti);
        // Identity motion: the warp is a copy.
        let disp: Vec<f32> = (0..h * w).map(|q| 0.1 + (q % 7) as f32 * 0.05).collect();
        let mut out = vec![0.0; h * w];
        assert_eq!(warp_inverse_depth(&g, &K, h, w, &disp, 9.0, &mut out), 1.0);
        assert_eq!(out, disp);
        // Far behind: every point lands behind camera j.
        let tj = Se3::new(UnitQuaternion::identity(), Vec3::new(0.0, 0.0, -100.0));
        let g = EdgeGeometry::new(&ti, &tj);
        let hit = warp_inverse_depth(&g, &K, h, w, &vec![0.5; h * w], 9.0, &mut out);
        assert_eq!(hit, 0.0);
        assert!(out.iter().all(|&v| v == 9.0));
        // A sideways shift: near points move further and cover far ones.
        // (u' = u + d: a point of inverse depth 1 moves one pixel, one of 0.2 stays.)
        let tj = Se3::new(UnitQuaternion::identity(), Vec3::new(1.0 / 30.0, 0.0, 0.0));
        let g = EdgeGeometry::new(&ti, &tj);
        let mut disp = vec![0.2f32; h * w];
        disp[5 * w + 10] = 1.0; // lands on (11, 5), as does the far point of (11, 5)
        warp_inverse_depth(&g, &K, h, w, &disp, 9.0, &mut out);
        assert_eq!(out[5 * w + 11], 1.0);
    }
}
