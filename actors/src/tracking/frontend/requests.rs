//! The operator calls and BA solves of the frontend: in-process, or as requests to the flow and
//! BA actors and their replies (docs/tracking.md, "Flow actor", "BA actor").

use std::sync::Arc;

use hislam_ba::prior::AlignModel;
use hislam_ba::reference::PriorUse;
use hislam_geom::Se3;
use hislam_msgs::{BaReply, FlowKeyframe, FlowReply, FlowRequest, Payload};
use hislam_runtime::{ActorError, Ctx};

use super::{BaMode, BaOutstanding, FlowMode, Frontend, Loop, Outstanding, Then};
use crate::tracking::ba::BaParams;
use crate::tracking::ba_actor::{align_from_msg, request_from_problem};
use crate::tracking::graph::{Edge, reproject};
use crate::tracking::operator::{FlowCall, KeyframeView};
use crate::tracking::pose;

impl Frontend {
    /// Starts one operator call on the active edges. In-process (`flow = "classical"`) or with
    /// no active edge the call completes here and `Ok(false)` is returned; with flow actors a
    /// request is emitted and `Ok(true)` says the frontend now awaits the replies.
    pub(super) fn operator_call(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        let grid = self.grid()?;
        if self.st.active.is_empty() {
            return Ok(false);
        }
        let hw2 = grid.hw() * 2;
        let ne = self.st.active.len();
        self.coords.resize(ne * hw2, 0.0);
        let mut targets = vec![0.0f32; ne * hw2];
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
        let edges: Vec<(usize, usize)> = self.st.active.iter().map(|e| (e.i, e.j)).collect();
        match &mut self.flow {
            FlowMode::Local(op) => {
                let mut weights = vec![0.0f32; ne * hw2];
                let mut eta = vec![0.0f32; sources.len() * grid.hw()];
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
                op.update(
                    &views,
                    FlowCall {
                        h: grid.h,
                        w: grid.w,
                        intr: grid.intr,
                        edges: &edges,
                        coords1: &self.coords[..ne * hw2],
                        targets: &mut targets,
                        weights: &mut weights,
                        sources: &sources,
                        eta: &mut eta,
                    },
                )
                .map_err(|e| ActorError::failed(e.to_string()))?;
                self.apply_flow(&targets, &weights, &sources, &eta)?;
                Ok(false)
            }
            FlowMode::Actors { shards } => {
                let shards = *shards;
                // Keyframes the edges refer to, in slot order; edges and sources index them.
                let mut used: Vec<usize> = edges.iter().flat_map(|&(i, j)| [i, j]).collect();
                used.sort_unstable();
                used.dedup();
                let local = |k: usize| used.binary_search(&k).unwrap_or(0) as u32;
                let mut images = Vec::new();
                let mut keyframes = Vec::with_capacity(used.len());
                for &k in &used {
                    let s = &self.st.slots[k];
                    if !self.st.flow_sent.contains(&s.frame) {
                        let img = s.image.clone().ok_or_else(|| {
                            ActorError::failed(format!(
                                "keyframe of frame {} has no image any more",
                                s.frame
                            ))
                        })?;
                        images.push((s.frame, img));
                        self.st.flow_sent.insert(s.frame);
                    }
                    let (t_cw, q_cw) = pose::parts(&s.pose);
                    keyframes.push(FlowKeyframe {
                        frame: s.frame,
                        t_cw,
                        q_cw,
                        disp: s.disp.clone().into(),
                    });
                }
                let request = Arc::new(FlowRequest {
                    id: self.st.next_request,
                    h: grid.h as u32,
                    w: grid.w as u32,
                    intr: grid.intr,
                    keyframes,
                    edges: edges.iter().map(|&(i, j)| (local(i), local(j))).collect(),
                    coords1: self.coords[..ne * hw2].to_vec().into(),
                    targets: targets.into(),
                    sources: sources.iter().map(|&s| local(s)).collect(),
                    images,
                    forget: std::mem::take(&mut self.st.flow_forget),
                });
                self.st.next_request += 1;
                let newest = self.newest_stamp();
                ctx.emit_at(
                    "flow_requests",
                    newest.0,
                    newest.1,
                    Payload::FlowRequest(request.clone()),
                )?;
                self.st.outstanding = Some(Outstanding {
                    request,
                    replies: vec![None; shards],
                });
                Ok(true)
            }
        }
    }

    /// Takes one flow actor's reply; when every shard has answered, merges the replies in shard
    /// order, applies them and returns `true`.
    pub(super) fn take_reply(&mut self, reply: &Arc<FlowReply>) -> Result<bool, ActorError> {
        let bad = |why: String| ActorError::input("flow_replies", why);
        let Some(out) = self.st.outstanding.as_mut() else {
            return Err(bad(format!(
                "reply {} (shard {}) while no flow request is outstanding",
                reply.id, reply.shard
            )));
        };
        let shards = out.replies.len();
        if reply.id != out.request.id {
            return Err(bad(format!(
                "reply to request {}, the outstanding request is {}",
                reply.id, out.request.id
            )));
        }
        if reply.shards as usize != shards || reply.shard as usize >= shards {
            return Err(bad(format!(
                "reply from shard {} of {}, but the frontend has flow_shards = {shards}",
                reply.shard, reply.shards
            )));
        }
        if out.replies[reply.shard as usize].is_some() {
            return Err(bad(format!(
                "a second reply from shard {} to request {}",
                reply.shard, reply.id
            )));
        }
        out.replies[reply.shard as usize] = Some(reply.clone());
        if out.replies.iter().any(Option::is_none) {
            return Ok(false);
        }
        let Some(out) = self.st.outstanding.take() else {
            return Ok(false);
        };
        let r = &out.request;
        let hw = r.h as usize * r.w as usize;
        let (ne, ns) = (r.edges.len(), r.sources.len());
        let mut targets = vec![0.0f32; ne * hw * 2];
        let mut weights = vec![0.0f32; ne * hw * 2];
        let mut eta = vec![0.0f32; ns * hw];
        let (mut edge_seen, mut src_seen) = (vec![false; ne], vec![false; ns]);
        for rep in out.replies.iter().flatten() {
            if rep.targets.len() != rep.edges.len() * hw * 2
                || rep.weights.len() != rep.edges.len() * hw * 2
                || rep.eta.len() != rep.sources.len() * hw
            {
                return Err(bad(format!(
                    "reply {} of shard {}: array lengths do not match its {} edges and {} sources on a {}x{} grid",
                    rep.id,
                    rep.shard,
                    rep.edges.len(),
                    rep.sources.len(),
                    r.w,
                    r.h
                )));
            }
            for (n, &e) in rep.edges.iter().enumerate() {
                let e = e as usize;
                if e >= ne || edge_seen[e] {
                    return Err(bad(format!(
                        "reply {} of shard {}: edge {e} is out of range or answered twice",
                        rep.id, rep.shard
                    )));
                }
                edge_seen[e] = true;
                let (d, s) = (e * hw * 2..(e + 1) * hw * 2, n * hw * 2..(n + 1) * hw * 2);
                targets[d.clone()].copy_from_slice(&rep.targets[s.clone()]);
                weights[d].copy_from_slice(&rep.weights[s]);
            }
            for (n, &k) in rep.sources.iter().enumerate() {
                let k = k as usize;
                if k >= ns || src_seen[k] {
                    return Err(bad(format!(
                        "reply {} of shard {}: source {k} is out of range or answered twice",
                        rep.id, rep.shard
                    )));
                }
                src_seen[k] = true;
                eta[k * hw..(k + 1) * hw].copy_from_slice(&rep.eta[n * hw..(n + 1) * hw]);
            }
        }
        if edge_seen.iter().chain(&src_seen).any(|s| !s) {
            return Err(bad(format!(
                "the replies to request {} leave edges or sources unanswered (shard params of the flow actors?)",
                r.id
            )));
        }
        let mut sources: Vec<usize> = self.st.active.iter().map(|e| e.i).collect();
        sources.sort_unstable();
        sources.dedup();
        self.apply_flow(&targets, &weights, &sources, &eta)?;
        Ok(true)
    }

    /// Stores an operator call's results in the active edges and the sources' damping.
    pub(super) fn apply_flow(
        &mut self,
        targets: &[f32],
        weights: &[f32],
        sources: &[usize],
        eta: &[f32],
    ) -> Result<(), ActorError> {
        let grid = self.grid()?;
        let hw2 = grid.hw() * 2;
        if targets.len() != self.st.active.len() * hw2 || eta.len() != sources.len() * grid.hw() {
            return Err(ActorError::failed(
                "flow results do not match the active edges",
            ));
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

    /// Tells the operator that no later call refers to the keyframe of `frame`.
    pub(super) fn forget_frame(&mut self, frame: u64) {
        match &mut self.flow {
            FlowMode::Local(op) => op.forget(frame),
            FlowMode::Actors { .. } => {
                if self.st.flow_sent.remove(&frame) {
                    self.st.flow_forget.push(frame);
                }
            }
        }
    }

    /// One BA call on poses `[t0, n)`; edges: active plus inactive ones with both ends `>= t0 - 3`
    /// (`use_inactive`). In-process (or with no edge) the call completes here and `Ok(false)` is
    /// returned; with a BA actor a request is emitted and `Ok(true)` says the frontend now awaits
    /// the reply.
    pub(super) fn bundle_adjust(
        &mut self,
        t0: usize,
        use_inactive: bool,
        ctx: &mut Ctx,
    ) -> Result<bool, ActorError> {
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
            return Ok(false);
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
        p.prior.clear();
        p.align.clear();
        let with_prior = slots_l.iter().any(|&k| !self.st.slots[k].prior.is_empty());
        for &k in &slots_l {
            let s = &self.st.slots[k];
            p.poses.push(s.pose);
            p.fixed.push(k < t0);
            p.disps.extend_from_slice(&s.disp);
            p.eta.extend_from_slice(&s.eta);
            if with_prior {
                if s.prior.is_empty() {
                    p.prior.extend(std::iter::repeat_n(0.0, s.disp.len()));
                } else {
                    p.prior.extend_from_slice(&s.prior);
                }
                p.align.extend_from_slice(&s.align);
            }
        }
        for e in &edges {
            p.edges.push((local[e.i], local[e.j]));
            p.targets.extend_from_slice(&e.target);
            p.weights.extend_from_slice(&e.weight);
        }
        let prior = match self.st.prior_align.map(align_from_msg) {
            Some(model) if with_prior => PriorUse {
                model,
                alpha: self.p.prior_alpha,
                in_ba: model == AlignModel::Fixed,
                jdsa: model != AlignModel::Fixed && self.st.iter.is_some_and(jdsa_now),
            },
            _ => PriorUse::OFF,
        };
        let global = self
            .st
            .iter
            .is_some_and(|l| matches!(l.then, Then::Global { .. }));
        let (eps, lambda) = if global {
            (self.p.global_eps, self.p.global_lambda)
        } else {
            (self.p.eps, self.p.lambda)
        };
        let params = BaParams {
            eps,
            lambda,
            huber: self.p.huber,
            prior,
            ..BaParams::FRONTEND
        };
        match &mut self.ba {
            BaMode::Local(ba) => {
                ba.solve(p, &params)
                    .map_err(|e| ActorError::failed(e.to_string()))?;
                let p = std::mem::take(&mut self.prob);
                let applied = self.apply_ba(&slots_l, &p.poses, &p.disps, &p.align);
                self.prob = p;
                applied?;
                Ok(false)
            }
            BaMode::Actor => {
                let frames: Vec<u64> = slots_l.iter().map(|&k| self.st.slots[k].frame).collect();
                let request = Arc::new(request_from_problem(
                    self.st.next_ba_request,
                    p,
                    &params,
                    &frames,
                ));
                self.st.next_ba_request += 1;
                let newest = self.newest_stamp();
                ctx.emit_at(
                    "ba_requests",
                    newest.0,
                    newest.1,
                    Payload::BaRequest(request.clone()),
                )?;
                self.st.ba_outstanding = Some(BaOutstanding {
                    request,
                    slots: slots_l,
                });
                Ok(true)
            }
        }
    }

    /// Takes the BA actor's reply to the outstanding request and applies it.
    pub(super) fn take_ba_reply(&mut self, reply: &BaReply) -> Result<(), ActorError> {
        let bad = |why: String| ActorError::input("ba_replies", why);
        let Some(out) = self.st.ba_outstanding.take() else {
            return Err(bad(format!(
                "reply {} while no BA request is outstanding",
                reply.id
            )));
        };
        let r = &out.request;
        if reply.id != r.id {
            return Err(bad(format!(
                "reply to request {}, the outstanding request is {}",
                reply.id, r.id
            )));
        }
        let hw = r.h as usize * r.w as usize;
        if reply.keyframes.len() != r.keyframes.len()
            || reply.keyframes.iter().any(|k| k.disp.len() != hw)
        {
            return Err(bad(format!(
                "reply {}: {} keyframes for a request of {} on a {}x{} grid (or a wrong depth count)",
                reply.id,
                reply.keyframes.len(),
                r.keyframes.len(),
                r.w,
                r.h
            )));
        }
        let poses: Vec<Se3> = reply
            .keyframes
            .iter()
            .map(|k| pose::from_parts(k.t_cw, k.q_cw))
            .collect();
        let disps: Vec<f32> = reply
            .keyframes
            .iter()
            .flat_map(|k| k.disp.iter().copied())
            .collect();
        let align: Vec<f64> = if reply.keyframes.iter().all(|k| k.align.len() == 4) {
            reply
                .keyframes
                .iter()
                .flat_map(|k| k.align.iter().copied())
                .collect()
        } else {
            Vec::new()
        };
        self.apply_ba(&out.slots, &poses, &disps, &align)
    }

    /// Writes a solved problem (local keyframe `l` = slot `slots_l[l]`, `disps` keyframe-major)
    /// back to the slots, unless it holds non-finite values.
    pub(super) fn apply_ba(
        &mut self,
        slots_l: &[usize],
        poses: &[Se3],
        disps: &[f32],
        align: &[f64],
    ) -> Result<(), ActorError> {
        let hw = self.grid()?.hw();
        if poses.len() != slots_l.len()
            || disps.len() != slots_l.len() * hw
            || slots_l.iter().any(|&k| k >= self.st.slots.len())
        {
            return Err(ActorError::failed(
                "BA results do not match the problem's keyframes",
            ));
        }
        if !poses.iter().all(Se3::is_finite)
            || !disps.iter().all(|d| d.is_finite())
            || !align.iter().all(|a| a.is_finite())
        {
            // Not applied; the caller undoes the update (or fails initialisation).
            self.st.diverged = true;
            return Ok(());
        }
        for (l, &k) in slots_l.iter().enumerate() {
            let s = &mut self.st.slots[k];
            s.pose = poses[l];
            s.disp.copy_from_slice(&disps[l * hw..(l + 1) * hw]);
            if !s.prior.is_empty()
                && let Some(a) = align.get(4 * l..4 * l + 4)
            {
                s.align.copy_from_slice(a);
            }
        }
        Ok(())
    }
}

/// Whether the BA call of loop `lp` runs JDSA (spec §7.3, with this frontend's call counts):
/// initialisation blocks 2 and 3 from their third call, a keyframe update from its second call.
fn jdsa_now(lp: Loop) -> bool {
    let idx = lp.calls - lp.left;
    match lp.then {
        Then::Boot | Then::Init1 => false,
        Then::Init2 | Then::Init3 => (2..7).contains(&idx),
        Then::Update1 { .. } => idx >= 1,
        Then::Update2 { .. } => true,
        Then::Global { .. } => false,
        Then::LoopCheck | Then::LoopSettle => false,
    }
}
