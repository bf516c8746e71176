//! `tracking.motion_filter`: keyframe selection (spec §3.2 with the classical replacement of §5.6).
//!
//! Each frame is reduced to a coarse grey image (1/8 resolution, box average of luma), and a dense
//! pyramidal Lucas-Kanade flow from the last keyframe's coarse image is estimated. `m_t` is the
//! mean flow magnitude in coarse pixels over the pixels whose LK system is well conditioned. A frame
//! becomes a keyframe when `m_t > thresh` (or `init_thresh` before `warmup` keyframes), the first
//! frame always, and the last frame at `stop()`. Frames without texture yield `m_t = 0` (no
//! keyframe). This built-in flow is used until the dense flow of `kernels/flow` lands.

use std::sync::Arc;

use hislam_msgs::{Frame, Message, MsgType, Payload};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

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
                                let e = ib.sample(xx as f32 + f[0], yy as f32 + f[1]) - ia.at(xx, yy);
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
                        sum += ((f[0] * f[0] + f[1] * f[1]) as f64).sqrt();
                        cnt += 1;
                    }
                }
                next[y * ia.w + x] = f;
            }
        }
        flow = next;
        fw = ia.w;
    }
    if cnt == 0 { (0.0, 0) } else { (sum / cnt as f64, cnt) }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct MfState {
    reference: Option<Gray>,
    keyframes: u64,
    /// The latest frame that was not a keyframe (emitted at stop as the last frame).
    pending: Option<Message>,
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
            return Err(ParamError::new(Some("thresh"), "must be a finite value >= 0"));
        }
        if p.radius == 0 || p.levels == 0 {
            return Err(ParamError::new(Some("radius"), "radius and levels must be >= 1"));
        }
        Ok(Box::new(MotionFilter::new(p)))
    }
}

impl Actor for MotionFilter {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::Frame(frame) = &msg.payload else {
            return Err(ActorError::input(port, format!("expected Frame, got {}", msg.payload.msg_type())));
        };
        let img = &frame.image;
        if img.width < 32 || img.height < 32 || img.data.len() != (img.width * img.height * 3) as usize {
            return Err(ActorError::input(
                port,
                format!("frame {}: image {}x{} with {} bytes", msg.meta.frame, img.width, img.height, img.data.len()),
            ));
        }
        let g = coarse_gray(frame);
        let m = match &self.st.reference {
            None => f64::INFINITY,
            Some(r) if r.w != g.w || r.h != g.h => {
                return Err(ActorError::input(port, format!("frame {}: image size changed", msg.meta.frame)));
            }
            Some(r) => mean_flow(r, &g, self.p.levels, self.p.iters, self.p.radius).0,
        };
        let th = if self.st.keyframes < self.p.warmup as u64 {
            self.p.init_thresh.unwrap_or(self.p.thresh)
        } else {
            self.p.thresh
        };
        ctx.emit("motion", &msg.meta, Payload::Scalar(if m.is_finite() { m } else { 0.0 }))?;
        if m > th {
            ctx.emit("keyframes", &msg.meta, Payload::Frame(Arc::clone(frame)))?;
            self.st.reference = Some(g);
            self.st.keyframes += 1;
            self.st.pending = None;
        } else {
            self.st.pending = Some(msg.clone());
        }
        Ok(())
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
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
