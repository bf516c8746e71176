//! `tracking.frontend`: keyframe buffer, factor graph, initialisation and the per-keyframe local
//! update of DROID-SLAM / HI-SLAM2 (spec §6.8, §6.9). The flow operator is, by default in
//! `graph.toml`, a separate `tracking.flow` actor (`flow = "actor"`): each operator call is a
//! [`FlowRequest`](hislam_msgs::FlowRequest) on `flow_requests` and the frontend continues when every shard's
//! [`FlowReply`](hislam_msgs::FlowReply) has come back on `flow_replies` (a `feedback = true` edge). `flow = "classical"`
//! calls the same operator in-process through the [`Correspondence`] trait (same numbers). Dense
//! BA is, the same way, a separate `tracking.ba` actor (`ba = "actor"`: a [`BaRequest`](hislam_msgs::BaRequest) on
//! `ba_requests`, the [`BaReply`](hislam_msgs::BaReply) on `ba_replies`) or an in-process [`BundleAdjuster`]
//! (`ba = "kernel"` / `"reference"`, same numbers). The frontend keeps the factor graph either way.
//!
//! The frontend is a state machine: keyframes that arrive while a request (flow or BA) is
//! outstanding are queued and taken in arrival order once it is idle, so its outputs do not
//! depend on how its two input ports interleave (record/replay stays exact with the threaded
//! executor). This file holds the machine (its steps are [`Then`]); the child modules hold its
//! parts: `params` and `state` (serialised by snapshots), `slots` (a new keyframe's slot and the
//! graph's edges), `requests` (operator calls and BA solves, in-process or to the actors),
//! `priors` (depth priors and JDSA's alignment), `global_ba` (end of stream) and `loop_closure`.
//!
//! Poses inside are world-to-camera `T_cw`; emitted poses are `T_wc`. Inverse depths are per
//! coarse pixel (1/8 resolution) in the run's normalised scale (mean inverse depth
//! `1 / scale_multiplier` right after initialisation).

use std::sync::Arc;

use hislam_geom::Se3;
use hislam_msgs::{
    Camera, ImageF32, Keyframe, KeyframeStatus, Message, MsgType, Payload, PoseStamped,
};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};

use super::ba::{BaProblem, BundleAdjuster};
use super::graph::{Grid, Slot, covisibility, frame_distance, mean};
use super::operator::Correspondence;
use super::pose;
use super::robust::{edge_health, ranges_text};

mod global_ba;
#[path = "loop_closure.rs"]
pub mod loop_closure;
mod params;
pub mod post_keyframes;
mod priors;
mod requests;
mod segments;
mod slots;
mod state;
#[cfg(test)]
mod tests;

pub use params::FrontendParams;
pub use state::{BaOutstanding, FrontendState, Loop, Outstanding, Then};

/// Where the frontend's BA solver lives.
enum BaMode {
    /// Called in-process.
    Local(Box<dyn BundleAdjuster>),
    /// A `tracking.ba` actor over `ba_requests` / `ba_replies`.
    Actor,
}

/// Where the frontend's flow operator lives.
enum FlowMode {
    /// Called in-process.
    Local(Box<dyn Correspondence>),
    /// `tracking.flow` actors over `flow_requests` / `flow_replies`.
    Actors { shards: usize },
}

/// Inputs and outputs of `tracking.frontend`.
pub const INPUTS: &[PortSpec] = &[
    PortSpec::required("keyframes", MsgType::Frame),
    PortSpec::optional("flow_replies", MsgType::FlowReply),
    PortSpec::optional("ba_replies", MsgType::BaReply),
    PortSpec::optional("prior_replies", MsgType::PriorReply),
    PortSpec::optional("loop_candidates", MsgType::LoopCandidates),
    PortSpec::optional("pgba_replies", MsgType::PgbaReply),
    PortSpec::optional("frames", MsgType::Frame),
];
pub const OUTPUTS: &[PortSpec] = &[
    PortSpec::optional("poses", MsgType::Pose),
    PortSpec::optional("keyframes", MsgType::Keyframe),
    PortSpec::optional("flow_requests", MsgType::FlowRequest),
    PortSpec::optional("ba_requests", MsgType::BaRequest),
    PortSpec::optional("prior_requests", MsgType::PriorRequest),
    PortSpec::optional("loop_queries", MsgType::LoopQuery),
    PortSpec::optional("pgba_requests", MsgType::PgbaRequest),
    PortSpec::optional("post_frames", MsgType::Frame),
    PortSpec::optional("aligned_priors", MsgType::Keyframe),
];

/// The frontend actor.
pub struct Frontend {
    p: FrontendParams,
    st: FrontendState,
    flow: FlowMode,
    ba: BaMode,
    // Scratch buffers (not state).
    coords: Vec<f32>,
    prob: BaProblem,
    /// The image pyramid of the newest keyframe (frame index), for the rotation prior.
    pyramids: Option<(u64, hislam_flow::Pyramid)>,
}

impl Frontend {
    /// Frame index and time of validity (ns) of the newest keyframe slot, which requests to
    /// the flow and BA actors carry as their metadata; `(0, 0)` with no slot.
    fn newest_stamp(&self) -> (u64, i64) {
        self.st
            .slots
            .last()
            .map_or((0, 0), |s| (s.frame, s.stamp_ns))
    }

    /// A frontend with an explicit operator and solver (tests, alternative operators).
    pub fn with_parts(
        p: FrontendParams,
        flow: Box<dyn Correspondence>,
        ba: Box<dyn BundleAdjuster>,
    ) -> Frontend {
        Frontend::new(p, FlowMode::Local(flow), BaMode::Local(ba))
    }

    fn new(p: FrontendParams, flow: FlowMode, ba: BaMode) -> Frontend {
        Frontend {
            p,
            st: FrontendState::default(),
            flow,
            ba,
            coords: Vec::new(),
            prob: BaProblem::default(),
            pyramids: None,
        }
    }

    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: FrontendParams = parse_params(table)?;
        for (key, value, known) in [
            (
                "motion_model",
                &p.motion_model,
                &["constant_velocity", "constant_position"][..],
            ),
            ("depth_init", &p.depth_init, &["warp", "mean"][..]),
            (
                "rotation_prior",
                &p.rotation_prior,
                &["image", "motion"][..],
            ),
            (
                "init_bootstrap",
                &p.init_bootstrap,
                &["two_view", "none"][..],
            ),
            ("prior", &p.prior, &["none", "actor"][..]),
            ("loop_closure", &p.loop_closure, &["none", "actor"][..]),
            ("prior_align", &p.prior_align, super::prior::ALIGN_NAMES),
            ("global_ba", &p.global_ba, &["none", "end"][..]),
            ("post_keyframes", &p.post_keyframes, &["none", "end"][..]),
        ] {
            if !known.contains(&value.as_str()) {
                return Err(ParamError::new(
                    Some(key),
                    format!("unknown value `{value}` (known: {})", known.join(", ")),
                ));
            }
        }
        if !(0.0..=1.0).contains(&p.init_min_translated) {
            return Err(ParamError::new(
                Some("init_min_translated"),
                "must be a fraction in [0, 1]",
            ));
        }
        if p.post_keyframes != "none" && p.global_ba == "none" {
            return Err(ParamError::new(
                Some("post_keyframes"),
                "needs `global_ba = \"end\"` (the inserted keyframes' poses and depths come from it)",
            ));
        }
        if !(p.post_covis.is_finite() && p.post_covis > 0.0 && p.post_covis < 1.0) {
            return Err(ParamError::new(
                Some("post_covis"),
                "must be a fraction of the image in (0, 1)",
            ));
        }
        if !(p.post_max_fraction.is_finite() && p.post_max_fraction >= 0.0) {
            return Err(ParamError::new(
                Some("post_max_fraction"),
                "must be a finite value >= 0",
            ));
        }
        if !(p.huber.is_finite() && p.huber >= 0.0) {
            return Err(ParamError::new(
                Some("huber"),
                "must be a finite value >= 0 (coarse px; 0 turns it off)",
            ));
        }
        if !(p.prior_alpha.is_finite() && p.prior_alpha > 0.0) {
            return Err(ParamError::new(
                Some("prior_alpha"),
                "must be a finite value > 0",
            ));
        }
        if !(0.0..=1.0).contains(&p.prior_min_confidence) {
            return Err(ParamError::new(
                Some("prior_min_confidence"),
                "must be in [0, 1]",
            ));
        }
        if !(p.max_extrapolation.is_finite() && p.max_extrapolation >= 0.0) {
            return Err(ParamError::new(
                Some("max_extrapolation"),
                "must be a finite value >= 0",
            ));
        }
        let ba = if p.ba == "actor" {
            BaMode::Actor
        } else {
            BaMode::Local(super::make_ba(&p.ba).map_err(|e| {
                ParamError::new(
                    Some("ba"),
                    format!("{} (or `actor`: a tracking.ba actor)", e.message),
                )
            })?)
        };
        let flow = if p.flow == "actor" {
            if p.flow_shards == 0 {
                return Err(ParamError::new(Some("flow_shards"), "must be at least 1"));
            }
            FlowMode::Actors {
                shards: p.flow_shards,
            }
        } else {
            FlowMode::Local(super::make_operator(&p.flow).map_err(|e| {
                ParamError::new(
                    Some("flow"),
                    format!("{} (or `actor`: tracking.flow actors)", e.message),
                )
            })?)
        };
        Ok(Box::new(Frontend::new(p, flow, ba)))
    }

    /// The same frontend with its BA solver replaced by a `tracking.ba` actor (requests on
    /// `ba_requests`, replies on `ba_replies`).
    pub fn with_ba_actor(mut self) -> Frontend {
        self.ba = BaMode::Actor;
        self
    }

    /// A frontend whose flow operator is `shards` `tracking.flow` actors.
    pub fn with_flow_actors(
        p: FrontendParams,
        shards: usize,
        ba: Box<dyn BundleAdjuster>,
    ) -> Frontend {
        Frontend::new(
            p,
            FlowMode::Actors {
                shards: shards.max(1),
            },
            BaMode::Local(ba),
        )
    }

    /// The current state (tests and diagnostics).
    pub fn state(&self) -> &FrontendState {
        &self.st
    }

    fn grid(&self) -> Result<Grid, ActorError> {
        self.st
            .grid
            .ok_or_else(|| ActorError::failed("frontend has no camera yet"))
    }

    /// Removes slot `r`, dropping its edges (not stored) and re-indexing the others.
    fn remove_slot(&mut self, r: usize) -> Slot {
        let slot = self.st.slots.remove(r);
        self.forget_frame(slot.frame);
        for set in [&mut self.st.active, &mut self.st.inactive] {
            set.retain(|e| e.i != r && e.j != r);
            for e in set.iter_mut() {
                if e.i > r {
                    e.i -= 1;
                }
                if e.j > r {
                    e.j -= 1;
                }
            }
        }
        slot
    }

    /// Schedules `calls` (operator call, BA) pairs, then `then`.
    fn iterate(&mut self, calls: usize, t0: usize, use_inactive: bool, then: Then) {
        self.st.iter = Some(Loop {
            left: calls,
            calls,
            t0,
            use_inactive,
            then,
        });
    }

    /// Runs until the frontend awaits flow or BA replies or has nothing left to do: the current loop,
    /// then queued keyframes in arrival order, then the end-of-input work.
    fn pump(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        loop {
            if self.waiting() {
                return Ok(());
            }
            if let Some(lp) = self.st.iter {
                if lp.left == 0 {
                    self.st.iter = None;
                    self.then(lp.then, ctx)?;
                } else if !self.operator_call(ctx)? {
                    self.finish_call(ctx)?;
                }
                continue;
            }
            if let Some(front) = self.st.queue.front()
                && self.st.prior_pending.contains(&front.meta.frame)
            {
                // The keyframe waits for its prior (bit-identical runs whatever the timing).
                return Ok(());
            }
            if let Some(msg) = self.st.queue.pop_front() {
                self.begin_keyframe(&msg, ctx)?;
                continue;
            }
            if self.st.ended && !self.st.end_started {
                self.st.end_started = true;
                self.begin_end(ctx)?;
                continue;
            }
            return Ok(());
        }
    }

    /// The BA half of a loop step, once the operator call completed. With a BA actor the step
    /// ends when its reply comes ([`Frontend::end_call`]).
    fn finish_call(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Some(lp) = self.st.iter else {
            return Err(ActorError::failed("flow results outside an iteration"));
        };
        // The bootstrap's operator call is followed by the two-view fit, not BA.
        if matches!(lp.then, Then::Boot | Then::LoopCheck)
            || !self.bundle_adjust(lp.t0, lp.use_inactive, ctx)?
        {
            self.end_call();
        }
        Ok(())
    }

    /// One (operator call, BA) pair of the current loop is done.
    fn end_call(&mut self) {
        if let Some(l) = self.st.iter.as_mut() {
            l.left -= 1;
        }
    }

    /// Whether a flow or BA request awaits its reply.
    fn waiting(&self) -> bool {
        self.st.outstanding.is_some() || self.st.ba_outstanding.is_some() || self.st.lc.waiting()
    }

    /// A new keyframe: a slot, then initialisation (once `warmup` are collected) or the local
    /// update.
    fn begin_keyframe(&mut self, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::Frame(frame) = &msg.payload else {
            return Err(ActorError::input(
                "keyframes",
                format!("expected Frame, got {}", msg.payload.msg_type()),
            ));
        };
        if !frame.camera.distortion.iter().all(|&k| k == 0.0) && self.st.received == 0 {
            ctx.warn("tracking.frontend: frames carry lens distortion; the pinhole model ignores it (undistort in preprocessing)");
        }
        self.push_slot(msg, frame)?;
        self.settle_post_pairs()?;
        self.attach_prior(ctx)?;
        if !self.st.initialized {
            if self.st.slots.len() >= self.p.warmup {
                self.begin_init()?;
            }
            return Ok(());
        }
        self.begin_update()
    }

    /// End of input: initialise on a short stream.
    fn begin_end(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.st.initialized {
            return self.begin_global(ctx);
        }
        if self.st.slots.len() >= self.p.min_init_keyframes.max(2) {
            let (n, first, last) = (
                self.st.slots.len(),
                self.st.slots.first().map_or(0, |s| s.frame),
                self.st.slots.last().map_or(0, |s| s.frame),
            );
            ctx.warn(format!(
                "tracking.frontend: stream ended after {n} keyframes (< warmup {}); initialised on those (frames {first}..={last}; other frames are interpolated by the filler)",
                self.p.warmup
            ));
            self.begin_init()
        } else if !self.st.seg.done.is_empty() {
            ctx.warn(format!(
                "tracking.frontend: map segment {}: only {} keyframe(s) before the end, fewer than min_init_keyframes = {}: not initialised, its frames hold the last pose",
                self.st.seg.done.len() + 1,
                self.st.slots.len(),
                self.p.min_init_keyframes.max(2)
            ));
            self.begin_global(ctx)
        } else {
            ctx.warn(format!(
                "tracking.frontend: only {} keyframe(s), fewer than min_init_keyframes = {}: no trajectory",
                self.st.slots.len(),
                self.p.min_init_keyframes.max(2)
            ));
            Ok(())
        }
    }

    /// Initialisation on the collected keyframes (spec §6.8), without JDSA: first block. With
    /// the `"image"` rotation prior the keyframes start at the rotations chained from their
    /// images (camera centres at the origin) instead of the identity.
    fn begin_init(&mut self) -> Result<(), ActorError> {
        let n = self.st.slots.len();
        if self.p.rotation_prior == "image" {
            let grid = self.grid()?;
            for k in 1..n {
                let (f, img) = (self.st.slots[k].frame, self.st.slots[k].image.clone());
                let Some(img) = img else { continue };
                let r = self.image_rotation(k - 1, f, &img, &grid);
                let prev = self.st.slots[k - 1].pose;
                self.st.slots[k].pose = match r {
                    Some(rba) => Se3::new(rba * prev.rot, nalgebra::Vector3::zeros()),
                    None => prev,
                };
            }
        }
        // Sensor depth (a metric prior) gives every warm-up keyframe its depth: no two-view
        // bootstrap, no wait for parallax.
        if self.take_prior_depths() {
            return self.init_blocks();
        }
        if self.p.init_bootstrap == "two_view" && n >= 2 {
            let consecutive: Vec<(usize, usize)> = (1..n).map(|k| (k - 1, k)).collect();
            self.add_edges(&consecutive, false)?;
            self.iterate(1, 1, false, Then::Boot);
            return Ok(());
        }
        self.init_blocks()
    }

    /// The first block of the reference initialisation: edges within `init_radius`.
    fn init_blocks(&mut self) -> Result<(), ActorError> {
        self.init_alignment();
        let n = self.st.slots.len();
        let mut pairs = Vec::new();
        for i in 0..n {
            for j in 0..n {
                if i != j && i.abs_diff(j) <= self.p.init_radius {
                    pairs.push((i, j));
                }
            }
        }
        self.add_edges(&pairs, false)?;
        self.iterate(self.p.init_iters, 1, false, Then::Init1);
        Ok(())
    }

    /// After the bootstrap's operator call on the consecutive warm-up edges: the two-view poses
    /// and depths (`tracking::bootstrap`), or, with too little parallax, the oldest warm-up
    /// keyframe dropped to wait for the next.
    fn after_boot(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let seed = rand::RngCore::next_u64(ctx.rng());
        let b = super::bootstrap::bootstrap(&grid, &self.st.slots, &self.st.active, seed);
        self.st.active.clear();
        let pairs = b.pairs.len();
        let translated = b.translated_pairs();
        let need = (self.p.init_min_translated * pairs as f64).ceil() as usize;
        // Not at the end of input (`end_started` is set in message order, unlike `ended`, which
        // depends on when the end arrives while keyframes are still queued).
        if translated < need
            && !self.st.end_started
            && self.st.deferrals < self.p.init_max_deferrals
            && self.st.slots.len() > 2
        {
            let slot = self.remove_slot(0);
            self.st.deferrals += 1;
            match self.st.deferred.as_mut() {
                Some(r) => r.1 = slot.frame,
                None => self.st.deferred = Some((slot.frame, slot.frame)),
            }
            return Ok(());
        }
        if translated < need {
            ctx.warn(format!(
                "tracking.frontend: initialised with too little parallax (translation found in {translated} of {pairs} warm-up keyframe pairs, frames {}..={}): the start is a rotation-only estimate, positions and scale stay undetermined until the camera translates",
                self.st.slots.first().map_or(0, |s| s.frame),
                self.st.slots.last().map_or(0, |s| s.frame)
            ));
        }
        if let Some((a, z)) = self.st.deferred {
            ctx.warn(format!(
                "tracking.frontend: frames {a}-{z}: too little parallax to initialise ({} deferrals; translation found in {translated} of {pairs} warm-up pairs at the end); tracking starts at frame {}, earlier frames hold its pose",
                self.st.deferrals,
                self.st.slots.first().map_or(0, |s| s.frame)
            ));
        }
        let mut all: Vec<f32> = b.disps.iter().flatten().flatten().copied().collect();
        all.sort_by(f32::total_cmp);
        let fill = all.get(all.len() / 2).copied().unwrap_or(1.0);
        for (k, s) in self.st.slots.iter_mut().enumerate() {
            s.pose = b.poses[k];
            match &b.disps[k] {
                Some(d) => s.disp.copy_from_slice(d),
                None => s.disp.iter_mut().for_each(|v| *v = fill),
            }
        }
        self.init_blocks()
    }

    /// The per-keyframe local update (spec §6.9): first block.
    fn begin_update(&mut self) -> Result<(), ActorError> {
        // Kept to undo the whole update when the new keyframe turns out lost.
        self.st.before = None;
        self.st.diverged = false;
        self.st.before = Some(Box::new(self.st.clone()));
        let max_age = self.p.max_age;
        let mut k = 0;
        while k < self.st.active.len() {
            if self.st.active[k].age > max_age {
                let e = self.st.active.remove(k);
                self.st.inactive.push(e);
            } else {
                k += 1;
            }
        }
        let t1 = self.st.slots.len();
        self.proximity(
            t1.saturating_sub(5),
            t1.saturating_sub(self.p.frontend_window),
            self.p.frontend_radius,
            self.p.frontend_nms,
            true,
        )?;
        let t0 = self
            .st
            .active
            .iter()
            .map(|e| e.i)
            .min()
            .map_or(2, |m| (m + 1).max(2));
        self.iterate(self.p.iters1, t0, true, Then::Update1 { t0, t1 });
        Ok(())
    }

    /// What follows an operator-call loop.
    fn then(&mut self, then: Then, ctx: &mut Ctx) -> Result<(), ActorError> {
        let it = self.p.init_iters;
        match then {
            Then::Boot => self.after_boot(ctx)?,
            Then::Init1 => {
                self.proximity(0, 0, 2, self.p.init_nms, false)?;
                self.iterate(it, 1, false, Then::Init2);
            }
            Then::Init2 => {
                // Remove redundant keyframes.
                let grid = self.grid()?;
                let mut removals = 0;
                while self.st.slots.len() > self.p.init_min_keyframes
                    && removals < self.p.init_max_removals
                {
                    let m = self.st.slots.len();
                    let best = (0..m - 2)
                        .map(|k| {
                            (
                                frame_distance(&grid, &self.st.slots, k, k + 2, self.p.beta),
                                k,
                            )
                        })
                        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    match best {
                        Some((d, k)) if d < self.p.keyframe_thresh => {
                            self.remove_slot(k + 1);
                            self.st.removed += 1;
                            removals += 1;
                        }
                        _ => break,
                    }
                }
                self.st.active.clear();
                self.st.inactive.clear();
                self.proximity(0, 0, 2, self.p.init_nms, false)?;
                self.iterate(it, 1, false, Then::Init3);
            }
            Then::Init3 => {
                self.finish_init()?;
                if let Some(line) = self.place_segment() {
                    ctx.warn(line);
                }
                // An initialisation at the end of input is emitted by `stop` (after the global
                // BA, when that is on).
                if self.st.end_started {
                    self.begin_global(ctx)?;
                } else {
                    self.emit_from(ctx, 0)?;
                }
            }
            Then::Update1 { t0, t1 } => self.after_update1(t0, t1, ctx)?,
            Then::Update2 { t0 } => {
                self.forget_old();
                self.emit_from(ctx, self.update_from(t0))?;
                self.loop_after_update(ctx)?;
            }
            Then::Global { graph, first } => self.after_global(graph, first, ctx)?,
            Then::LoopCheck => self.loop_after_check(ctx)?,
            Then::LoopSettle => self.loop_after_settle(ctx)?,
        }
        Ok(())
    }

    /// Scale normalisation and edge retirement at the end of initialisation.
    fn finish_init(&mut self) -> Result<(), ActorError> {
        if std::mem::take(&mut self.st.diverged) {
            return Err(ActorError::failed(
                "initialisation failed: BA produced non-finite values",
            ));
        }
        // Scale normalisation: mean inverse depth becomes 1 / scale_multiplier.
        let all: Vec<f32> = self
            .st
            .slots
            .iter()
            .flat_map(|s| s.disp.iter().copied())
            .collect();
        // A metric prior (RGB-D mode) has fixed the scale already.
        let s = if self.metric_prior() {
            1.0
        } else {
            mean(&all) * self.p.scale_multiplier
        };
        if !(s.is_finite() && s > 0.0) {
            return Err(ActorError::failed(format!(
                "initialisation failed: mean inverse depth {s}"
            )));
        }
        for slot in &mut self.st.slots {
            slot.pose.t = slot.pose.t.map(|v| v * s);
            for d in &mut slot.disp {
                *d = (*d as f64 / s) as f32;
            }
            slot.align = slot.align.map(|t| t / s);
        }
        self.st.initialized = true;
        let t1 = self.st.slots.len();
        let mut k = 0;
        while k < self.st.active.len() {
            if self.st.active[k].i + 4 < t1 {
                let e = self.st.active.remove(k);
                self.st.inactive.push(e);
            } else {
                k += 1;
            }
        }
        Ok(())
    }

    /// The first slot whose estimate an update starting at `t0` changed.
    fn update_from(&self, t0: usize) -> usize {
        t0.saturating_sub(3)
            .min(self.st.slots.len().saturating_sub(1))
    }

    /// After the `iters1` block: lost tracking, keyframe removal or the `iters2` block.
    fn after_update1(&mut self, t0: usize, t1: usize, ctx: &mut Ctx) -> Result<(), ActorError> {
        // Lost tracking: the new keyframe's edges carry (almost) no weight, their residual
        // exploded, or BA diverged. The update is undone and the keyframe dropped.
        let before = self.st.before.take();
        let newest = t1 - 1;
        let grid = self.grid()?;
        let h = edge_health(&grid, &self.st.slots, &self.st.active, newest);
        let diverged = std::mem::take(&mut self.st.diverged);
        if diverged || h.mean_weight < self.p.lost_weight || h.residual > self.p.lost_residual {
            if let Some(b) = before {
                // Back to the estimate before this update; the request bookkeeping and the
                // keyframes queued meanwhile are kept (they are not part of the estimate).
                let cur = std::mem::replace(&mut self.st, *b);
                self.st.queue = cur.queue;
                self.st.iter = cur.iter;
                self.st.outstanding = cur.outstanding;
                self.st.next_request = cur.next_request;
                self.st.ba_outstanding = cur.ba_outstanding;
                self.st.next_ba_request = cur.next_ba_request;
                self.st.ended = cur.ended;
                self.st.end_started = cur.end_started;
                self.st.flow_sent = cur.flow_sent;
                self.st.flow_forget = cur.flow_forget;
                self.st.prior_pending = cur.prior_pending;
                self.st.prior_ready = cur.prior_ready;
                self.st.post = cur.post;
                self.st.post_pairs = cur.post_pairs;
            }
            let mut slot = self.remove_slot(newest);
            let prev = &self.st.slots[newest - 1];
            slot.pose = prev.pose;
            self.st.lost += 1;
            match self.st.lost_runs.last_mut() {
                Some(r) if self.st.last_lost => r.1 = slot.frame,
                _ => self.st.lost_runs.push((slot.frame, slot.frame)),
            }
            self.st.last_lost = true;
            ctx.warn(format!(
                "frame {}: tracking lost (mean weight {:.4}, residual {:.2} coarse px{}), keyframe dropped, pose propagated from frame {}",
                slot.frame,
                h.mean_weight,
                h.residual,
                if diverged { ", BA diverged" } else { "" },
                prev.frame
            ));
            self.emit_slot(ctx, &slot, KeyframeStatus::Removed)?;
            self.emit_from(ctx, newest)?;
            return self.after_lost(ctx);
        }
        self.st.seg.lost_in_row = 0;
        if std::mem::take(&mut self.st.last_lost) {
            ctx.warn(format!(
                "frame {}: tracking recovered (relocalised against the last good keyframe, frame {})",
                self.st.slots[newest].frame,
                self.st.slots[newest - 1].frame
            ));
        }

        let r = t1 - 2;
        let removable = t1 >= 4
            && frame_distance(&grid, &self.st.slots, t1 - 3, r, self.p.beta)
                < self.p.keyframe_thresh
            && covisibility(
                &grid,
                &self.st.slots,
                r,
                self.st.lc.log_scale,
                &mut self.coords,
            ) < self.p.covis_thresh;
        if removable {
            let slot = self.remove_slot(r);
            self.st.removed += 1;
            self.emit_slot(ctx, &slot, KeyframeStatus::Removed)?;
            self.forget_old();
            self.emit_from(ctx, self.update_from(t0))?;
            self.loop_after_update(ctx)
        } else {
            self.iterate(self.p.iters2, t0, true, Then::Update2 { t0 });
            Ok(())
        }
    }

    /// Drops images and inactive edges that can no longer take part (bounded memory).
    fn forget_old(&mut self) {
        let n = self.st.slots.len();
        let keep_from = n.saturating_sub(self.p.frontend_window + 5);
        self.st.inactive.retain(|e| e.i.max(e.j) >= keep_from);
        // Loop closure checks edges to any old keyframe: the operator keeps every image then.
        let forget_upto = if self.loop_closure_on() { 0 } else { keep_from };
        for k in 0..forget_upto {
            let in_use = self.st.active.iter().any(|e| e.i == k || e.j == k);
            if !in_use && self.st.slots[k].image.is_some() {
                let f = self.st.slots[k].frame;
                if self.keeps_images() {
                    // The global BA needs it again at the end; the operator may forget it.
                    if self.flow_holds(f) {
                        self.forget_frame(f);
                    }
                } else {
                    self.st.slots[k].image = None;
                    self.forget_frame(f);
                }
            }
        }
    }

    fn emit_slot(&self, ctx: &mut Ctx, s: &Slot, status: KeyframeStatus) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let pose = pose::to_pose_wc(&s.pose);
        let kf = Keyframe {
            pose,
            inv_depth: ImageF32 {
                width: grid.w as u32,
                height: grid.h as u32,
                data: s.disp.clone().into(),
            },
            camera: Camera {
                width: grid.w as u32,
                height: grid.h as u32,
                fx: grid.intr[0],
                fy: grid.intr[1],
                cx: grid.intr[2],
                cy: grid.intr[3],
                distortion: vec![],
            },
            status,
        };
        if status == KeyframeStatus::Active || self.st.initialized {
            if let Some(aligned) = self.aligned_prior_of(ctx, s, &kf) {
                ctx.emit_at(
                    "aligned_priors",
                    s.frame,
                    s.stamp_ns,
                    Payload::Keyframe(Arc::new(aligned)),
                )?;
            }
            ctx.emit_at(
                "keyframes",
                s.frame,
                s.stamp_ns,
                Payload::Keyframe(Arc::new(kf)),
            )?;
        }
        if status == KeyframeStatus::Active {
            let stamp_s = s.stamp_ns as f64 * 1e-9;
            ctx.emit_at(
                "poses",
                s.frame,
                s.stamp_ns,
                Payload::Pose(PoseStamped { stamp_s, pose }),
            )?;
        }
        Ok(())
    }

    fn emit_from(&self, ctx: &mut Ctx, from: usize) -> Result<(), ActorError> {
        for s in &self.st.slots[from.min(self.st.slots.len())..] {
            self.emit_slot(ctx, s, KeyframeStatus::Active)?;
        }
        Ok(())
    }
}

impl Actor for Frontend {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        match (port, &msg.payload) {
            ("keyframes", Payload::Frame(f)) => {
                if self.p.prior == "actor" {
                    self.request_prior(msg, f, ctx)?;
                }
                self.st.queue.push_back(msg.clone());
            }
            ("prior_replies", Payload::PriorReply(r)) => {
                if self.st.prior_pending.remove(&r.frame) {
                    self.st.prior_ready.insert(r.frame, r.clone());
                } else {
                    ctx.warn(format!(
                        "tracking.frontend: prior reply for frame {}, which is no keyframe awaiting a prior: ignored",
                        r.frame
                    ));
                }
            }
            ("flow_replies", Payload::FlowReply(r)) => {
                if self.take_reply(r)? {
                    self.finish_call(ctx)?;
                }
            }
            ("frames", _) => self.take_post_frame(msg)?,
            ("loop_candidates", Payload::LoopCandidates(c)) => self.loop_take_candidates(c)?,
            ("pgba_replies", Payload::PgbaReply(r)) => self.loop_take_pgba(r, ctx)?,
            ("ba_replies", Payload::BaReply(r)) => {
                self.take_ba_reply(r)?;
                self.end_call();
            }
            _ => {
                return Err(ActorError::input(
                    port,
                    format!("unexpected {} message", msg.payload.msg_type()),
                ));
            }
        }
        self.pump(ctx)
    }

    fn flush(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.st.ended = true;
        self.pump(ctx)
    }

    fn awaiting_feedback(&self) -> bool {
        self.waiting() || !self.st.prior_pending.is_empty()
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if !self.st.ended {
            // Called without `flush` (tests, recordings made before the end-of-input hook).
            self.flush(ctx)?;
        }
        if self.st.outstanding.is_some() {
            return Err(ActorError::failed(
                "stopped while a flow request awaits its replies (is `flow_replies` wired from every tracking.flow shard?)",
            ));
        }
        if self.st.ba_outstanding.is_some() {
            return Err(ActorError::failed(
                "stopped while a BA request awaits its reply (is `ba_requests` wired to a tracking.ba actor and its `replies` back to `ba_replies`?)",
            ));
        }
        if !self.st.prior_pending.is_empty() {
            return Err(ActorError::failed(format!(
                "stopped while {} prior requests await their replies (is `prior_requests` wired to a prior actor and its `replies` back to `prior_replies`?)",
                self.st.prior_pending.len()
            )));
        }
        if self.p.prior == "actor" {
            ctx.warn(format!(
                "tracking.frontend: depth priors ({}): {} keyframes with a usable prior, {} without",
                self.st
                    .prior_align
                    .map_or("none arrived".to_string(), |a| format!("{a:?}")),
                self.st.prior_used,
                self.st.prior_unusable
            ));
        }
        if self.st.lc.waiting() {
            return Err(ActorError::failed(
                "stopped while a loop query or PGBA request awaits its reply (are `loop_queries` / `loop_candidates` wired to a loop.detect actor and `pgba_requests` / `pgba_replies` to a loop.pgba actor?)",
            ));
        }
        self.loop_summary(ctx);
        self.segments_summary(ctx);
        if self.st.lost > 0 {
            ctx.warn(format!(
                "tracking.frontend: tracking lost on {} keyframes (frames {})",
                self.st.lost,
                ranges_text(&self.st.lost_runs)
            ));
        }
        if !self.st.initialized {
            return Ok(());
        }
        self.emit_from(ctx, 0)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}
