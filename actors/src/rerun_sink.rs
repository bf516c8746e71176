//! `sink.rerun` (cargo feature `rerun`): logs a run to rerun, into an `.rrd` file (written at
//! the end of the run through [`write_atomic_bytes`]) and/or streamed to a running viewer.
//!
//! Entities (the world is the SLAM world of `trajectory.tum`: the first keyframe's camera,
//! x right, y down, z forward, the run's monocular scale):
//! - `world/camera`: the estimated camera pose `T_wc` of every frame (`Transform3D`), with
//!   `world/camera/image`: the `Pinhole` of the tracker's camera and the frame (`Image`);
//! - `world/keyframes/<frame>`: each keyframe's pose and its coarse inverse depth as coloured
//!   points (`Points3D` in the keyframe's camera frame, [`crate::view::keyframe_points`]);
//!   a newer estimate replaces the older one, a removed keyframe is cleared;
//! - `world/trajectory`: the estimated trajectory so far (`LineStrips3D`), and at the end
//!   `world/groundtruth`: the ground truth Sim3-aligned to it (`hislam_geom::umeyama`);
//! - `world/map`: the Gaussian map's means as points in their colours (each `GaussianMap`);
//! - `plot/...`: online scalars (`Scalars`): BA cost before and after each call, active
//!   keyframes, map Gaussians, the camera's travelled path length.
//!
//! Timelines from the message metadata: `frame` (the input frame index) and `time` (`stamp_ns`
//! since the epoch). The log-time and log-tick timelines are off, so the logged data depend only
//! on the messages (the file still carries rerun's own ids).

use std::collections::BTreeMap;
use std::path::PathBuf;

use hislam_msgs::{KeyframeStatus, Message, MsgType, Payload, Pose};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use re_sdk::sink::{GrpcSink, LogSink, MemorySink, MemorySinkStorage};
use re_sdk::{RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes::{
    Clear, Image, LineStrips3D, Pinhole, Points3D, Scalars, Transform3D, ViewCoordinates,
};
use re_sdk_types::datatypes::Quaternion;
use serde::Deserialize;

use crate::sinks::write_atomic_bytes;
use crate::view::{coarse_colours, keyframe_points};

/// Parameters of `sink.rerun`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RerunParams {
    /// The `.rrd` file, relative to the run's output directory (none: no file).
    #[serde(default)]
    pub rrd: Option<PathBuf>,
    /// The gRPC proxy URL of a running viewer to stream to
    /// (`rerun+http://127.0.0.1:9876/proxy`; none: no streaming).
    #[serde(default)]
    pub viewer: Option<String>,
    /// Log the image of every this many frames (1: all).
    #[serde(default = "one")]
    pub image_every: u64,
}

fn one() -> u64 {
    1
}

const INPUTS: &[PortSpec] = &[
    PortSpec::optional("frames", MsgType::Frame),
    PortSpec::optional("poses", MsgType::Pose),
    PortSpec::optional("keyframes", MsgType::Keyframe),
    PortSpec::optional("gt", MsgType::GtPose),
    PortSpec::optional("map", MsgType::GaussianMap),
    PortSpec::optional("ba", MsgType::BaReply),
];

/// The `sink.rerun` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "sink.rerun",
    doc: "Logs frames, poses, keyframe points, trajectory, map and scalars to rerun (.rrd / viewer)",
    inputs: INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(RerunParams),
    build: |table, ctx| Ok(Box::new(RerunSink::from_params(table, ctx)?)),
};

/// The `sink.rerun` actor.
pub struct RerunSink {
    rec: RecordingStream,
    storage: Option<(PathBuf, MemorySinkStorage)>,
    image_every: u64,
    /// Coarse colours per frame index (for the keyframes' points).
    colours: BTreeMap<u64, (u32, u32, Vec<[u8; 3]>)>,
    /// Estimated camera positions by frame index.
    track: BTreeMap<u64, [f64; 3]>,
    /// Ground-truth positions by frame index.
    gt: BTreeMap<u64, [f64; 3]>,
    /// Frame indices of the active keyframes.
    active: std::collections::BTreeSet<u64>,
    path_length: f64,
    pinhole_logged: Option<(u32, u32)>,
}

fn failed(e: impl std::fmt::Display) -> ActorError {
    ActorError::Failed(format!("sink.rerun: {e}"))
}

impl RerunSink {
    pub fn from_params(table: &toml::Table, ctx: &BuildCtx) -> Result<RerunSink, ParamError> {
        let p: RerunParams = parse_params(table)?;
        if p.image_every == 0 {
            return Err(ParamError::new(Some("image_every"), "must be >= 1"));
        }
        let bad = |reason: String| ParamError::new(None, reason);
        let rec = RecordingStreamBuilder::new("hislam")
            .buffered()
            .map_err(|e| bad(e.to_string()))?;
        rec.set_log_time_enabled(false);
        rec.set_log_tick_enabled(false);
        let mut sinks: Vec<Box<dyn LogSink>> = Vec::new();
        let storage = match p.rrd {
            Some(path) => {
                let path = if path.is_absolute() {
                    path
                } else {
                    ctx.out_dir
                        .clone()
                        .unwrap_or_else(|| PathBuf::from("."))
                        .join(path)
                };
                let mem = MemorySink::new(rec.clone());
                let storage = mem.buffer();
                sinks.push(Box::new(mem));
                Some((path, storage))
            }
            None => None,
        };
        if let Some(url) = &p.viewer {
            let uri = url
                .parse()
                .map_err(|e| ParamError::new(Some("viewer"), format!("URL `{url}`: {e}")))?;
            sinks.push(Box::new(GrpcSink::new(uri)));
        }
        rec.set_sinks(sinks);
        Ok(RerunSink {
            rec,
            storage,
            image_every: p.image_every,
            colours: BTreeMap::new(),
            track: BTreeMap::new(),
            gt: BTreeMap::new(),
            active: Default::default(),
            path_length: 0.0,
            pinhole_logged: None,
        })
    }

    /// Sets both timelines to the message's frame and stamp.
    fn at(&self, msg: &Message) {
        self.rec.set_time_sequence("frame", msg.meta.frame as i64);
        self.rec
            .set_timestamp_nanos_since_epoch("time", msg.meta.stamp_ns);
    }

    fn scalar(&self, path: &str, v: f64) -> Result<(), ActorError> {
        if v.is_finite() {
            self.rec.log(path, &Scalars::single(v)).map_err(failed)?;
        }
        Ok(())
    }
}

fn transform(p: &Pose) -> Transform3D {
    let q = p.q;
    Transform3D::from_translation_rotation(
        [p.t[0] as f32, p.t[1] as f32, p.t[2] as f32],
        Quaternion::from_xyzw([q[0] as f32, q[1] as f32, q[2] as f32, q[3] as f32]),
    )
}

fn strip(track: &BTreeMap<u64, [f64; 3]>) -> LineStrips3D {
    let pts: Vec<[f32; 3]> = track
        .values()
        .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
        .collect();
    LineStrips3D::new([pts])
}

impl Actor for RerunSink {
    fn start(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        self.rec
            .log_static("world", &ViewCoordinates::RIGHT_HAND_Y_DOWN())
            .map_err(failed)
    }

    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        self.at(msg);
        match (port, &msg.payload) {
            ("frames", Payload::Frame(f)) => {
                self.colours
                    .insert(msg.meta.frame, coarse_colours(&f.image));
                let (w, h) = (f.image.width, f.image.height);
                if self.pinhole_logged != Some((w, h)) {
                    let c = &f.camera;
                    self.rec
                        .log_static(
                            "world/camera/image",
                            &Pinhole::from_focal_length_and_resolution(
                                [c.fx as f32, c.fy as f32],
                                [w as f32, h as f32],
                            )
                            .with_principal_point([c.cx as f32, c.cy as f32]),
                        )
                        .map_err(failed)?;
                    self.pinhole_logged = Some((w, h));
                }
                if msg.meta.frame % self.image_every == 0 {
                    self.rec
                        .log(
                            "world/camera/image",
                            &Image::from_rgb24(f.image.data.to_vec(), [w, h]),
                        )
                        .map_err(failed)?;
                }
            }
            ("poses", Payload::Pose(p)) => {
                self.rec
                    .log("world/camera", &transform(&p.pose))
                    .map_err(failed)?;
                let t = p.pose.t;
                if let Some((_, last)) = self.track.range(..msg.meta.frame).next_back() {
                    let d = (0..3).map(|k| (t[k] - last[k]).powi(2)).sum::<f64>();
                    self.path_length += d.sqrt();
                }
                self.track.insert(msg.meta.frame, t);
                self.rec
                    .log("world/trajectory", &strip(&self.track))
                    .map_err(failed)?;
                self.scalar("plot/path_length", self.path_length)?;
            }
            ("keyframes", Payload::Keyframe(kf)) => {
                let path = format!("world/keyframes/{}", msg.meta.frame);
                match kf.status {
                    KeyframeStatus::Active => {
                        self.active.insert(msg.meta.frame);
                        let colours = self
                            .colours
                            .get(&msg.meta.frame)
                            .filter(|(w, h, _)| (*w, *h) == (kf.camera.width, kf.camera.height))
                            .map(|(_, _, c)| c.as_slice());
                        let pts = keyframe_points(kf, colours);
                        self.rec
                            .log(path.as_str(), &transform(&pts.pose))
                            .map_err(failed)?;
                        let mut cloud = Points3D::new(pts.xyz).with_radii([0.004f32]);
                        if !pts.rgb.is_empty() {
                            cloud = cloud.with_colors(pts.rgb);
                        }
                        self.rec
                            .log(format!("{path}/points"), &cloud)
                            .map_err(failed)?;
                    }
                    KeyframeStatus::Removed => {
                        self.active.remove(&msg.meta.frame);
                        self.rec
                            .log(path.as_str(), &Clear::recursive())
                            .map_err(failed)?;
                    }
                }
                self.scalar("plot/keyframes", self.active.len() as f64)?;
            }
            ("gt", Payload::GtPose(p)) => {
                self.gt.insert(msg.meta.frame, p.pose.t);
            }
            ("map", Payload::GaussianMap(m)) => {
                let g = &m.gaussians.params;
                let n = g.means.len() / 3;
                let pts: Vec<[f32; 3]> = g
                    .means
                    .chunks_exact(3)
                    .map(|c| [c[0], c[1], c[2]])
                    .collect();
                let colours: Vec<[u8; 3]> = g
                    .colors
                    .chunks_exact(3)
                    .map(|c| [c[0], c[1], c[2]].map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8))
                    .collect();
                let mut cloud = Points3D::new(pts).with_radii([0.003f32]);
                if colours.len() == n {
                    cloud = cloud.with_colors(colours);
                }
                self.rec.log("world/map", &cloud).map_err(failed)?;
                self.scalar("plot/map/gaussians", n as f64)?;
            }
            ("ba", Payload::BaReply(r)) => {
                self.scalar("plot/ba/cost_before", r.cost_before)?;
                self.scalar("plot/ba/cost_after", r.cost_after)?;
            }
            (port, p) => {
                return Err(ActorError::input(
                    port,
                    format!("unexpected {} message", p.msg_type()),
                ));
            }
        }
        Ok(())
    }

    fn stop(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        // Ground truth in the estimate's frame: Sim3 from ground truth to estimate over the
        // frames both have.
        let both: Vec<u64> = self
            .gt
            .keys()
            .filter(|f| self.track.contains_key(f))
            .copied()
            .collect();
        let v = |p: &[f64; 3]| hislam_geom::Vec3::new(p[0], p[1], p[2]);
        let x: Vec<_> = both.iter().map(|f| v(&self.gt[f])).collect();
        let y: Vec<_> = both.iter().map(|f| v(&self.track[f])).collect();
        if let Ok(s) = hislam_geom::umeyama(&x, &y, true) {
            let aligned: BTreeMap<u64, [f64; 3]> = self
                .gt
                .iter()
                .map(|(f, p)| {
                    let a = s.act(&v(p));
                    (*f, [a.x, a.y, a.z])
                })
                .collect();
            self.rec
                .log_static(
                    "world/groundtruth",
                    &strip(&aligned).with_colors([[255u8, 170, 0]]),
                )
                .map_err(failed)?;
        }
        if let Some((path, storage)) = &self.storage {
            let bytes = storage.drain_as_bytes().map_err(failed)?;
            write_atomic_bytes(path, &bytes)?;
        }
        self.rec.flush_blocking().map_err(failed)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Err(ActorError::Snapshot(
            "sink.rerun streams to rerun and keeps no replayable state".into(),
        ))
    }

    fn restore(&mut self, _state: &[u8]) -> Result<(), ActorError> {
        Err(ActorError::Snapshot(
            "sink.rerun streams to rerun and keeps no replayable state".into(),
        ))
    }
}
