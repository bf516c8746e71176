//! `tracking.flow`: the flow operator as its own actor (spec §5.5 contract; the role of DROID's
//! update operator). It answers each [`FlowRequest`] of `tracking.frontend` with a
//! [`FlowReply`]: for each edge `(i, j)` of its shard the revised target coordinates of keyframe
//! `i`'s coarse grid in `j` and a confidence per coordinate in `[0, 1]`, and for each source
//! keyframe of its shard the per-pixel depth damping `eta`.
//!
//! Sharding: with `shards = N`, the actor with `shard = k` answers the sources whose rank in the
//! request's (sorted) source list is `k mod N`, with all of their outgoing edges. Edges are
//! grouped by source because a source's damping is a function of all of its edges' weights; so
//! every edge and source is computed exactly as with one shard, and results are bit-identical
//! for any `N`.
//!
//! Keyframe images arrive once (in the first request that refers to them) and are kept by frame id
//! until a request lists them in `forget`; pyramids are a cache of the operator (rebuilt on
//! demand, not part of the snapshot). The frontend sends nothing else in between, so there is no
//! race between edges and images.

use std::collections::BTreeMap;
use std::sync::Arc;

use hislam_geom::Se3;
use hislam_msgs::{FlowReply, FlowRequest, Frame, Message, MsgType, Payload};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::operator::{Correspondence, FlowCall, KeyframeView};
use super::pose;

/// Params of `tracking.flow`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FlowActorParams {
    /// The operator: `"classical"` (kernels/flow, spec §5.6).
    pub flow: String,
    /// This actor's shard, `0 <= shard < shards`.
    pub shard: usize,
    /// Number of flow actors the frontend's requests go to (the frontend's `flow_shards`).
    #[schemars(range(min = 1))]
    pub shards: usize,
    /// Classical operator: pixels whose weight is 0 whatever the match (first grid row/column,
    /// flat patch, prediction out of reach of the image, failed depth test) are not matched; their
    /// target is the prediction (`hislam_flow::EdgeShortcuts::skip_unweighted`).
    pub skip_unweighted: bool,
    /// Classical operator: a pixel whose previous target is within this many coarse px (max
    /// norm) of its prediction skips the integer search and starts LK at `warm_top_level`
    /// (0 disables it).
    #[schemars(range(min = 0.0))]
    pub warm_radius: f32,
    /// Classical operator: coarsest LK level of a warm-started pixel (0-2).
    #[schemars(range(max = 2))]
    pub warm_top_level: usize,
    /// Classical operator: LK iterations per pyramid level (index = level; absent: the kernel's
    /// default `[2, 2, 3, 4]`).
    pub lk_iters: Option<[usize; 4]>,
    /// Classical operator: LK stops once a step is below this many pixels of the level (absent:
    /// the kernel's default 0.02).
    pub lk_eps: Option<f32>,
    /// Classical operator: check each match by matching the destination patch back into the
    /// source through the whole coarse-to-fine chain (`hislam_flow::FlowParams::fb_match`)
    /// instead of a few level-0 LK steps, which converge back to the source for a consistently
    /// wrong match; the confidence then marks wrong matches more reliably (costs more).
    pub fb_match: bool,
    /// Classical operator: radius (coarse px) of the integer ZNCC search around the prediction
    /// (absent: the kernel's default 2).
    pub search_radius: Option<i32>,
}

impl Default for FlowActorParams {
    fn default() -> Self {
        FlowActorParams {
            flow: "classical".into(),
            shard: 0,
            shards: 1,
            skip_unweighted: true,
            warm_radius: 0.0,
            warm_top_level: 1,
            lk_iters: None,
            lk_eps: None,
            fb_match: false,
            search_radius: None,
        }
    }
}

/// Inputs and outputs of `tracking.flow`.
pub const INPUTS: &[PortSpec] = &[PortSpec::required("requests", MsgType::FlowRequest)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::optional("replies", MsgType::FlowReply)];

/// The flow actor.
pub struct FlowActor {
    p: FlowActorParams,
    op: Box<dyn Correspondence>,
    /// Keyframe images by frame id (the actor's state).
    images: BTreeMap<u64, Arc<Frame>>,
}

impl FlowActor {
    /// A flow actor around an explicit operator (tests, alternative operators).
    pub fn with_operator(p: FlowActorParams, op: Box<dyn Correspondence>) -> FlowActor {
        FlowActor {
            p,
            op,
            images: BTreeMap::new(),
        }
    }

    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: FlowActorParams = parse_params(table)?;
        if p.shards == 0 {
            return Err(ParamError::new(Some("shards"), "must be at least 1"));
        }
        if p.shard >= p.shards {
            return Err(ParamError::new(
                Some("shard"),
                format!("shard {} is not below shards = {}", p.shard, p.shards),
            ));
        }
        if !(p.warm_radius.is_finite() && p.warm_radius >= 0.0) {
            return Err(ParamError::new(
                Some("warm_radius"),
                "must be finite and >= 0",
            ));
        }
        let op: Box<dyn Correspondence> = match p.flow.as_str() {
            "classical" => {
                let mut c = super::classical::ClassicalFlow::default();
                c.shortcuts = hislam_flow::EdgeShortcuts {
                    skip_unweighted: p.skip_unweighted,
                    warm_radius: p.warm_radius,
                    warm_top_level: p.warm_top_level,
                };
                c.params.fb_match = p.fb_match;
                if let Some(r) = p.search_radius {
                    if !(0..=8).contains(&r) {
                        return Err(ParamError::new(Some("search_radius"), "must be in 0..=8"));
                    }
                    c.params.search_radius = r;
                }
                if let Some(it) = p.lk_iters {
                    c.params.lk_iters = it;
                }
                if let Some(eps) = p.lk_eps {
                    if !(eps.is_finite() && eps >= 0.0) {
                        return Err(ParamError::new(Some("lk_eps"), "must be finite and >= 0"));
                    }
                    c.params.lk_eps = eps;
                }
                if c.shortcuts.warm_top_level > c.params.lk_top_level {
                    return Err(ParamError::new(
                        Some("warm_top_level"),
                        format!("must be at most {}", c.params.lk_top_level),
                    ));
                }
                Box::new(c)
            }
            other => super::make_operator(other)?,
        };
        Ok(Box::new(FlowActor::with_operator(p, op)))
    }

    /// Answers one request (this shard's part).
    pub fn answer(&mut self, r: &FlowRequest) -> Result<FlowReply, ActorError> {
        let bad = |why: String| ActorError::input("requests", format!("request {}: {why}", r.id));
        for f in &r.forget {
            self.images.remove(f);
            self.op.forget(*f);
        }
        for (f, img) in &r.images {
            self.images.insert(*f, img.clone());
        }
        let (h, w) = (r.h as usize, r.w as usize);
        let hw = h * w;
        let nk = r.keyframes.len();
        let ne = r.edges.len();
        if r.coords1.len() != ne * hw * 2 || r.targets.len() != ne * hw * 2 {
            return Err(bad(format!(
                "{ne} edges on a {w}x{h} grid need {} coordinates, got {} and {}",
                ne * hw * 2,
                r.coords1.len(),
                r.targets.len()
            )));
        }
        if let Some(k) = r.keyframes.iter().find(|k| k.disp.len() != hw) {
            return Err(bad(format!(
                "keyframe of frame {}: {} inverse depths, the grid has {hw}",
                k.frame,
                k.disp.len()
            )));
        }
        if r.edges
            .iter()
            .any(|&(i, j)| i as usize >= nk || j as usize >= nk)
            || r.sources.iter().any(|&s| s as usize >= nk)
        {
            return Err(bad(format!("an edge or source index is not below {nk}")));
        }
        // This shard's sources (by rank) and their outgoing edges, in request order.
        let n = self.p.shards;
        let my_src: Vec<u32> = (0..r.sources.len() as u32)
            .filter(|&s| s as usize % n == self.p.shard)
            .collect();
        let my_kf: Vec<u32> = my_src.iter().map(|&s| r.sources[s as usize]).collect();
        let my_edges: Vec<u32> = (0..ne as u32)
            .filter(|&e| my_kf.contains(&r.edges[e as usize].0))
            .collect();
        let mut reply = FlowReply {
            id: r.id,
            shard: self.p.shard as u32,
            shards: n as u32,
            edges: my_edges.clone(),
            targets: Vec::with_capacity(my_edges.len() * hw * 2).into(),
            weights: vec![0.0; my_edges.len() * hw * 2].into(),
            sources: my_src,
            eta: vec![0.0; my_kf.len() * hw].into(),
        };
        if my_edges.is_empty() {
            return Ok(reply);
        }
        let mut coords1 = Vec::with_capacity(my_edges.len() * hw * 2);
        for &e in &my_edges {
            let o = e as usize * hw * 2;
            coords1.extend_from_slice(&r.coords1[o..o + hw * 2]);
            reply
                .targets
                .make_mut()
                .extend_from_slice(&r.targets[o..o + hw * 2]);
        }
        let poses: Vec<Se3> = r
            .keyframes
            .iter()
            .map(|k| pose::from_parts(k.t_cw, k.q_cw))
            .collect();
        let views: Vec<KeyframeView> = r
            .keyframes
            .iter()
            .zip(&poses)
            .map(|(k, pose)| KeyframeView {
                frame: k.frame,
                image: self.images.get(&k.frame),
                pose,
                disp: &k.disp,
            })
            .collect();
        let edges: Vec<(usize, usize)> = my_edges
            .iter()
            .map(|&e| {
                let (i, j) = r.edges[e as usize];
                (i as usize, j as usize)
            })
            .collect();
        let sources: Vec<usize> = my_kf.iter().map(|&s| s as usize).collect();
        self.op
            .update(
                &views,
                FlowCall {
                    h,
                    w,
                    intr: r.intr,
                    edges: &edges,
                    coords1: &coords1,
                    targets: &mut reply.targets,
                    weights: &mut reply.weights,
                    sources: &sources,
                    eta: &mut reply.eta,
                },
            )
            .map_err(|e| bad(e.to_string()))?;
        Ok(reply)
    }
}

impl Actor for FlowActor {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::FlowRequest(r) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected FlowRequest, got {}", msg.payload.msg_type()),
            ));
        };
        let reply = self.answer(r)?;
        ctx.emit("replies", &msg.meta, Payload::FlowReply(Arc::new(reply)))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.images).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        let images: BTreeMap<u64, Arc<Frame>> =
            postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        for f in self.images.keys() {
            self.op.forget(*f);
        }
        self.images = images;
        Ok(())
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
    use crate::tracking::synthetic::{Oracle, drive, frame_msg};

    fn oracle() -> Box<dyn Correspondence> {
        Box::new(Oracle::room(1.0))
    }

    fn msg(e: &Emitted, seq: u64) -> Message {
        Message {
            meta: Meta {
                seq,
                frame: e.frame,
                stamp_ns: e.stamp_ns,
            },
            payload: e.payload.clone(),
        }
    }

    /// Frontend and `shards` flow actors wired by hand: requests go to every shard, replies come
    /// back in reverse shard order. With `burst`, every keyframe is delivered before any reply
    /// (the frontend must queue them). Returns the frontend's outputs other than requests.
    fn run_actors(shards: usize, n: u64, burst: bool) -> (Vec<Emitted>, Vec<String>, u64) {
        let p = FrontendParams::default();
        let mut fe = Frontend::with_flow_actors(p, shards, Box::new(SchurBa::default()));
        let mut flows: Vec<FlowActor> = (0..shards)
            .map(|k| {
                FlowActor::with_operator(
                    FlowActorParams {
                        shard: k,
                        shards,
                        ..FlowActorParams::default()
                    },
                    oracle(),
                )
            })
            .collect();
        let (mut out, mut warnings) = (Vec::new(), Vec::new());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut inbox: VecDeque<(&str, Message)> = VecDeque::new();
        let mut seq = 0u64;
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
                seq += 1;
                if e.port == 2 {
                    requests += 1;
                    let m = msg(&e, seq);
                    for f in flows.iter_mut().rev() {
                        let mut fem = Vec::new();
                        let (mut r2, mut w2) = (ChaCha8Rng::seed_from_u64(1), Vec::new());
                        let mut ctx = Ctx::new("flow", OUTPUTS, &mut fem, &mut r2, &mut w2);
                        f.step("requests", &m, &mut ctx).unwrap();
                        for r in fem {
                            inbox.push_back(("flow_replies", msg(&r, 0)));
                        }
                    }
                } else {
                    out.push(e);
                }
            }
        };
        let kfs: Vec<Message> = (0..n).map(frame_msg).collect();
        let mut pending: VecDeque<Message> = kfs.into();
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

    /// The graph path (requests to flow actors, 1 or 2 shards, keyframes arriving while requests
    /// are outstanding) gives exactly the outputs of the in-process operator.
    #[test]
    fn flow_actors_give_the_in_process_outputs_for_any_shard_count_and_interleaving() {
        let n = 30;
        let mut local = Frontend::with_parts(
            FrontendParams::default(),
            oracle(),
            Box::new(SchurBa::default()),
        );
        let inputs: Vec<(&str, Message)> = (0..n).map(|k| ("keyframes", frame_msg(k))).collect();
        let want = drive(&mut local, frontend::OUTPUTS, &inputs, true).unwrap();
        assert!(want.emitted.len() > 20);
        for (shards, burst) in [(1, false), (2, false), (2, true), (3, true)] {
            let (got, warnings, requests) = run_actors(shards, n, burst);
            assert!(requests > 30, "{requests} requests");
            assert_eq!(got, want.emitted, "{shards} shards, burst {burst}");
            assert_eq!(warnings, want.warnings);
        }
    }

    /// A short stream initialises at the end of input through the flow actors too.
    #[test]
    fn short_stream_initialises_at_end_of_input_through_requests() {
        let mut local = Frontend::with_parts(
            FrontendParams::default(),
            oracle(),
            Box::new(SchurBa::default()),
        );
        let inputs: Vec<(&str, Message)> = (0..6).map(|k| ("keyframes", frame_msg(k))).collect();
        let want = drive(&mut local, frontend::OUTPUTS, &inputs, true).unwrap();
        let (got, warnings, requests) = run_actors(2, 6, true);
        assert!(requests > 0);
        assert!(!got.is_empty());
        assert_eq!(got, want.emitted);
        assert!(warnings.iter().any(|w| w.contains("initialised on those")));
    }

    #[test]
    fn bad_replies_and_params_are_errors() {
        let t: toml::Table = "shard = 2\nshards = 2".parse().unwrap();
        let e = FlowActor::build(&t, &BuildCtx::default()).err().unwrap();
        assert_eq!(e.key.as_deref(), Some("shard"));
        let t: toml::Table = "flow = \"nope\"".parse().unwrap();
        assert!(FlowActor::build(&t, &BuildCtx::default()).is_err());
        let t: toml::Table = "warm_top_level = 3".parse().unwrap();
        let e = FlowActor::build(&t, &BuildCtx::default()).err().unwrap();
        assert_eq!(e.key.as_deref(), Some("warm_top_level"));
        let t: toml::Table = "warm_radius = -1.0".parse().unwrap();
        let e = FlowActor::build(&t, &BuildCtx::default()).err().unwrap();
        assert_eq!(e.key.as_deref(), Some("warm_radius"));
        let t: toml::Table = "lk_iters = [1, 1, 1, 1]\nlk_eps = 0.05".parse().unwrap();
        assert!(FlowActor::build(&t, &BuildCtx::default()).is_ok());
        // A reply while nothing is outstanding names the port.
        let mut fe =
            Frontend::with_flow_actors(FrontendParams::default(), 1, Box::new(SchurBa::default()));
        let reply = Message {
            meta: Meta::default(),
            payload: Payload::FlowReply(Arc::new(FlowReply {
                id: 0,
                shard: 0,
                shards: 1,
                edges: vec![],
                targets: hislam_msgs::F32s::new(),
                weights: hislam_msgs::F32s::new(),
                sources: vec![],
                eta: hislam_msgs::F32s::new(),
            })),
        };
        let e = drive(
            &mut fe,
            frontend::OUTPUTS,
            &[("flow_replies", reply)],
            false,
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("flow_replies"), "{e}");
    }
}
