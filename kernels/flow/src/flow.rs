//! The flow operator: per-edge update (`flow_update`, spec §5.5/§5.6), dense flow for the motion
//! filter (`flow_between`, spec §3.2) and the per-source depth damping (`eta_from_weights`).

use crate::FlowError;
use crate::image::{PYRAMID_LEVELS, Pyramid};
use crate::lk::{MAX_R, Template, search};

/// Tunable parameters of the matcher. Distances are in pixels of the level named, intensities on
/// the `[0, 1]` scale.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowParams {
    /// Pyramid level of the integer ZNCC search (3 = 1/8 resolution = the coarse grid itself).
    pub search_level: usize,
    /// Search radius in pixels of `search_level` (0 disables the search).
    pub search_radius: i32,
    /// Patch radius of the search template (side `2r+1`).
    pub search_patch_radius: usize,
    /// The search moves the estimate only if its best ZNCC beats the prediction's by this margin.
    pub search_margin: f32,
    /// Radius of the second, wider search tried when the first match has a level-0 ZNCC below
    /// `retry_below` (no retry if not larger than `search_radius`).
    pub retry_radius: i32,
    /// See `retry_radius`.
    pub retry_below: f32,
    /// Coarsest level refined by Lucas-Kanade (the refinement runs from here down to level 0).
    pub lk_top_level: usize,
    /// LK patch radius per level (index = level).
    pub patch_radius: [usize; PYRAMID_LEVELS],
    /// LK Gauss-Newton iterations per level (index = level).
    pub lk_iters: [usize; PYRAMID_LEVELS],
    /// LK stops once a step is below this many pixels (of the level).
    pub lk_eps: f32,
    /// Largest correction `|target - coords1|` per call, coarse px (spec §5.6 step 4: 4). Use
    /// `f32::INFINITY` for the motion filter.
    pub max_delta: f32,
    /// `s_corr = clip((zncc - zncc_lo) / zncc_span, 0, 1)`.
    pub zncc_lo: f32,
    /// See `zncc_lo`.
    pub zncc_span: f32,
    /// Forward-backward tolerance: `s_fb = exp(-e_fb^2 / (2 sigma^2))`, `e_fb` in full-res px.
    pub fb_sigma: f32,
    /// LK iterations of the backward check at level 0 (0 disables it: `s_fb = 1`).
    pub fb_iters: usize,
    /// Texture saturation: `s_tex,c = min(1, mean(g_c^2) / tex_tau)` with `g_c` the level-0
    /// gradient along axis `c` in intensity per full-res px, over the level-0 source patch.
    pub tex_tau: f32,
    /// Targets closer than this (full-res px) to the image border get weight 0.
    pub border: f32,
}

impl Default for FlowParams {
    fn default() -> Self {
        Self {
            search_level: 3,
            search_radius: 2,
            search_patch_radius: 2,
            search_margin: 0.05,
            retry_radius: 0,
            retry_below: 0.7,
            lk_top_level: 2,
            patch_radius: [4, 3, 3, 2],
            lk_iters: [3, 3, 4, 4],
            lk_eps: 0.02,
            max_delta: 4.0,
            zncc_lo: 0.5,
            zncc_span: 0.4,
            fb_sigma: 1.0,
            fb_iters: 2,
            tex_tau: 2.5e-4,
            border: 0.0,
        }
    }
}

impl FlowParams {
    /// Parameters of the motion filter's dense flow: no clamp on the correction, and a wider
    /// second search (radius 5 at 1/8 resolution) for pixels whose first match is poor, since the
    /// start is only the identity plus a global shift.
    pub fn motion_filter() -> Self {
        Self {
            max_delta: f32::INFINITY,
            retry_radius: 5,
            ..Self::default()
        }
    }

    /// Cheaper parameters for repeated calls on an edge whose prediction is already within about
    /// half a coarse pixel (after the first call and a BA step): no search, LK on levels 1 and 0
    /// only, one backward iteration.
    pub fn refine() -> Self {
        Self {
            search_radius: 0,
            lk_top_level: 1,
            lk_iters: [2, 2, 0, 0],
            fb_iters: 1,
            ..Self::default()
        }
    }

    fn validate(&self) -> Result<(), FlowError> {
        let bad = |m: &str| Err(FlowError::Params(m.to_string()));
        if self.search_level >= PYRAMID_LEVELS || self.lk_top_level >= PYRAMID_LEVELS {
            return bad("search_level and lk_top_level must be < 4");
        }
        if self.search_patch_radius > MAX_R
            || self.patch_radius.iter().any(|&r| r > MAX_R || r == 0)
        {
            return bad("patch radii must be in 1..=4");
        }
        let max_s = crate::lk::MAX_SEARCH as i32;
        if !(0..=max_s).contains(&self.search_radius) || !(0..=max_s).contains(&self.retry_radius) {
            return bad("search_radius and retry_radius must be in 0..=8");
        }
        if !(self.zncc_span > 0.0 && self.fb_sigma > 0.0 && self.tex_tau > 0.0) {
            return bad("zncc_span, fb_sigma and tex_tau must be > 0");
        }
        if self.max_delta.is_nan() || self.max_delta <= 0.0 || self.zncc_lo.is_nan() {
            return bad("max_delta must be > 0 and zncc_lo finite");
        }
        Ok(())
    }
}

/// Output of [`flow_update`]: per coarse pixel of the source, row-major `h x w`.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowResult {
    /// Revised target `p̌ = coords1 + Δ` in destination coarse px (`x`, `y`); always finite.
    pub target: Vec<[f32; 2]>,
    /// Confidence per coordinate (`x`, `y`) in `[0, 1]`; 0 = ignore.
    pub weight: Vec<[f32; 2]>,
}

/// Coarse grid `(h, w) = (H / 8, W / 8)` (integer division) of a pyramid.
pub fn coarse_size(p: &Pyramid) -> (usize, usize) {
    (p.height() / 8, p.width() / 8)
}

/// The identity grid `coords0`: coarse pixel `(u, v)` at `[u, v]`, row-major `h x w`.
pub fn identity_coords(h: usize, w: usize) -> Vec<[f32; 2]> {
    (0..h * w)
        .map(|k| [(k % w) as f32, (k / w) as f32])
        .collect()
}

/// One call of the classical flow operator for an edge `src -> dst` (spec §5.5).
///
/// `coords1[k]` is the current reprojection (destination coarse px) of source coarse pixel
/// `k = v * w + u`. For each pixel, the source patch around full-res `(8u, 8v)` is searched and
/// refined in `dst` starting from `8 * coords1[k]`; the result is clamped to
/// `|target - coords1| <= params.max_delta`. Non-finite `coords1` entries give `target = (u, v)`
/// with weight 0. Targets outside the destination image (minus `params.border`) get weight 0. The
/// caller applies the depth test of §5.6 step 5 (`Z_j < 0.25` -> weight 0), which needs geometry.
pub fn flow_update(
    src: &Pyramid,
    dst: &Pyramid,
    coords1: &[[f32; 2]],
    params: &FlowParams,
) -> Result<FlowResult, FlowError> {
    flow_update_strided(src, dst, coords1, params, 1)
}

/// [`flow_update`] on the coarse pixels with `u % stride == stride / 2` and
/// `v % stride == stride / 2` only; the others keep `target = coords1` (or `(u, v)` if not finite)
/// with weight 0.
fn flow_update_strided(
    src: &Pyramid,
    dst: &Pyramid,
    coords1: &[[f32; 2]],
    params: &FlowParams,
    stride: usize,
) -> Result<FlowResult, FlowError> {
    params.validate()?;
    let stride = stride.max(1);
    if src.width() != dst.width() || src.height() != dst.height() {
        return Err(FlowError::SizeMismatch(
            src.width(),
            src.height(),
            dst.width(),
            dst.height(),
        ));
    }
    let (h, w) = coarse_size(src);
    if coords1.len() != h * w {
        return Err(FlowError::GridLength {
            what: "coords1",
            got: coords1.len(),
            need: h * w,
            w,
            h,
        });
    }
    let mut target = Vec::with_capacity(h * w);
    let mut weight = Vec::with_capacity(h * w);
    let mut scratch = Scratch {
        search: Template::empty(1),
        level: Template::empty(1),
        back: Template::empty(1),
    };
    for (k, c1) in coords1.iter().enumerate() {
        let (u, v) = (k % w, k / w);
        let (t, wt) = if u % stride == stride / 2 && v % stride == stride / 2 {
            track_pixel(src, dst, u, v, *c1, params, &mut scratch)
        } else if c1[0].is_finite() && c1[1].is_finite() {
            (*c1, [0.0, 0.0])
        } else {
            ([u as f32, v as f32], [0.0, 0.0])
        };
        target.push(t);
        weight.push(wt);
    }
    Ok(FlowResult { target, weight })
}

/// Template buffers reused across pixels.
struct Scratch {
    search: Template,
    level: Template,
    back: Template,
}

/// Tracks one source coarse pixel; returns `(target, weight)` in coarse px.
fn track_pixel(
    src: &Pyramid,
    dst: &Pyramid,
    u: usize,
    v: usize,
    c1: [f32; 2],
    p: &FlowParams,
    sc: &mut Scratch,
) -> ([f32; 2], [f32; 2]) {
    let own = [u as f32, v as f32];
    if !(c1[0].is_finite() && c1[1].is_finite()) {
        return (own, [0.0, 0.0]);
    }
    let (fu, fv) = (8 * u, 8 * v);
    // Current estimate in full-res px. A prediction far outside the image cannot be matched.
    let (wf, hf) = (dst.width() as f32, dst.height() as f32);
    let (mut qx, mut qy) = (8.0 * c1[0], 8.0 * c1[1]);
    if qx < -wf || qx > 2.0 * wf || qy < -hf || qy > 2.0 * hf {
        return (c1, [0.0, 0.0]);
    }
    (qx, qy) = match_from(src, dst, fu, fv, qx, qy, p.search_radius, p, sc);
    if p.retry_radius > p.search_radius {
        // A poor match gets a second, wider search from the same prediction; keep the better one.
        let z1 = sc.level.zncc(&dst.levels[0].img, qx, qy);
        if z1 < p.retry_below {
            let (q0x, q0y) = (8.0 * c1[0], 8.0 * c1[1]);
            let (rx, ry) = match_from(src, dst, fu, fv, q0x, q0y, p.retry_radius, p, sc);
            if sc.level.zncc(&dst.levels[0].img, rx, ry) > z1 {
                (qx, qy) = (rx, ry);
            }
        }
    }
    let tpl0 = &sc.level;
    // Clamp the correction.
    let mut t = [qx / 8.0, qy / 8.0];
    let (dx, dy) = (t[0] - c1[0], t[1] - c1[1]);
    let dn = (dx * dx + dy * dy).sqrt();
    if !dn.is_finite() {
        return (c1, [0.0, 0.0]);
    }
    if dn > p.max_delta {
        t = [c1[0] + dx * p.max_delta / dn, c1[1] + dy * p.max_delta / dn];
        qx = 8.0 * t[0];
        qy = 8.0 * t[1];
    }
    // Coarse pixels on the first row/column sit on the image edge: half of their level-0 patch is
    // border-replicated, which biases LK towards zero motion. They get weight 0.
    if u == 0 || v == 0 {
        return (t, [0.0, 0.0]);
    }
    let inside =
        qx >= p.border && qy >= p.border && qx <= wf - 1.0 - p.border && qy <= hf - 1.0 - p.border;
    if !inside || !tpl0.ok {
        return (t, [0.0, 0.0]);
    }
    let zncc = tpl0.zncc(&dst.levels[0].img, qx, qy);
    let s_corr = ((zncc - p.zncc_lo) / p.zncc_span).clamp(0.0, 1.0);
    let s_fb = if p.fb_iters == 0 || s_corr == 0.0 {
        if s_corr == 0.0 { 0.0 } else { 1.0 }
    } else {
        let back = &mut sc.back;
        back.fill_at(&dst.levels[0], qx, qy, p.patch_radius[0]);
        if back.ok {
            let (bx, by) = back.track(&src.levels[0], fu as f32, fv as f32, p.fb_iters, p.lk_eps);
            let e2 = (bx - fu as f32).powi(2) + (by - fv as f32).powi(2);
            (-e2 / (2.0 * p.fb_sigma * p.fb_sigma)).exp()
        } else {
            0.0
        }
    };
    let sc = s_corr * s_fb;
    let wx = sc * (tpl0.energy[0] / p.tex_tau).min(1.0);
    let wy = sc * (tpl0.energy[1] / p.tex_tau).min(1.0);
    let clean = |x: f32| {
        if x.is_finite() {
            x.clamp(0.0, 1.0)
        } else {
            0.0
        }
    };
    (t, [clean(wx), clean(wy)])
}

/// ZNCC search at `search_level` with `radius`, then LK from `lk_top_level` down to level 0, from
/// the full-res estimate `(qx, qy)`. Leaves the level-0 template in `sc.level`.
#[allow(clippy::too_many_arguments)]
fn match_from(
    src: &Pyramid,
    dst: &Pyramid,
    fu: usize,
    fv: usize,
    mut qx: f32,
    mut qy: f32,
    radius: i32,
    p: &FlowParams,
    sc: &mut Scratch,
) -> (f32, f32) {
    if radius > 0 {
        let l = p.search_level;
        let s = (1u32 << l) as f32;
        let tpl = &mut sc.search;
        tpl.fill_integer(
            &src.levels[l],
            (fu >> l) as isize,
            (fv >> l) as isize,
            p.search_patch_radius,
        );
        if tpl.ok {
            let (bx, by, zb, zc) = search(tpl, &dst.levels[l], qx / s, qy / s, radius);
            // Leave the prediction only for a clearly better match (repetitive texture and flat
            // regions otherwise attract the search).
            if zb > zc + p.search_margin {
                qx = bx * s;
                qy = by * s;
            }
        }
    }
    // LK from the coarsest refined level down to level 0; the level-0 template stays in
    // `sc.level` for the confidence.
    for l in (0..=p.lk_top_level).rev() {
        let s = (1u32 << l) as f32;
        let tpl = &mut sc.level;
        tpl.fill_integer(
            &src.levels[l],
            (fu >> l) as isize,
            (fv >> l) as isize,
            p.patch_radius[l],
        );
        let (x, y) = tpl.track(&dst.levels[l], qx / s, qy / s, p.lk_iters[l], p.lk_eps);
        qx = x * s;
        qy = y * s;
    }
    (qx, qy)
}

/// Dense flow of the motion filter (spec §3.2 with §5.6): from frame `a` to frame `b`.
#[derive(Clone, Debug, PartialEq)]
pub struct MotionFlow {
    /// Flow `target - coords0` per coarse pixel of `a`, coarse px, row-major `h x w`.
    pub flow: Vec<[f32; 2]>,
    /// Confidence per coordinate in `[0, 1]`.
    pub weight: Vec<[f32; 2]>,
    /// The global translation found first at 1/8 resolution, coarse px.
    pub global_shift: [f32; 2],
    /// Confidence-weighted mean of `|flow|` over coarse pixels (coarse px): `m_t` of §3.2. Falls
    /// back to `|global_shift|` when no pixel has weight (then `valid_fraction == 0`).
    pub mean_magnitude: f32,
    /// Fraction of the evaluated coarse pixels whose mean weight is above 0.5.
    pub valid_fraction: f32,
}

/// Dense 1/8-resolution flow from `a` to `b` starting at the identity, for keyframe selection.
///
/// First a global integer translation of the 1/8 images (±`global_radius` coarse px, mean absolute
/// difference of the globally normalised images over their overlap), then [`flow_update`] from
/// `coords0 + shift` with `params` (use [`FlowParams::motion_filter`]). Equivalent to
/// [`flow_between_strided`] with stride 1.
pub fn flow_between(
    a: &Pyramid,
    b: &Pyramid,
    global_radius: i32,
    params: &FlowParams,
) -> Result<MotionFlow, FlowError> {
    flow_between_strided(a, b, global_radius, params, 1)
}

/// [`flow_between`] evaluated on every `stride`-th coarse pixel in x and y (the one at offset
/// `stride / 2` in each block), which is enough for the mean magnitude of the motion filter and
/// `stride^2` times cheaper. Unevaluated pixels have `flow = global_shift` and weight 0; the mean
/// magnitude and valid fraction are over the evaluated pixels.
pub fn flow_between_strided(
    a: &Pyramid,
    b: &Pyramid,
    global_radius: i32,
    params: &FlowParams,
    stride: usize,
) -> Result<MotionFlow, FlowError> {
    let stride = stride.max(1);
    if a.width() != b.width() || a.height() != b.height() {
        return Err(FlowError::SizeMismatch(
            a.width(),
            a.height(),
            b.width(),
            b.height(),
        ));
    }
    let shift = global_shift(a, b, global_radius.clamp(0, 32));
    let (h, w) = coarse_size(a);
    let c0 = identity_coords(h, w);
    let c1: Vec<[f32; 2]> = c0
        .iter()
        .map(|c| [c[0] + shift[0], c[1] + shift[1]])
        .collect();
    let r = flow_update_strided(a, b, &c1, params, stride)?;
    let flow: Vec<[f32; 2]> = r
        .target
        .iter()
        .zip(&c0)
        .map(|(t, c)| [t[0] - c[0], t[1] - c[1]])
        .collect();
    let (mut sw, mut swm, mut valid) = (0.0f64, 0.0f64, 0usize);
    let mut evaluated = 0usize;
    for (k, (f, wt)) in flow.iter().zip(&r.weight).enumerate() {
        if (k % w) % stride != stride / 2 || (k / w) % stride != stride / 2 {
            continue;
        }
        evaluated += 1;
        let m = 0.5 * (wt[0] + wt[1]);
        sw += f64::from(m);
        swm += f64::from(m) * f64::from((f[0] * f[0] + f[1] * f[1]).sqrt());
        if m > 0.5 {
            valid += 1;
        }
    }
    let mean_magnitude = if sw > 1e-6 {
        (swm / sw) as f32
    } else {
        (shift[0] * shift[0] + shift[1] * shift[1]).sqrt()
    };
    Ok(MotionFlow {
        flow,
        weight: r.weight,
        global_shift: shift,
        mean_magnitude,
        valid_fraction: valid as f32 / evaluated.max(1) as f32,
    })
}

/// Integer translation (level-3 px = coarse px) that best maps `a` onto `b` at 1/8 resolution:
/// the largest ZNCC of the two images over their overlap (every second row and column, overlap at
/// least half of each side). ZNCC with per-overlap statistics is insensitive to exposure changes
/// and to the intensity bias a shrinking overlap would otherwise introduce.
fn global_shift(a: &Pyramid, b: &Pyramid, rad: i32) -> [f32; 2] {
    let la = &a.levels[3].img;
    let lb = &b.levels[3].img;
    let (w, h) = (la.width as i32, la.height as i32);
    let mut best = ([0.0f32, 0.0f32], f32::NEG_INFINITY);
    // Centre first so that ties prefer no motion.
    let mut cands = vec![(0, 0)];
    for dy in -rad..=rad {
        for dx in -rad..=rad {
            if (dx, dy) != (0, 0) {
                cands.push((dx, dy));
            }
        }
    }
    for (dx, dy) in cands {
        let x0 = 0.max(-dx);
        let x1 = w.min(w - dx);
        let y0 = 0.max(-dy);
        let y1 = h.min(h - dy);
        if (x1 - x0) * 2 < w || (y1 - y0) * 2 < h {
            continue;
        }
        let (mut sa, mut sb, mut saa, mut sbb, mut sab, mut n) =
            (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for y in (y0..y1).step_by(2) {
            let ra = &la.data[(y * w) as usize..((y + 1) * w) as usize];
            let rb = &lb.data[((y + dy) * w) as usize..((y + dy + 1) * w) as usize];
            let xb0 = (x0 + dx) as usize;
            for (p, q) in ra[x0 as usize..x1 as usize]
                .iter()
                .zip(&rb[xb0..])
                .step_by(2)
            {
                sa += p;
                sb += q;
                saa += p * p;
                sbb += q * q;
                sab += p * q;
                n += 1.0;
            }
        }
        let va = saa - sa * sa / n;
        let vb = sbb - sb * sb / n;
        if va <= 0.0 || vb <= 0.0 {
            continue;
        }
        let z = (sab - sa * sb / n) / (va * vb).sqrt();
        if z > best.1 {
            best = ([dx as f32, dy as f32], z);
        }
    }
    best.0
}

/// Parameters of the depth damping of spec §5.6 step 6.
#[derive(Clone, Debug, PartialEq)]
pub struct EtaParams {
    /// Base damping `eta0` (> 0).
    pub eta0: f32,
    /// Extra damping factor `kappa` for unobserved pixels.
    pub kappa: f32,
}

impl Default for EtaParams {
    fn default() -> Self {
        Self {
            eta0: 1e-3,
            kappa: 4.0,
        }
    }
}

/// Per-pixel depth damping of one source keyframe, `eta(p) = eta0 (1 + kappa (1 - w̄(p)))`, with
/// `w̄` the mean over its outgoing edges (`edge_weights`, each `h x w`) of the mean of the two
/// coordinate weights. With no edge, `w̄ = 0`. Always `> 0` when `eta0 > 0` (checked).
pub fn eta_from_weights(
    edge_weights: &[&[[f32; 2]]],
    n: usize,
    p: &EtaParams,
) -> Result<Vec<f32>, FlowError> {
    if !(p.eta0 > 0.0 && p.eta0.is_finite() && p.kappa >= 0.0 && p.kappa.is_finite()) {
        return Err(FlowError::Params("eta0 must be > 0 and kappa >= 0".into()));
    }
    let mut acc = vec![0.0f32; n];
    for ew in edge_weights {
        if ew.len() != n {
            return Err(FlowError::GridLength {
                what: "edge weights",
                got: ew.len(),
                need: n,
                w: n,
                h: 1,
            });
        }
        for (a, wt) in acc.iter_mut().zip(ew.iter()) {
            let m = 0.5 * (wt[0] + wt[1]);
            *a += if m.is_finite() {
                m.clamp(0.0, 1.0)
            } else {
                0.0
            };
        }
    }
    let ne = edge_weights.len().max(1) as f32;
    Ok(acc
        .into_iter()
        .map(|a| p.eta0 * (1.0 + p.kappa * (1.0 - a / ne)))
        .collect())
}
