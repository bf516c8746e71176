//! `decode`: turns source frames as stored (JPEG/PNG bytes) into RGB images.
//!
//! Input `frames: EncodedFrame`, output `frames: Frame` (8-bit RGB; grey or 16-bit images are
//! converted). The camera is passed through. Every frame of a run must have the size of the first
//! one and of its camera; a corrupt image or a size change is an error naming the file.
//! No params.

use std::path::Path;
use std::sync::Arc;

use hislam_msgs::{Frame, ImageRgb8, Message, MsgType, Payload};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use serde::{Deserialize, Serialize};

/// Parameters of `decode` (none).
#[derive(Clone, Debug, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DecodeParams {}

const INPUTS: &[PortSpec] = &[PortSpec::required("frames", MsgType::EncodedFrame)];
const OUTPUTS: &[PortSpec] = &[PortSpec::required("frames", MsgType::Frame)];

/// The `decode` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "decode",
    doc: "Decodes JPEG/PNG frames to 8-bit RGB; all frames must have the first frame's size",
    inputs: INPUTS,
    outputs: OUTPUTS,
    params_schema: || schemars::schema_for!(DecodeParams),
    build: |table, ctx| Ok(Box::new(Decode::from_params(table, ctx)?)),
};

/// The `decode` actor.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct Decode {
    /// Size and origin of the first frame.
    first: Option<(u32, u32, String)>,
}

impl Decode {
    pub fn from_params(table: &toml::Table, _ctx: &BuildCtx) -> Result<Decode, ParamError> {
        let _: DecodeParams = parse_params(table)?;
        Ok(Decode::default())
    }
}

/// Decodes one encoded image to RGB8; errors name `origin`.
pub fn decode_rgb8(format: &str, data: &[u8], origin: &str) -> Result<ImageRgb8, ActorError> {
    let path = Path::new(origin);
    let fmt = match format {
        "jpeg" => image::ImageFormat::Jpeg,
        "png" => image::ImageFormat::Png,
        other => {
            return Err(ActorError::data(
                path,
                None,
                format!("unsupported image format `{other}` (expected jpeg or png)"),
            ));
        }
    };
    let img = image::load_from_memory_with_format(data, fmt)
        .map_err(|e| ActorError::data(path, None, format!("cannot decode {format} image: {e}")))?;
    let rgb = img.into_rgb8();
    let (width, height) = rgb.dimensions();
    Ok(ImageRgb8 {
        width,
        height,
        data: rgb.into_raw(),
    })
}

impl Actor for Decode {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::EncodedFrame(ef) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected EncodedFrame, got {}", msg.payload.msg_type()),
            ));
        };
        let image = decode_rgb8(&ef.format, &ef.data, &ef.origin)?;
        let path = Path::new(&ef.origin);
        match &self.first {
            None => self.first = Some((image.width, image.height, ef.origin.clone())),
            Some((w, h, origin)) => {
                if (image.width, image.height) != (*w, *h) {
                    return Err(ActorError::data(
                        path,
                        None,
                        format!(
                            "image is {}x{} but the first frame ({origin}) is {w}x{h}",
                            image.width, image.height
                        ),
                    ));
                }
            }
        }
        if (image.width, image.height) != (ef.camera.width, ef.camera.height) {
            return Err(ActorError::data(
                path,
                None,
                format!(
                    "image is {}x{} but its camera is {}x{}",
                    image.width, image.height, ef.camera.width, ef.camera.height
                ),
            ));
        }
        let frame = Frame {
            image,
            camera: ef.camera.clone(),
        };
        ctx.emit("frames", &msg.meta, Payload::Frame(Arc::new(frame)))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        serde_json::to_vec(self).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        *self = serde_json::from_slice(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}
