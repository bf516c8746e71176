//! `tracking.filler`: a pose for every input frame (spec §11.4).
//!
//! Each frame first gets the SE(3) interpolation between the bracketing keyframes' latest
//! estimates (`T_t = Exp(a · Log(T_1 T_0⁻¹)) · T_0` on world-to-camera poses `T_cw`, `a` from the
//! time stamps); frames before the first (after the last) keyframe get its pose. With
//! `refine = "motion_ba"` each non-keyframe frame is then refined as in the reference: a few
//! rounds of [flow operator on the edges keyframe → frame from its bracketing keyframes (their
//! coarse inverse depths and poses fixed), then a motion-only Gauss-Newton solve of the frame's
//! pose alone (6 dof, `kernels/ba` with `motion_only`, Huber IRLS)]. A refinement that does not
//! lower the robust cost (the Huber loss on the last round's flow) of the interpolated pose by
//! the factor `refine_min_gain`, or that is not finite, is dropped (the interpolated pose stays)
//! and counted in the summary line.
//!
//! Everything is computed and emitted at `stop()`, in input-frame order, once all keyframe
//! estimates are final, so the result does not depend on how the two input streams interleaved.
//! For the refinement the actor keeps each frame as 8-bit grey at the preprocessed resolution
//! (one byte per pixel, not the RGB frame) and each keyframe's coarse inverse depth.

use std::collections::{BTreeMap, BTreeSet};

use hislam_ba::{BaOptions, BaProblem, Edge, Intrinsics, ba_step, induced_coords};
use hislam_geom::Se3;
use hislam_msgs::{Frame, KeyframeStatus, Message, MsgType, Payload, Pose, PoseStamped};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::classical::ClassicalFlow;
use super::operator::{Correspondence, FlowCall, KeyframeView};
use super::pose::{from_pose_wc, to_pose_wc};

/// Params of `tracking.filler`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FillerParams {
    /// `"none"`: interpolation only. `"motion_ba"`: then the motion-only BA refinement of every
    /// non-keyframe frame against its bracketing keyframes (spec §11.4 steps 3-5).
    pub refine: String,
    /// Refinement rounds per frame, each one flow operator call on the frame's edges and one
    /// motion-only solve (spec: 6).
    #[schemars(range(min = 1))]
    pub refine_calls: usize,
    /// Gauss-Newton iterations of each motion-only solve (spec: 2).
    #[schemars(range(min = 1))]
    pub refine_gn_iters: usize,
    /// Huber threshold (coarse px) of the motion-only solve and of the acceptance test (0: plain
    /// least squares; the frontend's BA uses 0.5).
    #[schemars(range(min = 0.0))]
    pub refine_huber: f64,
    /// The classical operator's settings: `"search"` (the frontend's: integer ZNCC search, then
    /// LK from 1/4 resolution) or `"lk"` (`hislam_flow::FlowParams::refine`: no search, LK on
    /// the two finest levels; the interpolated start is usually within a coarse pixel, and the
    /// search biased the refined poses on KITTI: docs/tracking.md).
    pub refine_flow: String,
    /// The classical operator's full forward-backward check (`hislam_flow::FlowParams::fb_match`,
    /// as `tracking.flow`'s param of the same name).
    pub refine_fb_match: bool,
    /// Refine every `refine_every`-th frame after each keyframe (1: all); the frames between
    /// are interpolated between the refined ones and the keyframes (fewer operator calls).
    #[schemars(range(min = 1))]
    pub refine_every: u64,
    /// Edges from the nearer bracketing keyframe only (by frame index; the earlier on a tie)
    /// instead of from both (spec).
    pub refine_nearest_only: bool,
    /// A refinement is kept only if it lowers the robust cost of the last round's flow by at
    /// least this factor (cost at the interpolated pose / cost at the refined pose; 1: kept
    /// whenever the cost does not rise, the reference has no test at all). The interpolation
    /// is often the better pose: where the motion is smooth (forward driving) the motion-only BA
    /// fits the errors of the fixed keyframe depths and still lowers the cost by 1-25 %; where
    /// the interpolation is wrong (a hand-held camera) it lowers it 3-40 times
    /// (docs/tracking.md, "Trajectory filler").
    #[schemars(range(min = 1.0))]
    pub refine_min_gain: f64,
}

impl Default for FillerParams {
    fn default() -> Self {
        FillerParams {
            refine: "none".into(),
            refine_calls: 6,
            refine_gn_iters: 2,
            refine_huber: 0.5,
            refine_flow: "lk".into(),
            refine_fb_match: false,
            refine_every: 1,
            refine_nearest_only: false,
            refine_min_gain: 2.0,
        }
    }
}

pub const INPUTS: &[PortSpec] = &[
    PortSpec::required("frames", MsgType::Frame),
    PortSpec::required("keyframes", MsgType::Keyframe),
];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::required("poses", MsgType::Pose)];

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct FillerState {
    /// Input frame index -> stamp (ns).
    frames: BTreeMap<u64, i64>,
    /// Keyframe frame index -> (stamp ns, latest `T_wc`).
    keyframes: BTreeMap<u64, (i64, Pose)>,
}

/// A frame as the refinement needs it: BT.601 luma rounded to 8 bits, row-major, at the
/// preprocessed resolution.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct Gray8 {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl Gray8 {
    fn from_frame(f: &Frame) -> Gray8 {
        let data = f
            .image
            .data
            .chunks_exact(3)
            .map(|p| {
                let y = 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]);
                (y + 0.5).min(255.0) as u8
            })
            .collect();
        Gray8 {
            width: f.image.width,
            height: f.image.height,
            data,
        }
    }
}

/// A keyframe's coarse grid as the refinement needs it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct CoarseDepth {
    /// Grid width and height (coarse px).
    w: usize,
    h: usize,
    /// Coarse intrinsics `K/8` (coarse px): fx, fy, cx, cy.
    intr: [f64; 4],
    /// Inverse depth (1 / world units), `h * w` row-major.
    disp: Vec<f32>,
}

/// The refinement's inputs, kept only with `refine = "motion_ba"` (and snapshotted after
/// [`FillerState`], so the default snapshot is unchanged).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct RefineState {
    /// Input frame index -> its grey image.
    gray: BTreeMap<u64, Gray8>,
    /// Keyframe frame index -> its latest coarse inverse depth.
    depth: BTreeMap<u64, CoarseDepth>,
}

/// How the refinement of one frame ended.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Outcome {
    /// The refined `T_cw`.
    Accepted(Se3),
    /// The robust cost rose: the interpolated pose stays.
    Worse,
    /// A non-finite pose or cost (or a solver refusal): the interpolated pose stays.
    NonFinite,
}

/// Accepts a refinement only if its pose and robust cost are finite and the cost `after` at the
/// refined pose is at most the interpolated pose's `before` divided by `min_gain` (both on the
/// last round's flow; `min_gain >= 1`).
fn judge(pose: &Se3, before: f64, after: f64, min_gain: f64) -> Outcome {
    if !(pose.is_finite() && before.is_finite() && after.is_finite()) {
        Outcome::NonFinite
    } else if after * min_gain > before {
        Outcome::Worse
    } else {
        Outcome::Accepted(*pose)
    }
}

/// Counts of the refinement, for the summary line.
#[derive(Clone, Debug, Default, PartialEq)]
struct RefineCounts {
    refined: usize,
    worse: usize,
    nonfinite: usize,
    /// Frames the operator could not process, with the first message.
    failed: usize,
    first_failure: Option<String>,
    /// Frames without an image or whose keyframes lack a coarse depth.
    missing: usize,
}

/// The filler actor.
#[derive(Default)]
pub struct Filler {
    p: FillerParams,
    st: FillerState,
    rs: RefineState,
    /// The flow operator of the refinement (`None` with `refine = "none"`).
    op: Option<Box<dyn Correspondence>>,
}

impl std::fmt::Debug for Filler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Filler")
            .field("p", &self.p)
            .field("frames", &self.st.frames.len())
            .field("keyframes", &self.st.keyframes.len())
            .finish()
    }
}

impl Filler {
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: FillerParams = parse_params(table)?;
        let op: Option<Box<dyn Correspondence>> = match p.refine.as_str() {
            "none" => None,
            "motion_ba" => {
                let mut c = ClassicalFlow::default();
                match p.refine_flow.as_str() {
                    "search" => {}
                    "lk" => c.params = hislam_flow::FlowParams::refine(),
                    other => {
                        return Err(ParamError::new(
                            Some("refine_flow"),
                            format!("unknown operator setting `{other}` (known: search, lk)"),
                        ));
                    }
                }
                c.params.fb_match = p.refine_fb_match;
                Some(Box::new(c))
            }
            other => {
                return Err(ParamError::new(
                    Some("refine"),
                    format!("unknown refinement `{other}` (known: none, motion_ba)"),
                ));
            }
        };
        if p.refine_calls == 0 || p.refine_gn_iters == 0 || p.refine_every == 0 {
            return Err(ParamError::new(
                Some("refine_calls"),
                "refine_calls, refine_gn_iters and refine_every must be at least 1",
            ));
        }
        if !(p.refine_min_gain.is_finite() && p.refine_min_gain >= 1.0) {
            return Err(ParamError::new(
                Some("refine_min_gain"),
                "must be finite and >= 1",
            ));
        }
        if !(p.refine_huber.is_finite() && p.refine_huber >= 0.0) {
            return Err(ParamError::new(
                Some("refine_huber"),
                "must be finite and >= 0",
            ));
        }
        Ok(Box::new(Filler::with_operator(p, op)))
    }

    /// A filler with an explicit refinement operator (tests, alternative operators); `op =
    /// None` interpolates only.
    pub fn with_operator(p: FillerParams, op: Option<Box<dyn Correspondence>>) -> Filler {
        Filler {
            p,
            op,
            ..Filler::default()
        }
    }

    fn refining(&self) -> bool {
        self.op.is_some()
    }

    /// One summary line saying how each input frame is posed: at a keyframe, interpolated
    /// between two (with the longest run of interpolated frames), or holding the first / last
    /// keyframe's pose before / after them (with their frame ranges).
    fn coverage(&self) -> String {
        let (Some(&first), Some(&last)) = (
            self.st.keyframes.keys().next(),
            self.st.keyframes.keys().next_back(),
        ) else {
            return String::new();
        };
        let (mut at, mut between, mut run, mut longest) = (0usize, 0usize, 0usize, 0usize);
        let (mut before, mut after): (Vec<u64>, Vec<u64>) = (Vec::new(), Vec::new());
        for &f in self.st.frames.keys() {
            if self.st.keyframes.contains_key(&f) {
                at += 1;
                run = 0;
            } else if f < first {
                before.push(f);
            } else if f > last {
                after.push(f);
            } else {
                between += 1;
                run += 1;
                longest = longest.max(run);
            }
        }
        let span = |v: &[u64]| match (v.first(), v.last()) {
            (Some(a), Some(b)) if a == b => format!(" (frame {a})"),
            (Some(a), Some(b)) => format!(" (frames {a}-{b})"),
            _ => String::new(),
        };
        let mut text = format!(
            "tracking.filler: {} frames posed: {at} at keyframes, {between} interpolated between keyframes (at most {longest} in a row)",
            self.st.frames.len()
        );
        if !before.is_empty() {
            text += &format!(
                ", {} before the first keyframe hold its pose{}",
                before.len(),
                span(&before)
            );
        }
        if !after.is_empty() {
            text += &format!(
                ", {} after the last keyframe hold its pose{}",
                after.len(),
                span(&after)
            );
        }
        text
    }

    /// The pose (`T_wc`) of a frame at `stamp_ns` from the keyframes, `None` without keyframes.
    fn pose_at(&self, frame: u64, stamp_ns: i64) -> Option<Pose> {
        match bracket(&self.st.keyframes, frame, stamp_ns)? {
            Bracket::At(p) => Some(p),
            Bracket::Between(p0, p1, a) => {
                let (t0, t1) = (from_pose_wc(&p0), from_pose_wc(&p1));
                Some(to_pose_wc(&t0.interpolate(&t1, a)))
            }
        }
    }

    /// The motion-only refinement of every selected non-keyframe frame (`refine = "motion_ba"`):
    /// the refined `T_cw` by frame, with the counts for the summary line.
    fn refine_all(&mut self) -> (BTreeMap<u64, Se3>, RefineCounts) {
        let mut counts = RefineCounts::default();
        let mut out = BTreeMap::new();
        let Some(mut op) = self.op.take() else {
            return (out, counts);
        };
        let kf_cw: BTreeMap<u64, Se3> = self
            .st
            .keyframes
            .iter()
            .map(|(&f, (_, p))| (f, from_pose_wc(p)))
            .collect();
        let mut cached: BTreeSet<u64> = BTreeSet::new();
        let frames: Vec<(u64, i64)> = self.st.frames.iter().map(|(&f, &s)| (f, s)).collect();
        for (frame, stamp_ns) in frames {
            if self.st.keyframes.contains_key(&frame) {
                continue;
            }
            let before = self
                .st
                .keyframes
                .range(..frame)
                .next_back()
                .map(|(&f, _)| f);
            let after = self.st.keyframes.range(frame..).next().map(|(&f, _)| f);
            let since = before.map_or(frame, |b| frame - b);
            if !since.is_multiple_of(self.p.refine_every) {
                continue;
            }
            let sources: Vec<u64> = match (before, after) {
                (Some(b), Some(a)) if self.p.refine_nearest_only => {
                    vec![if frame - b <= a - frame { b } else { a }]
                }
                _ => before.into_iter().chain(after).collect(),
            };
            let Some(init) = self.pose_at(frame, stamp_ns).map(|p| from_pose_wc(&p)) else {
                continue;
            };
            // The operator keeps pyramids of this frame's keyframes only.
            for f in cached.iter().copied().collect::<Vec<_>>() {
                if !sources.contains(&f) {
                    op.forget(f);
                    cached.remove(&f);
                }
            }
            let ready = sources.iter().chain([&frame]).all(|f| {
                self.rs.gray.contains_key(f) && (*f == frame || self.rs.depth.contains_key(f))
            });
            if !ready {
                counts.missing += 1;
                continue;
            }
            let mut cache = || -> Result<(), String> {
                for &f in sources.iter().chain([&frame]) {
                    if let Some(g) = self.rs.gray.get(&f) {
                        op.cache_gray8(f, g.width as usize, g.height as usize, &g.data)
                            .map_err(|e| e.to_string())?;
                        cached.insert(f);
                    }
                }
                Ok(())
            };
            let result = cache().and_then(|()| {
                let kfs: Vec<(u64, &Se3, &CoarseDepth)> = sources
                    .iter()
                    .filter_map(|f| Some((*f, kf_cw.get(f)?, self.rs.depth.get(f)?)))
                    .collect();
                refine_frame(op.as_mut(), &self.p, frame, &init, &kfs)
            });
            op.forget(frame);
            cached.remove(&frame);
            match result {
                Ok(Outcome::Accepted(pose)) => {
                    counts.refined += 1;
                    out.insert(frame, pose);
                }
                Ok(Outcome::Worse) => counts.worse += 1,
                Ok(Outcome::NonFinite) => counts.nonfinite += 1,
                Err(e) => {
                    counts.failed += 1;
                    counts
                        .first_failure
                        .get_or_insert(format!("frame {frame}: {e}"));
                }
            }
        }
        for f in cached {
            op.forget(f);
        }
        self.op = Some(op);
        (out, counts)
    }

    /// The pose (`T_wc`) of every input frame with the refinement: keyframes keep their message
    /// pose, refined frames their refined pose, the others (not selected by `refine_every`, or
    /// refinement dropped) are interpolated between the keyframes and refined frames around them.
    fn poses_refined(&mut self) -> (Vec<(u64, i64, Pose)>, RefineCounts) {
        let (refined, counts) = self.refine_all();
        let mut anchors: BTreeMap<u64, (i64, Se3)> = self
            .st
            .keyframes
            .iter()
            .map(|(&f, (s, p))| (f, (*s, from_pose_wc(p))))
            .collect();
        for (&f, pose) in &refined {
            if let Some(&s) = self.st.frames.get(&f) {
                anchors.insert(f, (s, *pose));
            }
        }
        let mut out = Vec::with_capacity(self.st.frames.len());
        for (&frame, &stamp_ns) in &self.st.frames {
            let pose = if let Some((_, p)) = self.st.keyframes.get(&frame) {
                Some(*p)
            } else if let Some(p) = refined.get(&frame) {
                Some(to_pose_wc(p))
            } else {
                interpolate(&anchors, frame, stamp_ns).map(|p| to_pose_wc(&p))
            };
            if let Some(pose) = pose {
                out.push((frame, stamp_ns, pose));
            }
        }
        (out, counts)
    }
}

/// Where a frame lies among anchors (keyframes, refined frames) keyed by frame index.
enum Bracket<T> {
    /// At an anchor, or outside the anchors' range (the nearest one).
    At(T),
    /// Between two anchors, at fraction `a` in `[0, 1]` from the first (by stamp; by frame
    /// index if the stamps do not increase).
    Between(T, T, f64),
}

/// The anchors around `frame` (`None` without anchors).
fn bracket<T: Copy>(
    anchors: &BTreeMap<u64, (i64, T)>,
    frame: u64,
    stamp_ns: i64,
) -> Option<Bracket<T>> {
    let before = anchors.range(..=frame).next_back();
    let after = anchors.range(frame..).next();
    match (before, after) {
        (Some((_, &(_, p))), None) | (None, Some((_, &(_, p)))) => Some(Bracket::At(p)),
        (Some((&f0, &(s0, p0))), Some((&f1, &(s1, p1)))) => {
            if f0 == f1 {
                return Some(Bracket::At(p0));
            }
            let span = (s1 - s0) as f64;
            let a = if span > 0.0 {
                ((stamp_ns - s0) as f64 / span).clamp(0.0, 1.0)
            } else {
                (frame - f0) as f64 / (f1 - f0) as f64
            };
            Some(Bracket::Between(p0, p1, a))
        }
        (None, None) => None,
    }
}

/// SE(3) interpolation on `T_cw` between the anchors around `frame` ([`bracket`]).
fn interpolate(anchors: &BTreeMap<u64, (i64, Se3)>, frame: u64, stamp_ns: i64) -> Option<Se3> {
    match bracket(anchors, frame, stamp_ns)? {
        Bracket::At(p) => Some(p),
        Bracket::Between(p0, p1, a) => Some(p0.interpolate(&p1, a)),
    }
}

/// Motion-only BA of frame `frame` (initial `T_cw` `init`) against keyframes `kfs` (frame id,
/// `T_cw`, coarse inverse depth; all on the same coarse grid): `refine_calls` rounds of one
/// operator call on the edges keyframe → frame and `refine_gn_iters` Gauss-Newton iterations on
/// the frame's pose (spec §11.4: ε = 0.1, λ = 1e-4), then [`judge`] on the Huber cost of the
/// last round's flow. `Err`: the operator failed (its message).
fn refine_frame(
    op: &mut dyn Correspondence,
    p: &FillerParams,
    frame: u64,
    init: &Se3,
    kfs: &[(u64, &Se3, &CoarseDepth)],
) -> Result<Outcome, String> {
    let Some(&(_, _, first)) = kfs.first() else {
        return Ok(Outcome::Accepted(*init));
    };
    let (h, w, intr) = (first.h, first.w, first.intr);
    let hw = h * w;
    if kfs
        .iter()
        .any(|(_, _, d)| d.h != h || d.w != w || d.intr != intr || d.disp.len() != hw)
    {
        return Err("keyframes on different coarse grids".into());
    }
    let k = Intrinsics {
        fx: intr[0],
        fy: intr[1],
        cx: intr[2],
        cy: intr[3],
    };
    let n = kfs.len();
    let t = n;
    let mut problem = BaProblem {
        h,
        w,
        intrinsics: k,
        poses: kfs.iter().map(|(_, p, _)| **p).chain([*init]).collect(),
        disps: kfs
            .iter()
            .map(|(_, _, d)| d.disp.clone())
            .chain([vec![0.0; hw]])
            .collect(),
        eta: vec![vec![0.0; hw]; n + 1],
        edges: Vec::new(),
        prior: Vec::new(),
    };
    let opts = BaOptions {
        t0: t,
        t1: None,
        iterations: p.refine_gn_iters,
        eps: 0.1,
        lambda: 1e-4,
        huber: p.refine_huber,
        motion_only: true,
        ..BaOptions::default()
    };
    let edges: Vec<(usize, usize)> = (0..n).map(|i| (i, t)).collect();
    let sources: Vec<usize> = (0..n).collect();
    let mut coords1 = vec![0.0f32; n * hw * 2];
    let mut targets = vec![0.0f32; n * hw * 2];
    let mut weights = vec![0.0f32; n * hw * 2];
    let mut eta = vec![0.0f32; n * hw];
    for call in 0..p.refine_calls {
        for (e, (_, _, d)) in kfs.iter().enumerate() {
            let (c, _) = induced_coords(&problem.poses[e], &problem.poses[t], &d.disp, &k, h, w);
            for (px, uv) in c.iter().enumerate() {
                coords1[(e * hw + px) * 2] = uv[0];
                coords1[(e * hw + px) * 2 + 1] = uv[1];
            }
        }
        if call == 0 {
            targets.copy_from_slice(&coords1);
        }
        let views: Vec<KeyframeView> = kfs
            .iter()
            .zip(&problem.poses)
            .zip(&problem.disps)
            .map(|(((f, _, _), pose), disp)| KeyframeView {
                frame: *f,
                image: None,
                pose,
                disp,
            })
            .chain([KeyframeView {
                frame,
                image: None,
                pose: &problem.poses[t],
                disp: &problem.disps[t],
            }])
            .collect();
        op.update(
            &views,
            FlowCall {
                h,
                w,
                intr,
                edges: &edges,
                coords1: &coords1,
                targets: &mut targets,
                weights: &mut weights,
                sources: &sources,
                eta: &mut eta,
            },
        )
        .map_err(|e| e.to_string())?;
        problem.edges = (0..n)
            .map(|e| {
                let o = e * hw * 2;
                Edge {
                    i: e,
                    j: t,
                    target: targets[o..o + hw * 2]
                        .chunks_exact(2)
                        .map(|c| [c[0], c[1]])
                        .collect(),
                    weight: weights[o..o + hw * 2]
                        .chunks_exact(2)
                        .map(|c| [c[0], c[1]])
                        .collect(),
                }
            })
            .collect();
        if ba_step(&mut problem, &opts).is_err() || !problem.poses[t].is_finite() {
            return Ok(Outcome::NonFinite);
        }
    }
    let refined = problem.poses[t];
    let after = problem.robust_cost(opts.weight_scale, opts.huber);
    problem.poses[t] = *init;
    let before = problem.robust_cost(opts.weight_scale, opts.huber);
    Ok(judge(&refined, before, after, p.refine_min_gain))
}

impl Actor for Filler {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        match (port, &msg.payload) {
            ("frames", Payload::Frame(f)) => {
                self.st.frames.insert(msg.meta.frame, msg.meta.stamp_ns);
                if self.refining() {
                    self.rs.gray.insert(msg.meta.frame, Gray8::from_frame(f));
                }
            }
            ("keyframes", Payload::Keyframe(k)) => {
                let ok = k.pose.t.iter().chain(&k.pose.q).all(|v| v.is_finite());
                if !ok {
                    return Err(ActorError::input(
                        port,
                        format!("frame {}: non-finite keyframe pose", msg.meta.frame),
                    ));
                }
                match k.status {
                    KeyframeStatus::Active => {
                        self.st
                            .keyframes
                            .insert(msg.meta.frame, (msg.meta.stamp_ns, k.pose));
                        if self.refining() {
                            let c = &k.camera;
                            let d = &k.inv_depth;
                            self.rs.depth.insert(
                                msg.meta.frame,
                                CoarseDepth {
                                    w: d.width as usize,
                                    h: d.height as usize,
                                    intr: [c.fx, c.fy, c.cx, c.cy],
                                    disp: d.data.to_vec(),
                                },
                            );
                        }
                    }
                    KeyframeStatus::Removed => {
                        self.st.keyframes.remove(&msg.meta.frame);
                        self.rs.depth.remove(&msg.meta.frame);
                    }
                }
            }
            (p, other) => {
                return Err(ActorError::input(
                    p,
                    format!("unexpected {} message", other.msg_type()),
                ));
            }
        }
        Ok(())
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.st.keyframes.is_empty() {
            if !self.st.frames.is_empty() {
                ctx.warn(format!(
                    "tracking.filler: no keyframe estimates, no poses for {} frames",
                    self.st.frames.len()
                ));
            }
            return Ok(());
        }
        let poses: Vec<(u64, i64, Pose)> = if self.refining() {
            let (poses, c) = self.poses_refined();
            let mut line = format!(
                "{}; motion-only BA: {} frames refined, {} kept the interpolated pose ({} gained less than refine_min_gain, {} non-finite, {} operator failures, {} without image or keyframe depth)",
                self.coverage(),
                c.refined,
                c.worse + c.nonfinite + c.failed + c.missing,
                c.worse,
                c.nonfinite,
                c.failed,
                c.missing
            );
            if let Some(e) = c.first_failure {
                line += &format!("; first failure: {e}");
            }
            ctx.warn(line);
            poses
        } else {
            ctx.warn(self.coverage());
            let frames: Vec<(u64, i64)> = self.st.frames.iter().map(|(&f, &s)| (f, s)).collect();
            frames
                .into_iter()
                .filter_map(|(f, s)| Some((f, s, self.pose_at(f, s)?)))
                .collect()
        };
        for (frame, stamp_ns, pose) in poses {
            let stamp_s = stamp_ns as f64 * 1e-9;
            ctx.emit_at(
                "poses",
                frame,
                stamp_ns,
                Payload::Pose(PoseStamped { stamp_s, pose }),
            )?;
        }
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        let mut out =
            postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        if self.refining() {
            out.extend(
                postcard::to_stdvec(&self.rs).map_err(|e| ActorError::Snapshot(e.to_string()))?,
            );
        }
        Ok(out)
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        let (st, rest) = postcard::take_from_bytes::<FillerState>(state)
            .map_err(|e| ActorError::Snapshot(e.to_string()))?;
        self.st = st;
        self.rs = if rest.is_empty() {
            RefineState::default()
        } else {
            postcard::from_bytes(rest).map_err(|e| ActorError::Snapshot(e.to_string()))?
        };
        Ok(())
    }
}

#[cfg(test)]
#[path = "filler_tests.rs"]
mod tests;
