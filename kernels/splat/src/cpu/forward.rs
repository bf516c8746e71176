//! Forward pass: projection (EWA), 16x16 tile binning, per-tile depth sort, front-to-back alpha
//! blending of colour, RaDe-GS unbiased depth and alpha; normals from the rendered depth.

use super::math::{
    M3, V3, ceil_f32, cross, dot, floor_f32, mtv, mv, quat_normalize, quat_to_rot, sigmoid,
};
use super::par::{self, Par};
use super::row::{Entry, FwdAcc, Isa, Thresh, fwd_entry};
use crate::error::{Result, SplatError, check_len};
use crate::types::{Gaussians, RenderCamera, RenderOptions, RenderOutput, TILE_SIZE};

/// Tolerance added to the 2D covariance determinant in the opacity factor (reference 1e-6).
pub(crate) const DET_EPS: f32 = 1e-6;

/// Pixels per tile.
pub(crate) const NP: usize = (TILE_SIZE * TILE_SIZE) as usize;

/// Pixels per tile row.
pub(crate) const TS: usize = TILE_SIZE as usize;

/// One Gaussian after projection into a camera (screen space, pixels).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Projected {
    /// Projected mean in pixels, pixel-centre-at-integer convention (see [`RenderCamera`]).
    pub mean2d: [f32; 2],
    /// Inverse of the 2D covariance `(a, b, c)` of `[[a, b], [b, c]]`, in 1/pixel².
    pub conic: [f32; 3],
    /// Effective opacity `sigmoid(logit) * sqrt(det / (det + 1e-6) + 1e-6)`.
    pub opacity: f32,
    /// Colour clamped to `>= 0`.
    pub color: [f32; 3],
    /// Camera-frame z of the mean (sort key), world units.
    pub depth: f32,
    /// Distance from the camera centre to the mean, world units (RaDe-GS `t_c`).
    pub dist: f32,
    /// RaDe-GS ray-plane coefficients: distance along a pixel ray is
    /// `dist + ray_plane · (mean2d - pixel)`, world units per pixel.
    pub ray_plane: [f32; 2],
    /// Screen-space radius in pixels beyond which alpha < `alpha_min` (0 when not rendered).
    pub radius: f32,
    /// Touched tiles: `[x0, y0]` inclusive to `[x1, y1]` exclusive; empty when not rendered.
    pub tile_min: [u32; 2],
    pub tile_max: [u32; 2],
}

impl Projected {
    /// True when the Gaussian touches at least one tile.
    pub fn visible(&self) -> bool {
        self.tile_min[0] < self.tile_max[0] && self.tile_min[1] < self.tile_max[1]
    }
}

/// Everything the backward pass needs from a forward pass.
#[derive(Clone, Debug, Default)]
pub struct ForwardState {
    pub width: u32,
    pub height: u32,
    /// Per Gaussian projection (invisible ones have an empty tile rectangle).
    pub projected: Vec<Projected>,
    /// Gaussian indices, grouped by tile, each group sorted by depth (ties by index).
    pub list: Vec<u32>,
    /// Per tile `[start, end)` into `list`, tiles row-major.
    pub tile_ranges: Vec<[u32; 2]>,
    /// Per pixel transmittance after the last blended Gaussian.
    pub final_t: Vec<f32>,
    /// Per pixel: 1 + position (within its tile's list) of the last blended Gaussian, 0 if none.
    pub n_contrib: Vec<u32>,
    /// Copies of the rendered depth and alpha (needed by the depth normalisation gradient).
    pub depth: Vec<f32>,
    pub alpha: Vec<f32>,
    /// (pixel, Gaussian) pairs evaluated by the forward pass (work counter).
    pub pairs_evaluated: u64,
    /// Per list entry the forward reached: its tile rows' culled pixel spans `[lo, hi)`
    /// (tile-local columns), which the backward pass reuses instead of recomputing them. Empty
    /// (or of another length than `list`): the backward computes them.
    pub spans: Vec<[(u8, u8); 16]>,
}

/// Number of tiles `(x, y)` of an image.
pub fn tile_grid(width: u32, height: u32) -> (u32, u32) {
    (width.div_ceil(TILE_SIZE), height.div_ceil(TILE_SIZE))
}

pub(crate) fn check_inputs(g: &Gaussians, cam: &RenderCamera) -> Result<()> {
    let n = g.means.len();
    check_len("Gaussians.rotations", n, g.rotations.len())?;
    check_len("Gaussians.log_scales", n, g.log_scales.len())?;
    check_len("Gaussians.opacity_logits", n, g.opacity_logits.len())?;
    check_len("Gaussians.colors", n, g.colors.len())?;
    if n > u32::MAX as usize / 2 {
        return Err(SplatError::Invalid(format!("too many Gaussians: {n}")));
    }
    if cam.width == 0 || cam.height == 0 || (cam.width as u64) * (cam.height as u64) > 1 << 28 {
        return Err(SplatError::Camera(format!(
            "image size {}x{} out of range",
            cam.width, cam.height
        )));
    }
    let finite = [cam.fx, cam.fy, cam.cx, cam.cy]
        .iter()
        .chain(cam.rot_cw.iter().flatten())
        .chain(cam.t_cw.iter())
        .all(|v| v.is_finite());
    if !finite || cam.fx <= 0.0 || cam.fy <= 0.0 {
        return Err(SplatError::Camera(format!(
            "intrinsics/pose must be finite with fx, fy > 0 (fx {}, fy {})",
            cam.fx, cam.fy
        )));
    }
    Ok(())
}

/// Clamp limits of `x/z`, `y/z` in the EWA Jacobian: `fov_clamp * tan(fov/2)`.
pub(crate) fn fov_limits(cam: &RenderCamera, opts: &RenderOptions) -> [f32; 2] {
    [
        opts.fov_clamp * cam.width as f32 / (2.0 * cam.fx),
        opts.fov_clamp * cam.height as f32 / (2.0 * cam.fy),
    ]
}

/// The EWA Jacobian `J` (2x3, rows) at camera point `t` with clamped `x/z`, `y/z`.
pub(crate) fn ewa_jacobian(cam: &RenderCamera, lim: [f32; 2], t: V3) -> [[f32; 3]; 2] {
    let iz = 1.0 / t[2];
    let ux = (t[0] * iz).clamp(-lim[0], lim[0]);
    let uy = (t[1] * iz).clamp(-lim[1], lim[1]);
    [
        [cam.fx * iz, 0.0, -cam.fx * ux * iz],
        [0.0, cam.fy * iz, -cam.fy * uy * iz],
    ]
}

/// RaDe-GS ray-plane coefficients (spec 10.5) with the plane normal `m = Σ_c⁻¹ r̂` computed from
/// the scale factorisation `Σ⁻¹ ∝ R diag(s_min² / s²) Rᵀ` (no eigen-solver, no flat-Gaussian
/// threshold: a flat Gaussian's normal is its flat axis by construction). Returns `[0, 0]` (centre
/// distance everywhere) when the plane is degenerate.
pub(crate) fn ray_plane(cam: &RenderCamera, rot: &M3, log_scale: V3, t: V3, dist: f32) -> [f32; 2] {
    let a = t[0] / t[2];
    let b = t[1] / t[2];
    let r = [a, b, 1.0];
    let v = mtv(&cam.rot_cw, r);
    let u = mtv(rot, v);
    let lmin = log_scale[0].min(log_scale[1]).min(log_scale[2]);
    let w = [
        (2.0 * (lmin - log_scale[0])).exp(),
        (2.0 * (lmin - log_scale[1])).exp(),
        (2.0 * (lmin - log_scale[2])).exp(),
    ];
    let ml = [w[0] * u[0], w[1] * u[1], w[2] * u[2]];
    let m = mv(&cam.rot_cw, mv(rot, ml));
    let den = dot(m, r);
    let q = 1.0 + a * a + b * b;
    if !(den > 1e-7 * dot(m, m).sqrt() * q.sqrt()) {
        return [0.0, 0.0];
    }
    let nu = (1.0 + b * b) * m[0] - a * b * m[1] - a * m[2];
    let nv = -a * b * m[0] + (1.0 + a * a) * m[1] - b * m[2];
    let rho = [
        dist * nu / (q * cam.fx * den),
        dist * nv / (q * cam.fy * den),
    ];
    if rho[0].is_finite() && rho[1].is_finite() {
        rho
    } else {
        [0.0, 0.0]
    }
}

/// The 2D (screen) covariance `Σ₂ = T Σ Tᵀ = M Mᵀ` of a Gaussian, with `T = J W` (2x3, px per
/// world unit) and `M = T R S` (2x3, px): column `k` of `M` is `m_k = s_k T r_k`, the screen image
/// of local axis `k`.
///
/// Numerics: `Σ₂` is assembled from the columns of `M` and its determinant by Cauchy-Binet,
/// `det = Σ_k (m_{k+1} × m_{k+2})²` with `m_k × m_l = s_k s_l n · (r_k × r_l)`, `n = T₀ × T₁`
/// (rows of `T` in the local frame). Every term is a square, so the determinant keeps its
/// relative precision however elongated the Gaussian is; the textbook `ac - b²` loses the ratio
/// of the two eigenvalues (about e^12 for a needle with two scales e^-6 of the third) in
/// cancellation. The backward pass ([`super::backward`]) uses the same crosses.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Cov2 {
    /// Columns `m_k` of `M` (px).
    pub m: [[f32; 2]; 3],
    /// `x[k] = m_{k+1} × m_{k+2}` (2D cross product, indices mod 3), px².
    pub x: V3,
    /// `Σ₂ = [[a, b], [b, c]]`, px².
    pub a: f32,
    pub b: f32,
    pub c: f32,
    /// `det Σ₂ = a c - b² = |x|²`, px⁴ (after [`Cov2::dilated`]: of `Σ₂ + d I`).
    pub det: f32,
}

impl Cov2 {
    /// The low-pass filtered covariance `Σ₂ + d I` (`d` = [`RenderOptions::dilation_px2`], px²)
    /// that the conic, the determinant and the radius use: `a, c` grow by `d`, and
    /// `det = |x|² + d (a + c) + d²` (every term `>= 0`, so it keeps the Cauchy-Binet precision;
    /// `d = 0` leaves every value bit-identical). `m` and `x` stay those of `M`: the backward
    /// pass uses `adj(Σ₂ + d I) m_k = adj(Σ₂) m_k + d m_k`. Same expression order in WGSL.
    pub(crate) fn dilated(self, d: f32) -> Cov2 {
        Cov2 {
            a: self.a + d,
            c: self.c + d,
            det: self.det + d * (self.a + self.c) + d * d,
            ..self
        }
    }
}

/// [`Cov2`] of a Gaussian with rotation `rot` (local to world), scales `s` (world units) and
/// `tm` = the two rows of `T = J W` (world frame).
pub(crate) fn cov2(rot: &M3, s: V3, tm: &[V3; 2]) -> Cov2 {
    let tl = [mtv(rot, tm[0]), mtv(rot, tm[1])];
    let m = [
        [s[0] * tl[0][0], s[0] * tl[1][0]],
        [s[1] * tl[0][1], s[1] * tl[1][1]],
        [s[2] * tl[0][2], s[2] * tl[1][2]],
    ];
    let n = cross(tl[0], tl[1]);
    let x = [s[1] * s[2] * n[0], s[2] * s[0] * n[1], s[0] * s[1] * n[2]];
    let a = m[0][0] * m[0][0] + m[1][0] * m[1][0] + m[2][0] * m[2][0];
    let b = m[0][0] * m[0][1] + m[1][0] * m[1][1] + m[2][0] * m[2][1];
    let c = m[0][1] * m[0][1] + m[1][1] * m[1][1] + m[2][1] * m[2][1];
    Cov2 {
        m,
        x,
        a,
        b,
        c,
        det: dot(x, x),
    }
}

/// Projects Gaussian `i`; `None` when it is culled, degenerate, non-finite or off-screen.
pub fn project(
    g: &Gaussians,
    i: usize,
    cam: &RenderCamera,
    opts: &RenderOptions,
) -> Option<Projected> {
    let mu = g.means[i];
    let q = g.rotations[i];
    let ls = g.log_scales[i];
    let logit = g.opacity_logits[i];
    let col = g.colors[i];
    let all_finite = mu
        .iter()
        .chain(q.iter())
        .chain(ls.iter())
        .chain(col.iter())
        .chain(std::iter::once(&logit))
        .all(|v| v.is_finite());
    if !all_finite {
        return None;
    }
    let w = &cam.rot_cw;
    let t0 = mv(w, mu);
    let t = [
        t0[0] + cam.t_cw[0],
        t0[1] + cam.t_cw[1],
        t0[2] + cam.t_cw[2],
    ];
    if !(t[2] > opts.near) {
        return None;
    }
    let (qn, qnorm) = quat_normalize(q);
    if qnorm == 0.0 {
        return None;
    }
    let rot = quat_to_rot(qn);
    let s = [ls[0].exp(), ls[1].exp(), ls[2].exp()];
    let lim = fov_limits(cam, opts);
    let j = ewa_jacobian(cam, lim, t);
    // T = J W (2x3); cov2 = T Σ Tᵀ.
    let tm = [mtv(w, j[0]), mtv(w, j[1])];
    // The reference's cull of degenerate Gaussians (det <= 1e-6 px⁴) on the undilated Σ₂, then
    // the low-pass dilation.
    let raw = cov2(&rot, s, &tm);
    let cv = raw.dilated(opts.dilation_px2);
    let (ca, cb, cc, det) = (cv.a, cv.b, cv.c, cv.det);
    if !(raw.det > DET_EPS) || !(det > DET_EPS) || !det.is_finite() {
        return None;
    }
    let h = (det / (det + DET_EPS) + DET_EPS).sqrt();
    let opacity = sigmoid(logit) * h;
    if !(opacity >= opts.alpha_min) {
        return None;
    }
    let conic = [cc / det, -cb / det, ca / det];
    let mid = 0.5 * (ca + cc);
    let lmax = mid + (mid * mid - det).max(0.1).sqrt();
    let k = (opacity / opts.alpha_min).ln();
    let radius = (2.0 * k * lmax).sqrt().ceil();
    let mean2d = [cam.fx * t[0] / t[2] + cam.cx, cam.fy * t[1] / t[2] + cam.cy];
    if !(radius.is_finite() && mean2d[0].is_finite() && mean2d[1].is_finite()) {
        return None;
    }
    let (tx, ty) = tile_grid(cam.width, cam.height);
    let ts = TILE_SIZE as f32;
    let lo = |v: f32, n: u32| ((v / ts).floor().clamp(0.0, n as f32)) as u32;
    let hi = |v: f32, n: u32| ((v / ts).floor() + 1.0).clamp(0.0, n as f32) as u32;
    let tile_min = [lo(mean2d[0] - radius, tx), lo(mean2d[1] - radius, ty)];
    let tile_max = [hi(mean2d[0] + radius, tx), hi(mean2d[1] + radius, ty)];
    if tile_min[0] >= tile_max[0] || tile_min[1] >= tile_max[1] {
        return None;
    }
    let dist = dot(t, t).sqrt();
    Some(Projected {
        mean2d,
        conic,
        opacity,
        color: [col[0].max(0.0), col[1].max(0.0), col[2].max(0.0)],
        depth: t[2],
        dist,
        ray_plane: ray_plane(cam, &rot, ls, t, dist),
        radius,
        tile_min,
        tile_max,
    })
}

/// Tile binning: per-tile Gaussian lists sorted by depth (ties by index, i.e. a stable sort).
pub fn bin_tiles(projected: &[Projected], tiles_x: u32, tiles_y: u32) -> (Vec<u32>, Vec<[u32; 2]>) {
    bin_tiles_with(projected, tiles_x, tiles_y, Par::SERIAL)
}

/// [`bin_tiles`] with the per-tile sorts spread over `par` (same result for any `par`): a
/// counting sort by tile (Gaussians scattered in index order), then each tile's keys
/// `(depth bits << 32) | index` sorted. Equal to sorting `(tile, depth, index)` globally.
pub fn bin_tiles_with(
    projected: &[Projected],
    tiles_x: u32,
    tiles_y: u32,
    par: Par,
) -> (Vec<u32>, Vec<[u32; 2]>) {
    let n_tiles = (tiles_x * tiles_y) as usize;
    let mut counts = vec![0usize; n_tiles];
    for p in projected.iter().filter(|p| p.visible()) {
        for ty in p.tile_min[1]..p.tile_max[1] {
            let row = (ty * tiles_x) as usize;
            for tx in p.tile_min[0]..p.tile_max[0] {
                counts[row + tx as usize] += 1;
            }
        }
    }
    let mut ranges = vec![[0u32; 2]; n_tiles];
    let mut cursor = vec![0usize; n_tiles];
    let mut start = 0usize;
    for tile in 0..n_tiles {
        cursor[tile] = start;
        ranges[tile] = [start as u32, (start + counts[tile]) as u32];
        start += counts[tile];
    }
    let mut keys = vec![0u64; start];
    for (i, p) in projected.iter().enumerate() {
        if !p.visible() {
            continue;
        }
        // depth > near > 0, so the IEEE bits order like the values.
        let key = ((p.depth.to_bits() as u64) << 32) | i as u64;
        for ty in p.tile_min[1]..p.tile_max[1] {
            let row = (ty * tiles_x) as usize;
            for tx in p.tile_min[0]..p.tile_max[0] {
                let c = &mut cursor[row + tx as usize];
                keys[*c] = key;
                *c += 1;
            }
        }
    }
    // One item per tile row: its tiles' keys are contiguous.
    let mut items = Vec::with_capacity(tiles_y as usize);
    let mut rest = keys.as_mut_slice();
    for ty in 0..tiles_y as usize {
        let r = &ranges[ty * tiles_x as usize..(ty + 1) * tiles_x as usize];
        let len = r.last().map_or(0, |l| l[1]) as usize - r.first().map_or(0, |f| f[0]) as usize;
        let (row, tail) = rest.split_at_mut(len);
        rest = tail;
        items.push((row, r));
    }
    par::map(par, items, |(row, r)| {
        let base = r.first().map_or(0, |f| f[0]) as usize;
        for [s, e] in r {
            row[*s as usize - base..*e as usize - base].sort_unstable();
        }
    });
    (keys.into_iter().map(|k| k as u32).collect(), ranges)
}

/// Per-pixel results of one tile, `TILE_SIZE²` pixels row-major within the tile.
#[derive(Clone, Debug)]
pub struct TileBuf {
    pub color: Vec<[f32; 3]>,
    pub alpha: Vec<f32>,
    pub depth: Vec<f32>,
    pub final_t: Vec<f32>,
    pub n_contrib: Vec<u32>,
    /// Number of (pixel, Gaussian) pairs evaluated (a work counter for benchmarks).
    pub evaluated: u64,
}

impl Default for TileBuf {
    fn default() -> Self {
        let n = (TILE_SIZE * TILE_SIZE) as usize;
        Self {
            color: vec![[0.0; 3]; n],
            alpha: vec![0.0; n],
            depth: vec![0.0; n],
            final_t: vec![1.0; n],
            n_contrib: vec![0; n],
            evaluated: 0,
        }
    }
}

/// `‖((x - cx)/fx, (y - cy)/fy, 1)‖`: ray distance per unit of z at pixel `(x, y)`.
#[inline]
pub(crate) fn ray_length(cam: &RenderCamera, x: f32, y: f32) -> f32 {
    let u = (x - cam.cx) / cam.fx;
    let v = (y - cam.cy) / cam.fy;
    (u * u + v * v + 1.0).sqrt()
}

/// Tile-local pixel rectangle `[x0, x1) x [y0, y1)` covered by a Gaussian's radius, for the tile
/// with origin `(ox, oy)`.
#[inline]
pub(crate) fn pixel_span(g: &Projected, ox: u32, oy: u32) -> (usize, usize, usize, usize) {
    let ts = TILE_SIZE as f32;
    let span = |m: f32, o: u32| {
        let lo = ceil_f32(m - g.radius) - o as f32;
        let hi = floor_f32(m + g.radius) + 1.0 - o as f32;
        (lo.clamp(0.0, ts) as usize, hi.clamp(0.0, ts) as usize)
    };
    let (x0, x1) = span(g.mean2d[0], ox);
    let (y0, y1) = span(g.mean2d[1], oy);
    (x0, x1, y0, y1)
}

/// Per-row pixel culling of one projected Gaussian: the pixels of a row where
/// `opacity e^power >= alpha_min` can pass lie in one interval, the chord of the ellipse
/// `ca dx² + 2 cb dx dy + cc dy² <= 2 ln(opacity / alpha_min)` (f64 from the f32 conic). The
/// interval is widened on every side (0.1 in power, 1 px in y, `1 + |slope|` px in x), far beyond
/// the f32 rounding of the per-pixel `power`, so it only skips pixels the per-pixel test rejects:
/// the images and gradients are those of the full square span, bit for bit (tested against a
/// brute-force renderer).
#[derive(Clone, Copy, Debug)]
pub(crate) struct RowCull {
    ok: bool,
    mx: f64,
    my: f64,
    /// Chord centre `dx = slope dy`.
    slope: f64,
    /// Half-chord² `r - q dy²`.
    q: f64,
    r: f64,
}

impl RowCull {
    /// `enabled = false`: no culling (the square span).
    pub(crate) fn new(g: &Projected, alpha_min: f32, enabled: bool) -> Self {
        let (ca, cb, cc) = (g.conic[0] as f64, g.conic[1] as f64, g.conic[2] as f64);
        let k = (g.opacity as f64 / alpha_min as f64).ln() + 0.1;
        let det = ca * cc - cb * cb;
        let slope = -cb / ca;
        let ok = enabled && ca > 0.0 && det > 0.0 && k > 0.0 && slope.is_finite() && k.is_finite();
        Self {
            ok,
            mx: g.mean2d[0] as f64,
            my: g.mean2d[1] as f64,
            slope,
            q: det / (ca * ca),
            r: 2.0 * k / ca,
        }
    }

    /// Tile-local `[lo, hi)` within `[x0, x1)` of the pixels of image row `py` that may pass,
    /// for the tile with x origin `ox`.
    /// (The reference for [`RowCull::span_fast`], which the tile loops use.)
    #[cfg(test)]
    #[inline]
    pub(crate) fn span(&self, py: u32, ox: u32, x0: usize, x1: usize) -> (usize, usize) {
        if !self.ok {
            return (x0, x1);
        }
        let dy = self.my - py as f64;
        let dye = (dy.abs() - 1.0).max(0.0);
        let h2 = self.r - self.q * dye * dye;
        if !(h2 >= 0.0) {
            return (x0, x0);
        }
        let half = h2.sqrt() + 1.0 + self.slope.abs();
        let c = self.mx - self.slope * dy - ox as f64;
        let lo = ((c - half).ceil().max(x0 as f64) as usize).min(x1);
        let hi = (((c + half).floor() + 1.0).min(x1 as f64).max(0.0) as usize).max(lo);
        (lo, hi)
    }

    /// [`RowCull::span_fast`] for the tile rows `y0..y1` (tile y origin `oy`) into `out[y]`,
    /// two rows per SSE2 instruction on x86_64 (the same f64 operations lane by lane; tested
    /// equal), [`RowCull::span_fast`] row by row elsewhere.
    #[inline]
    pub(crate) fn spans(
        &self,
        (ox, oy): (u32, u32),
        (x0, x1, y0, y1): (usize, usize, usize, usize),
        out: &mut [(u8, u8); 16],
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.ok {
            // SAFETY: SSE2 is part of the x86_64 base ISA.
            unsafe { self.spans_sse2((ox, oy), (x0, x1, y0, y1), out) };
            return;
        }
        self.spans_scalar((ox, oy), (x0, x1, y0, y1), out);
    }

    /// The portable [`RowCull::spans`] (`x1 <= 16`, `y1 <= 16`).
    pub(crate) fn spans_scalar(
        &self,
        (ox, oy): (u32, u32),
        (x0, x1, y0, y1): (usize, usize, usize, usize),
        out: &mut [(u8, u8); 16],
    ) {
        for (y, s) in out.iter_mut().enumerate().take(y1).skip(y0) {
            let (lo, hi) = self.span_fast(oy + y as u32, ox, x0, x1);
            // lo <= hi <= x1 <= 16.
            *s = (lo as u8, hi as u8);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse2")]
    fn spans_sse2(
        &self,
        (ox, oy): (u32, u32),
        (x0, x1, y0, y1): (usize, usize, usize, usize),
        out: &mut [(u8, u8); 16],
    ) {
        use std::arch::x86_64::*;
        let one = _mm_set1_pd(1.0);
        let zero = _mm_setzero_pd();
        let sign = _mm_set1_pd(-0.0);
        let (x0f, x1f) = (_mm_set1_pd(x0 as f64), _mm_set1_pd(x1 as f64));
        let (lo_c, hi_c) = (_mm_set1_pd(-1.0), _mm_set1_pd(17.0));
        let (my, mx, q, r) = (
            _mm_set1_pd(self.my),
            _mm_set1_pd(self.mx),
            _mm_set1_pd(self.q),
            _mm_set1_pd(self.r),
        );
        let slope = _mm_set1_pd(self.slope);
        let aslope = _mm_set1_pd(self.slope.abs());
        let oxf = _mm_set1_pd(ox as f64);
        let mut y = y0;
        while y < y1 {
            let py = _mm_set_pd((oy + y as u32 + 1) as f64, (oy + y as u32) as f64);
            let dy = _mm_sub_pd(my, py);
            let dye = _mm_max_pd(_mm_sub_pd(_mm_andnot_pd(sign, dy), one), zero);
            let h2 = _mm_sub_pd(r, _mm_mul_pd(_mm_mul_pd(q, dye), dye));
            let valid = _mm_cmpge_pd(h2, zero);
            let half = _mm_add_pd(_mm_add_pd(_mm_sqrt_pd(h2), one), aslope);
            let c = _mm_sub_pd(_mm_sub_pd(mx, _mm_mul_pd(slope, dy)), oxf);
            let clamp = |v: __m128d| _mm_min_pd(_mm_max_pd(v, lo_c), hi_c);
            let vl = clamp(_mm_sub_pd(c, half));
            let tl = _mm_cvtepi32_pd(_mm_cvttpd_epi32(vl));
            let ceil = _mm_add_pd(tl, _mm_and_pd(_mm_cmplt_pd(tl, vl), one));
            let lo = _mm_min_pd(_mm_max_pd(ceil, x0f), x1f);
            let vh = clamp(_mm_add_pd(c, half));
            let th = _mm_cvtepi32_pd(_mm_cvttpd_epi32(vh));
            let floor = _mm_sub_pd(th, _mm_and_pd(_mm_cmpgt_pd(th, vh), one));
            let hi = _mm_max_pd(
                _mm_max_pd(_mm_min_pd(_mm_add_pd(floor, one), x1f), zero),
                lo,
            );
            let sel = |a: __m128d| _mm_or_pd(_mm_and_pd(valid, a), _mm_andnot_pd(valid, x0f));
            let lo = _mm_cvttpd_epi32(sel(lo));
            let hi = _mm_cvttpd_epi32(sel(hi));
            let (l0, h0) = (_mm_cvtsi128_si32(lo), _mm_cvtsi128_si32(hi));
            out[y] = (l0 as u8, h0 as u8);
            if y + 1 < y1 {
                let l1 = _mm_cvtsi128_si32(_mm_shuffle_epi32::<1>(lo));
                let h1 = _mm_cvtsi128_si32(_mm_shuffle_epi32::<1>(hi));
                out[y + 1] = (l1 as u8, h1 as u8);
            }
            y += 2;
        }
    }

    /// [`RowCull::span`] with branch-free integer rounding (`x0 <= x1 <= 16`): the chord ends
    /// are clamped to `[-1, 17]` first, which changes no result (beyond the tile both clamp to
    /// the same pixel bound) and keeps the truncation to i32 exact. Equal to `span` (tested).
    #[inline(always)]
    pub(crate) fn span_fast(&self, py: u32, ox: u32, x0: usize, x1: usize) -> (usize, usize) {
        if !self.ok {
            return (x0, x1);
        }
        let dy = self.my - py as f64;
        let dye = (dy.abs() - 1.0).max(0.0);
        let h2 = self.r - self.q * dye * dye;
        if !(h2 >= 0.0) {
            return (x0, x0);
        }
        let half = h2.sqrt() + 1.0 + self.slope.abs();
        let c = self.mx - self.slope * dy - ox as f64;
        let (x0i, x1i) = (x0 as i32, x1 as i32);
        let vl = (c - half).clamp(-1.0, 17.0);
        let tl = vl as i32;
        let ceil = tl + ((tl as f64) < vl) as i32;
        let lo = ceil.max(x0i).min(x1i);
        let vh = (c + half).clamp(-1.0, 17.0);
        let th = vh as i32;
        let floor = th - ((th as f64) > vh) as i32;
        let hi = (floor + 1).min(x1i).max(0).max(lo);
        (lo as usize, hi as usize)
    }
}

/// Rasterizes one tile (front-to-back over its depth-sorted list) into `buf`. Tiles are
/// independent: a caller may render disjoint tile sets on different workers.
pub fn rasterize_tile(
    state: &ForwardState,
    cam: &RenderCamera,
    opts: &RenderOptions,
    tile: u32,
    buf: &mut TileBuf,
) {
    rasterize_tile_impl(state, cam, opts, tile, buf, true, Isa::best(), None);
}

/// Tile-local pixel x coordinates `(ox + x) as f32` of a tile row.
#[inline]
pub(crate) fn row_px(ox: u32) -> [f32; TS] {
    std::array::from_fn(|x| (ox + x as u32) as f32)
}

/// Requests the cache lines of `p` (a hint; no effect on results).
#[inline(always)]
pub(crate) fn prefetch(p: &Projected) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        let a = (p as *const Projected).cast::<i8>();
        // SAFETY: prefetching is a hint and never faults; both addresses lie inside `*p`
        // (72 bytes).
        unsafe {
            _mm_prefetch::<_MM_HINT_T0>(a);
            _mm_prefetch::<_MM_HINT_T0>(a.add(std::mem::size_of::<Projected>() - 1));
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Entries ahead whose projection [`prefetch`] requests.
pub(crate) const PREFETCH_AHEAD: usize = 8;

/// [`rasterize_tile`] with the per-row culling ([`RowCull`]) on or off (`cull`; off: every
/// pixel of the square span is evaluated) and with the row kernels of `isa` (portable, SSE2 or
/// AVX2): the outputs are the same, only the work differs (see [`super::row`]). `spans_out`
/// (the tile's slice of [`ForwardState::spans`]) receives the spans of every entry reached.
#[allow(clippy::too_many_arguments)]
pub(crate) fn rasterize_tile_impl(
    state: &ForwardState,
    cam: &RenderCamera,
    opts: &RenderOptions,
    tile: u32,
    buf: &mut TileBuf,
    cull: bool,
    isa: Isa,
    mut spans_out: Option<&mut [[(u8, u8); 16]]>,
) {
    let (tiles_x, _) = tile_grid(cam.width, cam.height);
    let ox = (tile % tiles_x) * TILE_SIZE;
    let oy = (tile / tiles_x) * TILE_SIZE;
    let np = NP;
    let mut s = FwdAcc::default();
    let mut n_done = 0usize;
    let mut evaluated = 0u64;
    for p in 0..np {
        let px = ox + (p as u32 % TILE_SIZE);
        let py = oy + (p as u32 / TILE_SIZE);
        if px >= cam.width || py >= cam.height {
            s.done[p / 4][p % 4] = u32::MAX;
            n_done += 1;
        }
    }
    let th = Thresh {
        alpha_min: opts.alpha_min,
        alpha_max: opts.alpha_max,
        transmittance_min: opts.transmittance_min,
    };
    let pxs = row_px(ox);
    let [start, end] = state.tile_ranges[tile as usize];
    let list = &state.list[start as usize..end as usize];
    for (j, &gi) in list.iter().enumerate() {
        if n_done == np {
            break;
        }
        if let Some(&ga) = list.get(j + PREFETCH_AHEAD) {
            prefetch(&state.projected[ga as usize]);
        }
        let g = &state.projected[gi as usize];
        let e = Entry::new(g, ox, oy, opts.alpha_min, cull);
        if let Some(out) = spans_out.as_deref_mut() {
            out[j] = e.spans;
        }
        let (ev, fin) = fwd_entry(&mut s, &e, &pxs, j as u32 + 1, &th, isa);
        evaluated += ev;
        n_done += fin;
    }
    for p in 0..np {
        let (q, l) = (p / 4, p % 4);
        let px = (ox + (p as u32 % TILE_SIZE)) as f32;
        let py = (oy + (p as u32 / TILE_SIZE)) as f32;
        let tr = s.tr[q][l];
        for ch in 0..3 {
            buf.color[p][ch] = s.c[ch][q][l] + tr * opts.background[ch];
        }
        let a = s.a[q][l];
        buf.alpha[p] = a;
        buf.depth[p] = if a > 0.0 {
            s.d[q][l] / (ray_length(cam, px, py) * a)
        } else {
            0.0
        };
        buf.final_t[p] = tr;
        buf.n_contrib[p] = s.last[q][l];
    }
    buf.evaluated = evaluated;
}

/// Renders colour, unbiased depth, alpha and depth normals; returns the state for
/// [`super::backward`]. Deterministic; runs on the calling thread ([`forward_with`] splits the
/// work; the result does not depend on the split).
pub fn forward(
    g: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
) -> Result<(RenderOutput, ForwardState)> {
    forward_with(g, cam, opts, Par::default())
}

/// Gaussians per work item of the per-Gaussian stages.
pub(crate) const CHUNK: usize = 4096;

/// Projects every Gaussian (invisible ones get `Projected::default()`), chunks spread over `par`.
pub fn project_all(
    g: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
    par: Par,
) -> Vec<Projected> {
    let mut projected = vec![Projected::default(); g.len()];
    let items: Vec<_> = projected.chunks_mut(CHUNK).enumerate().collect();
    par::map(par, items, |(c, out)| {
        for (k, p) in out.iter_mut().enumerate() {
            *p = project(g, c * CHUNK + k, cam, opts).unwrap_or_default();
        }
    });
    projected
}

/// Rasterizes every tile of `state` (projected Gaussians and tile lists set) into `out` and the
/// per-pixel state, one tile row per work item. Returns the evaluated-pair count.
pub fn rasterize_all(
    state: &mut ForwardState,
    out: &mut RenderOutput,
    cam: &RenderCamera,
    opts: &RenderOptions,
    par: Par,
) -> u64 {
    let (tiles_x, tiles_y) = tile_grid(cam.width, cam.height);
    let w = cam.width as usize;
    let ts = TILE_SIZE as usize;
    let mut final_t = std::mem::take(&mut state.final_t);
    let mut n_contrib = std::mem::take(&mut state.n_contrib);
    let mut spans = vec![[(0u8, 0u8); 16]; state.list.len()];
    let span_rows = split_tile_rows(&mut spans, &state.tile_ranges, tiles_x, tiles_y);
    let items: Vec<_> = out
        .color
        .chunks_mut(3 * ts * w)
        .zip(out.alpha.chunks_mut(ts * w))
        .zip(out.depth.chunks_mut(ts * w))
        .zip(final_t.chunks_mut(ts * w))
        .zip(n_contrib.chunks_mut(ts * w))
        .zip(span_rows)
        .enumerate()
        .take(tiles_y as usize)
        .collect();
    let st: &ForwardState = state;
    let isa = Isa::best();
    let counts = par::map(
        par,
        items,
        |(ty, (((((color, alpha), depth), ft), nc), (base, sp)))| {
            let mut buf = TileBuf::default();
            let mut evaluated = 0u64;
            let rows = alpha.len() / w;
            for tx in 0..tiles_x {
                let tile = ty as u32 * tiles_x + tx;
                let [s, e] = st.tile_ranges[tile as usize];
                let tile_spans = &mut sp[s as usize - base..e as usize - base];
                rasterize_tile_impl(st, cam, opts, tile, &mut buf, true, isa, Some(tile_spans));
                evaluated += buf.evaluated;
                let ox = (tx * TILE_SIZE) as usize;
                for p in 0..ts * ts {
                    let (x, y) = (ox + p % ts, p / ts);
                    if x >= w || y >= rows {
                        continue;
                    }
                    let k = y * w + x;
                    color[3 * k..3 * k + 3].copy_from_slice(&buf.color[p]);
                    alpha[k] = buf.alpha[p];
                    depth[k] = buf.depth[p];
                    ft[k] = buf.final_t[p];
                    nc[k] = buf.n_contrib[p];
                }
            }
            evaluated
        },
    );
    state.final_t = final_t;
    state.n_contrib = n_contrib;
    state.spans = spans;
    counts.iter().sum()
}

/// Splits a per-list-entry array into one slice per tile row (a row's entries are contiguous in
/// the tile-major list), each with the list position of its first entry.
pub(crate) fn split_tile_rows<'a, T>(
    v: &'a mut [T],
    tile_ranges: &[[u32; 2]],
    tiles_x: u32,
    tiles_y: u32,
) -> Vec<(usize, &'a mut [T])> {
    let mut rows = Vec::with_capacity(tiles_y as usize);
    let mut rest = v;
    for ty in 0..tiles_y {
        let r = &tile_ranges[(ty * tiles_x) as usize..((ty + 1) * tiles_x) as usize];
        let base = r.first().map_or(0, |f| f[0]) as usize;
        let len = r.last().map_or(0, |l| l[1]) as usize - base;
        let (row, tail) = rest.split_at_mut(len);
        rest = tail;
        rows.push((base, row));
    }
    rows
}

/// [`forward`] on `par` threads. Tiles, tile rows and Gaussian chunks are independent work
/// items that write disjoint outputs, so the result is bit-identical for every `par`.
pub fn forward_with(
    g: &Gaussians,
    cam: &RenderCamera,
    opts: &RenderOptions,
    par: Par,
) -> Result<(RenderOutput, ForwardState)> {
    check_inputs(g, cam)?;
    if !(opts.dilation_px2 >= 0.0 && opts.dilation_px2.is_finite()) {
        return Err(SplatError::Invalid(format!(
            "RenderOptions.dilation_px2 must be finite and >= 0 (got {})",
            opts.dilation_px2
        )));
    }
    let (tiles_x, tiles_y) = tile_grid(cam.width, cam.height);
    let projected = project_all(g, cam, opts, par);
    let (list, tile_ranges) = bin_tiles_with(&projected, tiles_x, tiles_y, par);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut state = ForwardState {
        width: cam.width,
        height: cam.height,
        projected,
        list,
        tile_ranges,
        final_t: vec![1.0; w * h],
        n_contrib: vec![0; w * h],
        depth: Vec::new(),
        alpha: Vec::new(),
        pairs_evaluated: 0,
        spans: Vec::new(),
    };
    let mut out = RenderOutput {
        width: cam.width,
        height: cam.height,
        color: vec![0.0; 3 * w * h],
        depth: vec![0.0; w * h],
        alpha: vec![0.0; w * h],
        normal: Vec::new(),
    };
    state.pairs_evaluated = rasterize_all(&mut state, &mut out, cam, opts, par);
    out.normal = super::normals::normals_from_depth_with(&out.depth, cam, par);
    state.depth.clone_from(&out.depth);
    state.alpha.clone_from(&out.alpha);
    Ok((out, state))
}
