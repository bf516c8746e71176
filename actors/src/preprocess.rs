//! `preprocess`: HI-SLAM2's per-frame preprocessing (spec §2.2): undistortion (new camera matrix
//! = K), border crop, bilinear resize to the target pixel count with sides rounded down to
//! multiples of 8, intrinsics scaled anisotropically.
//!
//! Input `frames: Frame`, output `frames: Frame` whose camera has no distortion. Optional input
//! `depth: Depth` (sensor depth in metres aligned with the frames, e.g. from `source.dataset`):
//! transformed the same way with nearest-neighbour sampling (invalid zeros are never blended) and
//! emitted on `depth`. A depth map that arrives before the first frame waits for it (the geometry
//! comes from the frames' camera).
//!
//! Params: `undistort` (default: true when the camera has non-zero distortion coefficients;
//! `false` ignores them, as the reference does without `--undistort`, with a warning),
//! `crop` (pixels removed on each side, default 0), `target_pixels` (default 218240 = 341*640),
//! or explicit `width` and `height` (both, in pixels).
//!
//! The undistortion map and output geometry are computed once per input camera.

use std::sync::Arc;

use hislam_image::{
    Distortion, Intrinsics, RES_PIXELS, ResizeScratch, UndistortMap, crop_border, crop_intrinsics,
    resize_bilinear_u8_into, resize_nearest_f32, scale_intrinsics, target_size,
};
use hislam_msgs::{Camera, Frame, ImageF32, ImageRgb8, Message, MsgType, Payload};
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
    /// Crop every border by the undistortion's valid margin instead, when that is larger: the
    /// smallest equal margin that leaves no pixel sampled (even in part) from outside the source
    /// (`UndistortMap::valid_margin`; 20 px for TUM fr1 at 640x480, 0 without distortion or with
    /// barrel distortion). The black border it removes is static in the image: the flow matches
    /// its edges at zero motion and the map cannot fit it.
    #[serde(default)]
    pub crop_invalid: bool,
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

const INPUTS: &[PortSpec] = &[
    PortSpec::required("frames", MsgType::Frame),
    PortSpec::optional("depth", MsgType::Depth),
];
const OUTPUTS: &[PortSpec] = &[
    PortSpec::required("frames", MsgType::Frame),
    PortSpec::optional("depth", MsgType::Depth),
];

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
    /// Pixels cropped from every border (`crop`, or the valid margin with `crop_invalid`).
    crop: usize,
    cropped: (usize, usize),
    out: Camera,
}

/// The `preprocess` actor.
#[derive(Debug)]
pub struct Preprocess {
    params: PreprocessParams,
    plan: Option<Plan>,
    /// Depth maps received before the first frame, in arrival order.
    pending: Vec<Message>,
    /// The undistorted frame (allocation reused from frame to frame).
    undist: Vec<u8>,
    /// Taps and row buffer of the resize, kept between frames.
    resize: ResizeScratch,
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
        Ok(Preprocess {
            params,
            plan: None,
            pending: Vec::new(),
            undist: Vec::new(),
            resize: ResizeScratch::default(),
        })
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
        let margin = match &map {
            Some(m) if self.params.crop_invalid => m.valid_margin(),
            _ => 0,
        };
        let c = self.params.crop.max(margin);
        if margin > self.params.crop {
            ctx.warn(format!(
                "preprocess: {c} pixels cropped from every border of the {w0}x{h0} undistorted frames (crop_invalid: the border sampled outside the source)"
            ));
        }
        if c.saturating_mul(2) >= w0 || c.saturating_mul(2) >= h0 {
            return Err(bad(format!(
                "crop of {c} pixels per side leaves nothing of a {w0}x{h0} image"
            )));
        }
        let cropped = (w0 - 2 * c, h0 - 2 * c);
        let kc = crop_intrinsics(k, c);
        let out_size = match (self.params.width, self.params.height) {
            (Some(w), Some(h)) if w.saturating_mul(h) > hislam_image::MAX_PIXELS => {
                return Err(bad(format!(
                    "output size {w}x{h} is more than {} pixels",
                    hislam_image::MAX_PIXELS
                )));
            }
            (Some(w), Some(h)) => (w, h),
            _ => target_size(cropped.0, cropped.1, self.params.target_pixels)
                .map_err(|e| bad(e.to_string()))?,
        };
        let ks = scale_intrinsics(kc, cropped, out_size);
        let to_u32 = |v: usize| u32::try_from(v).map_err(|_| bad(format!("size {v} too large")));
        Ok(Plan {
            input: cam.clone(),
            map,
            crop: c,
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

impl Preprocess {
    /// Transforms one depth map with the current plan and emits it.
    fn depth(&self, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let (Some(plan), Payload::Depth(d)) = (self.plan.as_ref(), &msg.payload) else {
            return Err(ActorError::input(
                "depth",
                format!("expected Depth, got {}", msg.payload.msg_type()),
            ));
        };
        let (w0, h0) = (plan.input.width, plan.input.height);
        if d.width == 0 && d.height == 0 {
            // "No depth for this frame" (source.dataset) passes on as it is.
            return ctx.emit("depth", &msg.meta, msg.payload.clone());
        }
        if (d.width, d.height) != (w0, h0) || d.data.len() != w0 as usize * h0 as usize {
            return Err(ActorError::input(
                "depth",
                format!(
                    "frame {}: depth map {}x{} ({} values) does not match the camera {w0}x{h0}",
                    msg.meta.frame,
                    d.width,
                    d.height,
                    d.data.len()
                ),
            ));
        }
        let err = |e: hislam_image::ImageError| ActorError::input("depth", e.to_string());
        let (w0, h0) = (w0 as usize, h0 as usize);
        let undist;
        let src: &[f32] = match &plan.map {
            Some(m) => {
                undist = m.apply_nearest_f32(&d.data, 1).map_err(err)?;
                &undist
            }
            None => &d.data,
        };
        let (cropped, cw, ch) = if plan.crop > 0 {
            crop_border(src, w0, h0, 1, plan.crop).map_err(err)?
        } else {
            (src.to_vec(), w0, h0)
        };
        let (ow, oh) = (plan.out.width as usize, plan.out.height as usize);
        let data = if (ow, oh) == (cw, ch) {
            cropped
        } else {
            resize_nearest_f32(&cropped, cw, ch, 1, ow, oh).map_err(err)?
        };
        let out = ImageF32 {
            width: plan.out.width,
            height: plan.out.height,
            data: data.into(),
        };
        ctx.emit("depth", &msg.meta, Payload::Depth(Arc::new(out)))
    }
}

impl Actor for Preprocess {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        if port == "depth" {
            if self.plan.is_none() {
                self.pending.push(msg.clone());
                return Ok(());
            }
            return self.depth(msg, ctx);
        }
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
        let src: &[u8] = match &plan.map {
            Some(m) => {
                m.apply_u8_into(&f.image.data, 3, &mut self.undist)
                    .map_err(err)?;
                &self.undist
            }
            None => &f.image.data,
        };
        // No copy of the (undistorted) image when nothing is cropped.
        let owned;
        let (cropped, cw, ch): (&[u8], usize, usize) = if plan.crop > 0 {
            owned = crop_border(src, w0, h0, 3, plan.crop).map_err(err)?;
            (&owned.0, owned.1, owned.2)
        } else {
            (src, w0, h0)
        };
        debug_assert_eq!((cw, ch), plan.cropped);
        let (ow, oh) = (plan.out.width as usize, plan.out.height as usize);
        let data = if (ow, oh) == (cw, ch) {
            cropped.to_vec()
        } else {
            let mut out = Vec::new();
            resize_bilinear_u8_into(cropped, (cw, ch, 3), (ow, oh), &mut self.resize, &mut out)
                .map_err(err)?;
            out
        };
        let out = Frame {
            image: ImageRgb8 {
                width: plan.out.width,
                height: plan.out.height,
                data: data.into(),
            },
            camera: plan.out.clone(),
        };
        ctx.emit("frames", &msg.meta, Payload::Frame(Arc::new(out)))?;
        for m in std::mem::take(&mut self.pending) {
            self.depth(&m, ctx)?;
        }
        Ok(())
    }

    /// At end of input, depth maps still waiting for a frame are an error (they had no camera).
    fn stop(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        if let Some(m) = self.pending.first() {
            return Err(ActorError::input(
                "depth",
                format!(
                    "{} depth map(s) (first: frame {}) arrived but no frame ever did",
                    self.pending.len(),
                    m.meta.frame
                ),
            ));
        }
        Ok(())
    }

    /// The plan is a cache derived from the input camera; only waiting depth maps are state.
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        let payloads: Vec<(hislam_msgs::Meta, Vec<u8>)> = self
            .pending
            .iter()
            .map(|m| {
                Ok((
                    m.meta,
                    m.payload
                        .encode()
                        .map_err(|e| ActorError::Snapshot(e.to_string()))?,
                ))
            })
            .collect::<Result<_, ActorError>>()?;
        serde_json::to_vec(&payloads).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.plan = None;
        self.pending.clear();
        if state.is_empty() {
            return Ok(());
        }
        let payloads: Vec<(hislam_msgs::Meta, Vec<u8>)> =
            serde_json::from_slice(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        for (meta, bytes) in payloads {
            let payload =
                Payload::decode(&bytes).map_err(|e| ActorError::Snapshot(e.to_string()))?;
            self.pending.push(Message { meta, payload });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use hislam_msgs::{Camera, Frame, ImageRgb8, Payload};
    use hislam_runtime::{BuildCtx, Emitted};

    use super::FACTORY;
    use crate::testutil::{Harness, build, build_err, data_dir};

    fn pre(params: &str) -> Harness {
        Harness::new(
            FACTORY,
            build(&FACTORY, params, &BuildCtx::default()).unwrap(),
        )
    }

    fn frame(image: ImageRgb8, camera: Camera) -> Emitted {
        Emitted {
            port: 0,
            frame: 3,
            stamp_ns: 99,
            payload: Payload::Frame(Arc::new(Frame { image, camera })),
        }
    }

    fn out_frame(e: &[Emitted]) -> Arc<Frame> {
        match &e[0].payload {
            Payload::Frame(f) => f.clone(),
            _ => panic!(),
        }
    }

    fn pattern(w: u32, h: u32) -> ImageRgb8 {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                for k in 0..3 {
                    data.push((x * 2 + y * 2 + 40 * k + (x * y) / 32) as u8);
                }
            }
        }
        ImageRgb8 {
            width: w,
            height: h,
            data: data.into(),
        }
    }

    fn cam(w: u32, h: u32, distortion: Vec<f64>) -> Camera {
        Camera {
            width: w,
            height: h,
            fx: 60.0,
            fy: 58.0,
            cx: 31.2,
            cy: 23.9,
            distortion,
        }
    }

    const TUM_DIST: [f64; 5] = [0.262383, -0.953104, -0.005358, 0.002628, 1.163314];

    /// Bit-exact against OpenCV running the reference's steps (undistort, crop, resize): see
    /// `actors/tests/fixtures/make_preprocess_fixture.py`.
    #[test]
    fn matches_opencv_reference_pipeline() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/preprocess_64x48_crop2_res1000.txt"
        );
        let text = std::fs::read_to_string(path).unwrap();
        let want: Vec<f64> = text.lines().skip(1).map(|l| l.parse().unwrap()).collect();
        assert_eq!(text.lines().next().unwrap(), "32 24 3");
        let mut p = pre("crop = 2\ntarget_pixels = 1000");
        let out = p
            .step(
                "frames",
                &frame(pattern(64, 48), cam(64, 48, TUM_DIST.to_vec())),
            )
            .unwrap();
        assert_eq!((out[0].frame, out[0].stamp_ns), (3, 99));
        let f = out_frame(&out);
        assert_eq!((f.image.width, f.image.height), (32, 24));
        // Bit-exact: undistortion and resize reproduce OpenCV's fixed-point paths.
        let got: Vec<f64> = f.image.data.iter().map(|&v| f64::from(v)).collect();
        assert_eq!(got, want);
        // Intrinsics: crop then anisotropic scale, no distortion left.
        let c = &f.camera;
        assert!(c.distortion.is_empty());
        assert!((c.fx - 60.0 * 32.0 / 60.0).abs() < 1e-12);
        assert!((c.fy - 58.0 * 24.0 / 44.0).abs() < 1e-12);
        assert!((c.cx - 29.2 * 32.0 / 60.0).abs() < 1e-12);
        assert!((c.cy - 21.9 * 24.0 / 44.0).abs() < 1e-12);
        assert!(p.warnings.is_empty());
    }

    #[test]
    fn replica_real_frame_to_spec_size() {
        let root = data_dir("replica_room0_20");
        let bytes = std::fs::read(root.join("results/frame000000.jpg")).unwrap();
        let image = crate::decode::decode_rgb8("jpeg", &bytes, "frame000000.jpg").unwrap();
        let camera = Camera {
            width: 1200,
            height: 680,
            fx: 600.0,
            fy: 600.0,
            cx: 599.5,
            cy: 339.5,
            distortion: vec![],
        };
        let src = image.clone();
        let mut p = pre("");
        let f = out_frame(&p.step("frames", &frame(image, camera)).unwrap());
        // The sensor depth of the same frame lands on the same 616x344 grid.
        let dpath = root.join("results/depth000000.png");
        let raw =
            crate::source::decode_depth(&dpath, &std::fs::read(&dpath).unwrap(), 6553.5).unwrap();
        let d = p
            .step(
                "depth",
                &depth_msg(3, raw.width, raw.height, raw.data.to_vec()),
            )
            .unwrap();
        let Payload::Depth(d) = &d[0].payload else {
            panic!()
        };
        assert_eq!((d.width, d.height), (616, 344));
        // Output pixel (x, y) reads source pixel floor((2x + 1) * 1200 / 1232), likewise in y.
        let (x, y) = (300usize, 170usize);
        let (sx, sy) = ((2 * x + 1) * 1200 / 1232, (2 * y + 1) * 680 / 688);
        assert_eq!(d.data[y * 616 + x], raw.data[sy * 1200 + sx]);
        assert!(d.data[y * 616 + x] > 0.1);
        assert_eq!((f.camera.width, f.camera.height), (616, 344));
        assert_eq!(f.image.data.len(), 616 * 344 * 3);
        assert!((f.camera.fx - 308.0).abs() < 1e-9);
        assert!((f.camera.fy - 303.53).abs() < 5e-3);
        assert!((f.camera.cx - 307.74).abs() < 5e-3);
        assert!((f.camera.cy - 171.75).abs() < 5e-3);
        let want = hislam_image::resize_bilinear_u8(&src.data, 1200, 680, 3, 616, 344).unwrap();
        assert_eq!(f.image.data, want);
    }

    #[test]
    fn explicit_size_and_undistort_off() {
        let mut p = pre("width = 16\nheight = 8\nundistort = false");
        let f = out_frame(
            &p.step(
                "frames",
                &frame(pattern(64, 48), cam(64, 48, TUM_DIST.to_vec())),
            )
            .unwrap(),
        );
        assert_eq!((f.image.width, f.image.height), (16, 8));
        assert!(f.camera.distortion.is_empty());
        assert_eq!(p.warnings.len(), 1, "{:?}", p.warnings);
        let want =
            hislam_image::resize_bilinear_u8(&pattern(64, 48).data, 64, 48, 3, 16, 8).unwrap();
        assert_eq!(f.image.data, want);
    }

    #[test]
    fn bad_params_and_cameras() {
        let b = BuildCtx::default();
        assert_eq!(
            build_err(&FACTORY, "width = 10", &b),
            "param `height`: set together with `width`"
        );
        assert_eq!(
            build_err(&FACTORY, "target_pixels = 0", &b),
            "param `target_pixels`: must be positive"
        );
        for (camera, want) in [
            (
                Camera {
                    fx: 0.0,
                    ..cam(64, 48, vec![])
                },
                "focal lengths must be positive, got fx 0 fy 58",
            ),
            (
                Camera {
                    fy: -1.0,
                    ..cam(64, 48, vec![])
                },
                "focal lengths must be positive, got fx 60 fy -1",
            ),
            (
                Camera {
                    cx: f64::NAN,
                    ..cam(64, 48, vec![])
                },
                "intrinsics must be finite",
            ),
            (
                cam(64, 48, vec![0.1, 0.2, 0.3]),
                "expected 0, 4 or 5 distortion coefficients",
            ),
            (
                cam(64, 48, vec![0.1, f64::NAN, 0.0, 0.0]),
                "distortion coefficients must be finite",
            ),
        ] {
            let e = pre("")
                .step("frames", &frame(pattern(64, 48), camera))
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("input port `frames`: camera: invalid camera parameters: "),
                "{e}"
            );
            assert!(e.contains(want), "{e}");
        }
        let e = pre("")
            .step("frames", &frame(pattern(64, 48), cam(32, 48, vec![])))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "input port `frames`: frame 3: image 64x48 (9216 bytes) does not match its camera 32x48"
        );
        let e = pre("width = 100000\nheight = 100000")
            .step("frames", &frame(pattern(64, 48), cam(64, 48, vec![])))
            .unwrap_err()
            .to_string();
        assert!(e.contains("output size 100000x100000 is more than"), "{e}");
        let e = pre("crop = 9223372036854775807")
            .step("frames", &frame(pattern(64, 48), cam(64, 48, vec![])))
            .unwrap_err()
            .to_string();
        assert!(e.contains("leaves nothing"), "{e}");
        let e = pre("crop = 24")
            .step("frames", &frame(pattern(64, 48), cam(64, 48, vec![])))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("crop of 24 pixels per side leaves nothing"),
            "{e}"
        );
    }

    fn depth_msg(frame: u64, w: u32, h: u32, data: Vec<f32>) -> Emitted {
        Emitted {
            port: 1,
            frame,
            stamp_ns: 99,
            payload: Payload::Depth(Arc::new(hislam_msgs::ImageF32 {
                width: w,
                height: h,
                data: data.into(),
            })),
        }
    }

    #[test]
    fn depth_follows_the_frames_geometry() {
        let mut p = pre("crop = 2\ntarget_pixels = 1000");
        let depth: Vec<f32> = (0..64 * 48)
            .map(|i| {
                if i % 5 == 0 {
                    0.0
                } else {
                    1.0 + (i % 7) as f32
                }
            })
            .collect();
        // Depth before the first frame waits for it.
        assert!(
            p.step("depth", &depth_msg(3, 64, 48, depth.clone()))
                .unwrap()
                .is_empty()
        );
        let snap = p.actor.snapshot().unwrap();
        let out = p
            .step(
                "frames",
                &frame(pattern(64, 48), cam(64, 48, TUM_DIST.to_vec())),
            )
            .unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!((out[1].port, out[1].frame), (1, 3));
        let Payload::Depth(d) = &out[1].payload else {
            panic!()
        };
        assert_eq!((d.width, d.height), (32, 24));
        // Nearest sampling: every output value is an input value, never a blend.
        assert!(d.data.iter().all(|v| depth.contains(v)));
        // Later depth maps are transformed at once, identically.
        let again = p
            .step("depth", &depth_msg(3, 64, 48, depth.clone()))
            .unwrap();
        assert_eq!(again[0].payload, out[1].payload);
        // "No depth for this frame" (0x0) passes on as it is.
        let none = p.step("depth", &depth_msg(5, 0, 0, vec![])).unwrap();
        assert_eq!(none[0].payload, depth_msg(5, 0, 0, vec![]).payload);
        // A restored actor still holds the waiting depth map.
        let mut p2 = pre("crop = 2\ntarget_pixels = 1000");
        p2.actor.restore(&snap).unwrap();
        let out2 = p2
            .step(
                "frames",
                &frame(pattern(64, 48), cam(64, 48, TUM_DIST.to_vec())),
            )
            .unwrap();
        assert_eq!(out2, out);
        // Wrong size, and depth that never meets a frame.
        let e = p
            .step("depth", &depth_msg(4, 32, 48, vec![0.0; 32 * 48]))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "input port `depth`: frame 4: depth map 32x48 (1536 values) does not match the camera 64x48"
        );
        let mut p3 = pre("");
        p3.step("depth", &depth_msg(0, 4, 4, vec![0.0; 16]))
            .unwrap();
        let e = p3.stop().unwrap_err().to_string();
        assert_eq!(
            e,
            "input port `depth`: 1 depth map(s) (first: frame 0) arrived but no frame ever did"
        );
    }

    /// The first `n` frames of `../shared/data/tum_fr1_rpy` from `source.dataset`, decoded.
    fn tum_frames(n: usize) -> Vec<Emitted> {
        let root = data_dir("tum_fr1_rpy");
        let src = build(
            &crate::source::FACTORY,
            &format!("path = '{}'\nmax_frames = {n}", root.display()),
            &BuildCtx::default(),
        )
        .unwrap();
        let mut s = Harness::new(crate::source::FACTORY, src);
        s.start().unwrap();
        let mut d = Harness::new(
            crate::decode::FACTORY,
            build(&crate::decode::FACTORY, "", &BuildCtx::default()).unwrap(),
        );
        s.drain(10)
            .unwrap()
            .into_iter()
            .filter(|e| e.port == 0)
            .map(|e| d.step("frames", &e).unwrap().remove(0))
            .collect()
    }

    /// source.dataset -> decode -> preprocess on real TUM frames (distorted, 640x480).
    #[test]
    fn tum_chain() {
        let mut p = pre("");
        for e in &tum_frames(2) {
            let out = p.step("frames", e).unwrap();
            assert_eq!((out[0].frame, out[0].stamp_ns), (e.frame, e.stamp_ns));
            let f = out_frame(&out);
            assert_eq!((f.camera.width, f.camera.height), (536, 400));
            assert!((f.camera.fx - 517.306408 * 536.0 / 640.0).abs() < 1e-9);
            assert!((f.camera.cy - 255.313989 * 400.0 / 480.0).abs() < 1e-9);
            assert!(f.camera.distortion.is_empty());
            // Undistortion with strong k1 leaves black corners only.
            assert_eq!(&f.image.data[..3], &[0, 0, 0]);
            let centre = (200 * 536 + 268) * 3;
            assert!(f.image.data[centre..centre + 3].iter().any(|&v| v > 0));
        }
    }

    /// `crop_invalid` on real TUM frames: the valid margin is cropped (the intrinsics move with
    /// it), the frame is lit to its border, the summary says so; without distortion nothing is
    /// cropped.
    #[test]
    fn crop_invalid_removes_the_undistortion_border() {
        let mut p = pre("crop_invalid = true");
        let f = out_frame(&p.step("frames", &tum_frames(1)[0]).unwrap());
        let w = p
            .warnings
            .iter()
            .find_map(|w| w.strip_prefix("preprocess: "))
            .unwrap_or_else(|| panic!("{:?}", p.warnings))
            .to_string();
        let c: f64 = w.split(' ').next().unwrap().parse().unwrap();
        assert!(
            w.ends_with("(crop_invalid: the border sampled outside the source)"),
            "{w}"
        );
        let (cw, ch) = (640.0 - 2.0 * c, 480.0 - 2.0 * c);
        let (ow, oh) = (f.camera.width as f64, f.camera.height as f64);
        assert!((f.camera.cx - (318.643040 - c) * ow / cw).abs() < 1e-9);
        assert!((f.camera.fy - 516.469215 * oh / ch).abs() < 1e-9);
        // Lit to the border: no black pixel (the uncropped frame starts with one).
        let black = f
            .image
            .data
            .chunks_exact(3)
            .filter(|p| p == &[0, 0, 0])
            .count();
        assert_eq!(black, 0);
        // No distortion: nothing to crop, no warning.
        let mut q = pre("crop_invalid = true");
        let mut plain = pre("");
        let cam = cam(64, 48, vec![]);
        let out = out_frame(
            &q.step("frames", &frame(pattern(64, 48), cam.clone()))
                .unwrap(),
        );
        let want = out_frame(&plain.step("frames", &frame(pattern(64, 48), cam)).unwrap());
        assert_eq!(out, want);
        assert!(q.warnings.is_empty(), "{:?}", q.warnings);
    }
}
