//! `loop.pgba`: the Sim(3) pose-graph bundle adjustment (spec 9.2) as its own actor. Answers each
//! [`PgbaRequest`] with one [`PgbaReply`]: the optimised Sim(3) poses and inverse depths of every
//! keyframe (the caller converts them back per spec 9.4), or a rejection with the reason (which
//! step, iteration and keyframe went non-finite, or that the cost rose), in which case the caller
//! keeps its state. The numerics are `hislam_ba::pgba`'s; the actor holds no state.

use std::sync::Arc;

use hislam_ba::{
    Edge, Intrinsics, PgbaOptions, PgbaProblem, RelPoseFactor, damping_from_operator, pgba_step,
};
use hislam_geom::Sim3;
use hislam_msgs::{Message, MsgType, Payload, PgbaKeyframeUpdate, PgbaReply, PgbaRequest};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::pose;

/// Params of `loop.pgba` (none yet: the request carries the solver settings).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LoopPgbaParams {}

/// Inputs and outputs of `loop.pgba`.
pub const INPUTS: &[PortSpec] = &[PortSpec::required("requests", MsgType::PgbaRequest)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::optional("replies", MsgType::PgbaReply)];

/// The kernel problem and options of a request, checked for consistent sizes and indices.
pub fn problem_from_request(r: &PgbaRequest) -> Result<(PgbaProblem, PgbaOptions), String> {
    let (h, w) = (r.h as usize, r.w as usize);
    let hw = h * w;
    let n = r.keyframes.len();
    let ne = r.edges.len();
    if r.targets.len() != ne * hw * 2 || r.weights.len() != ne * hw * 2 {
        return Err(format!(
            "{ne} edges on a {w}x{h} grid need {} targets and weights, got {} and {}",
            ne * hw * 2,
            r.targets.len(),
            r.weights.len()
        ));
    }
    let mut poses = Vec::with_capacity(n);
    let mut disps = Vec::with_capacity(n);
    let mut eta = Vec::with_capacity(n);
    for k in &r.keyframes {
        if k.disp.len() != hw || k.eta.len() != hw {
            return Err(format!(
                "keyframe of frame {}: {} inverse depths and {} damping values, the {w}x{h} grid has {hw}",
                k.frame,
                k.disp.len(),
                k.eta.len()
            ));
        }
        poses.push(Sim3::from_se3(&pose::from_parts(k.t_cw, k.q_cw)));
        disps.push(k.disp.to_vec());
        eta.push(k.eta.iter().map(|&e| damping_from_operator(e)).collect());
    }
    let pairs = |v: &[f32], e: usize| -> Vec<[f32; 2]> {
        v[e * hw * 2..(e + 1) * hw * 2]
            .chunks_exact(2)
            .map(|c| [c[0], c[1]])
            .collect()
    };
    let edges = r
        .edges
        .iter()
        .enumerate()
        .map(|(e, &(i, j))| Edge {
            i: i as usize,
            j: j as usize,
            target: pairs(&r.targets, e),
            weight: pairs(&r.weights, e),
        })
        .collect();
    let rel = r
        .rel
        .iter()
        .map(|f| RelPoseFactor {
            i: f.i as usize,
            j: f.j as usize,
            rel: pose::from_parts(f.t, f.q),
            var: f.var,
            valid: 1.0,
        })
        .collect();
    let problem = PgbaProblem {
        h,
        w,
        intrinsics: Intrinsics {
            fx: r.intr[0],
            fy: r.intr[1],
            cx: r.intr[2],
            cy: r.intr[3],
        },
        poses,
        disps,
        eta,
        edges,
        rel,
    };
    let opts = PgbaOptions {
        t0: r.t0 as usize,
        iterations: r.iters as usize,
        eps: r.eps,
        lambda: r.lambda,
        weight_scale: r.weight_scale,
        pose_weight: r.pose_weight,
        disp_min: r.min_disp,
        disp_max: r.max_disp,
        ..PgbaOptions::default()
    };
    Ok((problem, opts))
}

/// Solves a request: `steps` calls of [`pgba_step`]; any failure rejects the whole request.
pub fn solve(r: &PgbaRequest) -> PgbaReply {
    let reject = |why: String| PgbaReply {
        id: r.id,
        keyframes: Vec::new(),
        cost_before: f64::NAN,
        cost_after: f64::NAN,
        rejected: Some(why),
    };
    let (mut p, opts) = match problem_from_request(r) {
        Ok(x) => x,
        Err(e) => return reject(e),
    };
    let (mut before, mut after) = (f64::NAN, f64::NAN);
    for step in 0..r.steps {
        match pgba_step(&mut p, &opts) {
            Ok(st) => {
                if step == 0 {
                    before = st.initial_cost;
                }
                after = st.final_cost;
            }
            Err(e) => return reject(format!("step {step}: {e}")),
        }
    }
    PgbaReply {
        id: r.id,
        keyframes: p
            .poses
            .iter()
            .zip(&p.disps)
            .map(|(s, d)| {
                let (t_cw, q_cw) = pose::parts(&s.rigid());
                PgbaKeyframeUpdate {
                    t_cw,
                    q_cw,
                    scale: s.s,
                    disp: d.as_slice().into(),
                }
            })
            .collect(),
        cost_before: before,
        cost_after: after,
        rejected: None,
    }
}

/// The `loop.pgba` actor.
pub struct LoopPgba;

impl LoopPgba {
    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let _p: LoopPgbaParams = parse_params(table)?;
        Ok(Box::new(LoopPgba))
    }
}

impl Actor for LoopPgba {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::PgbaRequest(r) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected PgbaRequest, got {}", msg.payload.msg_type()),
            ));
        };
        let reply = solve(r);
        ctx.emit("replies", &msg.meta, Payload::PgbaReply(Arc::new(reply)))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(Vec::new())
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        hislam_runtime::restore_stateless("loop.pgba", state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_ba::induced_coords;
    use hislam_geom::{Se3, Vec6};
    use hislam_msgs::{PgbaKeyframe, PgbaRelPose};

    fn request(perturb: bool) -> PgbaRequest {
        let (h, w) = (12usize, 16usize);
        let k = Intrinsics {
            fx: 20.0,
            fy: 20.0,
            cx: 7.5,
            cy: 5.5,
        };
        let gt: Vec<Se3> = (0..4)
            .map(|i| {
                Se3::exp(&Vec6::new(
                    0.1 * i as f64,
                    0.02 * i as f64,
                    0.0,
                    0.0,
                    0.02 * i as f64,
                    0.0,
                ))
            })
            .collect();
        let disp = vec![0.3f32; h * w];
        let mut edges = Vec::new();
        let (mut targets, mut weights) = (Vec::new(), Vec::new());
        for (i, j) in [(0usize, 3usize), (3, 0), (0, 1), (1, 0), (2, 3), (3, 2)] {
            let (t, _) = induced_coords(&gt[i], &gt[j], &disp, &k, h, w);
            edges.push((i as u32, j as u32));
            targets.extend(t.iter().flatten());
            weights.extend(std::iter::repeat_n(1.0f32, 2 * h * w));
        }
        let mut est = gt.clone();
        if perturb {
            est[3] = Se3::exp(&Vec6::new(0.02, -0.01, 0.01, 0.0, 0.005, 0.0)).compose(&gt[3]);
        }
        let rel = (0..3)
            .map(|i| {
                let r = est[i + 1].compose(&est[i].inverse());
                let (t, q) = pose::parts(&r);
                PgbaRelPose {
                    i: i as u32,
                    j: i as u32 + 1,
                    t,
                    q,
                    var: [1e-2, 1e-2, 1e-2, 1e-3, 1e-3, 1e-3],
                }
            })
            .collect();
        PgbaRequest {
            id: 9,
            h: h as u32,
            w: w as u32,
            intr: [k.fx, k.fy, k.cx, k.cy],
            keyframes: est
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let (t_cw, q_cw) = pose::parts(p);
                    PgbaKeyframe {
                        frame: i as u64,
                        t_cw,
                        q_cw,
                        disp: disp.as_slice().into(),
                        eta: vec![1e-6; h * w].into(),
                    }
                })
                .collect(),
            t0: 2,
            edges,
            targets: targets.into(),
            weights: weights.into(),
            rel,
            steps: 3,
            iters: 2,
            eps: 1e-3,
            lambda: 1e-5,
            weight_scale: 1e-3,
            pose_weight: 1e-3,
            min_disp: 1e-3,
            max_disp: 10.0,
        }
    }

    #[test]
    fn solves_and_rejects() {
        let r = request(true);
        let a = solve(&r);
        assert!(a.rejected.is_none(), "{:?}", a.rejected);
        assert_eq!(a.keyframes.len(), 4);
        assert!(a.cost_after < a.cost_before);
        // Fixed keyframes keep their pose and scale.
        assert_eq!(a.keyframes[0].t_cw, r.keyframes[0].t_cw);
        assert_eq!(a.keyframes[1].scale, 1.0);
        // Same request, same bytes.
        assert_eq!(
            Payload::PgbaReply(Arc::new(solve(&r)))
                .encode()
                .expect("encode"),
            Payload::PgbaReply(Arc::new(a)).encode().expect("encode")
        );
        // NaN depth: rejected, with the reason.
        let mut bad = r.clone();
        let mut d = bad.keyframes[2].disp.to_vec();
        d[4] = f32::NAN;
        bad.keyframes[2].disp = d.into();
        let a = solve(&bad);
        assert!(a.keyframes.is_empty());
        assert!(
            a.rejected.as_deref().unwrap_or("").contains("step 0"),
            "{:?}",
            a.rejected
        );
        // Wrong sizes: rejected.
        let mut bad = r;
        bad.targets = vec![0.0; 3].into();
        assert!(solve(&bad).rejected.is_some());
    }
}
