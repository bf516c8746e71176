//! `source.dataset`: streams a dataset directory as undecoded frames, plus ground truth and
//! sensor depth on their own ports.
//!
//! Outputs: `frames: EncodedFrame` (every frame), `gt: GtPose` (frames with ground truth only),
//! `depth: Depth` (metres, 0 = invalid; only with `depth = true`; one per frame, 0x0 when no
//! depth image is associated with the frame). Ground truth is a distinct
//! message type so that it can only reach evaluation sinks.
//!
//! Message metadata: `frame` is the 0-based index of the emitted frame (after `start`/`stride`),
//! `stamp_ns` the frame's time of validity (see `docs/datasets.md` for each layout's clock).
//!
//! Params: `path` (dataset directory; default: the run's INPUT), `start` (first frame index,
//! default 0), `stride` (default 1), `max_frames` (default all), `depth` (default false), `calib`
//! (a `calib.txt` overriding the dataset's), `fps` (image folders, default 30), `poses` (KITTI
//! ground truth file). Relative paths resolve against the graph file's directory.

pub mod layouts;
pub mod text;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use hislam_msgs::{Camera, EncodedFrame, ImageF32, Message, MsgType, Payload, PoseStamped};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use serde::{Deserialize, Serialize};

pub use layouts::{Dataset, FrameEntry, Layout, OpenOptions, detect, open};

/// Parameters of `source.dataset`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DatasetParams {
    /// Dataset directory; defaults to the run's INPUT.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Index of the first frame to emit.
    #[serde(default)]
    pub start: usize,
    /// Emit every `stride`-th frame (at least 1).
    #[serde(default = "one")]
    pub stride: usize,
    /// Stop after this many frames.
    #[serde(default)]
    pub max_frames: Option<usize>,
    /// Emit sensor depth (TUM, Replica) on the `depth` port.
    #[serde(default)]
    pub depth: bool,
    /// With `depth = true`: a dataset without sensor depth (KITTI, EuRoC, an image folder) is
    /// not an error; it emits no depth (the default graph reads depth this way, for evaluation).
    #[serde(default)]
    pub depth_optional: bool,
    /// A `calib.txt` (`fx fy cx cy [k1 k2 p1 p2 [k3]]`) overriding the dataset's calibration.
    #[serde(default)]
    pub calib: Option<PathBuf>,
    /// Frame rate for image folders (stamps are `index / fps` seconds).
    #[serde(default = "thirty")]
    pub fps: f64,
    /// KITTI ground-truth poses (`poses/XX.txt`), when not found beside the sequence.
    #[serde(default)]
    pub poses: Option<PathBuf>,
}

fn one() -> usize {
    1
}
fn thirty() -> f64 {
    30.0
}

const OUTPUTS: &[PortSpec] = &[
    PortSpec::required("frames", MsgType::EncodedFrame),
    PortSpec::optional("gt", MsgType::GtPose),
    PortSpec::optional("depth", MsgType::Depth),
];

/// The `source.dataset` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "source.dataset",
    doc: "Streams a dataset directory (TUM, Replica, EuRoC, KITTI, image folder) as encoded frames, \
          with ground truth and sensor depth on separate ports",
    inputs: &[],
    outputs: OUTPUTS,
    params_schema: || schemars::schema_for!(DatasetParams),
    build: |table, ctx| Ok(Box::new(DatasetSource::from_params(table, ctx)?)),
};

/// The `source.dataset` actor.
#[derive(Debug)]
pub struct DatasetSource {
    root: PathBuf,
    params: DatasetParams,
    opts: OpenOptions,
    /// Indexed at `start` (or the first `poll`).
    dataset: Option<Dataset>,
    /// Indices into `dataset.frames` of the frames to emit.
    selected: Vec<usize>,
    /// Number of frames emitted so far (the next frame's `Meta::frame`).
    next: u64,
}

#[derive(Serialize, Deserialize)]
struct Snapshot {
    next: u64,
}

fn resolve(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

impl DatasetSource {
    /// Builds the actor from its params table (no file is read until `start`).
    pub fn from_params(table: &toml::Table, ctx: &BuildCtx) -> Result<DatasetSource, ParamError> {
        let params: DatasetParams = parse_params(table)?;
        if params.stride == 0 {
            return Err(ParamError::new(Some("stride"), "must be at least 1"));
        }
        if !(params.fps.is_finite() && params.fps > 0.0) {
            return Err(ParamError::new(Some("fps"), "must be a positive number"));
        }
        let root = match (&params.path, &ctx.input) {
            (Some(p), _) => resolve(&ctx.graph_dir, p),
            (None, Some(input)) => input.clone(),
            (None, None) => {
                return Err(ParamError::new(
                    Some("path"),
                    "no dataset: set `path` or pass an INPUT directory to the run",
                ));
            }
        };
        let opts = OpenOptions {
            calib: params.calib.as_ref().map(|p| resolve(&ctx.graph_dir, p)),
            fps: params.fps,
            poses: params.poses.as_ref().map(|p| resolve(&ctx.graph_dir, p)),
            depth: params.depth,
            depth_optional: params.depth_optional,
        };
        Ok(DatasetSource {
            root,
            params,
            opts,
            dataset: None,
            selected: Vec::new(),
            next: 0,
        })
    }

    /// The indexed dataset (after `start`).
    pub fn dataset(&self) -> Option<&Dataset> {
        self.dataset.as_ref()
    }

    fn ensure_open(&mut self) -> Result<(), ActorError> {
        if self.dataset.is_some() {
            return Ok(());
        }
        let ds = open(&self.root, &self.opts)?;
        let n = ds.frames.len();
        let max = self.params.max_frames.unwrap_or(usize::MAX);
        self.selected = (self.params.start..n)
            .step_by(self.params.stride)
            .take(max)
            .collect();
        if self.selected.is_empty() {
            return Err(ActorError::data(
                &self.root,
                None,
                format!(
                    "no frames selected: start {} stride {} max_frames {:?} of {n} frames",
                    self.params.start, self.params.stride, self.params.max_frames
                ),
            ));
        }
        self.dataset = Some(ds);
        Ok(())
    }
}

fn format_of(path: &Path) -> Result<&'static str, ActorError> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("jpg" | "jpeg") => Ok("jpeg"),
        Some("png") => Ok("png"),
        _ => Err(ActorError::data(path, None, "not a .jpg/.jpeg/.png image")),
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, ActorError> {
    std::fs::read(path).map_err(|source| ActorError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Decodes a 16-bit depth PNG to metres (`raw / scale`, 0 = invalid).
pub fn decode_depth(path: &Path, bytes: &[u8], scale: f64) -> Result<ImageF32, ActorError> {
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| ActorError::data(path, None, format!("cannot decode depth image: {e}")))?;
    if img.color() != image::ColorType::L16 {
        return Err(ActorError::data(
            path,
            None,
            format!(
                "depth image must be a 16-bit grey PNG, got {:?}",
                img.color()
            ),
        ));
    }
    let img = img.into_luma16();
    let (width, height) = img.dimensions();
    let inv = 1.0 / scale;
    let data = img
        .into_raw()
        .into_iter()
        .map(|v| (f64::from(v) * inv) as f32)
        .collect();
    Ok(ImageF32 {
        width,
        height,
        data,
    })
}

impl Actor for DatasetSource {
    fn start(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        self.ensure_open()
    }

    fn poll(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        self.ensure_open()?;
        let Some(ds) = self.dataset.as_ref() else {
            return Ok(false);
        };
        let Some(&idx) = usize::try_from(self.next)
            .ok()
            .and_then(|i| self.selected.get(i))
        else {
            return Ok(false);
        };
        let entry = &ds.frames[idx];
        let path = ds.root.join(&entry.image);
        let format = format_of(&path)?;
        let data = read_bytes(&path)?;
        let camera = Camera {
            width: ds.width,
            height: ds.height,
            fx: ds.calib.fx,
            fy: ds.calib.fy,
            cx: ds.calib.cx,
            cy: ds.calib.cy,
            distortion: ds.calib.distortion.clone(),
        };
        let frame = self.next;
        let stamp = entry.stamp_ns;
        let encoded = EncodedFrame {
            format: format.to_string(),
            data: data.into(),
            camera,
            origin: entry.image.to_string_lossy().into_owned(),
        };
        ctx.emit_at(
            "frames",
            frame,
            stamp,
            Payload::EncodedFrame(Arc::new(encoded)),
        )?;
        if let Some(pose) = entry.gt {
            let gt = PoseStamped {
                stamp_s: stamp as f64 * 1e-9,
                pose,
            };
            ctx.emit_at("gt", frame, stamp, Payload::GtPose(gt))?;
        }
        if let Some(scale) = ds.depth_scale {
            // A frame without an associated depth image gets an empty (0x0) one, so that
            // consumers waiting for a frame's depth (a depth prior) learn that there is none.
            let depth = match &entry.depth {
                Some(d) => {
                    let dpath = ds.root.join(d);
                    decode_depth(&dpath, &read_bytes(&dpath)?, scale)?
                }
                None => ImageF32 {
                    width: 0,
                    height: 0,
                    data: Default::default(),
                },
            };
            ctx.emit_at("depth", frame, stamp, Payload::Depth(Arc::new(depth)))?;
        }
        self.next += 1;
        Ok(true)
    }

    fn step(&mut self, port: &str, _msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        Err(ActorError::input(port, "source.dataset has no inputs"))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        serde_json::to_vec(&Snapshot { next: self.next })
            .map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        let s: Snapshot =
            serde_json::from_slice(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        self.next = s.next;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
