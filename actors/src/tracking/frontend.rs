//! `tracking.frontend`: keyframe buffer, factor graph, initialisation and the per-keyframe local
//! update of DROID-SLAM / HI-SLAM2 (spec §6.8, §6.9), with the flow operator and BA behind the
//! [`Correspondence`] and [`BundleAdjuster`] traits.
//!
//! Poses inside are world-to-camera `T_cw`; emitted poses are `T_wc`. Inverse depths are per
//! coarse pixel (1/8 resolution) in the run's normalised scale (mean inverse depth
//! `1 / scale_multiplier` right after initialisation).

use std::sync::Arc;

use hislam_msgs::{
    Camera, Frame, ImageF32, Keyframe, KeyframeStatus, Message, MsgType, Payload, PoseStamped,
};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::ba::{BaParams, BaProblem, BundleAdjuster};
use super::graph::{
    Edge, Grid, ProximitySettings, Slot, covisibility, frame_distance, mean, proximity_edges,
    reproject,
};
use super::operator::{Correspondence, FlowCall, KeyframeView};
use super::robust::{edge_health, ranges_text};
use super::se3::Se3;

/// Params of `tracking.frontend` (defaults: spec §14 and its hard-coded constants).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FrontendParams {
    /// Flow operator: `"classical"` (kernels/flow; see module docs for its state).
    pub flow: String,
    /// BA solver: `"kernel"` (kernels/ba) or `"reference"` (the CPU reference in `tracking::ba`).
    pub ba: String,
    /// Keyframes collected before initialisation.
    pub warmup: usize,
    /// If the stream ends before `warmup` keyframes, initialise anyway with at least this many.
    pub min_init_keyframes: usize,
    /// Operator calls in each of the three initialisation blocks.
    pub init_iters: usize,
    /// Index distance of the initial edges.
    pub init_radius: usize,
    /// NMS radius of the proximity edges added during initialisation.
    pub init_nms: usize,
    /// Keyframes kept at least during initialisation pruning, and the most removed there.
    pub init_min_keyframes: usize,
    pub init_max_removals: usize,
    /// Operator calls per new keyframe, and after it is kept.
    pub iters1: usize,
    pub iters2: usize,
    /// Edge lifetime in operator calls.
    pub max_age: u32,
    /// Most active edges.
    pub max_factors: usize,
    /// Frame distance (coarse px) below which a keyframe may be removed.
    pub keyframe_thresh: f64,
    /// Covisibility distance below which a keyframe may be removed.
    pub covis_thresh: f64,
    /// Most frame distance for proximity edges (coarse px).
    pub frontend_thresh: f64,
    /// Proximity-edge targets lie in the last `frontend_window` keyframes.
    pub frontend_window: usize,
    pub frontend_radius: usize,
    pub frontend_nms: usize,
    /// Weight of the full (vs translation-only) induced flow in the frame distance.
    pub beta: f64,
    /// Mean inverse depth after initialisation is `1 / scale_multiplier`.
    pub scale_multiplier: f64,
    /// Damping of the reduced camera system (added, and times its diagonal).
    pub eps: f64,
    pub lambda: f64,
    /// A new keyframe whose edges have mean weight below this is declared lost (pose propagated,
    /// keyframe dropped, warning).
    pub lost_weight: f64,
    /// ... or whose confidence-weighted residual (coarse px) is above this after `iters1` calls.
    pub lost_residual: f64,
}

impl Default for FrontendParams {
    fn default() -> Self {
        FrontendParams {
            flow: "classical".into(),
            ba: "kernel".into(),
            warmup: 12,
            min_init_keyframes: 3,
            init_iters: 8,
            init_radius: 3,
            init_nms: 2,
            init_min_keyframes: 8,
            init_max_removals: 4,
            iters1: 4,
            iters2: 2,
            max_age: 25,
            max_factors: 48,
            keyframe_thresh: 4.0,
            covis_thresh: 0.1,
            frontend_thresh: 16.0,
            frontend_window: 25,
            frontend_radius: 2,
            frontend_nms: 1,
            beta: 0.3,
            scale_multiplier: 2.0,
            eps: 0.1,
            lambda: 1e-4,
            lost_weight: 0.02,
            lost_residual: 4.0,
        }
    }
}

/// Everything the frontend knows, serialised by snapshot.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrontendState {
    pub grid: Option<Grid>,
    pub slots: Vec<Slot>,
    pub active: Vec<Edge>,
    pub inactive: Vec<Edge>,
    pub initialized: bool,
    /// Keyframes received, lost, removed (for the summary and tests).
    pub received: u64,
    pub lost: u64,
    pub removed: u64,
    /// Frame ranges of keyframes lost one after the other, and whether the last one was lost.
    pub lost_runs: Vec<(u64, u64)>,
    pub last_lost: bool,
}

/// Inputs and outputs of `tracking.frontend`.
pub const INPUTS: &[PortSpec] = &[PortSpec::required("keyframes", MsgType::Frame)];
pub const OUTPUTS: &[PortSpec] = &[
    PortSpec::optional("poses", MsgType::Pose),
    PortSpec::optional("keyframes", MsgType::Keyframe),
];

/// The frontend actor.
pub struct Frontend {
    p: FrontendParams,
    st: FrontendState,
    flow: Box<dyn Correspondence>,
    ba: Box<dyn BundleAdjuster>,
    // Scratch buffers (not state).
    coords: Vec<f32>,
    prob: BaProblem,
    /// Set when a BA call produced non-finite values (the step is not applied).
    diverged: bool,
}

impl Frontend {
    /// A frontend with an explicit operator and solver (tests, alternative operators).
    pub fn with_parts(
        p: FrontendParams,
        flow: Box<dyn Correspondence>,
        ba: Box<dyn BundleAdjuster>,
    ) -> Frontend {
        Frontend {
            p,
            st: FrontendState::default(),
            flow,
            ba,
            coords: Vec::new(),
            prob: BaProblem::default(),
            diverged: false,
        }
    }

    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: FrontendParams = parse_params(table)?;
        let ba = super::make_ba(&p.ba)?;
        let flow = super::make_operator(&p.flow)?;
        Ok(Box::new(Frontend::with_parts(p, flow, ba)))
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

    /// Appends a keyframe slot.
    fn push_slot(&mut self, msg: &Message, frame: &Arc<Frame>) -> Result<(), ActorError> {
        let cam = &frame.camera;
        let img = &frame.image;
        if img.width as usize * img.height as usize * 3 != img.data.len() {
            return Err(ActorError::input(
                "keyframes",
                format!(
                    "frame {}: image {}x{} holds {} bytes",
                    msg.meta.frame,
                    img.width,
                    img.height,
                    img.data.len()
                ),
            ));
        }
        let intr = [cam.fx / 8.0, cam.fy / 8.0, cam.cx / 8.0, cam.cy / 8.0];
        if intr.iter().any(|v| !v.is_finite()) || cam.fx <= 0.0 || cam.fy <= 0.0 {
            return Err(ActorError::input(
                "keyframes",
                format!("frame {}: bad intrinsics {cam:?}", msg.meta.frame),
            ));
        }
        let grid = Grid {
            h: img.height as usize / 8,
            w: img.width as usize / 8,
            intr,
        };
        if grid.h < 4 || grid.w < 4 {
            return Err(ActorError::input(
                "keyframes",
                format!(
                    "frame {}: image {}x{} is too small",
                    msg.meta.frame, img.width, img.height
                ),
            ));
        }
        match self.st.grid {
            None => self.st.grid = Some(grid),
            Some(g) if g == grid => {}
            Some(g) => {
                return Err(ActorError::input(
                    "keyframes",
                    format!(
                        "frame {}: camera changed mid-run ({}x{} grid {:?} -> {}x{} {:?})",
                        msg.meta.frame, g.w, g.h, g.intr, grid.w, grid.h, grid.intr
                    ),
                ));
            }
        }
        // Constant-position prediction (spec §6.9.6): last pose, mean inverse depth of the last map.
        let (pose, d) = match self.st.slots.last() {
            Some(s) if self.st.initialized => (s.pose, mean(&s.disp) as f32),
            _ => (Se3::IDENTITY, 1.0),
        };
        let hw = grid.hw();
        self.st.slots.push(Slot {
            frame: msg.meta.frame,
            stamp_ns: msg.meta.stamp_ns,
            image: Some(frame.clone()),
            pose,
            disp: vec![d; hw],
            eta: vec![1e-6; hw],
        });
        self.st.received += 1;
        Ok(())
    }

    /// Adds edges (skipping ones that exist, active or inactive); when `remove`, the oldest active
    /// edges are retired so that at most `max_factors` stay active.
    fn add_edges(&mut self, pairs: &[(usize, usize)], remove: bool) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let mut new: Vec<(usize, usize)> = Vec::new();
        for &(i, j) in pairs {
            let exists = i == j
                || new.contains(&(i, j))
                || self.st.active.iter().any(|e| e.i == i && e.j == j)
                || self.st.inactive.iter().any(|e| e.i == i && e.j == j);
            if !exists {
                new.push((i, j));
            }
        }
        if remove && self.st.active.len() + new.len() > self.p.max_factors {
            let excess = self.st.active.len() + new.len() - self.p.max_factors;
            // Retire the oldest (largest age; ties: lowest index first).
            let mut order: Vec<usize> = (0..self.st.active.len()).collect();
            order.sort_by(|&a, &b| {
                self.st.active[b]
                    .age
                    .cmp(&self.st.active[a].age)
                    .then(a.cmp(&b))
            });
            let mut gone: Vec<usize> = order.into_iter().take(excess).collect();
            gone.sort_unstable();
            for k in gone.into_iter().rev() {
                let e = self.st.active.remove(k);
                self.st.inactive.push(e);
            }
        }
        for (i, j) in new {
            let mut target = vec![0.0; grid.hw() * 2];
            let (si, sj) = (&self.st.slots[i], &self.st.slots[j]);
            reproject(&grid, &si.pose, &sj.pose, &si.disp, &mut target);
            self.st.active.push(Edge {
                i,
                j,
                target,
                weight: vec![0.0; grid.hw() * 2],
                age: 0,
            });
        }
        Ok(())
    }

    fn proximity(
        &mut self,
        src_start: usize,
        tgt_start: usize,
        rad: usize,
        nms: usize,
        remove: bool,
    ) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let existing: Vec<(usize, usize)> = self
            .st
            .active
            .iter()
            .chain(&self.st.inactive)
            .map(|e| (e.i, e.j))
            .collect();
        let s = ProximitySettings {
            src_start,
            tgt_start,
            rad,
            nms,
            thresh: self.p.frontend_thresh,
            max_factors: self.p.max_factors,
            beta: self.p.beta,
        };
        let pairs = proximity_edges(&grid, &self.st.slots, &existing, &s);
        self.add_edges(&pairs, remove)
    }

    /// One operator call on the active edges.
    fn operator_call(&mut self) -> Result<(), ActorError> {
        let grid = self.grid()?;
        if self.st.active.is_empty() {
            return Ok(());
        }
        let hw2 = grid.hw() * 2;
        let ne = self.st.active.len();
        self.coords.resize(ne * hw2, 0.0);
        let mut targets = vec![0.0f32; ne * hw2];
        let mut weights = vec![0.0f32; ne * hw2];
        for (k, e) in self.st.active.iter().enumerate() {
            let (si, sj) = (&self.st.slots[e.i], &self.st.slots[e.j]);
            reproject(
                &grid,
                &si.pose,
                &sj.pose,
                &si.disp,
                &mut self.coords[k * hw2..(k + 1) * hw2],
            );
            targets[k * hw2..(k + 1) * hw2].copy_from_slice(&e.target);
        }
        let mut sources: Vec<usize> = self.st.active.iter().map(|e| e.i).collect();
        sources.sort_unstable();
        sources.dedup();
        let mut eta = vec![0.0f32; sources.len() * grid.hw()];
        let edges: Vec<(usize, usize)> = self.st.active.iter().map(|e| (e.i, e.j)).collect();
        {
            let views: Vec<KeyframeView> = self
                .st
                .slots
                .iter()
                .map(|s| KeyframeView {
                    frame: s.frame,
                    image: s.image.as_ref(),
                    pose: &s.pose,
                    disp: &s.disp,
                })
                .collect();
            self.flow
                .update(
                    &views,
                    FlowCall {
                        h: grid.h,
                        w: grid.w,
                        intr: grid.intr,
                        edges: &edges,
                        coords1: &self.coords,
                        targets: &mut targets,
                        weights: &mut weights,
                        sources: &sources,
                        eta: &mut eta,
                    },
                )
                .map_err(|e| ActorError::failed(e.to_string()))?;
        }
        for (k, e) in self.st.active.iter_mut().enumerate() {
            let (t, w) = (
                &targets[k * hw2..(k + 1) * hw2],
                &weights[k * hw2..(k + 1) * hw2],
            );
            for q in 0..hw2 {
                // Non-finite operator output is treated as "no information".
                if t[q].is_finite() && w[q].is_finite() {
                    e.target[q] = t[q];
                    e.weight[q] = w[q].clamp(0.0, 1.0);
                } else {
                    e.weight[q] = 0.0;
                }
            }
            e.age += 1;
        }
        for (k, &s) in sources.iter().enumerate() {
            let src = &eta[k * grid.hw()..(k + 1) * grid.hw()];
            for (dst, &v) in self.st.slots[s].eta.iter_mut().zip(src) {
                *dst = if v.is_finite() && v > 0.0 { v } else { 1e-6 };
            }
        }
        Ok(())
    }

    /// One BA call on poses `[t0, n)`; edges: active plus inactive ones with both ends `>= t0 - 3`
    /// (`use_inactive`).
    fn bundle_adjust(&mut self, t0: usize, use_inactive: bool) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let n = self.st.slots.len();
        let lo = t0.saturating_sub(3);
        let edges: Vec<&Edge> = self
            .st
            .active
            .iter()
            .chain(
                self.st
                    .inactive
                    .iter()
                    .filter(|e| use_inactive && e.i >= lo && e.j >= lo),
            )
            .collect();
        if edges.is_empty() {
            return Ok(());
        }
        // Local problem: every slot touched by an edge, plus the free window.
        let mut used = vec![false; n];
        for e in &edges {
            used[e.i] = true;
            used[e.j] = true;
        }
        let mut local = vec![usize::MAX; n];
        let mut slots_l = Vec::new();
        for k in 0..n {
            if used[k] || k >= t0 {
                local[k] = slots_l.len();
                slots_l.push(k);
            }
        }
        let hw = grid.hw();
        let p = &mut self.prob;
        p.intr = grid.intr;
        p.h = grid.h;
        p.w = grid.w;
        p.poses.clear();
        p.fixed.clear();
        p.disps.clear();
        p.eta.clear();
        p.edges.clear();
        p.targets.clear();
        p.weights.clear();
        for &k in &slots_l {
            let s = &self.st.slots[k];
            p.poses.push(s.pose);
            p.fixed.push(k < t0);
            p.disps.extend_from_slice(&s.disp);
            p.eta.extend_from_slice(&s.eta);
        }
        for e in &edges {
            p.edges.push((local[e.i], local[e.j]));
            p.targets.extend_from_slice(&e.target);
            p.weights.extend_from_slice(&e.weight);
        }
        let params = BaParams {
            eps: self.p.eps,
            lambda: self.p.lambda,
            ..BaParams::FRONTEND
        };
        self.ba
            .solve(p, &params)
            .map_err(|e| ActorError::failed(e.to_string()))?;
        if !p.poses.iter().all(Se3::is_finite) || !p.disps.iter().all(|d| d.is_finite()) {
            // Not applied; the caller undoes the update (or fails initialisation).
            self.diverged = true;
            return Ok(());
        }
        for (l, &k) in slots_l.iter().enumerate() {
            let s = &mut self.st.slots[k];
            s.pose = p.poses[l];
            s.disp.copy_from_slice(&p.disps[l * hw..(l + 1) * hw]);
        }
        Ok(())
    }

    /// Removes slot `r`, dropping its edges (not stored) and re-indexing the others.
    fn remove_slot(&mut self, r: usize) -> Slot {
        let slot = self.st.slots.remove(r);
        self.flow.forget(slot.frame);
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

    fn iterate(&mut self, calls: usize, t0: usize, use_inactive: bool) -> Result<(), ActorError> {
        for _ in 0..calls {
            self.operator_call()?;
            self.bundle_adjust(t0, use_inactive)?;
        }
        Ok(())
    }

    /// Initialisation on the collected keyframes (spec §6.8), without JDSA.
    fn initialize(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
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
        let it = self.p.init_iters;
        self.iterate(it, 1, false)?;
        self.proximity(0, 0, 2, self.p.init_nms, false)?;
        self.iterate(it, 1, false)?;
        // Remove redundant keyframes.
        let grid = self.grid()?;
        let mut removals = 0;
        while self.st.slots.len() > self.p.init_min_keyframes && removals < self.p.init_max_removals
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
        self.iterate(it, 1, false)?;
        if std::mem::take(&mut self.diverged) {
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
        let s = mean(&all) * self.p.scale_multiplier;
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
        let _ = ctx;
        Ok(())
    }

    /// The per-keyframe local update (spec §6.9). Returns the first slot whose estimate changed.
    fn update(&mut self, ctx: &mut Ctx) -> Result<usize, ActorError> {
        // Kept to undo the whole update when the new keyframe turns out lost.
        let before = self.st.clone();
        self.diverged = false;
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
        self.iterate(self.p.iters1, t0, true)?;

        // Lost tracking: the new keyframe's edges carry (almost) no weight, their residual
        // exploded, or BA diverged. The update is undone and the keyframe dropped.
        let newest = t1 - 1;
        let grid = self.grid()?;
        let h = edge_health(&grid, &self.st.slots, &self.st.active, newest);
        let diverged = std::mem::take(&mut self.diverged);
        if diverged || h.mean_weight < self.p.lost_weight || h.residual > self.p.lost_residual {
            self.st = before;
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
            return Ok(newest);
        }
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
            && covisibility(&grid, &self.st.slots, r, &mut self.coords) < self.p.covis_thresh;
        if removable {
            let slot = self.remove_slot(r);
            self.st.removed += 1;
            self.emit_slot(ctx, &slot, KeyframeStatus::Removed)?;
        } else {
            self.iterate(self.p.iters2, t0, true)?;
        }
        self.forget_old();
        Ok(t0
            .saturating_sub(3)
            .min(self.st.slots.len().saturating_sub(1)))
    }

    /// Drops images and inactive edges that can no longer take part (bounded memory).
    fn forget_old(&mut self) {
        let n = self.st.slots.len();
        let keep_from = n.saturating_sub(self.p.frontend_window + 5);
        self.st.inactive.retain(|e| e.i.max(e.j) >= keep_from);
        for k in 0..keep_from {
            let in_use = self.st.active.iter().any(|e| e.i == k || e.j == k);
            if !in_use && self.st.slots[k].image.is_some() {
                self.st.slots[k].image = None;
                let f = self.st.slots[k].frame;
                self.flow.forget(f);
            }
        }
    }

    fn emit_slot(&self, ctx: &mut Ctx, s: &Slot, status: KeyframeStatus) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let pose = s.pose.to_pose_wc();
        let kf = Keyframe {
            pose,
            inv_depth: ImageF32 {
                width: grid.w as u32,
                height: grid.h as u32,
                data: s.disp.clone(),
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
        let Payload::Frame(frame) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected Frame, got {}", msg.payload.msg_type()),
            ));
        };
        if !frame.camera.distortion.iter().all(|&k| k == 0.0) && self.st.received == 0 {
            ctx.warn("tracking.frontend: frames carry lens distortion; the pinhole model ignores it (undistort in preprocessing)");
        }
        self.push_slot(msg, frame)?;
        if !self.st.initialized {
            if self.st.slots.len() >= self.p.warmup {
                self.initialize(ctx)?;
                self.emit_from(ctx, 0)?;
            }
            return Ok(());
        }
        let from = self.update(ctx)?;
        self.emit_from(ctx, from)
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if !self.st.initialized {
            if self.st.slots.len() >= self.p.min_init_keyframes.max(2) {
                ctx.warn(format!(
                    "tracking.frontend: stream ended after {} keyframes (< warmup {}); initialised on those",
                    self.st.slots.len(),
                    self.p.warmup
                ));
                self.initialize(ctx)?;
            } else {
                ctx.warn(format!(
                    "tracking.frontend: only {} keyframes, no trajectory",
                    self.st.slots.len()
                ));
                return Ok(());
            }
        }
        if self.st.lost > 0 {
            ctx.warn(format!(
                "tracking.frontend: tracking lost on {} keyframes (frames {})",
                self.st.lost,
                ranges_text(&self.st.lost_runs)
            ));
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

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use hislam_msgs::Pose;
    use nalgebra::Vector3;

    use super::*;
    use crate::tracking::ba::SchurBa;
    use crate::tracking::kernel_ba::KernelBa;
    use crate::tracking::synthetic::{Oracle, Run, ate_sim3, drive, frame_msg, true_wc};

    fn frontend(speed: f64, blind: Vec<u64>) -> Frontend {
        Frontend::with_parts(
            FrontendParams::default(),
            Box::new(Oracle {
                speed,
                clamp: 4.0,
                blind,
            }),
            Box::new(SchurBa::default()),
        )
    }

    /// Latest Active keyframe pose per frame, removed ones dropped.
    fn final_keyframes(run: &Run) -> BTreeMap<u64, Pose> {
        let mut m = BTreeMap::new();
        for e in &run.emitted {
            if let Payload::Keyframe(k) = &e.payload {
                match k.status {
                    KeyframeStatus::Active => m.insert(e.frame, k.pose),
                    KeyframeStatus::Removed => m.remove(&e.frame),
                };
            }
        }
        m
    }

    fn ate(kfs: &BTreeMap<u64, Pose>, speed: f64) -> (f64, f64) {
        let est: Vec<Vector3<f64>> = kfs.values().map(|p| Vector3::from(p.t)).collect();
        let gt: Vec<Vector3<f64>> = kfs.keys().map(|&f| true_wc(f, speed).trans()).collect();
        ate_sim3(&est, &gt)
    }

    fn inputs(n: u64) -> Vec<(&'static str, Message)> {
        (0..n).map(|k| ("keyframes", frame_msg(k))).collect()
    }

    #[test]
    fn recovers_synthetic_trajectory_with_oracle_flow() {
        let mut f = frontend(1.0, vec![]);
        let run = drive(&mut f, OUTPUTS, &inputs(40), true).unwrap();
        let kfs = final_keyframes(&run);
        let st = f.state();
        assert!(st.initialized);
        assert_eq!(kfs.len(), st.slots.len());
        assert!(kfs.len() >= 12, "{} keyframes kept", kfs.len());
        assert!(st.active.len() <= FrontendParams::default().max_factors);
        let (rmse, _) = ate(&kfs, 1.0);
        // Trajectory extent is ~2.4 m; exact targets must give a near-exact trajectory.
        assert!(rmse < 0.01, "ATE {rmse} m over {} keyframes", kfs.len());
        // Scale normalisation held at init time: inverse depths stay in a sane normalised range.
        for s in &st.slots {
            let m = mean(&s.disp);
            assert!(
                m > 0.05 && m < 5.0,
                "frame {} mean inverse depth {m}",
                s.frame
            );
        }
        assert!(run.warnings.is_empty(), "{:?}", run.warnings);
    }

    #[test]
    fn kernel_ba_recovers_the_trajectory_too() {
        let mut f = Frontend::with_parts(
            FrontendParams::default(),
            Box::new(Oracle {
                speed: 1.0,
                clamp: 4.0,
                blind: vec![],
            }),
            Box::new(KernelBa),
        );
        let run = drive(&mut f, OUTPUTS, &inputs(24), true).unwrap();
        let kfs = final_keyframes(&run);
        assert!(kfs.len() >= 8);
        let (rmse, _) = ate(&kfs, 1.0);
        assert!(rmse < 0.01, "ATE {rmse} m");
    }

    #[test]
    fn snapshot_restore_continues_identically() {
        let all = inputs(22);
        let mut a = frontend(1.0, vec![]);
        let full = drive(&mut a, OUTPUTS, &all, true).unwrap();

        let mut b = frontend(1.0, vec![]);
        let first = drive(&mut b, OUTPUTS, &all[..16], false).unwrap();
        let snap = b.snapshot().unwrap();
        let mut c = frontend(1.0, vec![]);
        c.restore(&snap).unwrap();
        let rest = drive(&mut c, OUTPUTS, &all[16..], true).unwrap();
        let mut joined = first.emitted;
        joined.extend(rest.emitted);
        assert_eq!(joined, full.emitted);
        assert_eq!(c.snapshot().unwrap(), a.snapshot().unwrap());
        assert!(c.restore(&snap[..snap.len() / 2]).is_err());
    }

    #[test]
    fn lost_keyframe_is_dropped_with_warning_and_propagated() {
        let mut f = frontend(1.0, vec![17]);
        let run = drive(&mut f, OUTPUTS, &inputs(24), true).unwrap();
        assert!(
            run.warnings
                .iter()
                .any(|w| w.contains("frame 17: tracking lost")),
            "{:?}",
            run.warnings
        );
        assert_eq!(f.state().lost, 1);
        let kfs = final_keyframes(&run);
        assert!(!kfs.contains_key(&17));
        let (rmse, _) = ate(&kfs, 1.0);
        assert!(rmse < 0.01, "ATE {rmse}");
    }

    #[test]
    fn slow_motion_removes_redundant_keyframes_and_keeps_slots_whole() {
        let mut f = frontend(0.35, vec![]);
        let run = drive(&mut f, OUTPUTS, &inputs(40), true).unwrap();
        let st = f.state();
        assert!(st.removed > 0, "no keyframe removed at low speed");
        // Slots stay whole structs, in frame order, every field sized (spec 6.10 fix).
        let hw = st.grid.unwrap().hw();
        for w in st.slots.windows(2) {
            assert!(w[0].frame < w[1].frame);
        }
        for s in &st.slots {
            assert_eq!((s.disp.len(), s.eta.len()), (hw, hw));
        }
        for e in st.active.iter().chain(&st.inactive) {
            assert!(e.i < st.slots.len() && e.j < st.slots.len() && e.i != e.j);
        }
        let kfs = final_keyframes(&run);
        let (rmse, _) = ate(&kfs, 0.35);
        assert!(rmse < 0.01, "ATE {rmse}");
    }

    #[test]
    fn removing_a_slot_moves_every_field_and_reindexes_edges() {
        let mut f = frontend(1.0, vec![]);
        drive(&mut f, OUTPUTS, &inputs(14), false).unwrap();
        let n = f.st.slots.len();
        let after = f.st.slots[n - 1].clone();
        let edges_before =
            f.st.active
                .iter()
                .filter(|e| e.i == n - 1 || e.j == n - 1)
                .count();
        f.remove_slot(n - 2);
        assert_eq!(f.st.slots[n - 2], after);
        let edges_after =
            f.st.active
                .iter()
                .filter(|e| e.i == n - 2 || e.j == n - 2)
                .count();
        assert!(edges_after <= edges_before && edges_after > 0);
        assert!(f.st.active.iter().all(|e| e.i < n - 1 && e.j < n - 1));
    }

    #[test]
    fn short_stream_initialises_at_stop_and_bad_input_is_an_error() {
        let mut f = frontend(1.0, vec![]);
        let run = drive(&mut f, OUTPUTS, &inputs(6), true).unwrap();
        assert!(f.state().initialized);
        assert!(
            run.warnings
                .iter()
                .any(|w| w.contains("initialised on those"))
        );
        let kfs = final_keyframes(&run);
        assert!(kfs.len() >= 3);

        let mut g = frontend(1.0, vec![]);
        let bad = Message {
            meta: Default::default(),
            payload: Payload::Scalar(1.0),
        };
        assert!(drive(&mut g, OUTPUTS, &[("keyframes", bad)], false).is_err());
        let mut m = frame_msg(0);
        if let Payload::Frame(fr) = &mut m.payload {
            Arc::make_mut(fr).image.data.pop();
        }
        let e = drive(&mut g, OUTPUTS, &[("keyframes", m)], false)
            .err()
            .unwrap();
        assert!(e.to_string().contains("bytes"), "{e}");
    }

    #[test]
    fn params_defaults_and_unknown_flow() {
        let t: toml::Table = "flow = \"nope\"".parse().unwrap();
        let e = Frontend::build(&t, &BuildCtx::default()).err().unwrap();
        assert_eq!(e.key.as_deref(), Some("flow"));
        let t: toml::Table = "bogus = 1".parse().unwrap();
        assert!(Frontend::build(&t, &BuildCtx::default()).is_err());
        // Defaults: classical flow (kernels/flow) and kernels/ba.
        assert!(Frontend::build(&toml::Table::new(), &BuildCtx::default()).is_ok());
        let t: toml::Table = "ba = \"reference\"".parse().unwrap();
        assert!(Frontend::build(&t, &BuildCtx::default()).is_ok());
    }
}
