//! `prior.sensor_depth`: the dataset's depth images as the depth prior (RGB-D mode).
//!
//! Inputs: `depth: Depth` (metres, 0 = invalid, aligned with the frames the tracker sees: wire it
//! from `pre.depth`, which undistorts and resizes depth like the images), `requests:
//! PriorRequest`. Output `replies: PriorReply`, one per request, in request order:
//! [`PriorKind::MetricDepth`] (or, with `distort`, [`PriorKind::RelativeDepth`]) at the depth
//! image's resolution. A request whose frame has no depth image (the dataset has none for it)
//! gets an empty reply and a warning; the keyframe proceeds without a prior.
//!
//! `distort = true` turns the sensor depth into a stand-in with the errors of a monocular prior,
//! for tests and benchmarks of the alignment (JDSA): per keyframe, from the run's seeded random
//! source, depth `z' = g · f(x, y) · (1 + σ n) · z` with a global scale `g` (log-uniform in
//! `[1/global, global]`), a smooth field `f` (bilinear between 3x3 control values uniform in
//! `1 ± field`: not representable by JDSA's 2x2 grid, only approximated), Gaussian noise `n`
//! of relative size `σ = noise`, and `holes` (a fraction of the image) in 16x16 blocks set to
//! unknown. It is named for what it is: sensor depth made worse, not a monocular network.
//!
//! Memory: depth images are kept from their arrival until a request for a later frame is
//! answered (the frames between keyframes), so it is bounded by how far the source runs ahead.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

use hislam_msgs::{F32s, ImageF32, Message, Meta, MsgType, Payload, PriorKind, PriorReply};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use rand::Rng;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::no_prior;

/// Params of `prior.sensor_depth`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SensorDepthParams {
    /// Make the depth a stand-in for a monocular prior (see the module docs).
    pub distort: bool,
    /// With `distort`: amplitude of the smooth scale field (0.2: ±20 %).
    pub field: f64,
    /// With `distort`: relative Gaussian noise per pixel.
    pub noise: f64,
    /// With `distort`: fraction of the image in holes (16x16 blocks).
    pub holes: f64,
    /// With `distort`: the global scale is log-uniform in `[1/global, global]` (1: none).
    pub global: f64,
}

impl Default for SensorDepthParams {
    fn default() -> Self {
        SensorDepthParams {
            distort: false,
            field: 0.2,
            noise: 0.02,
            holes: 0.05,
            global: 2.0,
        }
    }
}

/// Inputs and outputs of `prior.sensor_depth`.
pub const INPUTS: &[PortSpec] = &[
    PortSpec::required("depth", MsgType::Depth),
    PortSpec::required("requests", MsgType::PriorRequest),
];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::required("replies", MsgType::PriorReply)];

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct State {
    /// Depth images by frame, not yet requested.
    depth: BTreeMap<u64, Arc<ImageF32>>,
    /// The newest frame whose depth arrived.
    newest: Option<u64>,
    /// Requests waiting for their frame's depth, in arrival order (meta, frame).
    pending: VecDeque<(Meta, u64)>,
    /// Replies sent, and those without depth.
    replied: u64,
    missing: u64,
    /// `flush` seen: no more depth comes.
    ended: bool,
}

/// The `prior.sensor_depth` actor.
pub struct SensorDepth {
    p: SensorDepthParams,
    st: State,
}

impl SensorDepth {
    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: SensorDepthParams = parse_params(table)?;
        for (key, v, lo, hi) in [
            ("field", p.field, 0.0, 0.9),
            ("noise", p.noise, 0.0, 1.0),
            ("holes", p.holes, 0.0, 0.9),
            ("global", p.global, 1.0, 100.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(ParamError::new(
                    Some(key),
                    format!("must be in [{lo}, {hi}], got {v}"),
                ));
            }
        }
        Ok(Box::new(SensorDepth {
            p,
            st: State::default(),
        }))
    }

    /// Answers the pending requests whose depth has arrived (or is known to be missing: a later
    /// frame's depth arrived, or `end`), in request order.
    fn answer(&mut self, ctx: &mut Ctx, end: bool) -> Result<(), ActorError> {
        while let Some(&(meta, frame)) = self.st.pending.front() {
            let reply = match self.st.depth.get(&frame) {
                Some(d) if d.width == 0 || d.height == 0 => {
                    self.st.missing += 1;
                    ctx.warn(format!(
                        "{}: the dataset has no depth image for keyframe frame {frame}; it proceeds without a prior",
                        ctx.actor_id()
                    ));
                    no_prior(frame)
                }
                Some(d) => {
                    let d = d.clone();
                    self.reply(frame, &d, ctx)
                }
                None if end || self.st.ended || self.st.newest.is_some_and(|n| n > frame) => {
                    self.st.missing += 1;
                    ctx.warn(format!(
                        "{}: no depth image for keyframe frame {frame}; it proceeds without a prior",
                        ctx.actor_id()
                    ));
                    no_prior(frame)
                }
                None => return Ok(()),
            };
            self.st.pending.pop_front();
            // Depth of earlier frames is no longer needed (requests come in frame order).
            self.st.depth.retain(|&f, _| f > frame);
            self.st.replied += 1;
            ctx.emit("replies", &meta, Payload::PriorReply(Arc::new(reply)))?;
        }
        Ok(())
    }

    fn reply(&self, frame: u64, d: &ImageF32, ctx: &mut Ctx) -> PriorReply {
        if !self.p.distort {
            return PriorReply {
                frame,
                kind: PriorKind::MetricDepth,
                depth: d.clone(),
                normals: F32s::new(),
                confidence: F32s::new(),
            };
        }
        let (w, h) = (d.width as usize, d.height as usize);
        let rng = ctx.rng();
        let lg = self.p.global.ln();
        let g = if lg > 0.0 {
            rng.random_range(-lg..=lg).exp()
        } else {
            1.0
        };
        let mut ctl = [[1.0f64; 3]; 3];
        for row in &mut ctl {
            for c in row.iter_mut() {
                *c = 1.0 + self.p.field * rng.random_range(-1.0..=1.0);
            }
        }
        let mut out: Vec<f32> = Vec::with_capacity(w * h);
        for y in 0..h {
            let fy = if h > 1 {
                2.0 * y as f64 / (h - 1) as f64
            } else {
                0.0
            };
            let (r0, ty) = ((fy.floor() as usize).min(1), fy - (fy.floor()).min(1.0));
            for x in 0..w {
                let fx = if w > 1 {
                    2.0 * x as f64 / (w - 1) as f64
                } else {
                    0.0
                };
                let (c0, tx) = ((fx.floor() as usize).min(1), fx - (fx.floor()).min(1.0));
                let f = (1.0 - ty) * ((1.0 - tx) * ctl[r0][c0] + tx * ctl[r0][c0 + 1])
                    + ty * ((1.0 - tx) * ctl[r0 + 1][c0] + tx * ctl[r0 + 1][c0 + 1]);
                // Box-Muller: two uniforms per pixel, always drawn (fixed random sequence).
                let (u1, u2): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
                let n = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                let z = d.data[y * w + x] as f64;
                let v = if z.is_finite() && z > 0.0 {
                    (g * f * (1.0 + self.p.noise * n) * z).max(0.0) as f32
                } else {
                    0.0
                };
                out.push(v);
            }
        }
        let blocks = (self.p.holes * (w * h) as f64 / 256.0).round() as usize;
        for _ in 0..blocks {
            let (bx, by) = (rng.random_range(0..w.max(1)), rng.random_range(0..h.max(1)));
            for y in by..(by + 16).min(h) {
                for x in bx..(bx + 16).min(w) {
                    out[y * w + x] = 0.0;
                }
            }
        }
        PriorReply {
            frame,
            kind: PriorKind::RelativeDepth,
            depth: ImageF32 {
                width: d.width,
                height: d.height,
                data: out.into(),
            },
            normals: F32s::new(),
            confidence: F32s::new(),
        }
    }
}

impl Actor for SensorDepth {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        match (port, &msg.payload) {
            ("depth", Payload::Depth(d)) => {
                if d.data.len() != d.width as usize * d.height as usize {
                    return Err(ActorError::input(
                        port,
                        format!(
                            "frame {}: depth {}x{} holds {} values",
                            msg.meta.frame,
                            d.width,
                            d.height,
                            d.data.len()
                        ),
                    ));
                }
                let f = msg.meta.frame;
                // Depth of frames before the oldest pending request is never asked for again.
                let oldest = self.st.pending.front().map(|p| p.1);
                if oldest.is_none_or(|o| f >= o) {
                    self.st.depth.insert(f, d.clone());
                }
                self.st.newest = Some(self.st.newest.map_or(f, |n| n.max(f)));
            }
            ("requests", Payload::PriorRequest(r)) => {
                self.st.pending.push_back((msg.meta, r.frame));
            }
            _ => {
                return Err(ActorError::input(
                    port,
                    format!("unexpected {} message", msg.payload.msg_type()),
                ));
            }
        }
        self.answer(ctx, false)
    }

    fn flush(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.st.ended = true;
        self.answer(ctx, true)
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.answer(ctx, true)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}
