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
