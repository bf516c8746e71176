//! `prior.depth_anything_v2`: Depth Anything V2 (kernels/depth_anything, candle on the CPU) as
//! the monocular depth prior of HI-SLAM2 (spec §4), from the user's weights file. Cargo feature
//! `depth-anything` (of hislam-actors and of the `hislam` binary).
//!
//! Input `requests: PriorRequest`, output `replies: PriorReply` (one per request, in order):
//! [`PriorKind::RelativeInverseDepth`] (affine-invariant disparity, larger is nearer, no unit) at
//! the network's input resolution (the keyframe image resized, aspect kept, each side a
//! multiple of 14 with the short side `>= input_size`: 686x518 for 4:3 at 518); the frontend
//! resamples it to its coarse grid and aligns it by JDSA (`prior_align = "auto"`: the 2x2 grid).
//!
//! Params:
//! - `weights`: the checkpoint, `.pth` (a PyTorch state dict, e.g. the original
//!   `depth_anything_v2_vits.pth`) or `.safetensors`, in the original repository's key layout
//!   (`pretrained.*`, `depth_head.*`) or in Hugging Face transformers' (`backbone.*`, `neck.*`,
//!   `head.*`: detected by its keys and renamed). Relative paths: to the graph file's folder.
//! - `encoder`: `"vits"` (default), `"vitb"` or `"vitl"`; must match the file.
//! - `input_size`: the short side of the network input in pixels (518, as the original).
//!
//! A missing or unreadable file, missing or misshapen tensors and an encoder that does not
//! match the file are param errors at build time naming the file. No weights are downloaded.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hislam_depth_anything::candle_core::{Device, Tensor};
use hislam_depth_anything::{Config, DepthAnythingV2, Encoder, PATCH, hf_to_original};
use hislam_msgs::{F32s, ImageF32, Message, MsgType, Payload, PriorKind, PriorReply};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::no_prior;

/// The type name.
pub const TYPE: &str = "prior.depth_anything_v2";

/// Params of `prior.depth_anything_v2`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DepthAnythingParams {
    /// The weights file (`.pth` or `.safetensors`; original or transformers key layout).
    pub weights: PathBuf,
    /// `"vits"`, `"vitb"` or `"vitl"`.
    pub encoder: String,
    /// Short side of the network input, pixels (a multiple of 14; 518 in the original).
    pub input_size: usize,
}

impl Default for DepthAnythingParams {
    fn default() -> Self {
        DepthAnythingParams {
            weights: PathBuf::new(),
            encoder: "vits".into(),
            input_size: 518,
        }
    }
}

/// Inputs and outputs of `prior.depth_anything_v2`.
pub const INPUTS: &[PortSpec] = &[PortSpec::required("requests", MsgType::PriorRequest)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::required("replies", MsgType::PriorReply)];

/// The `prior.depth_anything_v2` actor (stateless between requests: the model is its params).
pub struct DepthAnything {
    model: DepthAnythingV2,
    input_size: usize,
}

/// Reads a weights file into named tensors (safetensors by extension, else a PyTorch pickle).
pub fn read_weights(path: &Path) -> Result<HashMap<String, Tensor>, String> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let tensors = if ext == "safetensors" {
        hislam_depth_anything::candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| format!("not a readable safetensors file: {e}"))?
    } else {
        hislam_depth_anything::candle_core::pickle::read_all(path)
            .map_err(|e| format!("not a readable PyTorch (.pth) state dict: {e}"))?
            .into_iter()
            .collect()
    };
    if hislam_depth_anything::keys::is_hf_layout(&tensors) {
        hf_to_original(tensors).map_err(|e| format!("transformers layout: {e}"))
    } else {
        Ok(tensors)
    }
}

impl DepthAnything {
    /// The factory's build function.
    pub fn build(table: &toml::Table, b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: DepthAnythingParams = parse_params(table)?;
        let encoder = Encoder::parse(&p.encoder).ok_or_else(|| {
            ParamError::new(
                Some("encoder"),
                format!("unknown encoder `{}` (known: vits, vitb, vitl)", p.encoder),
            )
        })?;
        if p.input_size < PATCH || !p.input_size.is_multiple_of(PATCH) {
            return Err(ParamError::new(
                Some("input_size"),
                format!("{} is not a positive multiple of {PATCH}", p.input_size),
            ));
        }
        if p.weights.as_os_str().is_empty() {
            return Err(ParamError::new(
                Some("weights"),
                "the weights file is required (e.g. depth_anything_v2_vits.pth from the \
                 Depth-Anything-V2 release; nothing is downloaded)",
            ));
        }
        let path = if p.weights.is_absolute() {
            p.weights.clone()
        } else {
            b.graph_dir.join(&p.weights)
        };
        if !path.is_file() {
            return Err(ParamError::new(
                Some("weights"),
                format!("{}: no such file", path.display()),
            ));
        }
        let tensors = read_weights(&path)
            .map_err(|e| ParamError::new(Some("weights"), format!("{}: {e}", path.display())))?;
        let model = DepthAnythingV2::new(&Config::of(encoder), &tensors)
            .map_err(|e| ParamError::new(Some("weights"), format!("{}: {e}", path.display())))?;
        Ok(Box::new(DepthAnything {
            model,
            input_size: p.input_size,
        }))
    }
}

impl Actor for DepthAnything {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::PriorRequest(r) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("unexpected {} message", msg.payload.msg_type()),
            ));
        };
        let (w, h) = (r.image.width as usize, r.image.height as usize);
        if w == 0 || h == 0 || r.image.data.len() != 3 * w * h {
            ctx.warn(format!(
                "{}: keyframe frame {}: image {w}x{h} with {} bytes is not RGB; it proceeds \
                 without a prior",
                ctx.actor_id(),
                r.frame,
                r.image.data.len()
            ));
            return ctx.emit(
                "replies",
                &msg.meta,
                Payload::PriorReply(Arc::new(no_prior(r.frame))),
            );
        }
        let d = self
            .model
            .infer(&r.image.data, w, h, self.input_size)
            .map_err(|e| {
                ActorError::failed(format!(
                    "{TYPE}: keyframe frame {}: inference: {e}",
                    r.frame
                ))
            })?;
        let reply = PriorReply {
            frame: r.frame,
            kind: PriorKind::RelativeInverseDepth,
            depth: ImageF32 {
                width: d.width as u32,
                height: d.height as u32,
                data: d.data.into(),
            },
            normals: F32s::new(),
            confidence: F32s::new(),
        };
        ctx.emit("replies", &msg.meta, Payload::PriorReply(Arc::new(reply)))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(Vec::new())
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        hislam_runtime::restore_stateless(TYPE, state)
    }
}

// Tests: tests/depth_anything.rs of the `hislam` package (one test binary with the feature:
// `cargo test -p hislam --features depth-anything --test depth_anything`).
