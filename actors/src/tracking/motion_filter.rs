//! `tracking.motion_filter`: keyframe selection (spec §3.2 with the classical replacement of §5.6).
//!
//! Each frame is reduced to a coarse grey image (1/8 resolution, box average of luma), and a dense
//! pyramidal Lucas-Kanade flow from the last keyframe's coarse image is estimated. `m_t` is the
//! mean flow magnitude in coarse pixels over the pixels whose LK system is well conditioned. A frame
//! becomes a keyframe when `m_t > thresh` (or `init_thresh` before `warmup` keyframes), the first usable
//! frame always, and the last frame at `stop()`. Frames without texture yield `m_t = 0` (no
//! keyframe). This built-in flow is used until the dense flow of `kernels/flow` lands.
//!
//! Robustness gate (docs/tracking.md "Robustness"): a frame without texture, too blurred, pure
//! noise ([`super::quality`]) or without usable flow against the last keyframe is never a keyframe
//! (that includes the first and the last frame); each run of such frames is one summary warning
//! naming its frame range. Consecutive frames that match each other but not the last keyframe
//! re-anchor the reference (`reanchor_after`).

use std::sync::Arc;

use hislam_msgs::{Frame, Message, MsgType, Payload};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::quality::frame_quality;

/// Params of `tracking.motion_filter`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MotionFilterParams {
    /// Keyframe threshold on the mean coarse flow (coarse pixels).
    pub thresh: f64,
    /// Threshold before `warmup` keyframes were emitted (defaults to `thresh` when absent).
    pub init_thresh: Option<f64>,
    /// Keyframes counted as warm-up for `init_thresh`.
    pub warmup: usize,
    /// Pyramid levels of the coarse LK (level 0 = 1/8 resolution).
    pub levels: usize,
    /// Gauss-Newton iterations per level.
    pub iters: usize,
    /// LK window radius (coarse pixels).
    pub radius: usize,
    /// Emit the last frame as a keyframe at stop (spec: the last frame is always a keyframe).
    pub last_is_keyframe: bool,
    /// Robustness gate (docs/tracking.md "Robustness"): coarse luma gradient magnitude
    /// (intensity in [0, 1] per coarse pixel) above which a coarse pixel counts as textured.
    pub min_grad: f64,
    /// A frame with fewer than this fraction of textured coarse pixels (black, constant, very
    /// dark) never becomes a keyframe.
    pub min_texture: f64,
    /// A frame whose sharpness (median `8 · fine / coarse` gradient over textured pixels, ~1 for
    /// heavy blur) is below this is too blurred to be a keyframe.
    pub min_sharpness: f64,
    /// A frame whose sharpness is above this is noise (detail far finer than the coarse grid
    /// everywhere; sharp natural frames measure 1.7-3.2 on TUM fr1/rpy, uniform noise ~47).
    pub max_sharpness: f64,
    /// A frame matching fewer than this fraction of the coarse pixels of the last keyframe (LK
    /// residual test) has no usable flow (noise, or the reference is lost): no keyframe.
    pub min_matched: f64,
    /// After this many consecutive well-textured frames that match each other but not the last
    /// keyframe, the latest becomes a keyframe anyway (re-anchoring after lost tracking); the
    /// frontend then relocalises it against its last good keyframe or drops it.
    pub reanchor_after: usize,
    /// A usable frame whose LK matches cover less than this fraction of the coarse grid becomes
    /// a keyframe even when its mean flow is below `thresh`: the mean only counts the pixels that
    /// still match, and under forward motion the fast-moving ones (the near road, the image
    /// border) stop matching first, so the mean stays small while the view has changed a lot.
    /// A fraction of the image, so it transfers across cameras (0 disables it).
    pub min_overlap: f64,
}

impl Default for MotionFilterParams {
    fn default() -> Self {
        MotionFilterParams {
            thresh: 2.4,
            init_thresh: None,
            warmup: 12,
            levels: 3,
            iters: 6,
            radius: 2,
            last_is_keyframe: true,
            min_grad: 0.005,
            min_texture: 0.5,
            min_sharpness: 1.45,
            max_sharpness: 8.0,
            min_matched: 0.01,
            reanchor_after: 2,
            min_overlap: 0.0,
        }
    }
}

pub const INPUTS: &[PortSpec] = &[PortSpec::required("frames", MsgType::Frame)];
pub const OUTPUTS: &[PortSpec] = &[
    PortSpec::required("keyframes", MsgType::Frame),
    PortSpec::optional("motion", MsgType::Scalar),
];

/// A single-channel f32 image.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Gray {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Gray {
    #[inline]
    fn at(&self, x: isize, y: isize) -> f32 {
        let x = x.clamp(0, self.w as isize - 1) as usize;
        let y = y.clamp(0, self.h as isize - 1) as usize;
        self.data[y * self.w + x]
    }

    /// Bilinear sample with clamped borders.
    #[inline]
    fn sample(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (ax, ay) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let a = self.at(xi, yi) * (1.0 - ax) + self.at(xi + 1, yi) * ax;
        let b = self.at(xi, yi + 1) * (1.0 - ax) + self.at(xi + 1, yi + 1) * ax;
        a * (1.0 - ay) + b * ay
    }

    /// 2x2 box downsampling.
    fn half(&self) -> Gray {
        let (w, h) = ((self.w / 2).max(1), (self.h / 2).max(1));
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (sx, sy) = (2 * x as isize, 2 * y as isize);
                data.push(
                    0.25 * (self.at(sx, sy)
                        + self.at(sx + 1, sy)
                        + self.at(sx, sy + 1)
                        + self.at(sx + 1, sy + 1)),
                );
            }
        }
        Gray { w, h, data }
    }
}

/// The coarse (1/8) grey image of an RGB frame, intensities in [0, 1].
pub fn coarse_gray(frame: &Frame) -> Gray {
    let (fw, fh) = (frame.image.width as usize, frame.image.height as usize);
    let (w, h) = (fw / 8, fh / 8);
    let mut data = vec![0.0f32; w * h];
    let px = &frame.image.data;
    for y in 0..h * 8 {
        let row = &px[y * fw * 3..(y * fw + w * 8) * 3];
        let dst = &mut data[(y / 8) * w..(y / 8 + 1) * w];
        for (x, c) in row.chunks_exact(3).enumerate() {
            dst[x / 8] += 0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32;
        }
    }
    let s = 1.0 / (64.0 * 255.0);
    data.iter_mut().for_each(|v| *v *= s);
    Gray { w, h, data }
}

/// Largest mean absolute intensity residual (intensities in [0, 1]) of a pixel counted in the mean.
const MAX_RESIDUAL: f32 = 0.03;

/// `a` and its central-difference gradients `0.5 (a(x+1) - a(x-1))` (border-clamped like
/// [`Gray::at`]) on the grid extended by `pad` pixels on every side, row-major with width
/// `a.w + 2 pad`: the values the LK window reads, computed once per level instead of once per
/// window sample and iteration (same expressions, same bits).
fn padded_with_gradients(a: &Gray, pad: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (pw, ph) = (a.w + 2 * pad, a.h + 2 * pad);
    let (mut v, mut gx, mut gy) = (
        Vec::with_capacity(pw * ph),
        Vec::with_capacity(pw * ph),
        Vec::with_capacity(pw * ph),
    );
    let p = pad as isize;
    for y in 0..ph as isize {
        for x in 0..pw as isize {
            let (xx, yy) = (x - p, y - p);
            v.push(a.at(xx, yy));
            gx.push(0.5 * (a.at(xx + 1, yy) - a.at(xx - 1, yy)));
            gy.push(0.5 * (a.at(xx, yy + 1) - a.at(xx, yy - 1)));
        }
    }
    (v, gx, gy)
}

/// `floor(x)` for finite `x` of magnitude below 2^23 (every such `f32` with a fraction), through
/// an integer truncation instead of the `floorf` call that baseline x86-64 (no SSE4.1) compiles
/// `f32::floor` to. Same value and sign as `x.floor()` (-0.0 stays -0.0); `None` outside that
/// range and for NaN, where the caller falls back to `f32::floor`.
#[inline(always)]
fn floor_small(x: f32) -> Option<(f32, isize)> {
    if x.abs() < 8_388_608.0 {
        let t = x as i32;
        let (t, f) = if (t as f32) > x {
            (t - 1, (t - 1) as f32)
        } else {
            (t, t as f32)
        };
        Some((f.copysign(x), t as isize))
    } else {
        None
    }
}

/// [`Gray::sample`] of one image through a copy padded by `pad` border-clamped pixels on every
/// side: a sample whose four taps lie in the padded grid reads them without clamping (the padded
/// values are those [`Gray::at`] returns there), any other falls back to [`Gray::sample`]. Same
/// expressions in the same order, same bits.
struct PaddedSampler<'a> {
    img: &'a Gray,
    pad: isize,
    /// Padded width and height (pixels).
    pw: isize,
    ph: isize,
    data: Vec<f32>,
}

impl<'a> PaddedSampler<'a> {
    fn new(img: &'a Gray, pad: usize) -> PaddedSampler<'a> {
        let (pw, ph) = (img.w + 2 * pad, img.h + 2 * pad);
        let p = pad as isize;
        let mut data = Vec::with_capacity(pw * ph);
        for y in 0..ph as isize {
            for x in 0..pw as isize {
                data.push(img.at(x - p, y - p));
            }
        }
        PaddedSampler {
            img,
            pad: p,
            pw: pw as isize,
            ph: ph as isize,
            data,
        }
    }

    #[inline(always)]
    fn sample(&self, x: f32, y: f32) -> f32 {
        if let (Some((x0, xi)), Some((y0, yi))) = (floor_small(x), floor_small(y)) {
            let (px, py) = (xi + self.pad, yi + self.pad);
            if px >= 0 && py >= 0 && px + 1 < self.pw && py + 1 < self.ph {
                let (ax, ay) = (x - x0, y - y0);
                let k = (py * self.pw + px) as usize;
                let pw = self.pw as usize;
                let d = &self.data[k..k + pw + 2];
                let a = d[0] * (1.0 - ax) + d[1] * ax;
                let b = d[pw] * (1.0 - ax) + d[pw + 1] * ax;
                return a * (1.0 - ay) + b * ay;
            }
        }
        self.img.sample(x, y)
    }

    /// Calls `visit(dx, dy, sample)` for the `(2r + 1)²` samples at `(x + dx + f0, y + dy + f1)`,
    /// `dy` outer and `dx` inner (the order of the LK sums), each the bits of [`Self::sample`].
    /// The sample columns share their floor and weight along a column (`(x + dx) as f32 + f0`
    /// does not depend on `dy`), so they are computed once per column and row when the whole
    /// window lies in the padded grid.
    #[inline(always)]
    fn window(
        &self,
        x: usize,
        y: usize,
        r: isize,
        f: [f32; 2],
        mut visit: impl FnMut(isize, isize, f32),
    ) {
        const N: usize = 16;
        let n = (2 * r + 1) as usize;
        if n <= N {
            let axis = |c: usize, f: f32, lim: isize, out: &mut [(usize, f32, f32); N]| -> bool {
                for (i, o) in out[..n].iter_mut().enumerate() {
                    let s = (c as isize + i as isize - r) as f32 + f;
                    let Some((s0, si)) = floor_small(s) else {
                        return false;
                    };
                    let p = si + self.pad;
                    if p < 0 || p + 1 >= lim {
                        return false;
                    }
                    let a = s - s0;
                    *o = (p as usize, a, 1.0 - a);
                }
                true
            };
            let mut cx = [(0usize, 0f32, 0f32); N];
            let mut cy = [(0usize, 0f32, 0f32); N];
            if axis(x, f[0], self.pw, &mut cx) && axis(y, f[1], self.ph, &mut cy) {
                let pw = self.pw as usize;
                for (j, &(py, ay, ay1)) in cy[..n].iter().enumerate() {
                    let (r0, r1) = (
                        &self.data[py * pw..(py + 1) * pw],
                        &self.data[(py + 1) * pw..(py + 2) * pw],
                    );
                    for (i, &(px, ax, ax1)) in cx[..n].iter().enumerate() {
                        let a = r0[px] * ax1 + r0[px + 1] * ax;
                        let b = r1[px] * ax1 + r1[px + 1] * ax;
                        visit(i as isize - r, j as isize - r, a * ay1 + b * ay);
                    }
                }
                return;
            }
        }
        for dy in -r..=r {
            for dx in -r..=r {
                let (xx, yy) = (x as isize + dx, y as isize + dy);
                visit(dx, dy, self.sample(xx as f32 + f[0], yy as f32 + f[1]));
            }
        }
    }
}

/// Dense pyramidal LK flow from `a` to `b` (same size); returns the mean flow magnitude (coarse
/// pixels of `a`) over well-conditioned pixels, and their count.
pub fn mean_flow(a: &Gray, b: &Gray, levels: usize, iters: usize, radius: usize) -> (f64, usize) {
    let mut pa = vec![a.clone()];
    let mut pb = vec![b.clone()];
    for _ in 1..levels.max(1) {
        let (na, nb) = (pa[pa.len() - 1].half(), pb[pb.len() - 1].half());
        if na.w < 2 * radius + 2 || na.h < 2 * radius + 2 {
            break;
        }
        pa.push(na);
        pb.push(nb);
    }
    let r = radius as isize;
    let (mut sum, mut cnt) = (0.0f64, 0usize);
    // Per level, a flow field at that level's resolution, upsampled to the next.
    let mut flow: Vec<[f32; 2]> = Vec::new();
    let mut fw = 0usize;
    for l in (0..pa.len()).rev() {
        let (ia, ib) = (&pa[l], &pb[l]);
        let (va, gxa, gya) = padded_with_gradients(ia, radius);
        // Flow steps are clamped to 2 px per iteration: a margin of radius + 8 keeps nearly
        // every sample on the fast path.
        let sb = PaddedSampler::new(ib, radius + 8);
        let pw = ia.w + 2 * radius;
        // Index of window sample (dx, dy) of pixel (x, y) in the padded arrays.
        let at = |x: usize, y: usize, dx: isize, dy: isize| {
            (y as isize + r + dy) as usize * pw + (x as isize + r + dx) as usize
        };
        let mut next = vec![[0.0f32; 2]; ia.w * ia.h];
        for y in 0..ia.h {
            for x in 0..ia.w {
                let init = if flow.is_empty() {
                    [0.0, 0.0]
                } else {
                    let (px, py) = ((x / 2).min(fw - 1), (y / 2).min(flow.len() / fw - 1));
                    let f = flow[py * fw + px];
                    [2.0 * f[0], 2.0 * f[1]]
                };
                // Structure tensor of the template window.
                let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
                for dy in -r..=r {
                    for dx in -r..=r {
                        let k = at(x, y, dx, dy);
                        let (gx, gy) = (gxa[k], gya[k]);
                        sxx += gx * gx;
                        sxy += gx * gy;
                        syy += gy * gy;
                    }
                }
                let det = sxx * syy - sxy * sxy;
                let tr = sxx + syy;
                let min_eig = 0.5 * (tr - ((sxx - syy).powi(2) + 4.0 * sxy * sxy).sqrt());
                let mut f = init;
                if min_eig > 1e-5 && det > 0.0 {
                    for _ in 0..iters {
                        let (mut bx, mut by) = (0.0f32, 0.0f32);
                        sb.window(x, y, r, f, |dx, dy, s| {
                            let k = at(x, y, dx, dy);
                            let e = s - va[k];
                            bx += gxa[k] * e;
                            by += gya[k] * e;
                        });
                        let du = -(syy * bx - sxy * by) / det;
                        let dv = -(sxx * by - sxy * bx) / det;
                        f[0] += du.clamp(-2.0, 2.0);
                        f[1] += dv.clamp(-2.0, 2.0);
                        if du * du + dv * dv < 1e-4 {
                            break;
                        }
                    }
                    if l == 0 {
                        // Keep pixels that stay inside the image and match well (robust mean).
                        let (tx, ty) = (x as f32 + f[0], y as f32 + f[1]);
                        let inside = tx >= 0.0
                            && ty >= 0.0
                            && tx <= (ia.w - 1) as f32
                            && ty <= (ia.h - 1) as f32;
                        let mut sad = 0.0f32;
                        sb.window(x, y, r, f, |dx, dy, s| {
                            sad += (s - va[at(x, y, dx, dy)]).abs();
                        });
                        let n = ((2 * r + 1) * (2 * r + 1)) as f32;
                        if inside && sad / n < MAX_RESIDUAL {
                            sum += ((f[0] * f[0] + f[1] * f[1]) as f64).sqrt();
                            cnt += 1;
                        }
                    }
                }
                next[y * ia.w + x] = f;
            }
        }
        flow = next;
        fw = ia.w;
    }
    if cnt == 0 {
        (0.0, 0)
    } else {
        (sum / cnt as f64, cnt)
    }
}

#[cfg(test)]
/// The original per-sample formulation of [`mean_flow`] (test reference: same bits).
pub fn mean_flow_reference(
    a: &Gray,
    b: &Gray,
    levels: usize,
    iters: usize,
    radius: usize,
) -> (f64, usize) {
    let mut pa = vec![a.clone()];
    let mut pb = vec![b.clone()];
    for _ in 1..levels.max(1) {
        let (na, nb) = (pa[pa.len() - 1].half(), pb[pb.len() - 1].half());
        if na.w < 2 * radius + 2 || na.h < 2 * radius + 2 {
            break;
        }
        pa.push(na);
        pb.push(nb);
    }
    let r = radius as isize;
    let (mut sum, mut cnt) = (0.0f64, 0usize);
    // Per level, a flow field at that level's resolution, upsampled to the next.
    let mut flow: Vec<[f32; 2]> = Vec::new();
    let mut fw = 0usize;
    for l in (0..pa.len()).rev() {
        let (ia, ib) = (&pa[l], &pb[l]);
        let mut next = vec![[0.0f32; 2]; ia.w * ia.h];
        for y in 0..ia.h {
            for x in 0..ia.w {
                let init = if flow.is_empty() {
                    [0.0, 0.0]
                } else {
                    let (px, py) = ((x / 2).min(fw - 1), (y / 2).min(flow.len() / fw - 1));
                    let f = flow[py * fw + px];
                    [2.0 * f[0], 2.0 * f[1]]
                };
                // Structure tensor of the template window.
                let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (xx, yy) = (x as isize + dx, y as isize + dy);
                        let gx = 0.5 * (ia.at(xx + 1, yy) - ia.at(xx - 1, yy));
                        let gy = 0.5 * (ia.at(xx, yy + 1) - ia.at(xx, yy - 1));
                        sxx += gx * gx;
                        sxy += gx * gy;
                        syy += gy * gy;
                    }
                }
                let det = sxx * syy - sxy * sxy;
                let tr = sxx + syy;
                let min_eig = 0.5 * (tr - ((sxx - syy).powi(2) + 4.0 * sxy * sxy).sqrt());
                let mut f = init;
                if min_eig > 1e-5 && det > 0.0 {
                    for _ in 0..iters {
                        let (mut bx, mut by) = (0.0f32, 0.0f32);
                        for dy in -r..=r {
                            for dx in -r..=r {
                                let (xx, yy) = (x as isize + dx, y as isize + dy);
                                let gx = 0.5 * (ia.at(xx + 1, yy) - ia.at(xx - 1, yy));
                                let gy = 0.5 * (ia.at(xx, yy + 1) - ia.at(xx, yy - 1));
                                let e =
                                    ib.sample(xx as f32 + f[0], yy as f32 + f[1]) - ia.at(xx, yy);
                                bx += gx * e;
                                by += gy * e;
                            }
                        }
                        let du = -(syy * bx - sxy * by) / det;
                        let dv = -(sxx * by - sxy * bx) / det;
                        f[0] += du.clamp(-2.0, 2.0);
                        f[1] += dv.clamp(-2.0, 2.0);
                        if du * du + dv * dv < 1e-4 {
                            break;
                        }
                    }
                    if l == 0 {
                        // Keep pixels that stay inside the image and match well (robust mean).
                        let (tx, ty) = (x as f32 + f[0], y as f32 + f[1]);
                        let inside = tx >= 0.0
                            && ty >= 0.0
                            && tx <= (ia.w - 1) as f32
                            && ty <= (ia.h - 1) as f32;
                        let mut sad = 0.0f32;
                        for dy in -r..=r {
                            for dx in -r..=r {
                                let (xx, yy) = (x as isize + dx, y as isize + dy);
                                sad += (ib.sample(xx as f32 + f[0], yy as f32 + f[1])
                                    - ia.at(xx, yy))
                                .abs();
                            }
                        }
                        let n = ((2 * r + 1) * (2 * r + 1)) as f32;
                        if inside && sad / n < MAX_RESIDUAL {
                            sum += ((f[0] * f[0] + f[1] * f[1]) as f64).sqrt();
                            cnt += 1;
                        }
                    }
                }
                next[y * ia.w + x] = f;
            }
        }
        flow = next;
        fw = ia.w;
    }
    if cnt == 0 {
        (0.0, 0)
    } else {
        (sum / cnt as f64, cnt)
    }
}

/// A run of consecutive unusable frames (first, last frame index; counts per cause).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct BadRun {
    first: u64,
    last: u64,
    textureless: u64,
    blurred: u64,
    noisy: u64,
    unmatched: u64,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct MfState {
    reference: Option<Gray>,
    /// Frame index of the reference (last keyframe).
    reference_frame: u64,
    keyframes: u64,
    /// The latest usable frame that was not a keyframe (emitted at stop as the last frame).
    pending: Option<Message>,
    /// The open run of unusable frames.
    bad: Option<BadRun>,
    /// Previous frame's coarse image when it was textured and sharp but did not match the
    /// reference, and how many such frames in a row matched their predecessor.
    unmatched_prev: Option<Gray>,
    unmatched_streak: usize,
    /// Frames skipped as unusable over the run.
    skipped: u64,
}

/// Why a frame is unusable.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Unusable {
    Textureless,
    Blurred,
    Noisy,
    Unmatched,
}

impl MotionFilter {
    fn mark_bad(&mut self, frame: u64, why: Unusable) {
        let r = self.st.bad.get_or_insert(BadRun {
            first: frame,
            last: frame,
            ..BadRun::default()
        });
        r.last = frame;
        match why {
            Unusable::Textureless => r.textureless += 1,
            Unusable::Blurred => r.blurred += 1,
            Unusable::Noisy => r.noisy += 1,
            Unusable::Unmatched => r.unmatched += 1,
        }
        self.st.skipped += 1;
    }

    /// Closes the open run of unusable frames with a warning naming its frames.
    fn close_bad(&mut self, ctx: &mut Ctx) {
        if let Some(r) = self.st.bad.take() {
            ctx.warn(format!(
                "frames {}-{}: {} unusable frames (textureless {}, blurred {}, noise {}, no flow match {}), no keyframe taken; their poses are interpolated",
                r.first,
                r.last,
                r.last - r.first + 1,
                r.textureless,
                r.blurred,
                r.noisy,
                r.unmatched
            ));
        }
    }
}

/// The motion-filter actor.
#[derive(Debug)]
pub struct MotionFilter {
    p: MotionFilterParams,
    st: MfState,
}

impl MotionFilter {
    pub fn new(p: MotionFilterParams) -> MotionFilter {
        MotionFilter {
            p,
            st: MfState::default(),
        }
    }

    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: MotionFilterParams = parse_params(table)?;
        if !(p.thresh.is_finite() && p.thresh >= 0.0) {
            return Err(ParamError::new(
                Some("thresh"),
                "must be a finite value >= 0",
            ));
        }
        if p.radius == 0 || p.levels == 0 {
            return Err(ParamError::new(
                Some("radius"),
                "radius and levels must be >= 1",
            ));
        }
        Ok(Box::new(MotionFilter::new(p)))
    }
}

impl Actor for MotionFilter {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::Frame(frame) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected Frame, got {}", msg.payload.msg_type()),
            ));
        };
        let img = &frame.image;
        if img.width < 32
            || img.height < 32
            || img.data.len() != (img.width * img.height * 3) as usize
        {
            return Err(ActorError::input(
                port,
                format!(
                    "frame {}: image {}x{} with {} bytes",
                    msg.meta.frame,
                    img.width,
                    img.height,
                    img.data.len()
                ),
            ));
        }
        let g = coarse_gray(frame);
        if let Some(r) = &self.st.reference
            && (r.w != g.w || r.h != g.h)
        {
            return Err(ActorError::input(
                port,
                format!("frame {}: image size changed", msg.meta.frame),
            ));
        }
        let q = frame_quality(frame, &g, self.p.min_grad as f32);
        let mut why = if (q.textured as f64) < self.p.min_texture {
            Some(Unusable::Textureless)
        } else if (q.sharpness as f64) < self.p.min_sharpness {
            Some(Unusable::Blurred)
        } else if (q.sharpness as f64) > self.p.max_sharpness {
            Some(Unusable::Noisy)
        } else {
            None
        };
        let mut reanchor = false;
        let mut overlap = 1.0;
        let m = match (&self.st.reference, why) {
            (_, Some(_)) => 0.0,
            (None, None) => f64::INFINITY,
            (Some(r), None) => {
                let (m, cnt) = mean_flow(r, &g, self.p.levels, self.p.iters, self.p.radius);
                let matched = cnt as f64 / (g.w * g.h).max(1) as f64;
                overlap = matched;
                if matched < self.p.min_matched {
                    why = Some(Unusable::Unmatched);
                    // Consecutive frames that agree with each other but not with the reference:
                    // the scene is fine, the reference is lost.
                    let agrees = self.st.unmatched_prev.as_ref().is_some_and(|p| {
                        let (_, c) = mean_flow(p, &g, self.p.levels, self.p.iters, self.p.radius);
                        c as f64 / (g.w * g.h).max(1) as f64 >= self.p.min_matched
                    });
                    self.st.unmatched_streak = if agrees {
                        self.st.unmatched_streak + 1
                    } else {
                        0
                    };
                    self.st.unmatched_prev = Some(g.clone());
                    if self.p.reanchor_after > 0
                        && self.st.unmatched_streak >= self.p.reanchor_after
                    {
                        reanchor = true;
                        why = None;
                    }
                }
                m
            }
        };
        let streak = self.st.unmatched_streak;
        if why.is_none() {
            self.st.unmatched_prev = None;
            self.st.unmatched_streak = 0;
        }
        let th = if self.st.keyframes < self.p.warmup as u64 {
            self.p.init_thresh.unwrap_or(self.p.thresh)
        } else {
            self.p.thresh
        };
        ctx.emit(
            "motion",
            &msg.meta,
            Payload::Scalar(if m.is_finite() { m } else { 0.0 }),
        )?;
        if let Some(w) = why {
            self.mark_bad(msg.meta.frame, w);
            return Ok(());
        }
        self.close_bad(ctx);
        if reanchor {
            ctx.warn(format!(
                "frame {}: {} textured frames in a row do not match the last keyframe (frame {}); re-anchored on this frame",
                msg.meta.frame,
                streak + 1,
                self.st.reference_frame
            ));
        }
        if m > th || reanchor || overlap < self.p.min_overlap {
            ctx.emit("keyframes", &msg.meta, Payload::Frame(Arc::clone(frame)))?;
            self.st.reference = Some(g);
            self.st.reference_frame = msg.meta.frame;
            self.st.keyframes += 1;
            self.st.pending = None;
        } else {
            self.st.pending = Some(msg.clone());
        }
        Ok(())
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.close_bad(ctx);
        if self.st.skipped > 0 {
            ctx.warn(format!(
                "tracking.motion_filter: {} unusable frames skipped in total",
                self.st.skipped
            ));
        }
        if self.p.last_is_keyframe
            && let Some(m) = self.st.pending.take()
        {
            ctx.emit("keyframes", &m.meta, m.payload.clone())?;
            self.st.keyframes += 1;
        }
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
#[path = "motion_filter_tests.rs"]
mod tests;
