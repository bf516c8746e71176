//! The flow operator: per-edge update (`flow_update`, spec §5.5/§5.6), dense flow for the motion
//! filter (`flow_between`, spec §3.2) and the per-source depth damping (`eta_from_weights`).

use crate::FlowError;
use crate::image::{PYRAMID_LEVELS, Pyramid};
use crate::lk::{MAX_R, SearchScratch, Template, search_with};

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
    /// Full forward-backward check: match the destination patch at the found target back into the
    /// source with the whole coarse-to-fine LK chain, starting from `target - (coords1 -
    /// coords0)` (the prior displacement undone, never the forward result), instead of a few
    /// level-0 LK steps from the source position (which converge back to the source for a
    /// consistent wrong match). Used by the motion filter, whose prior is a global model.
    pub fb_match: bool,
    /// Motion filter only ([`flow_between`]): after matching, an affine image model is fitted
    /// robustly (IRLS, Cauchy) to the weighted matches, and each weight is multiplied by
    /// `exp(-d^2 / (2 model_sigma^2))` with `d` the distance (coarse px) of the match from the
    /// model. `f32::INFINITY` disables it. Ignored by [`flow_update`].
    pub model_sigma: f32,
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
            lk_iters: [2, 2, 3, 4],
            lk_eps: 0.02,
            max_delta: 4.0,
            zncc_lo: 0.5,
            zncc_span: 0.4,
            fb_sigma: 1.0,
            fb_iters: 2,
            tex_tau: 2.5e-4,
            border: 0.0,
            fb_match: false,
            model_sigma: f32::INFINITY,
        }
    }
}

impl FlowParams {
    /// Parameters of the motion filter's dense flow: no clamp on the correction, the full
    /// backward LK check (`fb_match`) and the robust affine consistency (`model_sigma = 1` coarse
    /// px), since the start is only a global image model. (A wider retry search is not needed with
    /// the rotation-aware start: measured equal or better without it.)
    pub fn motion_filter() -> Self {
        Self {
            max_delta: f32::INFINITY,
            retry_radius: 0,
            fb_match: true,
            model_sigma: 1.0,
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
        if self.model_sigma.is_nan() || self.model_sigma <= 0.0 {
            return bad("model_sigma must be > 0 (infinity disables the model check)");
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

/// `Ok` when two pyramids have the same full-resolution size.
fn same_size(a: &Pyramid, b: &Pyramid) -> Result<(), FlowError> {
    if a.width() != b.width() || a.height() != b.height() {
        return Err(FlowError::SizeMismatch(
            a.width(),
            a.height(),
            b.width(),
            b.height(),
        ));
    }
    Ok(())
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
    flow_update_strided(src, None, dst, coords1, params, 1, &Hints::NONE)
}

/// Source templates of one keyframe, built once and reused by every edge call with that keyframe
/// as source ([`flow_update_with`]). The template of source coarse pixel `(u, v)` at level `l`
/// (patch radius `r`) is the patch at the integer level-`l` position `(8u >> l, 8v >> l)`: it
/// depends on the source image only, not on the edge or the prediction, so caching it changes no
/// bit of the result. Memory: about `4 * 1.1 kB` per coarse pixel for the default parameters
/// (5 MB for a 320x240 image).
#[derive(Clone, Debug)]
pub struct SourceTemplates {
    /// Coarse grid `(h, w)` of the source.
    hw: (usize, usize),
    /// Full-resolution size `(width, height)` of the source.
    size: (usize, usize),
    /// `(level, radius, templates)`, templates row-major over the coarse grid.
    sets: Vec<(usize, usize, Vec<Template>)>,
}

impl SourceTemplates {
    /// Builds the templates that `params` uses: the search template (if `search_radius > 0` or
    /// `retry_radius > 0`) and the LK templates of levels `lk_top_level..=0`.
    pub fn new(src: &Pyramid, params: &FlowParams) -> Result<Self, FlowError> {
        params.validate()?;
        let (h, w) = coarse_size(src);
        let mut need: Vec<(usize, usize)> = Vec::new();
        if params.search_radius > 0 || params.retry_radius > 0 {
            need.push((params.search_level, params.search_patch_radius));
        }
        for l in (0..=params.lk_top_level).rev() {
            need.push((l, params.patch_radius[l]));
        }
        let mut sets: Vec<(usize, usize, Vec<Template>)> = Vec::with_capacity(need.len());
        for (l, r) in need {
            if sets.iter().any(|s| s.0 == l && s.1 == r) {
                continue;
            }
            let lev = &src.levels[l];
            // Filled in place: `Template::at_integer` per pixel zeroed a ~1 kB temporary and moved
            // it into the vector (same templates, `Template::fill_integer` writes every field).
            let mut tpls = Vec::with_capacity(h * w);
            tpls.resize_with(h * w, || Template::empty(r));
            for (k, t) in tpls.iter_mut().enumerate() {
                let (fu, fv) = (8 * (k % w), 8 * (k / w));
                t.fill_integer(lev, (fu >> l) as isize, (fv >> l) as isize, r);
            }
            sets.push((l, r, tpls));
        }
        Ok(Self {
            hw: (h, w),
            size: (src.width(), src.height()),
            sets,
        })
    }

    /// Hints the CPU to load coarse pixel `k`'s templates of every set into the cache (no effect on
    /// any result). The sets of a keyframe take ~20 MB at 640x480, far more than the caches, and
    /// each pixel's templates are read once per edge: without the hint the first read of each
    /// template waits for memory.
    #[inline]
    fn prefetch(&self, k: usize) {
        #[cfg(target_arch = "x86_64")]
        for (_, _, tpls) in &self.sets {
            if let Some(t) = tpls.get(k) {
                // The cache lines that the patch's samples use (radius 2 and 3 fill a fraction of
                // the fixed-size buffers), and the scalar fields.
                let bytes = 4 * t.n().div_ceil(8) * 8;
                let fields = [
                    (t.t.as_ptr().cast::<i8>(), bytes),
                    (t.gx.as_ptr().cast::<i8>(), bytes),
                    (t.gy.as_ptr().cast::<i8>(), bytes),
                    (t.hinv.as_ptr().cast::<i8>(), 1),
                    ((&t.ok as *const bool).cast::<i8>(), 1),
                ];
                for (p, len) in fields {
                    for o in (0..len).step_by(64).chain(std::iter::once(len - 1)) {
                        // SAFETY: prefetching never faults and reads nothing into the program;
                        // the address stays inside the template (SSE is part of the x86-64
                        // baseline).
                        unsafe {
                            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                                p.wrapping_add(o),
                            )
                        };
                    }
                }
            }
        }
    }

    /// The cached template of coarse pixel `k` at level `l`, radius `r`, if built.
    #[inline]
    fn get(&self, l: usize, r: usize, k: usize) -> Option<&Template> {
        self.sets
            .iter()
            .find(|s| s.0 == l && s.1 == r)
            .and_then(|s| s.2.get(k))
    }
}

/// [`flow_update`] with the source templates precomputed by [`SourceTemplates::new`] from the same
/// `src` pyramid (bit-identical result, cheaper: the templates are the same for every edge and call
/// leaving that keyframe). Templates that `tpls` lacks (other parameters) are computed on the fly.
/// Fails if `tpls` was built for an image of another size.
pub fn flow_update_with(
    src: &Pyramid,
    tpls: &SourceTemplates,
    dst: &Pyramid,
    coords1: &[[f32; 2]],
    params: &FlowParams,
) -> Result<FlowResult, FlowError> {
    if tpls.size != (src.width(), src.height()) || tpls.hw != coarse_size(src) {
        return Err(FlowError::SizeMismatch(
            tpls.size.0,
            tpls.size.1,
            src.width(),
            src.height(),
        ));
    }
    flow_update_strided(src, Some(tpls), dst, coords1, params, 1, &Hints::NONE)
}

/// Per-pixel shortcuts of [`flow_update_edge`] (the frontend's repeated calls on an edge).
#[derive(Clone, Debug, PartialEq)]
pub struct EdgeShortcuts {
    /// Skip the matching of pixels whose weight is certainly 0 (first row or column of the coarse
    /// grid, flat source patch, prediction farther than `max_delta` outside the image, or `skip`
    /// set by the caller): they get `target = coords1` and weight 0 instead of the matched
    /// target with weight 0. Weight-0 targets carry no information (BA and the frontend ignore
    /// them), so this changes no weight and no weighted target.
    pub skip_unweighted: bool,
    /// Warm start: a pixel whose previous target (the last call's output for this edge) is
    /// within this distance (coarse px, max norm) of `coords1`, and not bit-equal to it (a fresh
    /// edge's previous target is `coords1` itself), skips the integer search and starts LK at
    /// `warm_top_level`. 0 disables it.
    pub warm_radius: f32,
    /// Coarsest LK level of a warm-started pixel (`<= lk_top_level` of the parameters).
    pub warm_top_level: usize,
}

impl Default for EdgeShortcuts {
    fn default() -> Self {
        Self {
            skip_unweighted: true,
            warm_radius: 0.0,
            warm_top_level: 1,
        }
    }
}

impl EdgeShortcuts {
    /// No shortcut: [`flow_update_edge`] gives exactly [`flow_update_with`].
    pub const NONE: EdgeShortcuts = EdgeShortcuts {
        skip_unweighted: false,
        warm_radius: 0.0,
        warm_top_level: 0,
    };
}

/// [`flow_update_with`] for a frontend edge with the per-pixel shortcuts of `sc`: `prev` is the
/// edge's previous target per pixel (`coords1` for a fresh edge; `None`: no warm start), `skip`
/// marks pixels the caller will give weight 0 anyway (e.g. the depth test of spec §5.6 step 5).
/// Every pixel's result is a function of its own inputs (`coords1[k]`, `prev[k]`, `skip[k]`)
/// and the two images only, so it does not depend on which other edges or pixels are computed
/// with it. With [`EdgeShortcuts::NONE`] the result equals [`flow_update_with`] bit for bit.
#[allow(clippy::too_many_arguments)]
pub fn flow_update_edge(
    src: &Pyramid,
    tpls: &SourceTemplates,
    dst: &Pyramid,
    coords1: &[[f32; 2]],
    prev: Option<&[[f32; 2]]>,
    skip: Option<&[bool]>,
    params: &FlowParams,
    sc: &EdgeShortcuts,
) -> Result<FlowResult, FlowError> {
    if tpls.size != (src.width(), src.height()) || tpls.hw != coarse_size(src) {
        return Err(FlowError::SizeMismatch(
            tpls.size.0,
            tpls.size.1,
            src.width(),
            src.height(),
        ));
    }
    let n = coords1.len();
    for (what, len) in [
        ("previous targets", prev.map(<[_]>::len)),
        ("skip mask", skip.map(<[_]>::len)),
    ] {
        if let Some(got) = len
            && got != n
        {
            let (h, w) = tpls.hw;
            return Err(FlowError::GridLength {
                what,
                got,
                need: n,
                w,
                h,
            });
        }
    }
    if sc.warm_radius.is_nan() || sc.warm_radius < 0.0 || sc.warm_top_level > params.lk_top_level {
        return Err(FlowError::Params(
            "warm_radius must be >= 0 and warm_top_level <= lk_top_level".into(),
        ));
    }
    let hints = Hints {
        skip_unweighted: sc.skip_unweighted,
        skip,
        warm: if sc.warm_radius > 0.0 {
            prev.map(|p| (p, sc.warm_radius, sc.warm_top_level))
        } else {
            None
        },
    };
    flow_update_strided(src, Some(tpls), dst, coords1, params, 1, &hints)
}

/// How many pixels ahead [`flow_update_strided`] asks for the source templates
/// ([`SourceTemplates::prefetch`]).
const PREFETCH_AHEAD: usize = 2;

/// The per-pixel shortcuts as [`flow_update_strided`] applies them.
struct Hints<'a> {
    skip_unweighted: bool,
    skip: Option<&'a [bool]>,
    /// Previous targets, warm radius, warm top level.
    warm: Option<(&'a [[f32; 2]], f32, usize)>,
}

impl Hints<'_> {
    const NONE: Hints<'static> = Hints {
        skip_unweighted: false,
        skip: None,
        warm: None,
    };
}

/// [`flow_update`] on the coarse pixels with `u % stride == stride / 2` and
/// `v % stride == stride / 2` only; the others keep `target = coords1` (or `(u, v)` if not finite)
/// with weight 0.
fn flow_update_strided(
    src: &Pyramid,
    tpls: Option<&SourceTemplates>,
    dst: &Pyramid,
    coords1: &[[f32; 2]],
    params: &FlowParams,
    stride: usize,
    hints: &Hints,
) -> Result<FlowResult, FlowError> {
    params.validate()?;
    let stride = stride.max(1);
    same_size(src, dst)?;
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
        ss: SearchScratch::default(),
    };
    for (k, c1) in coords1.iter().enumerate() {
        if let Some(t) = tpls {
            t.prefetch(k + PREFETCH_AHEAD);
        }
        let (u, v) = (k % w, k / w);
        let (t, wt) = if u % stride == stride / 2 && v % stride == stride / 2 {
            let skip = hints.skip.is_some_and(|s| s[k]);
            // Warm start: the previous target agrees with the prediction (and is not the
            // prediction itself, as for a fresh edge).
            let top = match hints.warm {
                Some((prev, rad, top)) => {
                    let p = prev[k];
                    let near = (p[0] - c1[0]).abs() <= rad && (p[1] - c1[1]).abs() <= rad;
                    let same =
                        p[0].to_bits() == c1[0].to_bits() && p[1].to_bits() == c1[1].to_bits();
                    (near && !same).then_some(top)
                }
                None => None,
            };
            let px = PixelMode {
                skip_unweighted: hints.skip_unweighted,
                skip,
                warm_top: top,
            };
            track_pixel(
                src,
                tpls.map(|t| (t, k)),
                dst,
                u,
                v,
                *c1,
                params,
                &px,
                &mut scratch,
            )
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

/// How one pixel is tracked ([`Hints`] resolved for it).
struct PixelMode {
    skip_unweighted: bool,
    /// The caller gives this pixel weight 0.
    skip: bool,
    /// Warm start: no search, LK from this level.
    warm_top: Option<usize>,
}

/// Template buffers reused across pixels.
struct Scratch {
    search: Template,
    level: Template,
    back: Template,
    ss: SearchScratch,
}

/// Tracks one source coarse pixel; returns `(target, weight)` in coarse px.
#[allow(clippy::too_many_arguments)]
fn track_pixel(
    src: &Pyramid,
    cache: Option<(&SourceTemplates, usize)>,
    dst: &Pyramid,
    u: usize,
    v: usize,
    c1: [f32; 2],
    p: &FlowParams,
    mode: &PixelMode,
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
    // The level-0 template: cached, or left in `sc.level` by `match_from`.
    let cached0 = cache.and_then(|(c, k)| c.get(0, p.patch_radius[0], k));
    if mode.skip_unweighted {
        // Pixels whose weight is 0 whatever the match (the tests below, decided before
        // matching): the first row/column, a flat source patch, a prediction so far outside
        // that no correction within `max_delta` reaches the image (1 px of margin for
        // rounding), or the caller's mask.
        let m = 8.0 * p.max_delta + 1.0;
        let out = qx + m < p.border
            || qy + m < p.border
            || qx - m > wf - 1.0 - p.border
            || qy - m > hf - 1.0 - p.border;
        if mode.skip || u == 0 || v == 0 || out || cached0.is_some_and(|t| !t.ok) {
            return (c1, [0.0, 0.0]);
        }
    }
    (qx, qy) = match mode.warm_top {
        Some(top) => match_from_level(src, cache, dst, fu, fv, qx, qy, 0, top, p, sc),
        None => match_from(src, cache, dst, fu, fv, qx, qy, p.search_radius, p, sc),
    };
    if p.retry_radius > p.search_radius {
        // A poor match gets a second, wider search from the same prediction; keep the better one.
        let z1 = cached0
            .unwrap_or(&sc.level)
            .zncc(&dst.levels[0].img, qx, qy);
        if z1 < p.retry_below {
            let (q0x, q0y) = (8.0 * c1[0], 8.0 * c1[1]);
            let (rx, ry) = match_from(src, cache, dst, fu, fv, q0x, q0y, p.retry_radius, p, sc);
            if cached0
                .unwrap_or(&sc.level)
                .zncc(&dst.levels[0].img, rx, ry)
                > z1
            {
                (qx, qy) = (rx, ry);
            }
        }
    }
    let tpl0 = cached0.unwrap_or(&sc.level);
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
    let s_fb = if s_corr == 0.0 {
        0.0
    } else if p.fb_match {
        // Back from the found target, starting at the prior displacement undone.
        let (sx, sy) = (qx - 8.0 * (c1[0] - own[0]), qy - 8.0 * (c1[1] - own[1]));
        match match_back(src, dst, qx, qy, sx, sy, p, &mut sc.back) {
            Some((bx, by)) => {
                let e2 = (bx - fu as f32).powi(2) + (by - fv as f32).powi(2);
                (-e2 / (2.0 * p.fb_sigma * p.fb_sigma)).exp()
            }
            None => 0.0,
        }
    } else if p.fb_iters == 0 {
        1.0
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
    cache: Option<(&SourceTemplates, usize)>,
    dst: &Pyramid,
    fu: usize,
    fv: usize,
    qx: f32,
    qy: f32,
    radius: i32,
    p: &FlowParams,
    sc: &mut Scratch,
) -> (f32, f32) {
    match_from_level(
        src,
        cache,
        dst,
        fu,
        fv,
        qx,
        qy,
        radius,
        p.lk_top_level,
        p,
        sc,
    )
}

/// [`match_from`] with LK from level `top` (`<= p.lk_top_level`) instead of `p.lk_top_level`.
#[allow(clippy::too_many_arguments)]
fn match_from_level(
    src: &Pyramid,
    cache: Option<(&SourceTemplates, usize)>,
    dst: &Pyramid,
    fu: usize,
    fv: usize,
    mut qx: f32,
    mut qy: f32,
    radius: i32,
    top: usize,
    p: &FlowParams,
    sc: &mut Scratch,
) -> (f32, f32) {
    if radius > 0 {
        let l = p.search_level;
        let s = (1u32 << l) as f32;
        let r = p.search_patch_radius;
        let tpl: &Template = match cache.and_then(|(c, k)| c.get(l, r, k)) {
            Some(t) => t,
            None => {
                sc.search
                    .fill_integer(&src.levels[l], (fu >> l) as isize, (fv >> l) as isize, r);
                &sc.search
            }
        };
        if tpl.ok {
            let (bx, by, zb, zc) =
                search_with(tpl, &dst.levels[l], qx / s, qy / s, radius, &mut sc.ss);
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
    for l in (0..=top).rev() {
        let s = (1u32 << l) as f32;
        let r = p.patch_radius[l];
        let tpl: &Template = match cache.and_then(|(c, k)| c.get(l, r, k)) {
            Some(t) => t,
            None => {
                sc.level
                    .fill_integer(&src.levels[l], (fu >> l) as isize, (fv >> l) as isize, r);
                &sc.level
            }
        };
        let (x, y) = tpl.track(&dst.levels[l], qx / s, qy / s, p.lk_iters[l], p.lk_eps);
        qx = x * s;
        qy = y * s;
    }
    (qx, qy)
}

/// The backward match of [`FlowParams::fb_match`]: the `dst` patch at full-res `(qx, qy)` is
/// tracked by coarse-to-fine LK (levels `lk_top_level..=0`, templates resampled at the target) in
/// `src` from the full-res start `(sx, sy)`, which comes from the prior, not from the forward
/// result. No integer search: with the global-model prior the start is within the LK basin for a
/// correct match, and a wrong forward match ends elsewhere. Returns the full-res source position,
/// `None` if the destination patch is flat.
#[allow(clippy::too_many_arguments)]
fn match_back(
    src: &Pyramid,
    dst: &Pyramid,
    qx: f32,
    qy: f32,
    sx: f32,
    sy: f32,
    p: &FlowParams,
    tpl: &mut Template,
) -> Option<(f32, f32)> {
    let (mut x, mut y) = (sx, sy);
    for l in (0..=p.lk_top_level).rev() {
        let s = (1u32 << l) as f32;
        tpl.fill_at(&dst.levels[l], qx / s, qy / s, p.patch_radius[l]);
        let (bx, by) = tpl.track(&src.levels[l], x / s, y / s, p.lk_iters[l], p.lk_eps);
        x = bx * s;
        y = by * s;
    }
    tpl.ok.then_some((x, y))
}

/// Dense flow of the motion filter (spec §3.2 with §5.6): from frame `a` to frame `b`.
#[derive(Clone, Debug, PartialEq)]
pub struct MotionFlow {
    /// Flow `target - coords0` per coarse pixel of `a`, coarse px, row-major `h x w`.
    pub flow: Vec<[f32; 2]>,
    /// Confidence per coordinate in `[0, 1]`.
    pub weight: Vec<[f32; 2]>,
    /// The translation of the global model found first at 1/8 resolution, coarse px (the motion of
    /// the image centre).
    pub global_shift: [f32; 2],
    /// The rotation of the global model about the image centre, radians (positive turns `+x`
    /// towards `+y`): the start of coarse pixel `c` is `R (c - centre) + centre + global_shift`.
    pub global_angle: f32,
    /// Confidence-weighted mean of `|flow|` over coarse pixels (coarse px): `m_t` of §3.2. Falls
    /// back to `|global_shift|` when no pixel has weight (then `valid_fraction == 0`).
    pub mean_magnitude: f32,
    /// Fraction of the evaluated coarse pixels whose mean weight is above 0.5.
    pub valid_fraction: f32,
}

/// Dense 1/8-resolution flow from `a` to `b` starting at the identity, for keyframe selection.
///
/// First a global rigid image model (roll about the image centre within ±15° and a shift within
/// ±`global_radius` coarse px, best ZNCC over the overlap at 1/16 then 1/8 resolution), then the
/// per-pixel matcher of [`flow_update`] from `coords1 = model(coords0)` with `params` (use
/// [`FlowParams::motion_filter`]), then (if `params.model_sigma` is finite) the weights are
/// reduced by the distance of each match from a robust affine fit. Equivalent to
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
/// `stride^2` times cheaper. Unevaluated pixels have the flow of the global model and weight 0;
/// the mean magnitude and valid fraction are over the evaluated pixels.
pub fn flow_between_strided(
    a: &Pyramid,
    b: &Pyramid,
    global_radius: i32,
    params: &FlowParams,
    stride: usize,
) -> Result<MotionFlow, FlowError> {
    let stride = stride.max(1);
    same_size(a, b)?;
    let (angle, shift) = global_model(a, b, global_radius.clamp(0, 32));
    let (h, w) = coarse_size(a);
    let c0 = identity_coords(h, w);
    let (ctr, cs, sn) = model_centre(a, angle);
    let c1: Vec<[f32; 2]> = c0
        .iter()
        .map(|c| {
            let (x, y) = (c[0] - ctr[0], c[1] - ctr[1]);
            [
                cs * x - sn * y + ctr[0] + shift[0],
                sn * x + cs * y + ctr[1] + shift[1],
            ]
        })
        .collect();
    let mut r = flow_update_strided(a, None, b, &c1, params, stride, &Hints::NONE)?;
    if params.model_sigma.is_finite() {
        let m0 = [
            [cs, -sn, ctr[0] + shift[0] - cs * ctr[0] + sn * ctr[1]],
            [sn, cs, ctr[1] + shift[1] - sn * ctr[0] - cs * ctr[1]],
        ];
        let model = fit_affine(&c0, &r.target, &r.weight, m0);
        let k = -0.5 / (params.model_sigma * params.model_sigma);
        for ((c, t), wt) in c0.iter().zip(&r.target).zip(r.weight.iter_mut()) {
            let d2 = affine_residual2(&model, c, t);
            let f = (k * d2).exp();
            *wt = [wt[0] * f, wt[1] * f];
        }
    }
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
        global_angle: angle,
        mean_magnitude,
        valid_fraction: valid as f32 / evaluated.max(1) as f32,
    })
}

/// Squared distance (coarse px^2) of target `t` from the affine model applied to `c`.
fn affine_residual2(m: &[[f32; 3]; 2], c: &[f32; 2], t: &[f32; 2]) -> f32 {
    let px = m[0][0] * c[0] + m[0][1] * c[1] + m[0][2];
    let py = m[1][0] * c[0] + m[1][1] * c[1] + m[1][2];
    (t[0] - px).powi(2) + (t[1] - py).powi(2)
}

/// Robust affine fit `t ≈ M [c; 1]` (coarse px) by iteratively reweighted least squares from `m0`:
/// match weight (mean of the two coordinates) times a Cauchy weight of the residual (scale 1 coarse
/// px), 4 iterations, sums in f64 in pixel order. Keeps the last model if a system is singular.
fn fit_affine(
    c0: &[[f32; 2]],
    target: &[[f32; 2]],
    weight: &[[f32; 2]],
    m0: [[f32; 3]; 2],
) -> [[f32; 3]; 2] {
    let mut m = m0;
    for _ in 0..4 {
        let mut a = [[0.0f64; 3]; 3];
        let mut bx = [0.0f64; 3];
        let mut by = [0.0f64; 3];
        let mut wsum = 0.0f64;
        for ((c, t), wt) in c0.iter().zip(target).zip(weight) {
            let w = 0.5 * (wt[0] + wt[1]);
            if w <= 0.0 {
                continue;
            }
            let d2 = affine_residual2(&m, c, t);
            let w = f64::from(w / (1.0 + d2));
            let v = [f64::from(c[0]), f64::from(c[1]), 1.0];
            for i in 0..3 {
                for j in 0..3 {
                    a[i][j] += w * v[i] * v[j];
                }
                bx[i] += w * v[i] * f64::from(t[0]);
                by[i] += w * v[i] * f64::from(t[1]);
            }
            wsum += w;
        }
        if wsum < 1e-3 {
            break;
        }
        match (solve3(&a, &bx), solve3(&a, &by)) {
            (Some(x), Some(y)) => {
                m = [
                    [x[0] as f32, x[1] as f32, x[2] as f32],
                    [y[0] as f32, y[1] as f32, y[2] as f32],
                ];
            }
            _ => break,
        }
    }
    m
}

/// Solves the 3x3 system `a x = b` by Cramer's rule; `None` if (nearly) singular.
fn solve3(a: &[[f64; 3]; 3], b: &[f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    let scale = a[0][0].abs() * a[1][1].abs() * a[2][2].abs();
    if !(d.abs() > 1e-12 * scale && d.is_finite()) {
        return None;
    }
    let mut x = [0.0; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut m = *a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *xk = det(&m) / d;
    }
    Some(x)
}

/// Centre of the global model in level-3 (= coarse) px and `(cos, sin)` of `angle`.
fn model_centre(a: &Pyramid, angle: f32) -> ([f32; 2], f32, f32) {
    let l3 = &a.levels[3].img;
    (
        [
            0.5 * (l3.width as f32 - 1.0),
            0.5 * (l3.height as f32 - 1.0),
        ],
        angle.cos(),
        angle.sin(),
    )
}

/// Roll angles tried by the global model search, degrees (0 first so that ties keep no rotation).
const GLOBAL_ANGLES_DEG: [f32; 11] = [
    0.0, -3.0, 3.0, -6.0, 6.0, -9.0, 9.0, -12.0, 12.0, -15.0, 15.0,
];

/// ZNCC between the samples `pa` of image `a` at points `pts` (level px of `lb`) mapped by the
/// rotation `(cs, sn)` about `ctr` plus `(tx, ty)` into `lb` (bilinear). Points that leave `lb` are
/// skipped; `None` if fewer than half of them remain or either side is flat.
#[allow(clippy::too_many_arguments)]
fn model_zncc(
    pts: &[[f32; 2]],
    pa: &[f32],
    lb: &crate::image::GrayImage,
    ctr: [f32; 2],
    cs: f32,
    sn: f32,
    tx: f32,
    ty: f32,
) -> Option<f32> {
    let (wm, hm) = (lb.width as f32 - 1.0, lb.height as f32 - 1.0);
    let (mut sa, mut sb, mut saa, mut sbb, mut sab, mut n) =
        (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32, 0usize);
    for (p, &va) in pts.iter().zip(pa) {
        let (x, y) = (p[0] - ctr[0], p[1] - ctr[1]);
        let bx = cs * x - sn * y + ctr[0] + tx;
        let by = sn * x + cs * y + ctr[1] + ty;
        if !(bx >= 0.0 && by >= 0.0 && bx <= wm && by <= hm) {
            continue;
        }
        let vb = lb.sample(bx, by);
        sa += va;
        sb += vb;
        saa += va * va;
        sbb += vb * vb;
        sab += va * vb;
        n += 1;
    }
    if n * 2 < pts.len() || n == 0 {
        return None;
    }
    let nf = n as f32;
    let va = saa - sa * sa / nf;
    let vb = sbb - sb * sb / nf;
    if va <= 0.0 || vb <= 0.0 {
        return None;
    }
    Some((sab - sa * sb / nf) / (va * vb).sqrt())
}

/// Global rigid image model (roll angle about the image centre + translation) that best
/// maps `a` onto `b`, by ZNCC over the overlap: first an exhaustive search over
/// [`GLOBAL_ANGLES_DEG`] x integer shifts `±rad` on a 1/16 image (level 3 decimated once more,
/// every second point per axis), then a local refinement at 1/8 (angles ±1.5°, shifts ±1 coarse px around the
/// best). Returns `(angle in radians, shift in coarse px)`. A pure translation is what the
/// reference's identity start cannot handle at strong roll (TUM fr1/rpy at gap 4); the search makes
/// the start of the per-pixel matcher follow the rotation. Deterministic (fixed candidate order,
/// ties keep the earlier candidate). The rigid case of [`global_fit`]; the caller checks sizes.
fn global_model(a: &Pyramid, b: &Pyramid, rad: i32) -> (f32, [f32; 2]) {
    let f = similarity_fit(a, b, rad, &[1.0], &GLOBAL_ANGLES_DEG);
    (f.angle, f.shift)
}

/// The best global similarity image model of [`global_fit`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GlobalFit {
    /// Roll about the coarse image centre, radians (positive turns `+x` towards `+y`).
    pub angle: f32,
    /// Magnification about the centre (> 1: `b` sees the scene larger, as after moving forward).
    pub scale: f32,
    /// Shift of the centre, coarse px.
    pub shift: [f32; 2],
    /// ZNCC of the model over the overlap at 1/8 resolution, and of the identity model.
    pub zncc: f32,
    pub zncc_identity: f32,
}

/// Global similarity image model `c ↦ s R (c - centre) + centre + shift` from `a` to `b` (same
/// size): magnification `s` from `scales`, roll from `angles_deg` (degrees; refined by ±1.5°
/// unless the list is just `[0]`), shift within ±`rad` coarse px (clamped to 0..=32), best ZNCC
/// over the overlap at 1/16 then refined at 1/8 resolution; ties keep the earlier candidate. With
/// `scales = [1]` and the default rolls this is the global stage of [`flow_between`]; the
/// frontend's rotation prior (`tracking::predict`) searches magnifications too.
pub fn global_fit(
    a: &Pyramid,
    b: &Pyramid,
    rad: i32,
    scales: &[f32],
    angles_deg: &[f32],
) -> Result<GlobalFit, FlowError> {
    same_size(a, b)?;
    Ok(similarity_fit(a, b, rad.clamp(0, 32), scales, angles_deg))
}

fn similarity_fit(
    a: &Pyramid,
    b: &Pyramid,
    rad: i32,
    scales: &[f32],
    angles_deg: &[f32],
) -> GlobalFit {
    let k5 = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    let a4 = crate::image::separable(&a.levels[3].img, &k5, 2);
    let b4 = crate::image::separable(&b.levels[3].img, &k5, 2);
    let (w4, h4) = (a4.width, a4.height);
    let ctr4 = [0.5 * (w4 as f32 - 1.0), 0.5 * (h4 as f32 - 1.0)];
    let r4 = (rad + 1) / 2;
    // For each angle, `b` resampled on the rotated grid: `bt(x) = b(R (x - c) + c)`, NaN outside.
    // Then `a(p)` against `b(R p + t)` with `t = R s` is `a(p)` against `bt(p + s)`: the shift
    // search over integer `s` needs no interpolation.
    let mut bt = vec![0.0f32; w4 * h4];
    let mut best = (0.0f32, [0.0f32, 0.0f32], f32::NEG_INFINITY);
    let shifts: Vec<i32> = std::iter::once(0)
        .chain((-r4..=r4).filter(|&d| d != 0))
        .collect();
    let (wm, hm) = (w4 as f32 - 1.0, h4 as f32 - 1.0);
    let mut best_scale = 1.0f32;
    for &sc in scales {
        for &deg in angles_deg {
            let th = deg.to_radians();
            let (cs, sn) = (sc * th.cos(), sc * th.sin());
            for (k, v) in bt.iter_mut().enumerate() {
                let (x, y) = ((k % w4) as f32 - ctr4[0], (k / w4) as f32 - ctr4[1]);
                let (bx, by) = (cs * x - sn * y + ctr4[0], sn * x + cs * y + ctr4[1]);
                *v = if bx >= 0.0 && by >= 0.0 && bx <= wm && by <= hm {
                    b4.sample(bx, by)
                } else {
                    f32::NAN
                };
            }
            for &dy in &shifts {
                for &dx in &shifts {
                    let (mut sa, mut sb, mut saa, mut sbb, mut sab, mut n) =
                        (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32, 0usize);
                    let mut total = 0usize;
                    for y in (0..h4).step_by(2) {
                        let yb = y as i32 + dy;
                        let row_a = &a4.data[y * w4..(y + 1) * w4];
                        for x in (0..w4).step_by(2) {
                            total += 1;
                            let xb = x as i32 + dx;
                            if yb < 0 || xb < 0 || yb >= h4 as i32 || xb >= w4 as i32 {
                                continue;
                            }
                            let vb = bt[yb as usize * w4 + xb as usize];
                            if vb.is_nan() {
                                continue;
                            }
                            let va = row_a[x];
                            sa += va;
                            sb += vb;
                            saa += va * va;
                            sbb += vb * vb;
                            sab += va * vb;
                            n += 1;
                        }
                    }
                    if n * 2 < total || n == 0 {
                        continue;
                    }
                    let nf = n as f32;
                    let (va, vb) = (saa - sa * sa / nf, sbb - sb * sb / nf);
                    if va <= 0.0 || vb <= 0.0 {
                        continue;
                    }
                    let z = (sab - sa * sb / nf) / (va * vb).sqrt();
                    if z > best.2 {
                        // t = s R shift, in level-3 px.
                        let (sx, sy) = (dx as f32, dy as f32);
                        best = (
                            th,
                            [2.0 * (cs * sx - sn * sy), 2.0 * (sn * sx + cs * sy)],
                            z,
                        );
                        best_scale = sc;
                    }
                }
            }
        }
    }
    // Refinement at 1/8 resolution (every second point).
    let l3a = &a.levels[3].img;
    let l3b = &b.levels[3].img;
    let mut pts3 = Vec::new();
    let mut pa3 = Vec::new();
    for y in (0..l3a.height).step_by(2) {
        for x in (0..l3a.width).step_by(2) {
            pts3.push([x as f32, y as f32]);
            pa3.push(l3a.data[y * l3a.width + x]);
        }
    }
    let (ctr3, _, _) = model_centre(a, 0.0);
    let (th0, t0) = (best.0, [best.1[0].round(), best.1[1].round()]);
    let mut best3 = (th0, t0, f32::NEG_INFINITY);
    let step = 1.5f32.to_radians();
    let zncc_identity =
        model_zncc(&pts3, &pa3, l3b, ctr3, 1.0, 0.0, 0.0, 0.0).unwrap_or(f32::NEG_INFINITY);
    let roll_steps: &[f32] = if angles_deg == [0.0] {
        &[0.0]
    } else {
        &[0.0, -step, step]
    };
    for &dth in roll_steps {
        let th = th0 + dth;
        let (cs, sn) = (best_scale * th.cos(), best_scale * th.sin());
        for dy in [0.0, -1.0, 1.0] {
            for dx in [0.0, -1.0, 1.0] {
                let (tx, ty) = (t0[0] + dx, t0[1] + dy);
                if let Some(z) = model_zncc(&pts3, &pa3, l3b, ctr3, cs, sn, tx, ty)
                    && z > best3.2
                {
                    best3 = (th, [tx, ty], z);
                }
            }
        }
    }
    GlobalFit {
        angle: best3.0,
        scale: best_scale,
        shift: best3.1,
        zncc: best3.2,
        zncc_identity,
    }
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
