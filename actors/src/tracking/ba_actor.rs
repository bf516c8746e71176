//! `tracking.ba`: dense bundle adjustment as its own actor (spec §6.4-6.7). It answers each
//! [`BaRequest`] of `tracking.frontend` (`ba = "actor"`) with a [`BaReply`]: the updated poses and
//! inverse depths of every keyframe of the request, after `iters` Gauss-Newton iterations with the
//! request's damping and bounds. The frontend keeps the factor graph; the request carries the
//! whole local problem, so the actor holds no state between requests.
//!
//! The problem travels as it is: [`problem_from_request`] rebuilds exactly the [`BaProblem`] and
//! [`BaParams`] the frontend would have passed to its in-process solver (same values, same order),
//! so the actor's answer is bit-identical to the in-process call (`ba = "kernel"`).

use std::sync::Arc;

use hislam_ba::prior::AlignModel;
use hislam_ba::reference::PriorUse;
use hislam_msgs::{
    BaKeyframe, BaKeyframeUpdate, BaPrior, BaReply, BaRequest, F32s, Message, MsgType, Payload,
    PriorAlign,
};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::ba::{BaParams, BaProblem, BaStats, BundleAdjuster};
use super::pose;

/// Params of `tracking.ba`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct BaActorParams {
    /// The solver: `"kernel"` (`hislam_ba::ba_step`) or `"reference"` (the CPU reference
    /// `hislam_ba::reference::SchurBa`).
    pub solver: String,
}

impl Default for BaActorParams {
    fn default() -> Self {
        BaActorParams {
            solver: "kernel".into(),
        }
    }
}

/// Inputs and outputs of `tracking.ba`.
pub const INPUTS: &[PortSpec] = &[PortSpec::required("requests", MsgType::BaRequest)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::optional("replies", MsgType::BaReply)];

/// Keyframe `k`'s `hw` values of a per-keyframe array (empty when it is too short).
fn grid(v: &[f32], k: usize, hw: usize) -> F32s {
    v.get(k * hw..(k + 1) * hw).unwrap_or(&[]).into()
}

/// The request for one BA call on `p` with `params` (`frames`: the keyframes' frame ids, in the
/// order of `p.poses`).
pub fn request_from_problem(
    id: u64,
    p: &BaProblem,
    params: &BaParams,
    frames: &[u64],
) -> BaRequest {
    let hw = p.h * p.w;
    let keyframes = p
        .poses
        .iter()
        .enumerate()
        .map(|(k, pose)| {
            let (t_cw, q_cw) = pose::parts(pose);
            BaKeyframe {
                frame: frames.get(k).copied().unwrap_or(0),
                t_cw,
                q_cw,
                fixed: p.fixed.get(k).copied().unwrap_or(false),
                disp: grid(&p.disps, k, hw),
                eta: grid(&p.eta, k, hw),
                prior: grid(&p.prior, k, hw),
                align: p.align.get(4 * k..4 * k + 4).unwrap_or(&[]).to_vec(),
            }
        })
        .collect();
    BaRequest {
        id,
        h: p.h as u32,
        w: p.w as u32,
        intr: p.intr,
        keyframes,
        edges: p.edges.iter().map(|&(i, j)| (i as u32, j as u32)).collect(),
        targets: p.targets.clone().into(),
        weights: p.weights.clone().into(),
        iters: params.iters as u32,
        eps: params.eps,
        lambda: params.lambda,
        min_depth: params.min_depth,
        weight_scale: params.weight_scale,
        min_disp: params.min_disp,
        huber: params.huber,
        prior: BaPrior {
            align: align_to_msg(params.prior.model),
            alpha: params.prior.alpha,
            in_ba: params.prior.in_ba,
            jdsa: params.prior.jdsa,
        },
    }
}

/// The message form of an alignment model.
pub fn align_to_msg(m: AlignModel) -> PriorAlign {
    match m {
        AlignModel::Fixed => PriorAlign::Fixed,
        AlignModel::Scale => PriorAlign::Scale,
        AlignModel::ScaleShift => PriorAlign::ScaleShift,
        AlignModel::Grid2x2 => PriorAlign::Grid2x2,
    }
}

/// The kernel form of a message's alignment model.
pub fn align_from_msg(m: PriorAlign) -> AlignModel {
    match m {
        PriorAlign::Fixed => AlignModel::Fixed,
        PriorAlign::Scale => AlignModel::Scale,
        PriorAlign::ScaleShift => AlignModel::ScaleShift,
        PriorAlign::Grid2x2 => AlignModel::Grid2x2,
    }
}

/// The problem and settings of a request, checked for consistent sizes and indices.
pub fn problem_from_request(r: &BaRequest) -> Result<(BaProblem, BaParams), String> {
    let (h, w) = (r.h as usize, r.w as usize);
    let hw = h * w;
    let n = r.keyframes.len();
    if let Some(k) = r
        .keyframes
        .iter()
        .find(|k| k.disp.len() != hw || k.eta.len() != hw)
    {
        return Err(format!(
            "keyframe of frame {}: {} inverse depths and {} damping values, the {w}x{h} grid has {hw}",
            k.frame,
            k.disp.len(),
            k.eta.len()
        ));
    }
    let ne = r.edges.len();
    if r.targets.len() != ne * hw * 2 || r.weights.len() != ne * hw * 2 {
        return Err(format!(
            "{ne} edges on a {w}x{h} grid need {} targets and weights, got {} and {}",
            ne * hw * 2,
            r.targets.len(),
            r.weights.len()
        ));
    }
    if r.edges
        .iter()
        .any(|&(i, j)| i as usize >= n || j as usize >= n)
    {
        return Err(format!("an edge index is not below {n}"));
    }
    let with_prior = r.keyframes.iter().any(|k| !k.prior.is_empty());
    if let Some(k) = r
        .keyframes
        .iter()
        .find(|k| with_prior && (k.prior.len() != hw || k.align.len() != 4))
    {
        return Err(format!(
            "keyframe of frame {}: {} prior values and {} alignment coefficients (the {w}x{h} grid needs {hw} and 4, for every keyframe once one has a prior)",
            k.frame,
            k.prior.len(),
            k.align.len()
        ));
    }
    let mut p = BaProblem {
        intr: r.intr,
        h,
        w,
        poses: Vec::with_capacity(n),
        fixed: Vec::with_capacity(n),
        disps: Vec::with_capacity(n * hw),
        eta: Vec::with_capacity(n * hw),
        edges: r
            .edges
            .iter()
            .map(|&(i, j)| (i as usize, j as usize))
            .collect(),
        targets: r.targets.to_vec(),
        weights: r.weights.to_vec(),
        prior: Vec::new(),
        align: Vec::new(),
    };
    for k in &r.keyframes {
        p.poses.push(pose::from_parts(k.t_cw, k.q_cw));
        p.fixed.push(k.fixed);
        p.disps.extend_from_slice(&k.disp);
        p.eta.extend_from_slice(&k.eta);
        if with_prior {
            p.prior.extend_from_slice(&k.prior);
            p.align.extend_from_slice(&k.align);
        }
    }
    let params = BaParams {
        iters: r.iters as usize,
        eps: r.eps,
        lambda: r.lambda,
        min_depth: r.min_depth,
        weight_scale: r.weight_scale,
        min_disp: r.min_disp,
        huber: r.huber,
        prior: PriorUse {
            model: align_from_msg(r.prior.align),
            alpha: r.prior.alpha,
            in_ba: r.prior.in_ba,
            jdsa: r.prior.jdsa,
        },
    };
    Ok((p, params))
}

/// The reply carrying the solved problem `p` (every keyframe, in order).
pub fn reply_from_problem(id: u64, p: &BaProblem, st: &BaStats) -> BaReply {
    let hw = p.h * p.w;
    BaReply {
        id,
        keyframes: p
            .poses
            .iter()
            .enumerate()
            .map(|(k, pose)| {
                let (t_cw, q_cw) = pose::parts(pose);
                BaKeyframeUpdate {
                    t_cw,
                    q_cw,
                    disp: grid(&p.disps, k, hw),
                    align: p.align.get(4 * k..4 * k + 4).unwrap_or(&[]).to_vec(),
                }
            })
            .collect(),
        cost_before: st.cost_before,
        cost_after: st.cost_after,
        failed_solves: st.failed_solves as u32,
    }
}

/// The BA actor.
pub struct BaActor {
    ba: Box<dyn BundleAdjuster>,
}

impl BaActor {
    /// A BA actor around an explicit solver (tests, alternative solvers).
    pub fn with_solver(ba: Box<dyn BundleAdjuster>) -> BaActor {
        BaActor { ba }
    }

    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: BaActorParams = parse_params(table)?;
        let ba =
            super::make_ba(&p.solver).map_err(|e| ParamError::new(Some("solver"), e.message))?;
        Ok(Box::new(BaActor::with_solver(ba)))
    }

    /// Solves one request.
    pub fn answer(&mut self, r: &BaRequest) -> Result<BaReply, ActorError> {
        let bad = |why: String| ActorError::input("requests", format!("request {}: {why}", r.id));
        let (mut p, params) = problem_from_request(r).map_err(bad)?;
        let st = self
            .ba
            .solve(&mut p, &params)
            .map_err(|e| bad(e.to_string()))?;
        Ok(reply_from_problem(r.id, &p, &st))
    }
}

impl Actor for BaActor {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::BaRequest(r) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected BaRequest, got {}", msg.payload.msg_type()),
            ));
        };
        let reply = self.answer(r)?;
        ctx.emit("replies", &msg.meta, Payload::BaReply(Arc::new(reply)))
    }

    /// No state between requests (solver buffers are scratch).
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(Vec::new())
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        hislam_runtime::restore_stateless("tracking.ba", state)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use hislam_msgs::Meta;
    use hislam_runtime::Emitted;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::tracking::ba::SchurBa;
    use crate::tracking::frontend::{self, Frontend, FrontendParams};
    use crate::tracking::kernel_ba::KernelBa;
    use crate::tracking::synthetic::{Oracle, drive, frame_msg};
    use hislam_geom::{Se3, Vec6};

    fn oracle() -> Box<Oracle> {
        Box::new(Oracle {
            blind: vec![17],
            ..Oracle::room(1.0)
        })
    }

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

    fn out_port(name: &str) -> usize {
        frontend::OUTPUTS
            .iter()
            .position(|p| p.name == name)
            .unwrap()
    }

    /// A frontend with a BA actor wired by hand (`solver` answers its requests). With `burst`,
    /// every keyframe is delivered before any reply; with `snap_at`, the frontend is snapshotted
    /// while its `snap_at`-th BA request is outstanding and replaced by a restored copy. Returns
    /// the frontend's outputs other than requests, its warnings and the number of BA requests.
    fn run_ba_actor(
        solver: fn() -> Box<dyn BundleAdjuster>,
        n: u64,
        burst: bool,
        snap_at: Option<u64>,
    ) -> (Vec<Emitted>, Vec<String>, u64) {
        let make =
            || Frontend::with_parts(FrontendParams::default(), oracle(), solver()).with_ba_actor();
        let mut fe = make();
        let mut ba = BaActor::with_solver(solver());
        let (mut out, mut warnings) = (Vec::new(), Vec::new());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut inbox: VecDeque<(&str, Message)> = VecDeque::new();
        let mut requests = 0u64;
        let mut feed = |fe: &mut Frontend,
                        call: &mut dyn FnMut(&mut Frontend, &mut Ctx) -> Result<(), ActorError>,
                        inbox: &mut VecDeque<(&str, Message)>| {
            let mut em = Vec::new();
            {
                let mut ctx = Ctx::new("fe", frontend::OUTPUTS, &mut em, &mut rng, &mut warnings);
                call(fe, &mut ctx).unwrap();
            }
            for e in em {
                if e.port == out_port("ba_requests") {
                    requests += 1;
                    if Some(requests) == snap_at {
                        let snap = fe.snapshot().unwrap();
                        *fe = make();
                        fe.restore(&snap).unwrap();
                    }
                    let (mut bem, mut r2, mut w2) =
                        (Vec::new(), ChaCha8Rng::seed_from_u64(1), Vec::new());
                    let mut ctx = Ctx::new("ba", OUTPUTS, &mut bem, &mut r2, &mut w2);
                    ba.step("requests", &msg(&e), &mut ctx).unwrap();
                    for r in bem {
                        inbox.push_back(("ba_replies", msg(&r)));
                    }
                } else {
                    out.push(e);
                }
            }
        };
        let mut pending: VecDeque<Message> = (0..n).map(frame_msg).collect();
        loop {
            if burst {
                while let Some(k) = pending.pop_front() {
                    inbox.push_back(("keyframes", k));
                }
            } else if inbox.is_empty()
                && let Some(k) = pending.pop_front()
            {
                inbox.push_back(("keyframes", k));
            }
            let Some((port, m)) = inbox.pop_front() else {
                break;
            };
            feed(&mut fe, &mut |fe, ctx| fe.step(port, &m, ctx), &mut inbox);
        }
        feed(&mut fe, &mut |fe, ctx| fe.flush(ctx), &mut inbox);
        while let Some((port, m)) = inbox.pop_front() {
            feed(&mut fe, &mut |fe, ctx| fe.step(port, &m, ctx), &mut inbox);
        }
        assert!(!fe.awaiting_feedback());
        feed(&mut fe, &mut |fe, ctx| fe.stop(ctx), &mut inbox);
        (out, warnings, requests)
    }

    fn reference() -> Box<dyn BundleAdjuster> {
        Box::new(SchurBa::default())
    }

    fn kernel() -> Box<dyn BundleAdjuster> {
        Box::new(KernelBa)
    }

    /// The graph path (BA requests to a `tracking.ba` actor, keyframes arriving while a request
    /// is outstanding, a snapshot taken mid-request) gives exactly the in-process outputs, for
    /// both solvers; the run includes a lost keyframe (frame 17), whose update is undone.
    #[test]
    fn ba_actor_gives_the_in_process_outputs() {
        let n = 30;
        let inputs: Vec<(&str, Message)> = (0..n).map(|k| ("keyframes", frame_msg(k))).collect();
        for solver in [reference as fn() -> Box<dyn BundleAdjuster>, kernel] {
            let mut local = Frontend::with_parts(FrontendParams::default(), oracle(), solver());
            let want = drive(&mut local, frontend::OUTPUTS, &inputs, true).unwrap();
            assert!(want.emitted.len() > 20);
            assert!(
                want.warnings.iter().any(|w| w.contains("frame 17")),
                "{:?}",
                want.warnings
            );
            for (burst, snap_at) in [(false, None), (true, None), (false, Some(40))] {
                let (got, warnings, requests) = run_ba_actor(solver, n, burst, snap_at);
                assert!(requests > 40, "{requests} requests");
                assert_eq!(got, want.emitted, "burst {burst}, snapshot {snap_at:?}");
                assert_eq!(warnings, want.warnings);
            }
        }
    }

    /// Request and reply carry the problem exactly: solving the rebuilt problem gives the same
    /// bits as solving the original one.
    #[test]
    fn request_roundtrip_rebuilds_the_problem_exactly() {
        let (h, w) = (3usize, 4usize);
        let hw = h * w;
        let p = BaProblem {
            intr: [4.0, 4.5, 1.5, 1.0],
            h,
            w,
            poses: vec![
                Se3::identity(),
                Se3::exp(&Vec6::new(0.1, 0.0, 0.02, 0.01, -0.02, 0.03)),
            ],
            fixed: vec![true, false],
            disps: (0..2 * hw).map(|k| 0.5 + 0.01 * k as f32).collect(),
            eta: vec![1e-3; 2 * hw],
            edges: vec![(0, 1), (1, 0)],
            targets: (0..2 * hw * 2).map(|k| (k % 5) as f32 * 0.7).collect(),
            weights: vec![0.5; 2 * hw * 2],
            // A prior on keyframe 1 only (0 elsewhere), aligned by JDSA after the BA.
            prior: (0..2 * hw)
                .map(|k| if k < hw { 0.0 } else { 0.3 + 0.02 * k as f32 })
                .collect(),
            align: vec![1.0, 1.0, 1.0, 1.0, 1.5, 1.4, 1.6, 1.5],
        };
        let params = BaParams {
            prior: PriorUse {
                model: AlignModel::Grid2x2,
                alpha: 0.01,
                in_ba: false,
                jdsa: true,
            },
            ..BaParams::FRONTEND
        };
        let r = request_from_problem(9, &p, &params, &[4, 8]);
        let wire = Payload::BaRequest(Arc::new(r)).encode().unwrap();
        let Payload::BaRequest(r) = Payload::decode(&wire).unwrap() else {
            panic!("not a request");
        };
        assert_eq!(r.keyframes[1].frame, 8);
        let (q, qp) = problem_from_request(&r).unwrap();
        assert_eq!(qp, params);
        assert_eq!(
            (&q.poses, &q.fixed, &q.disps, &q.eta, &q.edges),
            (&p.poses, &p.fixed, &p.disps, &p.eta, &p.edges)
        );
        assert_eq!((&q.targets, &q.weights), (&p.targets, &p.weights));
        assert_eq!((&q.prior, &q.align), (&p.prior, &p.align));
        let mut a = p.clone();
        KernelBa.solve(&mut a, &params).unwrap();
        let reply = BaActor::with_solver(kernel()).answer(&r).unwrap();
        assert_eq!(reply.id, 9);
        for (k, u) in reply.keyframes.iter().enumerate() {
            assert_eq!((u.t_cw, u.q_cw), pose::parts(&a.poses[k]));
            assert_eq!(u.disp[..], a.disps[k * hw..(k + 1) * hw]);
            assert_eq!(u.align[..], a.align[4 * k..4 * k + 4]);
        }
        assert_ne!(
            reply.keyframes[1].align,
            p.align[4..8],
            "JDSA did not move the grid"
        );
        assert_eq!(
            reply.keyframes[0].align,
            p.align[..4],
            "no prior, no alignment step"
        );
        assert_ne!(
            reply.keyframes[1].t_cw,
            pose::parts(&p.poses[1]).0,
            "BA did not move"
        );
    }

    #[test]
    fn bad_requests_replies_and_params_are_errors() {
        let t: toml::Table = "solver = \"nope\"".parse().unwrap();
        let e = BaActor::build(&t, &BuildCtx::default()).err().unwrap();
        assert_eq!(e.key.as_deref(), Some("solver"));
        assert!(BaActor::build(&toml::Table::new(), &BuildCtx::default()).is_ok());
        let t: toml::Table = "ba = \"actor\"".parse().unwrap();
        assert!(Frontend::build(&t, &BuildCtx::default()).is_ok());
        let t: toml::Table = "ba = \"nope\"".parse().unwrap();
        let e = Frontend::build(&t, &BuildCtx::default()).err().unwrap();
        assert_eq!(e.key.as_deref(), Some("ba"));

        // A request whose arrays do not match its grid names the request.
        let mut r = BaRequest {
            id: 5,
            h: 2,
            w: 2,
            intr: [2.0, 2.0, 0.5, 0.5],
            keyframes: vec![BaKeyframe {
                frame: 0,
                t_cw: [0.0; 3],
                q_cw: [0.0, 0.0, 0.0, 1.0],
                fixed: true,
                disp: vec![1.0; 4].into(),
                eta: vec![1e-6; 4].into(),
                prior: F32s::new(),
                align: vec![],
            }],
            edges: vec![(0, 1)],
            targets: vec![0.0; 8].into(),
            weights: vec![0.0; 8].into(),
            iters: 1,
            eps: 0.1,
            lambda: 1e-4,
            min_depth: 0.25,
            weight_scale: 0.001,
            min_disp: 0.001,
            huber: 0.0,
            prior: BaPrior::default(),
        };
        let mut a = BaActor::with_solver(kernel());
        let e = a.answer(&r).err().unwrap().to_string();
        assert!(e.contains("request 5") && e.contains("not below 1"), "{e}");
        r.edges.clear();
        let e = a.answer(&r).err().unwrap().to_string();
        assert!(e.contains("need 0 targets"), "{e}");

        // A reply while nothing is outstanding names the port.
        let mut fe =
            Frontend::with_parts(FrontendParams::default(), oracle(), kernel()).with_ba_actor();
        let reply = Message {
            meta: Meta::default(),
            payload: Payload::BaReply(Arc::new(BaReply {
                id: 0,
                keyframes: vec![],
                cost_before: 0.0,
                cost_after: 0.0,
                failed_solves: 0,
            })),
        };
        let e = drive(&mut fe, frontend::OUTPUTS, &[("ba_replies", reply)], false)
            .err()
            .unwrap();
        assert!(e.to_string().contains("ba_replies"), "{e}");
        // A frontend whose requests are never answered refuses to stop.
        let mut fe =
            Frontend::with_parts(FrontendParams::default(), oracle(), kernel()).with_ba_actor();
        let inputs: Vec<(&str, Message)> = (0..12).map(|k| ("keyframes", frame_msg(k))).collect();
        let e = drive(&mut fe, frontend::OUTPUTS, &inputs, true)
            .err()
            .unwrap();
        assert!(e.to_string().contains("BA request"), "{e}");
    }
}
