//! Sinks that write run outputs.
//!
//! `sink.trajectory_tum`: inputs `poses: Pose` (required) and `gt: GtPose` (optional). At `stop`
//! it writes `path` (default `trajectory.tum`) and, when any ground truth arrived, `gt_path`
//! (default `groundtruth.tum`), both relative to the run's output directory (`--out`; the current
//! directory when none). TUM format: one line per frame, `stamp tx ty tz qx qy qz qw` (stamp in
//! seconds from the message's time of validity, 9 decimals; translation and quaternion xyzw, 9
//! decimals), sorted by frame index; a later pose for the same frame replaces the earlier one.
//! Files are written atomically (temporary file, then rename).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use hislam_msgs::{Message, MsgType, Payload, Pose};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use serde::{Deserialize, Serialize};

/// Parameters of `sink.trajectory_tum`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryParams {
    /// Output file for the estimated poses, relative to the run's output directory.
    #[serde(default = "default_path")]
    pub path: PathBuf,
    /// Output file for the ground truth, relative to the run's output directory.
    #[serde(default = "default_gt_path")]
    pub gt_path: PathBuf,
}

fn default_path() -> PathBuf {
    PathBuf::from("trajectory.tum")
}
fn default_gt_path() -> PathBuf {
    PathBuf::from("groundtruth.tum")
}

const INPUTS: &[PortSpec] = &[
    PortSpec::required("poses", MsgType::Pose),
    PortSpec::optional("gt", MsgType::GtPose),
];

/// The `sink.trajectory_tum` actor type.
pub const TRAJECTORY_TUM: ActorFactory = ActorFactory {
    type_name: "sink.trajectory_tum",
    doc: "Writes estimated (and ground-truth) poses in TUM format at the end of the run",
    inputs: INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(TrajectoryParams),
    build: |table, ctx| Ok(Box::new(TrajectorySink::from_params(table, ctx)?)),
};

/// Poses by frame index: `(stamp_ns, pose)`.
type Track = BTreeMap<u64, (i64, Pose)>;

/// The `sink.trajectory_tum` actor.
#[derive(Debug)]
pub struct TrajectorySink {
    path: PathBuf,
    gt_path: PathBuf,
    state: SinkState,
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct SinkState {
    poses: Track,
    gt: Track,
}

impl TrajectorySink {
    pub fn from_params(table: &toml::Table, ctx: &BuildCtx) -> Result<TrajectorySink, ParamError> {
        let p: TrajectoryParams = parse_params(table)?;
        Ok(TrajectorySink {
            path: ctx.output_path(&p.path),
            gt_path: ctx.output_path(&p.gt_path),
            state: SinkState::default(),
        })
    }
}

/// Formats a time stamp in nanoseconds as seconds with 9 decimals, exactly.
pub fn format_stamp(ns: i64) -> String {
    let sign = if ns < 0 { "-" } else { "" };
    let a = ns.unsigned_abs();
    format!("{sign}{}.{:09}", a / 1_000_000_000, a % 1_000_000_000)
}

/// The TUM text of a track (one line per frame, in frame order).
fn tum_text(track: &Track) -> String {
    let mut s = String::new();
    for (stamp, p) in track.values() {
        s.push_str(&format!(
            "{} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
            format_stamp(*stamp),
            p.t[0],
            p.t[1],
            p.t[2],
            p.q[0],
            p.q[1],
            p.q[2],
            p.q[3]
        ));
    }
    s
}

/// Writes `text` to `path` atomically: a temporary file beside it, then a rename.
pub fn write_atomic(path: &Path, text: &str) -> Result<(), ActorError> {
    write_atomic_bytes(path, text.as_bytes())
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, then a rename.
pub fn write_atomic_bytes(path: &Path, bytes: &[u8]) -> Result<(), ActorError> {
    let io = |source| ActorError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(io)
}

impl Actor for TrajectorySink {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        let (track, ps) = match (port, &msg.payload) {
            ("poses", Payload::Pose(ps)) => (&mut self.state.poses, ps),
            ("gt", Payload::GtPose(ps)) => (&mut self.state.gt, ps),
            _ => {
                return Err(ActorError::input(
                    port,
                    format!("unexpected {} message", msg.payload.msg_type()),
                ));
            }
        };
        let p = ps.pose;
        if p.t.iter().chain(p.q.iter()).any(|v| !v.is_finite()) {
            return Err(ActorError::input(
                port,
                format!("frame {}: pose is not finite: {p:?}", msg.meta.frame),
            ));
        }
        track.insert(msg.meta.frame, (msg.meta.stamp_ns, p));
        Ok(())
    }

    fn stop(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        write_atomic(&self.path, &tum_text(&self.state.poses))?;
        if !self.state.gt.is_empty() {
            write_atomic(&self.gt_path, &tum_text(&self.state.gt))?;
        }
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        serde_json::to_vec(&self.state).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.state =
            serde_json::from_slice(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use hislam_msgs::{Payload, Pose, PoseStamped};
    use hislam_runtime::{BuildCtx, Emitted};

    use super::{TRAJECTORY_TUM, format_stamp};
    use crate::testutil::{Harness, TempDir, build};

    fn pose(frame: u64, stamp_ns: i64, x: f64, gt: bool) -> Emitted {
        let ps = PoseStamped {
            stamp_s: stamp_ns as f64 * 1e-9,
            pose: Pose {
                t: [x, -2.5, 1.0 / 3.0],
                q: [0.0, 0.0, 0.0, 1.0],
            },
        };
        Emitted {
            port: 0,
            frame,
            stamp_ns,
            payload: if gt {
                Payload::GtPose(ps)
            } else {
                Payload::Pose(ps)
            },
        }
    }

    fn sink(dir: &TempDir, params: &str) -> Harness {
        let ctx = BuildCtx {
            out_dir: Some(dir.path().join("out")),
            ..Default::default()
        };
        Harness::new(
            TRAJECTORY_TUM,
            build(&TRAJECTORY_TUM, params, &ctx).unwrap(),
        )
    }

    #[test]
    fn sorted_by_frame_last_duplicate_wins() {
        let dir = TempDir::new("sink");
        let mut s = sink(&dir, "");
        s.step("poses", &pose(2, 1_305_031_229_596_000_000, 3.0, false))
            .unwrap();
        s.step("poses", &pose(0, 1_305_031_229_528_748_000, 1.0, false))
            .unwrap();
        s.step("poses", &pose(1, 1_305_031_229_564_425_000, 2.0, false))
            .unwrap();
        s.step("poses", &pose(1, 1_305_031_229_564_425_000, 2.5, false))
            .unwrap();
        s.stop().unwrap();
        let text = std::fs::read_to_string(dir.path().join("out/trajectory.tum")).unwrap();
        assert_eq!(
            text,
            "1305031229.528748000 1.000000000 -2.500000000 0.333333333 0.000000000 0.000000000 0.000000000 1.000000000\n\
             1305031229.564425000 2.500000000 -2.500000000 0.333333333 0.000000000 0.000000000 0.000000000 1.000000000\n\
             1305031229.596000000 3.000000000 -2.500000000 0.333333333 0.000000000 0.000000000 0.000000000 1.000000000\n"
        );
        assert!(!dir.path().join("out/groundtruth.tum").exists());
        assert!(!dir.path().join("out/trajectory.tum.tmp").exists());
    }

    #[test]
    fn gt_file_custom_paths_and_snapshot() {
        let dir = TempDir::new("sink-gt");
        let mut s = sink(&dir, "path = 'est/a.txt'\ngt_path = 'gt.txt'");
        s.step("poses", &pose(0, 5, 1.0, false)).unwrap();
        s.step("gt", &pose(0, 5, 9.0, true)).unwrap();
        let snap = s.actor.snapshot().unwrap();
        let mut s2 = sink(&dir, "path = 'est/a.txt'\ngt_path = 'gt.txt'");
        s2.actor.restore(&snap).unwrap();
        s2.stop().unwrap();
        let est = std::fs::read_to_string(dir.path().join("out/est/a.txt")).unwrap();
        let gt = std::fs::read_to_string(dir.path().join("out/gt.txt")).unwrap();
        assert!(est.starts_with("0.000000005 1.000000000 "), "{est}");
        assert!(gt.starts_with("0.000000005 9.000000000 "), "{gt}");
    }

    #[test]
    fn bad_input() {
        let dir = TempDir::new("sink-bad");
        let mut s = sink(&dir, "");
        let mut p = pose(4, 0, f64::NAN, false);
        let e = s.step("poses", &p).unwrap_err().to_string();
        assert!(
            e.starts_with("input port `poses`: frame 4: pose is not finite"),
            "{e}"
        );
        p = pose(4, 0, 1.0, true);
        let e = s.step("poses", &p).unwrap_err().to_string();
        assert_eq!(e, "input port `poses`: unexpected GtPose message");
        // An output path that cannot be created names the file.
        std::fs::write(dir.path().join("out"), "a file, not a directory").unwrap();
        let e = s.stop().unwrap_err().to_string();
        assert!(
            e.starts_with(&format!(
                "{}: ",
                dir.path().join("out/trajectory.tum").display()
            )),
            "{e}"
        );
    }

    #[test]
    fn stamps_format_exactly() {
        assert_eq!(format_stamp(0), "0.000000000");
        assert_eq!(format_stamp(33_333_333), "0.033333333");
        assert_eq!(format_stamp(-1_500_000_000), "-1.500000000");
    }
}
