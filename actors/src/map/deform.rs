//! `map.deform`: anchored map deformation as its own actor (spec 10.9). It answers each
//! [`MapDeformRequest`] of `map.update` (the Gaussians and the keyframes that moved: pose before
//! and after, Sim(3) scale) with the Gaussians moved by `hislam_splat::deform`: each Gaussian
//! keeps its place in its own anchor keyframe's camera, scaled about that camera's centre; the
//! three reference bugs (scale about the world origin, wxyz read as xyzw, storage-order anchor
//! lookup) are fixed there, with a test each. No state between requests.

use std::collections::BTreeMap;
use std::sync::Arc;

use hislam_msgs::{MapDeformReply, MapDeformRequest, Message, MsgType, Payload};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use hislam_splat::deform::{AnchorMotion, deform};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{gaussians_from_set, rigid_of_se3, se3_of_parts, set_from_gaussians};

/// Params of `map.deform` (none yet).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MapDeformParams {}

pub const INPUTS: &[PortSpec] = &[PortSpec::required("requests", MsgType::MapDeformRequest)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::optional("replies", MsgType::MapDeformReply)];

/// The `map.deform` actor.
#[derive(Debug, Default)]
pub struct MapDeform;

impl MapDeform {
    pub fn build(table: &toml::Table, _ctx: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let _: MapDeformParams = parse_params(table)?;
        Ok(Box::new(MapDeform))
    }

    /// The deformed Gaussians of one request.
    pub fn answer(r: &MapDeformRequest) -> Result<MapDeformReply, String> {
        let mut g = gaussians_from_set(&r.gaussians)?;
        let mut motions = BTreeMap::new();
        for m in &r.motions {
            let bad = || format!("keyframe {}: non-finite or zero quaternion", m.frame);
            let old = se3_of_parts(m.old_t_cw, m.old_q_cw).ok_or_else(bad)?;
            let new = se3_of_parts(m.new_t_cw, m.new_q_cw).ok_or_else(bad)?;
            let id = u32::try_from(m.frame).map_err(|_| format!("frame {} > u32", m.frame))?;
            motions.insert(
                id,
                AnchorMotion {
                    old: rigid_of_se3(&old),
                    new: rigid_of_se3(&new),
                    scale: m.scale,
                },
            );
        }
        let moved = deform(&mut g, &motions).map_err(|e| e.to_string())?;
        Ok(MapDeformReply {
            id: r.id,
            gaussians: set_from_gaussians(&g),
            moved: moved as u64,
        })
    }
}

impl Actor for MapDeform {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::MapDeformRequest(r) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected MapDeformRequest, got {}", msg.payload.msg_type()),
            ));
        };
        let reply = Self::answer(r)
            .map_err(|e| ActorError::input(port, format!("request {}: {e}", r.id)))?;
        ctx.emit(
            "replies",
            &msg.meta,
            Payload::MapDeformReply(Arc::new(reply)),
        )
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(Vec::new())
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        hislam_runtime::restore_stateless("map.deform", state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::parts_of_se3;
    use hislam_geom::Se3;
    use hislam_msgs::KeyframeMotion;
    use hislam_splat::Gaussians;
    use nalgebra::Vector6;

    #[test]
    fn moves_only_the_moved_keyframes_gaussians_and_refuses_bad_poses() {
        let g = Gaussians {
            means: vec![[0.0, 0.0, 2.0], [1.0, 0.0, 3.0]],
            rotations: vec![[1.0, 0.0, 0.0, 0.0]; 2],
            log_scales: vec![[-3.0; 3]; 2],
            opacity_logits: vec![0.0; 2],
            colors: vec![[0.5; 3]; 2],
            anchors: vec![4, 8],
        };
        let old = Se3::identity();
        let new = Se3::exp(&Vector6::new(0.1, 0.0, 0.0, 0.0, 0.05, 0.0));
        let (ot, oq) = parts_of_se3(&old);
        let (nt, nq) = parts_of_se3(&new);
        let req = MapDeformRequest {
            id: 3,
            gaussians: set_from_gaussians(&g),
            motions: vec![KeyframeMotion {
                frame: 8,
                old_t_cw: ot,
                old_q_cw: oq,
                new_t_cw: nt,
                new_q_cw: nq,
                scale: 1.0,
            }],
        };
        let r = MapDeform::answer(&req).unwrap();
        assert_eq!((r.id, r.moved), (3, 1));
        let out = gaussians_from_set(&r.gaussians).unwrap();
        assert_eq!(out.means[0], g.means[0]);
        // The moved Gaussian sits where it was in keyframe 8's camera.
        let pc = new.act(&nalgebra::Vector3::new(
            out.means[1][0] as f64,
            out.means[1][1] as f64,
            out.means[1][2] as f64,
        ));
        assert!((pc - nalgebra::Vector3::new(1.0, 0.0, 3.0)).norm() < 1e-5);
        let mut bad = req.clone();
        bad.motions[0].new_q_cw = [0.0; 4];
        assert!(MapDeform::answer(&bad).unwrap_err().contains("keyframe 8"));
    }
}
