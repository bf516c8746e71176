//! Normals from a rendered depth map (spec 10.6) and their gradient.

use super::math::{V3, cross, dot};
use super::par::{self, Par};
use crate::types::RenderCamera;

#[inline]
fn ray(cam: &RenderCamera, x: usize, y: usize) -> V3 {
    [
        (x as f32 - cam.cx) / cam.fx,
        (y as f32 - cam.cy) / cam.fy,
        1.0,
    ]
}

#[inline]
fn point(depth: &[f32], cam: &RenderCamera, x: usize, y: usize) -> Option<V3> {
    let z = depth[y * cam.width as usize + x];
    if z > 0.0 && z.is_finite() {
        let r = ray(cam, x, y);
        Some([z * r[0], z * r[1], z * r[2]])
    } else {
        None
    }
}

/// `(U, V, U × V)` at an interior pixel, `U = P[y+1,x] - P[y-1,x]`, `V = P[y,x+1] - P[y,x-1]`,
/// or `None` if a neighbour has no depth or the cross product vanishes.
fn raw(depth: &[f32], cam: &RenderCamera, x: usize, y: usize) -> Option<(V3, V3, V3, f32)> {
    let pd = point(depth, cam, x, y + 1)?;
    let pu = point(depth, cam, x, y - 1)?;
    let pr = point(depth, cam, x + 1, y)?;
    let pl = point(depth, cam, x - 1, y)?;
    let u = [pd[0] - pu[0], pd[1] - pu[1], pd[2] - pu[2]];
    let v = [pr[0] - pl[0], pr[1] - pl[1], pr[2] - pl[2]];
    let n = cross(u, v);
    let len = dot(n, n).sqrt();
    if len > 1e-20 && len.is_finite() {
        Some((u, v, n, len))
    } else {
        None
    }
}

/// Camera-frame unit normals from a z-depth map (`width * height`, world units), xyz interleaved:
/// `normalize((P[y+1,x] - P[y-1,x]) × (P[y,x+1] - P[y,x-1]))` with `P = z · K⁻¹ (x, y, 1)`. Points
/// towards the camera (`(0, 0, -1)` for a fronto-parallel plane). Zero on the border and where a
/// neighbour has no depth.
pub fn normals_from_depth(depth: &[f32], cam: &RenderCamera) -> Vec<f32> {
    normals_from_depth_with(depth, cam, Par::SERIAL)
}

/// Image rows per work item of [`normals_from_depth_with`].
const ROWS: usize = 16;

/// [`normals_from_depth`] with blocks of rows spread over `par` (every pixel is computed on its
/// own, so the result does not depend on `par`).
pub fn normals_from_depth_with(depth: &[f32], cam: &RenderCamera, par: Par) -> Vec<f32> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = vec![0.0; 3 * w * h];
    if depth.len() != w * h || w == 0 {
        return out;
    }
    let items: Vec<_> = out.chunks_mut(3 * w * ROWS).enumerate().collect();
    par::map(par, items, |(b, rows)| {
        for (r, row) in rows.chunks_mut(3 * w).enumerate() {
            let y = b * ROWS + r;
            if y == 0 || y + 1 >= h {
                continue;
            }
            for x in 1..w.saturating_sub(1) {
                if let Some((_, _, n, len)) = raw(depth, cam, x, y) {
                    let k = 3 * x;
                    row[k] = n[0] / len;
                    row[k + 1] = n[1] / len;
                    row[k + 2] = n[2] / len;
                }
            }
        }
    });
    out
}

/// Adds the gradient of the normals w.r.t. the depth to `d_depth`, given `d_normal` (xyz
/// interleaved). Pixels with zero normal have no gradient.
pub fn normals_from_depth_backward(
    depth: &[f32],
    cam: &RenderCamera,
    d_normal: &[f32],
    d_depth: &mut [f32],
) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    if depth.len() != w * h || d_normal.len() != 3 * w * h || d_depth.len() != w * h {
        return;
    }
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let k = y * w + x;
            let g = [d_normal[3 * k], d_normal[3 * k + 1], d_normal[3 * k + 2]];
            if g == [0.0; 3] {
                continue;
            }
            let Some((u, v, n, len)) = raw(depth, cam, x, y) else {
                continue;
            };
            let nh = [n[0] / len, n[1] / len, n[2] / len];
            let gd = dot(nh, g);
            let gn = [
                (g[0] - nh[0] * gd) / len,
                (g[1] - nh[1] * gd) / len,
                (g[2] - nh[2] * gd) / len,
            ];
            let du = cross(v, gn);
            let dv = cross(gn, u);
            let mut add = |xx: usize, yy: usize, d: V3, sign: f32| {
                d_depth[yy * w + xx] += sign * dot(d, ray(cam, xx, yy));
            };
            add(x, y + 1, du, 1.0);
            add(x, y - 1, du, -1.0);
            add(x + 1, y, dv, 1.0);
            add(x - 1, y, dv, -1.0);
        }
    }
}
