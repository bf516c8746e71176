//! `preprocess`: HI-SLAM2's per-frame preprocessing (spec §2.2): undistortion (new camera matrix
//! = K), border crop, bilinear resize to the target pixel count with sides rounded down to
//! multiples of 8, intrinsics scaled anisotropically.
//!
//! Input `frames: Frame`, output `frames: Frame` whose camera has no distortion.
//!
//! Params: `undistort` (default: true when the camera has non-zero distortion coefficients;
//! `false` ignores them, as the reference does without `--undistort`, with a warning),
//! `crop` (pixels removed on each side, default 0), `target_pixels` (default 218240 = 341*640),
//! or explicit `width` and `height` (both, in pixels).
//!
//! The undistortion map and output geometry are computed once per input camera.

use std::sync::Arc;

use hislam_image::{
    Distortion, Intrinsics, RES_PIXELS, UndistortMap, crop_border, crop_intrinsics,
    resize_bilinear_u8, scale_intrinsics, target_size,
};
use hislam_msgs::{Camera, Frame, ImageRgb8, Message, MsgType, Payload};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use serde::Deserialize;

/// Parameters of `preprocess`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PreprocessParams {
    /// Undistort (default: when the camera has distortion coefficients).
    #[serde(default)]
    pub undistort: Option<bool>,
    /// Pixels cropped from every border after undistortion.
    #[serde(default)]
    pub crop: usize,
    /// Target pixel count of the HI-SLAM2 resize rule.
    #[serde(default = "res")]
    pub target_pixels: usize,
    /// Explicit output width in pixels (with `height`), instead of `target_pixels`.
    #[serde(default)]
    pub width: Option<usize>,
    /// Explicit output height in pixels (with `width`).
    #[serde(default)]
    pub height: Option<usize>,
}

fn res() -> usize {
    RES_PIXELS
}

const INPUTS: &[PortSpec] = &[PortSpec::required("frames", MsgType::Frame)];
const OUTPUTS: &[PortSpec] = &[PortSpec::required("frames", MsgType::Frame)];

/// The `preprocess` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "preprocess",
    doc: "Undistorts, crops and resizes frames by the HI-SLAM2 rule (341*640 pixels, sides \
          multiples of 8), scaling the intrinsics",
    inputs: INPUTS,
    outputs: OUTPUTS,
    params_schema: || schemars::schema_for!(PreprocessParams),
    build: |table, ctx| Ok(Box::new(Preprocess::from_params(table, ctx)?)),
};

/// What is computed once per input camera.
#[derive(Debug)]
struct Plan {
    input: Camera,
    map: Option<UndistortMap>,
    cropped: (usize, usize),
    out: Camera,
}

/// The `preprocess` actor.
#[derive(Debug)]
pub struct Preprocess {
    params: PreprocessParams,
    plan: Option<Plan>,
}

impl Preprocess {
    pub fn from_params(table: &toml::Table, _ctx: &BuildCtx) -> Result<Preprocess, ParamError> {
        let params: PreprocessParams = parse_params(table)?;
        match (params.width, params.height) {
            (Some(0), _) => return Err(ParamError::new(Some("width"), "must be positive")),
            (_, Some(0)) => return Err(ParamError::new(Some("height"), "must be positive")),
            (Some(_), None) => {
                return Err(ParamError::new(Some("height"), "set together with `width`"));
            }
            (None, Some(_)) => {
                return Err(ParamError::new(Some("width"), "set together with `height`"));
            }
            _ => {}
        }
        if params.target_pixels == 0 {
            return Err(ParamError::new(Some("target_pixels"), "must be positive"));
        }
        Ok(Preprocess { params, plan: None })
    }

    fn plan(&self, cam: &Camera, ctx: &mut Ctx) -> Result<Plan, ActorError> {
        let bad = |reason: String| ActorError::input("frames", format!("camera: {reason}"));
        let k = Intrinsics {
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
        };
        k.validate().map_err(|e| bad(e.to_string()))?;
        let dist = Distortion::from_coeffs(&cam.distortion).map_err(|e| bad(e.to_string()))?;
        let (w0, h0) = (cam.width as usize, cam.height as usize);
        let undistort = self.params.undistort.unwrap_or(!dist.is_zero());
        let map = if undistort && !dist.is_zero() {
            Some(UndistortMap::new(k, &dist, w0, h0).map_err(|e| bad(e.to_string()))?)
        } else {
            if !dist.is_zero() {
                ctx.warn(
                    "preprocess: undistort = false, the camera's distortion coefficients are \
                     ignored",
                );
            }
            None
        };
        let c = self.params.crop;
        if 2 * c >= w0 || 2 * c >= h0 {
            return Err(bad(format!(
                "crop of {c} pixels per side leaves nothing of a {w0}x{h0} image"
            )));
        }
        let cropped = (w0 - 2 * c, h0 - 2 * c);
        let kc = crop_intrinsics(k, c);
        let out_size = match (self.params.width, self.params.height) {
            (Some(w), Some(h)) => (w, h),
            _ => target_size(cropped.0, cropped.1, self.params.target_pixels)
                .map_err(|e| bad(e.to_string()))?,
        };
        let ks = scale_intrinsics(kc, cropped, out_size);
        let to_u32 = |v: usize| u32::try_from(v).map_err(|_| bad(format!("size {v} too large")));
        Ok(Plan {
            input: cam.clone(),
            map,
            cropped,
            out: Camera {
                width: to_u32(out_size.0)?,
                height: to_u32(out_size.1)?,
                fx: ks.fx,
                fy: ks.fy,
                cx: ks.cx,
                cy: ks.cy,
                distortion: vec![],
            },
        })
    }
}

impl Actor for Preprocess {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::Frame(f) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected Frame, got {}", msg.payload.msg_type()),
            ));
        };
        if (f.image.width, f.image.height) != (f.camera.width, f.camera.height)
            || f.image.data.len() != f.image.width as usize * f.image.height as usize * 3
        {
            return Err(ActorError::input(
                port,
                format!(
                    "frame {}: image {}x{} ({} bytes) does not match its camera {}x{}",
                    msg.meta.frame,
                    f.image.width,
                    f.image.height,
                    f.image.data.len(),
                    f.camera.width,
                    f.camera.height
                ),
            ));
        }
        if self.plan.as_ref().is_none_or(|p| p.input != f.camera) {
            self.plan = Some(self.plan(&f.camera, ctx)?);
        }
        let Some(plan) = self.plan.as_ref() else {
            return Err(ActorError::failed("preprocess: no plan"));
        };
        let err = |e: hislam_image::ImageError| ActorError::input(port, e.to_string());
        let (w0, h0) = (f.image.width as usize, f.image.height as usize);
        let undist;
        let src: &[u8] = match &plan.map {
            Some(m) => {
                undist = m.apply_u8(&f.image.data, 3).map_err(err)?;
                &undist
            }
            None => &f.image.data,
        };
        let (cropped, cw, ch) = if self.params.crop > 0 {
            crop_border(src, w0, h0, 3, self.params.crop).map_err(err)?
        } else {
            (src.to_vec(), w0, h0)
        };
        debug_assert_eq!((cw, ch), plan.cropped);
        let (ow, oh) = (plan.out.width as usize, plan.out.height as usize);
        let data = if (ow, oh) == (cw, ch) {
            cropped
        } else {
            resize_bilinear_u8(&cropped, cw, ch, 3, ow, oh).map_err(err)?
        };
        let out = Frame {
            image: ImageRgb8 {
                width: plan.out.width,
                height: plan.out.height,
                data,
            },
            camera: plan.out.clone(),
        };
        ctx.emit("frames", &msg.meta, Payload::Frame(Arc::new(out)))
    }

    /// Stateless apart from a cache derived from the input camera.
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(Vec::new())
    }

    fn restore(&mut self, _state: &[u8]) -> Result<(), ActorError> {
        self.plan = None;
        Ok(())
    }
}
