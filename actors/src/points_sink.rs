//! `sink.points`: writes the keyframes' coloured point cloud, `points.ply` (the cloud HI-SLAM2
//! users open in a point-cloud viewer).
//!
//! Inputs: `keyframes: Keyframe` (the stream whose final poses `trajectory.tum` carries: in the
//! default graph the map's, in the tracking graph the frontend's; later messages for a frame
//! replace earlier ones, `Removed` withdraws it) and `frames: Frame` (the images the keyframes
//! were made from, for the colours; optional `post_frames: Frame`, the frontend's images of the
//! keyframes it inserts at the end of stream, older than the newest keyframe). At `stop`, every coarse pixel of every active keyframe
//! with an inverse depth becomes a world point `T_wc ((u - cx) / fx, (v - cy) / fy, 1) / d`,
//! coloured by its frame's pixel `(8u, 8v)`, and is kept when at least `min_consistent` of the
//! `neighbours` keyframes on each side see the same depth there within `rel_depth`
//! (`hislam_recon::points`). `path` (default `points.ply`, relative to the run's output
//! directory) is a binary little-endian PLY, `float x y z, uchar red green blue`, in the world
//! frame of `trajectory.tum` (camera-to-world, OpenCV camera axes, the run's SLAM units).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use hislam_msgs::{Frame, Keyframe, KeyframeStatus, Message, MsgType, Payload};
use hislam_recon::{ConsistencyParams, KeyframeDepth, Pinhole, Se3};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use serde::{Deserialize, Serialize};

use crate::sinks::write_atomic_bytes;

/// Parameters of `sink.points`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PointsParams {
    /// Output file, relative to the run's output directory.
    #[serde(default = "default_path")]
    pub path: PathBuf,
    /// Keyframes compared on each side (in frame order).
    #[serde(default = "default_neighbours")]
    pub neighbours: usize,
    /// Largest relative depth difference of a consistent view.
    #[serde(default = "default_rel_depth")]
    pub rel_depth: f64,
    /// Consistent views a point needs (0 keeps every point with a depth).
    #[serde(default = "default_min_consistent")]
    pub min_consistent: usize,
}

fn default_path() -> PathBuf {
    PathBuf::from("points.ply")
}
fn default_neighbours() -> usize {
    ConsistencyParams::default().neighbours
}
fn default_rel_depth() -> f64 {
    ConsistencyParams::default().rel_depth
}
fn default_min_consistent() -> usize {
    ConsistencyParams::default().min_consistent
}

const INPUTS: &[PortSpec] = &[
    PortSpec::required("keyframes", MsgType::Keyframe),
    PortSpec::required("frames", MsgType::Frame),
    PortSpec::optional("post_frames", MsgType::Frame),
];

/// The `sink.points` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "sink.points",
    doc: "Writes points.ply: the keyframes' coloured points filtered by multi-view depth consistency, in the frame of trajectory.tum",
    inputs: INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(PointsParams),
    build: |table, ctx| Ok(Box::new(PointsSink::from_params(table, ctx)?)),
};

#[derive(Debug, Default, Serialize, Deserialize)]
struct State {
    /// Active keyframes by frame index (latest message).
    keyframes: BTreeMap<u64, Arc<Keyframe>>,
    /// Frames that are or may become keyframes: every frame that was ever a keyframe, and those
    /// after the newest keyframe (keyframes are made in frame order, so older frames that are
    /// not keyframes never will be).
    frames: BTreeMap<u64, Arc<Frame>>,
    ever: std::collections::BTreeSet<u64>,
    /// Images from `post_frames` (kept to the end: their keyframe message may come later).
    #[serde(default)]
    post: BTreeMap<u64, Arc<Frame>>,
}

impl State {
    fn newest(&self) -> u64 {
        self.ever.last().copied().unwrap_or(0)
    }
}

/// The `sink.points` actor.
#[derive(Debug)]
pub struct PointsSink {
    path: PathBuf,
    params: ConsistencyParams,
    st: State,
}

impl PointsSink {
    pub fn from_params(table: &toml::Table, ctx: &BuildCtx) -> Result<PointsSink, ParamError> {
        let p: PointsParams = parse_params(table)?;
        if !(p.rel_depth.is_finite() && p.rel_depth >= 0.0) {
            return Err(ParamError::new(Some("rel_depth"), "must be >= 0"));
        }
        let path = ctx.output_path(&p.path);
        Ok(PointsSink {
            path,
            params: ConsistencyParams {
                neighbours: p.neighbours,
                rel_depth: p.rel_depth,
                min_consistent: p.min_consistent,
            },
            st: State::default(),
        })
    }
}

impl Actor for PointsSink {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        match &msg.payload {
            Payload::Keyframe(k) => match k.status {
                KeyframeStatus::Active => {
                    let f = msg.meta.frame;
                    self.st.keyframes.insert(f, k.clone());
                    if self.st.ever.insert(f) && f == self.st.newest() {
                        let ever = &self.st.ever;
                        self.st.frames.retain(|g, _| *g >= f || ever.contains(g));
                    }
                }
                KeyframeStatus::Removed => {
                    self.st.keyframes.remove(&msg.meta.frame);
                }
            },
            Payload::Frame(f) if port == "post_frames" => {
                // The image of a keyframe inserted at the end (older than the newest keyframe).
                self.st.post.insert(msg.meta.frame, f.clone());
            }
            Payload::Frame(f) => {
                let g = msg.meta.frame;
                if g >= self.st.newest() || self.st.ever.contains(&g) {
                    self.st.frames.insert(g, f.clone());
                }
            }
            p => {
                return Err(ActorError::input(
                    port,
                    format!("unexpected {} message", p.msg_type()),
                ));
            }
        }
        Ok(())
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let mut colors = Vec::new();
        let mut used = Vec::new();
        for (f, k) in &self.st.keyframes {
            let Some(frame) = self.st.frames.get(f).or_else(|| self.st.post.get(f)) else {
                ctx.warn(format!("points: keyframe {f} has no frame; left out"));
                continue;
            };
            let Some(t_wc) = Se3::from_data(&[
                k.pose.t[0],
                k.pose.t[1],
                k.pose.t[2],
                k.pose.q[0],
                k.pose.q[1],
                k.pose.q[2],
                k.pose.q[3],
            ]) else {
                ctx.warn(format!(
                    "points: keyframe {f} has a non-finite pose; left out"
                ));
                continue;
            };
            // One home for the coarse grid's colours: the viewers' (pixel (8u, 8v)).
            let (gw, gh, c) = crate::view::coarse_colours(&frame.image);
            if (gw, gh) != (k.camera.width, k.camera.height) {
                ctx.warn(format!(
                    "points: keyframe {f}: a {gw}x{gh} colour grid for a {}x{} depth grid; left out",
                    k.camera.width, k.camera.height
                ));
                continue;
            }
            colors.push(c);
            used.push((t_wc, k));
        }
        if used.is_empty() {
            ctx.warn(format!(
                "{}: not written: no keyframes (tracking may never have initialised)",
                self.path.display()
            ));
            return Ok(());
        }
        let kfs: Vec<KeyframeDepth> = used
            .iter()
            .zip(&colors)
            .map(|((t_wc, k), c)| KeyframeDepth {
                t_wc: *t_wc,
                camera: Pinhole {
                    width: k.camera.width,
                    height: k.camera.height,
                    fx: k.camera.fx,
                    fy: k.camera.fy,
                    cx: k.camera.cx,
                    cy: k.camera.cy,
                },
                inv_depth: &k.inv_depth.data,
                colors: c,
            })
            .collect();
        let pc = hislam_recon::consistent_points(&kfs, &self.params)
            .map_err(|e| ActorError::input("keyframes", e))?;
        let bytes = hislam_recon::ply::encode_points(&pc.points, &pc.colors)
            .map_err(|e| ActorError::failed(format!("{}: {e}", self.path.display())))?;
        write_atomic_bytes(&self.path, &bytes)?;
        ctx.warn(format!(
            "points: {} of {} keyframe depths from {} keyframes (consistent in >= {} of the {} \
             keyframes on each side within {} %)",
            pc.points.len(),
            pc.candidates,
            kfs.len(),
            self.params.min_consistent,
            self.params.neighbours,
            self.params.rel_depth * 100.0
        ));
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use hislam_msgs::{
        Camera, Frame, ImageF32, ImageRgb8, Keyframe, KeyframeStatus, Payload, Pose,
    };
    use hislam_runtime::{BuildCtx, Emitted};

    use super::FACTORY;
    use crate::testutil::{Harness, TempDir, build, build_err};

    fn camera(w: u32, h: u32, f: f64) -> Camera {
        Camera {
            width: w,
            height: h,
            fx: f,
            fy: f,
            cx: (w as f64 - 1.0) / 2.0,
            cy: (h as f64 - 1.0) / 2.0,
            distortion: vec![],
        }
    }

    fn frame(i: u64) -> Emitted {
        let data: Vec<u8> = (0..64 * 48).flat_map(|_| [10 * i as u8, 20, 30]).collect();
        Emitted {
            port: 0,
            frame: i,
            stamp_ns: i as i64,
            payload: Payload::Frame(Arc::new(Frame {
                image: ImageRgb8 {
                    width: 64,
                    height: 48,
                    data: data.into(),
                },
                camera: camera(64, 48, 64.0),
            })),
        }
    }

    /// A keyframe at x = `x` seeing the plane z = 2 (inverse depth 0.5 everywhere).
    fn keyframe(i: u64, x: f64, status: KeyframeStatus) -> Emitted {
        Emitted {
            port: 0,
            frame: i,
            stamp_ns: i as i64,
            payload: Payload::Keyframe(Arc::new(Keyframe {
                pose: Pose {
                    t: [x, 0.0, 0.0],
                    q: [0.0, 0.0, 0.0, 1.0],
                },
                inv_depth: ImageF32 {
                    width: 8,
                    height: 6,
                    data: vec![0.5f32; 48].into(),
                },
                camera: camera(8, 6, 8.0),
                status,
            })),
        }
    }

    fn sink(dir: &TempDir) -> Harness {
        let ctx = BuildCtx {
            out_dir: Some(dir.path().to_path_buf()),
            ..Default::default()
        };
        Harness::new(FACTORY, build(&FACTORY, "", &ctx).unwrap())
    }

    fn run(dir: &TempDir, order: &[(&str, Emitted)]) -> Vec<u8> {
        let mut s = sink(dir);
        for (port, e) in order {
            s.step(port, e).unwrap();
        }
        s.stop().unwrap();
        std::fs::read(dir.path().join("points.ply")).unwrap()
    }

    #[test]
    fn points_of_the_final_keyframes_whatever_the_arrival_order() {
        use KeyframeStatus::{Active, Removed};
        let dir = TempDir::new("points");
        // Frames 0..6, keyframes 0, 3 and 5; keyframe 5 is withdrawn, keyframe 3 re-estimated.
        let mut a: Vec<(&str, Emitted)> = (0..6).map(|i| ("frames", frame(i))).collect();
        a.extend([
            ("keyframes", keyframe(0, 0.0, Active)),
            ("keyframes", keyframe(3, 0.5, Active)),
            ("keyframes", keyframe(5, 0.2, Active)),
            ("keyframes", keyframe(5, 0.2, Removed)),
            ("keyframes", keyframe(3, 0.1, Active)),
        ]);
        let one = run(&dir, &a);
        // Keyframe messages first, frames after (another executor's interleaving).
        let mut b: Vec<(&str, Emitted)> = a[6..].to_vec();
        b.extend(a[..6].iter().cloned());
        assert_eq!(run(&dir, &b), one);
        let text = String::from_utf8_lossy(&one);
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        let n = (one.len() - end) / 15;
        assert!(text.contains(&format!("element vertex {n}\n")));
        // Two keyframes 0.1 apart on a plane 2 away agree on nearly every pixel.
        assert!(n > 80 && n <= 96, "{n} points");
        // Every point on the plane, coloured by its own keyframe's frame (red 0 or 30).
        for k in 0..n {
            let p = &one[end + 15 * k..end + 15 * (k + 1)];
            let z = f32::from_le_bytes([p[8], p[9], p[10], p[11]]);
            assert!((z - 2.0).abs() < 1e-5, "z {z}");
            assert!(p[12] == 0 || p[12] == 30, "red {}", p[12]);
        }
    }

    #[test]
    fn no_keyframes_no_file_and_bad_params_are_refused() {
        let dir = TempDir::new("points-none");
        let mut s = sink(&dir);
        s.step("frames", &frame(0)).unwrap();
        s.stop().unwrap();
        assert!(!dir.path().join("points.ply").exists());
        assert!(s.warnings.iter().any(|w| w.contains("not written")));
        let e = build_err(&FACTORY, "rel_depth = -1.0", &BuildCtx::default());
        assert!(e.contains("rel_depth"), "{e}");
    }
}
