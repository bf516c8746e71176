//! `map.adam`: the map's optimiser as its own actor (spec 10.8, 11.3). It holds Adam's moments
//! for every Gaussian parameter and the learning rates of each group, follows the map's layout
//! changes, and answers each [`MapAdamRequest`] (one iteration's gradients) with the step to add
//! to the parameters. In the refinement a request also carries one keyframe's camera gradients
//! (pose twist and exposure); each keyframe has its own Adam for those (its own step count), as
//! in the reference. Another optimiser is a one-line change in `graph.toml`: it only needs this
//! request/reply contract (docs/map.md).

use std::collections::BTreeMap;
use std::sync::Arc;

use hislam_msgs::{LayoutChange, MapAdamReply, MapAdamRequest, Message, MsgType, Payload};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use hislam_splat::adam::{self, Adam, AdamConfig, VecAdam};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{grads_from_params, params_from_step};

/// Params of `map.adam`. Defaults are the reference's (spec 10.8; refinement 11.3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MapAdamParams {
    /// Learning rate of the means, world units per step (reference `1.6e-4 * 6`).
    pub lr_means: f32,
    /// Of the colours (linear RGB; the reference's 2.5e-3 on SH DC times 0.28209479).
    pub lr_colors: f32,
    /// Of the opacity logits.
    pub lr_opacity: f32,
    /// Of the log-scales (reference `1e-3 * 6`).
    pub lr_scales: f32,
    /// Of the quaternions.
    pub lr_rotations: f32,
    /// Of a keyframe's pose twist in the refinement (reference `pose_lr` 1e-4).
    pub lr_pose: f32,
    /// Of a keyframe's exposure `[a, b]` in the refinement (reference 0.01).
    pub lr_exposure: f32,
    pub beta1: f32,
    pub beta2: f32,
    /// Adam's epsilon (reference 1e-15).
    pub eps: f32,
}

impl Default for MapAdamParams {
    fn default() -> Self {
        let c = AdamConfig::default();
        Self {
            lr_means: c.lr_means,
            lr_colors: c.lr_colors,
            lr_opacity: c.lr_opacity,
            lr_scales: c.lr_scales,
            lr_rotations: c.lr_rotations,
            lr_pose: 1e-4,
            lr_exposure: 0.01,
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.eps,
        }
    }
}

pub const INPUTS: &[PortSpec] = &[PortSpec::required("requests", MsgType::MapAdamRequest)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::optional("replies", MsgType::MapAdamReply)];

#[derive(Debug, Default, Serialize, Deserialize)]
struct State {
    adam: Adam,
    cameras: BTreeMap<u64, VecAdam>,
}

/// The `map.adam` actor.
#[derive(Debug)]
pub struct MapAdam {
    p: MapAdamParams,
    st: State,
}

impl MapAdam {
    pub fn build(table: &toml::Table, _ctx: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: MapAdamParams = parse_params(table)?;
        let lrs = [
            ("lr_means", p.lr_means),
            ("lr_colors", p.lr_colors),
            ("lr_opacity", p.lr_opacity),
            ("lr_scales", p.lr_scales),
            ("lr_rotations", p.lr_rotations),
            ("lr_pose", p.lr_pose),
            ("lr_exposure", p.lr_exposure),
        ];
        for (k, v) in lrs {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ParamError::new(
                    Some(k),
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        if !(p.beta1 >= 0.0 && p.beta1 < 1.0 && p.beta2 >= 0.0 && p.beta2 < 1.0) {
            return Err(ParamError::new(Some("beta1"), "betas must be in [0, 1)"));
        }
        Ok(Box::new(MapAdam::new(p)))
    }

    pub fn new(p: MapAdamParams) -> Self {
        let st = State {
            adam: Adam::new(config(&p), 0),
            cameras: BTreeMap::new(),
        };
        MapAdam { p, st }
    }

    /// The step for one request.
    pub fn answer(&mut self, r: &MapAdamRequest) -> Result<MapAdamReply, String> {
        for ch in &r.layout {
            let k = match ch {
                LayoutChange::Append(n) => adam::LayoutChange::Append(*n as usize),
                LayoutChange::Retain(keep) => adam::LayoutChange::Retain(keep.clone()),
                LayoutChange::Reset(ids) => {
                    adam::LayoutChange::Reset(ids.iter().map(|i| *i as usize).collect())
                }
            };
            self.st.adam.apply_layout(&k).map_err(|e| e.to_string())?;
        }
        let n = self.st.adam.len();
        let grads = grads_from_params(&r.grads, n)
            .map_err(|e| format!("{e} (the optimiser tracks {n} after the layout changes)"))?;
        if !(r.lr_means_factor.is_finite() && r.lr_means_factor >= 0.0) {
            return Err(format!(
                "lr_means_factor {} is not finite and >= 0",
                r.lr_means_factor
            ));
        }
        let step = self
            .st
            .adam
            .delta(&grads, r.lr_means_factor)
            .map_err(|e| e.to_string())?;
        let camera = match r.camera {
            None => None,
            Some((kf, g)) => {
                let lrs = [
                    [self.p.lr_pose; 6].as_slice(),
                    [self.p.lr_exposure; 2].as_slice(),
                ]
                .concat();
                let a = self.st.cameras.entry(kf).or_insert_with(|| VecAdam::new(8));
                let d = a
                    .delta(&config(&self.p), &g, &lrs)
                    .map_err(|e| e.to_string())?;
                let mut out = [0.0f32; 8];
                out.copy_from_slice(&d);
                Some((kf, out))
            }
        };
        Ok(MapAdamReply {
            id: r.id,
            step: params_from_step(&step),
            camera,
        })
    }
}

fn config(p: &MapAdamParams) -> AdamConfig {
    AdamConfig {
        lr_means: p.lr_means,
        lr_colors: p.lr_colors,
        lr_opacity: p.lr_opacity,
        lr_scales: p.lr_scales,
        lr_rotations: p.lr_rotations,
        beta1: p.beta1,
        beta2: p.beta2,
        eps: p.eps,
    }
}

impl Actor for MapAdam {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::MapAdamRequest(r) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected MapAdamRequest, got {}", msg.payload.msg_type()),
            ));
        };
        let reply = self
            .answer(r)
            .map_err(|e| ActorError::input(port, format!("request {}: {e}", r.id)))?;
        ctx.emit("replies", &msg.meta, Payload::MapAdamReply(Arc::new(reply)))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_allocvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{params_from_grads, step_from_params};
    use hislam_splat::GaussianGrads;

    #[test]
    fn follows_the_layout_and_matches_the_kernel_adam() {
        let mut a = MapAdam::new(MapAdamParams::default());
        let mut k = Adam::new(AdamConfig::default(), 0);
        let mut g = GaussianGrads::zeros(3);
        g.means[1] = [0.5, -1.0, 2.0];
        g.opacity_logits[2] = 0.3;
        let req = |id, layout, g: &GaussianGrads| MapAdamRequest {
            id,
            layout,
            grads: params_from_grads(g),
            lr_means_factor: 1.0,
            camera: None,
        };
        let r = a
            .answer(&req(0, vec![LayoutChange::Append(3)], &g))
            .unwrap();
        k.push(3);
        let d = k.delta(&g, 1.0).unwrap();
        assert_eq!(step_from_params(&r.step, 3).unwrap(), d);
        // Drop Gaussian 0: the moments of the others follow.
        let g2 = GaussianGrads::zeros(2);
        let r = a
            .answer(&req(
                1,
                vec![LayoutChange::Retain(vec![false, true, true])],
                &g2,
            ))
            .unwrap();
        k.retain(&[false, true, true]);
        assert_eq!(
            step_from_params(&r.step, 2).unwrap(),
            k.delta(&g2, 1.0).unwrap()
        );
        assert!(
            step_from_params(&r.step, 2).unwrap().means[0][0] != 0.0,
            "momentum kept"
        );
        // A gradient of the wrong size is refused with the counts.
        let e = a
            .answer(&req(2, vec![], &GaussianGrads::zeros(5)))
            .unwrap_err();
        assert!(e.contains("tracks 2"), "{e}");
        // Snapshots round-trip.
        let snap = a.snapshot().unwrap();
        let mut b = MapAdam::new(MapAdamParams::default());
        b.restore(&snap).unwrap();
        let (ra, rb) = (
            a.answer(&req(3, vec![], &g2)),
            b.answer(&req(3, vec![], &g2)),
        );
        assert_eq!(ra.unwrap(), rb.unwrap());
    }

    #[test]
    fn camera_steps_have_their_own_adam_per_keyframe() {
        let mut a = MapAdam::new(MapAdamParams::default());
        let mut grads = [0.0f32; 8];
        grads[0] = 2.0;
        grads[7] = -1.0;
        let req = |kf| MapAdamRequest {
            id: 0,
            layout: vec![],
            grads: params_from_grads(&GaussianGrads::zeros(0)),
            lr_means_factor: 1.0,
            camera: Some((kf, grads)),
        };
        let s1 = a.answer(&req(4)).unwrap().camera.unwrap().1;
        // Adam's first step is -lr * sign(g).
        assert!((s1[0] + 1e-4).abs() < 1e-9, "{s1:?}");
        assert!((s1[7] - 0.01).abs() < 1e-7, "{s1:?}");
        assert_eq!(s1[3], 0.0);
        let s2 = a.answer(&req(9)).unwrap().camera.unwrap().1;
        assert_eq!(s1, s2, "another keyframe starts from its own zero moments");
    }
}
