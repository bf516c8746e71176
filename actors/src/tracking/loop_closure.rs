//! Loop closure in `tracking.frontend` (issue 14, spec 8, 9): the frontend side of the
//! `loop.detect` and `loop.pgba` actors. A child module of `frontend` (it works on the
//! frontend's state); `frontend.rs` only calls these hooks.
//!
//! With `loop_closure = "actor"`, after each keyframe update:
//! 1. relative-pose factors (spec 9.1, [`hislam_ba::relative_pose_factor`]) are extracted from
//!    the inactive edges not seen before (edges that left the active window), stored by frame
//!    index;
//! 2. a [`LoopQuery`] (every keyframe's pose and depth) goes to `loop_queries`; the frontend
//!    waits for the [`LoopCandidates`] on `loop_candidates` before its next keyframe, so loop
//!    results apply at a message-determined point (bit-identical runs);
//! 3. pairs released by the detector get a flow check: one operator call (the flow actors, or the
//!    in-process operator) on the loop edges in both directions, no BA; a pair whose mean
//!    confidence over both directions is below `loop_min_weight` is rejected and counted;
//! 4. the accepted pairs, the active edges, the inactive edges of their sources and all stored
//!    relative-pose factors form a [`PgbaRequest`] (keyframes before `max(2, oldest loop
//!    keyframe + 1)` fixed) to `pgba_requests`; the [`PgbaReply`] on `pgba_replies` is applied
//!    per spec 9.4 (`T = (R, t/s)`, inverse depth and prior alignment `× s`, stored relative
//!    translations `/ s_i`), or, when rejected, counted and warned with its reason;
//! 5. `loop_settle_calls` operator + BA calls re-settle the window, then every keyframe is
//!    re-emitted on `keyframes` (pose updates for the filler and the map).
//!
//! Poses are world→camera `T_cw`, inverse depths per coarse pixel in the run's scale.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use hislam_ba::{Intrinsics, RelPoseFactor, relative_pose_factor};
use hislam_geom::Se3;
use hislam_msgs::{
    LoopCandidates, LoopKeyframe, LoopQuery, Payload, PgbaKeyframe, PgbaRelPose, PgbaReply,
    PgbaRequest,
};
use hislam_runtime::{ActorError, Ctx};
use serde::{Deserialize, Serialize};

use super::{Frontend, Then};
use crate::tracking::graph::{Edge, Grid, reproject};
use crate::tracking::pose;

/// A stored relative-pose factor, by the keyframes' frame indices (slot indices change when
/// keyframes are removed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoredRel {
    pub fi: u64,
    pub fj: u64,
    /// Measured `T̃_ij` (camera i → camera j).
    #[serde(with = "crate::tracking::pose::serde_cw")]
    pub rel: Se3,
    /// Diagonal of its covariance, `(τ, φ)`.
    pub var: [f64; 6],
}

/// Loop pairs under the flow check, and the active edges put aside meanwhile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopCheck {
    pub pairs: Vec<(usize, usize)>,
    pub saved_active: Vec<Edge>,
    /// The depth damping of the loop edges' sources before the check's operator call (restored
    /// after it, so a check leaves the frontend's state as it was).
    pub saved_eta: Vec<(usize, Vec<f32>)>,
}

/// A PGBA request awaiting its reply: its id and the frame of each of its keyframes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgbaOutstanding {
    pub id: u64,
    pub frames: Vec<u64>,
    pub pairs: Vec<(u64, u64)>,
}

/// The loop-closure part of the frontend's state (snapshotted with it).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LoopClosureState {
    pub rel: Vec<StoredRel>,
    /// Inactive edges already turned into factors, by frame pair.
    pub rel_seen: BTreeSet<(u64, u64)>,
    pub next_query: u64,
    pub query_out: Option<u64>,
    pub check: Option<LoopCheck>,
    pub next_pgba: u64,
    pub pgba_out: Option<PgbaOutstanding>,
    /// Loop pairs the detector released, accepted by the flow check, rejected by it; PGBAs
    /// applied and rolled back.
    pub detected: u64,
    pub accepted: u64,
    pub rejected_flow: u64,
    pub applied: u64,
    pub rolled_back: u64,
    /// The sum of `ln s` over the PGBAs applied, `s` the Sim(3) scale each gave the newest
    /// keyframe: the window's inverse depths are `exp(log_scale)` times what they were in the
    /// run's own scale, and scale-dependent tests (the covisibility of keyframe removal, spec
    /// 6.3) divide it out. 0 without loop closure.
    pub log_scale: f64,
}

impl LoopClosureState {
    /// Whether a loop query or PGBA request awaits its reply.
    pub fn waiting(&self) -> bool {
        self.query_out.is_some() || self.pgba_out.is_some()
    }
}

impl Frontend {
    /// Loop closure is on (`loop_closure = "actor"`).
    pub(super) fn loop_closure_on(&self) -> bool {
        self.p.loop_closure == "actor"
    }

    /// Hook after a keyframe update: relative-pose factors from new inactive edges, then the
    /// loop query.
    pub(super) fn loop_after_update(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if !self.loop_closure_on() || !self.st.initialized {
            return Ok(());
        }
        let grid = self.grid()?;
        let (h, w) = (grid.h, grid.w);
        for e in &self.st.inactive {
            let (si, sj) = (&self.st.slots[e.i], &self.st.slots[e.j]);
            if !self.st.lc.rel_seen.insert((si.frame, sj.frame)) {
                continue;
            }
            if let Some(f) = self.edge_factor(&grid, e) {
                self.st.lc.rel.push(StoredRel {
                    fi: si.frame,
                    fj: sj.frame,
                    rel: f.rel,
                    var: f.var,
                });
            }
        }
        let keyframes = self
            .st
            .slots
            .iter()
            .map(|s| {
                let (t_cw, q_cw) = pose::parts(&s.pose);
                LoopKeyframe {
                    frame: s.frame,
                    t_cw,
                    q_cw,
                    disp: s.disp.clone().into(),
                }
            })
            .collect::<Vec<_>>();
        let n = keyframes.len();
        if n == 0 {
            return Ok(());
        }
        let id = self.st.lc.next_query;
        self.st.lc.next_query += 1;
        let q = LoopQuery {
            id,
            h: h as u32,
            w: w as u32,
            intr: grid.intr,
            keyframes,
            query: n as u32 - 1,
            flush: false,
        };
        let newest = self.newest_stamp();
        ctx.emit_at(
            "loop_queries",
            newest.0,
            newest.1,
            Payload::LoopQuery(Arc::new(q)),
        )?;
        self.st.lc.query_out = Some(id);
        Ok(())
    }

    /// The detector's answer: starts the flow check of the released pairs.
    pub(super) fn loop_take_candidates(&mut self, c: &LoopCandidates) -> Result<(), ActorError> {
        if self.st.lc.query_out != Some(c.id) {
            return Err(ActorError::input(
                "loop_candidates",
                format!(
                    "answer to query {}, the outstanding one is {:?}",
                    c.id, self.st.lc.query_out
                ),
            ));
        }
        self.st.lc.query_out = None;
        if c.pairs.is_empty() {
            return Ok(());
        }
        self.st.lc.detected += c.pairs.len() as u64;
        let slot_of: BTreeMap<u64, usize> = self
            .st
            .slots
            .iter()
            .enumerate()
            .map(|(k, s)| (s.frame, k))
            .collect();
        let pairs: Vec<(usize, usize)> = c
            .pairs
            .iter()
            .filter_map(|(a, b)| Some((*slot_of.get(a)?, *slot_of.get(b)?)))
            .filter(|(a, b)| a != b)
            .collect();
        let missing = c.pairs.len() - pairs.len();
        self.st.lc.rejected_flow += missing as u64;
        if pairs.is_empty() {
            return Ok(());
        }
        if pairs
            .iter()
            .any(|&(a, b)| self.st.slots[a].image.is_none() || self.st.slots[b].image.is_none())
        {
            // Images gone (they are kept while loop closure is on; only a restored old state
            // lacks them): nothing can be checked.
            self.st.lc.rejected_flow += pairs.len() as u64;
            return Ok(());
        }
        let grid = self.grid()?;
        let mut loop_edges = Vec::with_capacity(2 * pairs.len());
        for &(a, b) in &pairs {
            for (i, j) in [(a, b), (b, a)] {
                let mut target = vec![0.0; grid.hw() * 2];
                let (si, sj) = (&self.st.slots[i], &self.st.slots[j]);
                reproject(&grid, &si.pose, &sj.pose, &si.disp, &mut target);
                loop_edges.push(Edge {
                    i,
                    j,
                    target,
                    weight: vec![0.0; grid.hw() * 2],
                    age: 0,
                });
            }
        }
        let sources: BTreeSet<usize> = loop_edges.iter().map(|e| e.i).collect();
        let saved_eta = sources
            .iter()
            .map(|&k| (k, self.st.slots[k].eta.clone()))
            .collect();
        let saved_active = std::mem::replace(&mut self.st.active, loop_edges);
        self.st.lc.check = Some(LoopCheck {
            pairs,
            saved_active,
            saved_eta,
        });
        let n = self.st.slots.len();
        self.iterate(1, n, false, Then::LoopCheck);
        Ok(())
    }

    /// After the flow check's operator call: accept or reject each pair, then the PGBA request.
    pub(super) fn loop_after_check(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Some(check) = self.st.lc.check.take() else {
            return Ok(());
        };
        let loop_edges = std::mem::replace(&mut self.st.active, check.saved_active);
        // The check's damping goes into the PGBA request only; the frontend keeps its own.
        let fresh_eta: Vec<(usize, Vec<f32>)> = check
            .saved_eta
            .into_iter()
            .map(|(k, eta)| (k, std::mem::replace(&mut self.st.slots[k].eta, eta)))
            .collect();
        let mut accepted: Vec<Edge> = Vec::new();
        let mut pairs = Vec::new();
        for (p, &(a, b)) in check.pairs.iter().enumerate() {
            let (e1, e2) = (&loop_edges[2 * p], &loop_edges[2 * p + 1]);
            let n = (e1.weight.len() + e2.weight.len()).max(1);
            let mean_w = e1
                .weight
                .iter()
                .chain(&e2.weight)
                .map(|&w| w as f64)
                .sum::<f64>()
                / n as f64;
            let ok = mean_w >= self.p.loop_min_weight;
            ctx.warn(format!(
                "tracking.frontend: loop pair frames {}-{}: flow check mean confidence {mean_w:.3} ({})",
                self.st.slots[a].frame,
                self.st.slots[b].frame,
                if ok { "accepted" } else { "rejected" }
            ));
            if ok {
                accepted.push(e1.clone());
                accepted.push(e2.clone());
                pairs.push((self.st.slots[a].frame, self.st.slots[b].frame));
                self.st.lc.accepted += 1;
            } else {
                self.st.lc.rejected_flow += 1;
            }
        }
        if accepted.is_empty() {
            return Ok(());
        }
        let grid = self.grid()?;
        let oldest = accepted.iter().map(|e| e.i.min(e.j)).min().unwrap_or(0);
        let t0 = (oldest + 1).max(2).min(self.st.slots.len());
        // Edges: the loop edges, the active ones, and the inactive ones of their sources.
        let mut edges: Vec<&Edge> = accepted.iter().chain(self.st.active.iter()).collect();
        let sources: BTreeSet<usize> = edges.iter().map(|e| e.i).collect();
        edges.extend(self.st.inactive.iter().filter(|e| sources.contains(&e.i)));
        let hw2 = grid.hw() * 2;
        let mut targets = Vec::with_capacity(edges.len() * hw2);
        let mut weights = Vec::with_capacity(edges.len() * hw2);
        for e in &edges {
            targets.extend_from_slice(&e.target);
            weights.extend_from_slice(&e.weight);
        }
        let slot_of: BTreeMap<u64, usize> = self
            .st
            .slots
            .iter()
            .enumerate()
            .map(|(k, s)| (s.frame, k))
            .collect();
        let mut rel: Vec<PgbaRelPose> = self
            .st
            .lc
            .rel
            .iter()
            .filter_map(|r| {
                let (i, j) = (*slot_of.get(&r.fi)?, *slot_of.get(&r.fj)?);
                let (t, q) = pose::parts(&r.rel);
                Some(PgbaRelPose {
                    i: i as u32,
                    j: j as u32,
                    t,
                    q,
                    var: r.var,
                })
            })
            .collect();
        if self.p.loop_window_factors {
            rel.extend(self.window_factors(&grid));
        }
        let keyframes = self
            .st
            .slots
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let (t_cw, q_cw) = pose::parts(&s.pose);
                let eta = fresh_eta
                    .iter()
                    .find(|(f, _)| *f == k)
                    .map_or(&s.eta, |(_, e)| e);
                PgbaKeyframe {
                    frame: s.frame,
                    t_cw,
                    q_cw,
                    disp: s.disp.clone().into(),
                    eta: eta.clone().into(),
                }
            })
            .collect();
        let id = self.st.lc.next_pgba;
        self.st.lc.next_pgba += 1;
        let req = PgbaRequest {
            id,
            h: grid.h as u32,
            w: grid.w as u32,
            intr: grid.intr,
            keyframes,
            t0: t0 as u32,
            edges: edges.iter().map(|e| (e.i as u32, e.j as u32)).collect(),
            targets: targets.into(),
            weights: weights.into(),
            rel,
            steps: self.p.loop_pgba_steps as u32,
            iters: 2,
            eps: 1e-3,
            lambda: 1e-5,
            weight_scale: 1e-3,
            pose_weight: 1e-3,
            min_disp: 1e-3,
            max_disp: 10.0,
        };
        let newest = self.newest_stamp();
        ctx.emit_at(
            "pgba_requests",
            newest.0,
            newest.1,
            Payload::PgbaRequest(Arc::new(req)),
        )?;
        self.st.lc.pgba_out = Some(PgbaOutstanding {
            id,
            frames: self.st.slots.iter().map(|s| s.frame).collect(),
            pairs,
        });
        Ok(())
    }

    /// Relative-pose factors (spec 9.1) of the active edges at the current estimate, for one
    /// PGBA request (`loop_window_factors`); not stored: those edges get their own stored
    /// factor when they go inactive. Without them the keyframes of the local window are tied to
    /// each other by reprojection edges only, which hardly see a keyframe's Sim(3) scale when
    /// the camera mostly rotates, and their scales jump in the PGBA.
    fn window_factors(&self, grid: &Grid) -> Vec<PgbaRelPose> {
        self.st
            .active
            .iter()
            .filter_map(|e| {
                let f = self.edge_factor(grid, e)?;
                let (t, q) = pose::parts(&f.rel);
                Some(PgbaRelPose {
                    i: e.i as u32,
                    j: e.j as u32,
                    t,
                    q,
                    var: f.var,
                })
            })
            .collect()
    }

    /// The relative-pose factor (spec 9.1) of edge `e` from its targets and weights at the
    /// current poses and inverse depths; `None` for an edge of the wrong size or too few valid
    /// weights.
    fn edge_factor(&self, grid: &Grid, e: &Edge) -> Option<RelPoseFactor> {
        let (si, sj) = (&self.st.slots[e.i], &self.st.slots[e.j]);
        let target: Vec<[f32; 2]> = e.target.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        let weight: Vec<[f32; 2]> = e.weight.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        if target.len() != grid.hw() {
            return None;
        }
        let k = intrinsics(&grid.intr);
        relative_pose_factor(
            e.i, e.j, &si.pose, &sj.pose, &si.disp, &target, &weight, &k, grid.h, grid.w,
        )
    }

    /// The PGBA result: applied per spec 9.4 and followed by the re-settling calls, or counted
    /// and reported when rejected.
    pub(super) fn loop_take_pgba(
        &mut self,
        r: &PgbaReply,
        ctx: &mut Ctx,
    ) -> Result<(), ActorError> {
        let Some(out) = self.st.lc.pgba_out.take() else {
            return Err(ActorError::input(
                "pgba_replies",
                format!("reply {} while no PGBA request is outstanding", r.id),
            ));
        };
        if out.id != r.id {
            return Err(ActorError::input(
                "pgba_replies",
                format!("reply {}, the outstanding request is {}", r.id, out.id),
            ));
        }
        let pairs_text = out
            .pairs
            .iter()
            .map(|(a, b)| format!("{a}-{b}"))
            .collect::<Vec<_>>()
            .join(", ");
        let ok = r.rejected.is_none()
            && r.keyframes.len() == self.st.slots.len()
            && out.frames.len() == self.st.slots.len()
            && r.keyframes.iter().all(|k| {
                k.scale.is_finite()
                    && k.scale > 0.0
                    && k.t_cw.iter().chain(&k.q_cw).all(|v| v.is_finite())
                    && k.disp.iter().all(|d| d.is_finite())
            });
        if !ok {
            self.st.lc.rolled_back += 1;
            ctx.warn(format!(
                "tracking.frontend: loop closure PGBA rolled back (loop frames {pairs_text}): {}",
                r.rejected
                    .as_deref()
                    .unwrap_or("reply does not match the keyframes")
            ));
            return Ok(());
        }
        let mut scale_of: BTreeMap<u64, f64> = BTreeMap::new();
        for (slot, k) in self.st.slots.iter_mut().zip(&r.keyframes) {
            if k.disp.len() != slot.disp.len() {
                continue;
            }
            let s = k.scale;
            let rigid = pose::from_parts(k.t_cw, k.q_cw);
            slot.pose = Se3::new(rigid.rot, rigid.t / s);
            for (d, &nd) in slot.disp.iter_mut().zip(k.disp.iter()) {
                *d = (nd as f64 * s) as f32;
            }
            slot.align = slot.align.map(|a| a * s);
            scale_of.insert(slot.frame, s);
        }
        if let Some(&s) = self.st.slots.last().and_then(|k| scale_of.get(&k.frame)) {
            self.st.lc.log_scale += s.ln();
        }
        for f in &mut self.st.lc.rel {
            if let Some(&s) = scale_of.get(&f.fi) {
                f.rel.t /= s;
            }
        }
        self.st.lc.applied += 1;
        let t0 = self
            .st
            .active
            .iter()
            .map(|e| e.i)
            .min()
            .map_or(2, |m| (m + 1).max(2));
        self.iterate(self.p.loop_settle_calls, t0, true, Then::LoopSettle);
        Ok(())
    }

    /// After the re-settling calls: every keyframe moved, re-emit them all.
    pub(super) fn loop_after_settle(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.emit_from(ctx, 0)
    }

    /// The summary line (at stop).
    pub(super) fn loop_summary(&self, ctx: &mut Ctx) {
        if !self.loop_closure_on() {
            return;
        }
        let l = &self.st.lc;
        ctx.warn(format!(
            "tracking.frontend: loop closure: {} loop pairs detected, {} accepted, {} rejected by the flow check; {} PGBA applied, {} rolled back; {} relative-pose factors",
            l.detected,
            l.accepted,
            l.rejected_flow,
            l.applied,
            l.rolled_back,
            l.rel.len()
        ));
    }
}

/// Coarse intrinsics from `[fx, fy, cx, cy]`.
fn intrinsics(k: &[f64; 4]) -> Intrinsics {
    Intrinsics {
        fx: k[0],
        fy: k[1],
        cx: k[2],
        cy: k[3],
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use hislam_msgs::{Message, Meta};
    use hislam_runtime::{Actor, Emitted};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use crate::tracking::frontend::{self, Frontend, FrontendParams};
    use crate::tracking::kernel_ba::KernelBa;
    use crate::tracking::loop_detect::{LoopDetect, LoopDetectActorParams};
    use crate::tracking::loop_pgba;
    use crate::tracking::synthetic::{Oracle, frame_msg};
    use hislam_runtime::Ctx;

    fn msg(e: &Emitted) -> Message {
        Message {
            meta: Meta {
                seq: 0,
                frame: e.frame,
                stamp_ns: e.stamp_ns,
            },
            payload: e.payload.clone(),
        }
    }

    fn port(name: &str) -> usize {
        frontend::OUTPUTS
            .iter()
            .position(|p| p.name == name)
            .unwrap()
    }

    /// The frontend with loop closure on, its queries answered by an in-process `loop.detect`
    /// (short ages, so the synthetic run finds pairs) and its PGBA requests by `loop.pgba`:
    /// returns the keyframe outputs and the warnings.
    fn run(n: u64) -> (Vec<Emitted>, Vec<String>) {
        let p = FrontendParams {
            loop_closure: "actor".into(),
            ..FrontendParams::default()
        };
        let oracle = Box::new(Oracle::room(1.0));
        let mut fe = Frontend::with_parts(p, oracle, Box::new(KernelBa));
        let mut det = LoopDetect::new(LoopDetectActorParams {
            min_query: 8,
            min_age: 6,
            lag: 1,
            ..LoopDetectActorParams::default()
        });
        let (mut out, mut warnings) = (Vec::new(), Vec::new());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut inbox: VecDeque<(&str, Message)> =
            (0..n).map(|k| ("keyframes", frame_msg(k))).collect();
        let mut stage = 0;
        loop {
            let mut em = Vec::new();
            {
                let mut ctx = Ctx::new("fe", frontend::OUTPUTS, &mut em, &mut rng, &mut warnings);
                match (inbox.pop_front(), stage) {
                    (Some((port, m)), _) => fe.step(port, &m, &mut ctx).unwrap(),
                    (None, 0) => {
                        fe.flush(&mut ctx).unwrap();
                        stage = 1;
                    }
                    (None, _) => {
                        fe.stop(&mut ctx).unwrap();
                        stage = 2;
                    }
                }
            }
            for e in em {
                if e.port == port("loop_queries") {
                    let hislam_msgs::Payload::LoopQuery(q) = &e.payload else {
                        panic!("not a query")
                    };
                    let a = det.answer(q).unwrap();
                    inbox.push_back((
                        "loop_candidates",
                        Message {
                            meta: msg(&e).meta,
                            payload: hislam_msgs::Payload::LoopCandidates(std::sync::Arc::new(a)),
                        },
                    ));
                } else if e.port == port("pgba_requests") {
                    let hislam_msgs::Payload::PgbaRequest(r) = &e.payload else {
                        panic!("not a request")
                    };
                    inbox.push_back((
                        "pgba_replies",
                        Message {
                            meta: msg(&e).meta,
                            payload: hislam_msgs::Payload::PgbaReply(std::sync::Arc::new(
                                loop_pgba::solve(r),
                            )),
                        },
                    ));
                } else if e.port == port("keyframes") {
                    out.push(e);
                }
            }
            if stage == 2 {
                break;
            }
        }
        (out, warnings)
    }

    /// A run with loop closure on completes (every query answered before the next keyframe),
    /// accepts pairs and applies PGBA, reports its counts, and is deterministic.
    #[test]
    fn loop_closure_runs_and_is_deterministic() {
        let (a, wa) = run(40);
        let summary = wa
            .iter()
            .find(|w| w.contains("loop closure:"))
            .expect("summary line");
        assert!(summary.contains("loop pairs detected"), "{summary}");
        // The synthetic run finds pairs and applies PGBA (48 pairs, 2 PGBAs when written).
        assert!(
            !summary.contains(" 0 accepted") && !summary.contains(" 0 PGBA applied"),
            "{summary}"
        );
        assert!(!a.is_empty());
        let (b, wb) = run(40);
        assert_eq!(wa, wb);
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.payload, y.payload);
        }
    }
}
