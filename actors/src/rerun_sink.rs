//! `sink.rerun` (cargo feature `rerun`): logs a run to rerun, into an `.rrd` file (rerun's
//! `FileSink`: written as the run goes, so a run that fails or is killed leaves what was logged;
//! the footer is written at the end) and/or streamed to a running viewer.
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
//! - `world/map`: the Gaussian map's means as points in their colours, after each keyframe's
//!   mapping (`map_progress`, which `map.update` emits only when an edge consumes it) and at the
//!   end (`map`);
//! - `world/loops`: a line between the two keyframes of every loop pair `loop.detect` released
//!   (`LoopCandidates`), and `events`: a `TextLog` per loop job and per PGBA result (applied, with
//!   its cost, or rolled back, with the reason);
//! - `plot/...`: online scalars (`Scalars`): BA cost before and after each call, active
//!   keyframes, map Gaussians, the camera's travelled path length, loop candidates found per
//!   query, PGBA cost before and after;
//! - `timing/<actor>`: the wall-clock milliseconds each actor spent in its calls since the
//!   previous frame (the executor's live counters, [`hislam_runtime::LiveTimings`]).
//!
//! Timelines from the message metadata: `frame` (the input frame index) and `time` (`stamp_ns`
//! since the epoch). The log-time and log-tick timelines are off, so everything but `timing/...`
//! depends only on the messages (the file still carries rerun's own ids).

use std::collections::BTreeMap;
use std::path::PathBuf;

use hislam_msgs::{GaussianMap, KeyframeStatus, Message, MsgType, Payload, Pose};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use re_sdk::sink::{FileSink, GrpcSink, LogSink};
use re_sdk::{RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes::{
    Clear, Image, LineStrips3D, Pinhole, Points3D, Scalars, TextLog, Transform3D, ViewCoordinates,
};
use re_sdk_types::components::TextLogLevel;
use re_sdk_types::datatypes::Quaternion;
use serde::Deserialize;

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
    PortSpec::optional("map_progress", MsgType::GaussianMap),
    PortSpec::optional("ba", MsgType::BaReply),
    PortSpec::optional("loops", MsgType::LoopCandidates),
    PortSpec::optional("pgba", MsgType::PgbaReply),
];

/// The `sink.rerun` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "sink.rerun",
    doc: "Logs frames, poses, keyframe points, trajectory, map, loops, scalars and actor timings to rerun (.rrd / viewer)",
    inputs: INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(RerunParams),
    build: |table, ctx| Ok(Box::new(RerunSink::from_params(table, ctx)?)),
};

/// The `sink.rerun` actor.
pub struct RerunSink {
    rec: RecordingStream,
    image_every: u64,
    /// Coarse colours per frame index (for the keyframes' points).
    colours: BTreeMap<u64, (u32, u32, Vec<[u8; 3]>)>,
    /// Estimated camera positions by frame index.
    track: BTreeMap<u64, [f64; 3]>,
    /// Ground-truth positions by frame index.
    gt: BTreeMap<u64, [f64; 3]>,
    /// Camera centres of the active keyframes by frame index (world units).
    active: BTreeMap<u64, [f64; 3]>,
    /// Loop pairs `(old, new)` released so far, by keyframe frame index.
    loops: Vec<(u64, u64)>,
    /// Each actor's live call time (ns) when the previous frame was logged.
    timing_ns: Vec<u64>,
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
        if let Some(path) = p.rrd {
            let path = ctx.output_path(&path);
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .map_err(|e| ParamError::new(Some("rrd"), format!("{}: {e}", dir.display())))?;
            }
            let file = FileSink::new(&path)
                .map_err(|e| ParamError::new(Some("rrd"), format!("{}: {e}", path.display())))?;
            sinks.push(Box::new(file));
        }
        if let Some(url) = &p.viewer {
            let uri = url
                .parse()
                .map_err(|e| ParamError::new(Some("viewer"), format!("URL `{url}`: {e}")))?;
            sinks.push(Box::new(GrpcSink::new(uri)));
        }
        rec.set_sinks(sinks);
        Ok(RerunSink {
            rec,
            image_every: p.image_every,
            colours: BTreeMap::new(),
            track: BTreeMap::new(),
            gt: BTreeMap::new(),
            active: BTreeMap::new(),
            loops: Vec::new(),
            timing_ns: Vec::new(),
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

    fn event(&self, level: &str, text: String) -> Result<(), ActorError> {
        self.rec
            .log("events", &TextLog::new(text).with_level(level))
            .map_err(failed)
    }

    /// The Gaussians' means as points in their colours.
    fn log_map(&self, m: &GaussianMap) -> Result<(), ActorError> {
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
        self.scalar("plot/map/gaussians", n as f64)
    }

    /// One segment per loop pair between the two keyframes' current camera centres (pairs with
    /// a removed keyframe are left out).
    fn log_loops(&self) -> Result<(), ActorError> {
        let f = |p: &[f64; 3]| [p[0] as f32, p[1] as f32, p[2] as f32];
        let segments: Vec<[[f32; 3]; 2]> = self
            .loops
            .iter()
            .filter_map(|(a, b)| Some([f(self.active.get(a)?), f(self.active.get(b)?)]))
            .collect();
        self.rec
            .log(
                "world/loops",
                &LineStrips3D::new(segments).with_colors([[230u8, 40, 200]]),
            )
            .map_err(failed)
    }

    /// `timing/<actor>`: milliseconds of calls since the previous frame, per actor.
    fn log_timings(&mut self, ctx: &Ctx) -> Result<(), ActorError> {
        let Some(live) = ctx.live_timings() else {
            return Ok(());
        };
        let now = live.read();
        self.timing_ns.resize(now.len(), 0);
        for ((id, ns, _), last) in now.iter().zip(self.timing_ns.iter_mut()) {
            let dt = ns.saturating_sub(*last);
            *last = *ns;
            self.rec
                .log(format!("timing/{id}"), &Scalars::single(dt as f64 * 1e-6))
                .map_err(failed)?;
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

    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.at(msg);
        match (port, &msg.payload) {
            ("frames", Payload::Frame(f)) => {
                self.log_timings(ctx)?;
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
                if msg.meta.frame.is_multiple_of(self.image_every) {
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
                        let colours = self
                            .colours
                            .get(&msg.meta.frame)
                            .filter(|(w, h, _)| (*w, *h) == (kf.camera.width, kf.camera.height))
                            .map(|(_, _, c)| c.as_slice());
                        let pts = keyframe_points(kf, colours);
                        self.active.insert(msg.meta.frame, pts.pose.t);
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
                if !self.loops.is_empty() {
                    self.log_loops()?;
                }
            }
            ("gt", Payload::GtPose(p)) => {
                self.gt.insert(msg.meta.frame, p.pose.t);
            }
            ("map" | "map_progress", Payload::GaussianMap(m)) => self.log_map(m)?,
            ("ba", Payload::BaReply(r)) => {
                self.scalar("plot/ba/cost_before", r.cost_before)?;
                self.scalar("plot/ba/cost_after", r.cost_after)?;
            }
            ("loops", Payload::LoopCandidates(c)) => {
                self.scalar("plot/loop/candidates", c.found as f64)?;
                if !c.pairs.is_empty() {
                    self.loops.extend(c.pairs.iter().copied());
                    let pairs: Vec<String> =
                        c.pairs.iter().map(|(a, b)| format!("{a}-{b}")).collect();
                    self.event(
                        TextLogLevel::INFO,
                        format!(
                            "loop job {}: {} keyframe pairs (old-new frames) {}",
                            c.id,
                            c.pairs.len(),
                            pairs.join(", ")
                        ),
                    )?;
                    self.log_loops()?;
                }
            }
            ("pgba", Payload::PgbaReply(r)) => {
                self.scalar("plot/pgba/cost_before", r.cost_before)?;
                self.scalar("plot/pgba/cost_after", r.cost_after)?;
                match &r.rejected {
                    None => self.event(
                        TextLogLevel::INFO,
                        format!(
                            "PGBA {} applied: {} keyframes, cost {:.4e} -> {:.4e}",
                            r.id,
                            r.keyframes.len(),
                            r.cost_before,
                            r.cost_after
                        ),
                    )?,
                    Some(why) => self.event(
                        TextLogLevel::WARN,
                        format!("PGBA {} rolled back: {why}", r.id),
                    )?,
                }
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
        self.rec.flush_blocking().map_err(failed)?;
        // Ends the .rrd (its footer); a viewer stream stays open.
        self.rec.finalize_deferred_sinks();
        Ok(())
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

#[cfg(test)]
mod tests {
    use std::process::Command;
    use std::sync::Arc;

    use hislam_msgs::{
        Camera, Frame, ImageF32, ImageRgb8, Keyframe, LoopCandidates, Meta, PgbaReply,
    };
    use hislam_runtime::LiveTimings;
    use rand::SeedableRng;

    use super::*;

    fn msg(frame: u64, payload: Payload) -> Message {
        Message {
            meta: Meta {
                seq: frame,
                frame,
                stamp_ns: frame as i64 * 33_000_000,
            },
            payload,
        }
    }

    fn camera(w: u32, h: u32) -> Camera {
        Camera {
            width: w,
            height: h,
            fx: w as f64,
            fy: w as f64,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            distortion: vec![],
        }
    }

    fn keyframe(frame: u64, x: f64) -> Message {
        let kf = Keyframe {
            pose: Pose {
                t: [x, 0.0, 0.0],
                q: [0.0, 0.0, 0.0, 1.0],
            },
            inv_depth: ImageF32 {
                width: 4,
                height: 3,
                data: vec![0.5f32; 12].into(),
            },
            camera: camera(4, 3),
            status: KeyframeStatus::Active,
        };
        msg(frame, Payload::Keyframe(Arc::new(kf)))
    }

    /// Loop pairs, PGBA results and the live timings reach the file (read back by rerun's own
    /// CLI where `HISLAM_RERUN_CLI` names it; `tests/rerun.rs` says how to get it).
    #[test]
    fn loops_pgba_results_and_actor_timings_are_logged() {
        let dir = std::env::temp_dir().join(format!("hislam-rerun-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let rrd = dir.join("sub/loops.rrd");
        let table: toml::Table =
            toml::from_str(&format!("rrd = {:?}", rrd.display().to_string())).unwrap();
        let build = BuildCtx {
            graph_dir: dir.clone(),
            input: None,
            out_dir: None,
            replay: false,
        };
        let mut sink = RerunSink::from_params(&table, &build).unwrap();
        let live = LiveTimings::new(vec!["frontend".into(), "map".into()]);
        let mut emitted = Vec::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut warnings = Vec::new();
        let mut ctx =
            Ctx::new("rerun", &[], &mut emitted, &mut rng, &mut warnings).with_live_timings(&live);
        sink.start(&mut ctx).unwrap();
        let frame = |f: u64| {
            let img = ImageRgb8 {
                width: 8,
                height: 6,
                data: vec![128u8; 8 * 6 * 3].into(),
            };
            msg(
                f,
                Payload::Frame(Arc::new(Frame {
                    image: img,
                    camera: camera(8, 6),
                })),
            )
        };
        for f in 0..3 {
            live.add(0, 2_000_000);
            sink.step("frames", &frame(f), &mut ctx).unwrap();
        }
        sink.step("keyframes", &keyframe(0, 0.0), &mut ctx).unwrap();
        sink.step("keyframes", &keyframe(2, 0.5), &mut ctx).unwrap();
        let loops = LoopCandidates {
            id: 7,
            pairs: vec![(0, 2)],
            found: 1,
        };
        sink.step(
            "loops",
            &msg(2, Payload::LoopCandidates(Arc::new(loops))),
            &mut ctx,
        )
        .unwrap();
        let applied = PgbaReply {
            id: 0,
            keyframes: vec![],
            cost_before: 2.0,
            cost_after: 1.0,
            rejected: None,
        };
        let rolled_back = PgbaReply {
            id: 1,
            keyframes: vec![],
            cost_before: 2.0,
            cost_after: f64::NAN,
            rejected: Some("step 1, iteration 0: non-finite pose of keyframe 2".into()),
        };
        for r in [applied, rolled_back] {
            sink.step("pgba", &msg(2, Payload::PgbaReply(Arc::new(r))), &mut ctx)
                .unwrap();
        }
        // A message type on the wrong port is an error naming the port.
        let e = sink
            .step("loops", &keyframe(3, 0.0), &mut ctx)
            .unwrap_err()
            .to_string();
        assert!(e.contains("loops"), "{e}");
        sink.stop(&mut ctx).unwrap();
        assert!(std::fs::metadata(&rrd).unwrap().len() > 0);
        let Some(cli) = std::env::var_os("HISLAM_RERUN_CLI") else {
            eprintln!("skipped the .rrd listing: HISLAM_RERUN_CLI is not set");
            let _ = std::fs::remove_dir_all(&dir);
            return;
        };
        let run = |args: &[&str]| {
            let o = Command::new(&cli).args(args).arg(&rrd).output().unwrap();
            let out = format!(
                "{}{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            );
            assert!(o.status.success(), "rerun {args:?}:\n{out}");
            out
        };
        run(&["rrd", "verify"]);
        let listing = run(&["rrd", "print", "--verbose"]);
        for what in [
            "/world/loops@LineStrips3D:strips",
            "/events@TextLog:text",
            "/events@TextLog:level",
            "/plot/loop/candidates@Scalars:scalars",
            "/plot/pgba/cost_before@Scalars:scalars",
            "/timing/frontend@Scalars:scalars",
            "/timing/map@Scalars:scalars",
        ] {
            assert!(listing.contains(what), "no {what}:\n{listing}");
        }
        // `-vvv` prints the data too: the three events' texts and levels.
        let data = run(&["rrd", "print", "-vvv"]);
        for text in [
            "loop job 7: 1 keyframe pairs (old-new frames) 0-2",
            "PGBA 0 applied: 0 keyframes",
            "PGBA 1 rolled back: step 1, iteration 0: non-finite pose of keyframe 2",
            "WARN",
        ] {
            assert!(data.contains(text), "no `{text}`:\n{data}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
