//! Initialisation of Gaussians from a posed RGB-D keyframe (spec 10.2).

use rand::Rng;

use crate::error::{Result, SplatError, check_len};
use crate::types::{Gaussians, RenderCamera};

/// Options of [`init_from_rgbd`]. `Default` is the reference for keyframes after the first.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitOptions {
    /// Keep a random `1/downsample` of the valid pixels (reference 32 for the first keyframe,
    /// 64 for the others). 1 keeps every pixel.
    pub downsample: u32,
    /// Valid depths are `0 < z < max_depth` (reference 100).
    pub max_depth: f32,
    /// Reference scale rule `sqrt(point_size * knn_d²)` with
    /// `point_size = min(0.05, 0.05 * median(z))` when true; the paper's rule (mean distance of
    /// the 3 nearest neighbours, `sqrt(knn_d²)`) when false.
    pub adaptive_point_size: bool,
    /// Initial opacity logit (reference 0, i.e. opacity 0.5).
    pub opacity_logit: f32,
}

impl Default for InitOptions {
    fn default() -> Self {
        Self {
            downsample: 64,
            max_depth: 100.0,
            adaptive_point_size: true,
            opacity_logit: 0.0,
        }
    }
}

/// Back-projects a random subset of the valid pixels of an RGB-D image into world-frame
/// Gaussians (identity rotation, isotropic scale from 3-nearest-neighbour distances, colour from
/// the pixel). `rgb` is interleaved linear RGB in [0, 1] (`3 * w * h`), `depth` the z-depth in
/// world units (`w * h`, 0 = invalid), pixels follow the [`RenderCamera`] convention. The random
/// subset comes only from `rng`; output order is pixel order.
pub fn init_from_rgbd<R: Rng + ?Sized>(
    rgb: &[f32],
    depth: &[f32],
    cam: &RenderCamera,
    opts: &InitOptions,
    anchor: u32,
    rng: &mut R,
) -> Result<Gaussians> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    check_len("init rgb", 3 * w * h, rgb.len())?;
    check_len("init depth", w * h, depth.len())?;
    if opts.downsample == 0 {
        return Err(SplatError::Invalid("init downsample must be >= 1".into()));
    }
    let valid: Vec<usize> = (0..w * h)
        .filter(|&k| depth[k] > 0.0 && depth[k] < opts.max_depth && depth[k].is_finite())
        .collect();
    let keep = valid.len() / opts.downsample as usize;
    let mut picked: Vec<usize> = rand::seq::index::sample(rng, valid.len(), keep)
        .into_iter()
        .map(|i| valid[i])
        .collect();
    picked.sort_unstable();
    let r = cam.rot_cw;
    let pts: Vec<[f32; 3]> = picked
        .iter()
        .map(|&k| {
            let z = depth[k];
            let pc = [
                z * ((k % w) as f32 - cam.cx) / cam.fx - cam.t_cw[0],
                z * ((k / w) as f32 - cam.cy) / cam.fy - cam.t_cw[1],
                z - cam.t_cw[2],
            ];
            [
                r[0][0] * pc[0] + r[1][0] * pc[1] + r[2][0] * pc[2],
                r[0][1] * pc[0] + r[1][1] * pc[1] + r[2][1] * pc[2],
                r[0][2] * pc[0] + r[1][2] * pc[1] + r[2][2] * pc[2],
            ]
        })
        .collect();
    let mut zs: Vec<f32> = picked.iter().map(|&k| depth[k]).collect();
    zs.sort_unstable_by(f32::total_cmp);
    let median = zs.get(zs.len() / 2).copied().unwrap_or(1.0);
    let spacing = median * (opts.downsample as f32).sqrt() / cam.fx.min(cam.fy);
    let d2 = knn3_mean_sq(&pts, 2.0 * spacing.max(1e-6));
    let point_size = (0.05f32).min(0.05 * median);
    let mut g = Gaussians::default();
    for (i, &k) in picked.iter().enumerate() {
        let d2 = d2[i].max(1e-7);
        let s = if opts.adaptive_point_size {
            (point_size * d2).sqrt()
        } else {
            d2.sqrt()
        };
        g.means.push(pts[i]);
        g.rotations.push([1.0, 0.0, 0.0, 0.0]);
        g.log_scales.push([s.ln(); 3]);
        g.opacity_logits.push(opts.opacity_logit);
        g.colors.push([rgb[3 * k], rgb[3 * k + 1], rgb[3 * k + 2]]);
        g.anchors.push(anchor);
    }
    Ok(g)
}

/// Ring limit of [`knn3_mean_sq`].
pub const MAX_RING: i32 = 3;

/// Mean squared distance to the 3 nearest other points, per point, on a uniform grid of cell size
/// `cell`: rings of cells are searched outwards until the 3rd distance is certain, at most
/// `MAX_RING` rings (beyond that, the mean over the neighbours found, or 0 if none: the caller
/// clamps). Exact for points whose 3 neighbours lie within `MAX_RING * cell`.
pub fn knn3_mean_sq(pts: &[[f32; 3]], cell: f32) -> Vec<f32> {
    let key = |p: &[f32; 3]| -> [i32; 3] { p.map(|v| (v / cell).floor().clamp(-1e9, 1e9) as i32) };
    let mut cells: Vec<([i32; 3], u32)> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| (key(p), i as u32))
        .collect();
    cells.sort_unstable();
    let lookup = |c: [i32; 3]| -> &[([i32; 3], u32)] {
        let lo = cells.partition_point(|e| e.0 < c);
        let hi = cells.partition_point(|e| e.0 <= c);
        &cells[lo..hi]
    };
    let mut out = vec![0.0; pts.len()];
    for (i, p) in pts.iter().enumerate() {
        let c = key(p);
        let mut best = [f32::INFINITY; 3];
        for ring in 0..=MAX_RING {
            for dz in -ring..=ring {
                for dy in -ring..=ring {
                    for dx in -ring..=ring {
                        if dx.abs().max(dy.abs()).max(dz.abs()) != ring {
                            continue;
                        }
                        for &(_, j) in lookup([c[0] + dx, c[1] + dy, c[2] + dz]) {
                            if j as usize == i {
                                continue;
                            }
                            let q = pts[j as usize];
                            let d = (p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2);
                            if d < best[2] {
                                best[2] = d;
                                best.sort_unstable_by(f32::total_cmp);
                            }
                        }
                    }
                }
            }
            // Points outside the searched cube are at least `ring * cell` away.
            let reach = ring as f32 * cell;
            if best[2] <= reach * reach {
                break;
            }
        }
        let found: Vec<f32> = best.iter().copied().filter(|d| d.is_finite()).collect();
        out[i] = if found.is_empty() {
            0.0
        } else {
            found.iter().sum::<f32>() / found.len() as f32
        };
    }
    out
}
