//! MCAP recording of runs, and reading recordings back (also truncated ones).
//!
//! Layout of a recording (see `docs/runtime.md`):
//! - a metadata record `hislam.run` first: `graph` (the graph.toml text), `graph_file`, `seed`,
//!   `hislam_version`, `executor`, `input`;
//! - one channel per output port, topic `actor.port`, message encoding `postcard` (the encoded
//!   [`hislam_msgs::Message`], metadata included), schema named after the message type with
//!   encoding [`SCHEMA_ENCODING`] and a short text naming the Rust type; log time = the
//!   message's `stamp_ns`, publish time = the run's global emission counter (exact order),
//!   MCAP sequence = the port's seq (mod 2^32);
//! - one channel per actor with inputs, topic `/hislam/inputs/<actor>`, JSON messages
//!   `{"port":..,"topic":..,"seq":..}`: the order in which the actor consumed its inputs;
//! - optional snapshot channels `/hislam/snapshots/<actor>` (postcard [`crate::exec::SlotState`],
//!   publish time = the global counter after the call it follows), added at the first snapshot;
//! - optional Foxglove mirror channels `/foxglove/actor.port` (JSON with the `foxglove.*` JSON
//!   schemas), for viewers only: [`read`] skips them. `foxglove.CompressedImage` of encoded
//!   frames, `foxglove.RawImage` of decoded ones, `foxglove.FrameTransform` (`world` ->
//!   `camera`) of every connected `Pose` port, and `foxglove.PointCloud` of every connected
//!   `Keyframe` port when the recorder has a [`ViewGeometry`] (the runtime knows no maths: the
//!   points come from that hook, which the binary takes from the actors crate);
//! - a metadata record `hislam.end` when the run finished (`failure` set if it failed).
//!
//! Events come from the actor threads through a bounded queue (back-pressure, never a drop);
//! encoding, compression and writing run on the recorder thread. Chunks (zstd or lz4) are finished and flushed to the file every [`RecordOptions::flush_every`]
//! messages or [`RecordOptions::flush_bytes`] bytes, so a killed run leaves every complete chunk
//! readable.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{Receiver, Sender};
use hislam_msgs::{Message, MsgType};

use crate::exec::{Event, Observer};
use crate::graph::Graph;

/// Schema encoding of the message channels (a hislam-specific text schema).
pub const SCHEMA_ENCODING: &str = "hislam-rust";
/// Message encoding of the message channels.
pub const MESSAGE_ENCODING: &str = "postcard";
/// Topic prefix of the input-order channels.
pub const INPUTS_PREFIX: &str = "/hislam/inputs/";
/// Topic prefix of the per-actor snapshot channels (`/hislam/snapshots/frontend`), written when
/// the run records snapshots (`hislam run --snapshot-every N`).
pub const SNAPSHOTS_PREFIX: &str = "/hislam/snapshots/";
/// Topic prefix of the Foxglove mirror channels (`/foxglove/source.frames`).
pub const FOXGLOVE_PREFIX: &str = "/foxglove/";

/// Errors of recording and reading recordings.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: MCAP: {reason}", path.display())]
    Mcap { path: PathBuf, reason: String },
    #[error("{}: {reason}", path.display())]
    Format { path: PathBuf, reason: String },
}

/// Chunk compression.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    None,
    Zstd,
    Lz4,
}

impl std::str::FromStr for Compression {
    type Err = String;
    fn from_str(s: &str) -> Result<Compression, String> {
        match s {
            "none" => Ok(Compression::None),
            "zstd" => Ok(Compression::Zstd),
            "lz4" => Ok(Compression::Lz4),
            _ => Err(format!("unknown compression `{s}` (none, zstd, lz4)")),
        }
    }
}

impl Compression {
    pub fn name(self) -> &'static str {
        match self {
            Compression::None => "none",
            Compression::Zstd => "zstd",
            Compression::Lz4 => "lz4",
        }
    }
}

/// Recorder settings.
#[derive(Clone, Debug)]
pub struct RecordOptions {
    pub compression: Compression,
    /// zstd level (0: the library default, 3); ignored for other compressions.
    pub level: u32,
    /// Finish the chunk and flush the file after this many messages.
    pub flush_every: usize,
    /// ... or after this many bytes of message data.
    pub flush_bytes: usize,
    /// Events the recorder queue holds before emitting actors wait (back-pressure; nothing is
    /// ever dropped).
    pub queue: usize,
    /// Foxglove mirror channels of the camera frames, see [`FoxgloveImages`]; unless `Off`, also
    /// the pose and keyframe mirrors (`foxglove.FrameTransform`, `foxglove.PointCloud`).
    pub foxglove: FoxgloveImages,
    /// Makes the hook that computes the keyframes' points for their `foxglove.PointCloud`
    /// mirrors; `None`: no point-cloud mirrors.
    pub view: Option<fn() -> Box<dyn ViewGeometry>>,
    /// Record each actor's state every this many steps (sources: polls), so that replay can
    /// start mid-recording ([`crate::replay::verify_from`]); 0 = no snapshots.
    pub snapshot_every: u64,
}

/// Which camera messages also go to Foxglove-readable mirror channels (topic
/// [`FOXGLOVE_PREFIX`]`actor.port`, JSON messages with the `foxglove.*` JSON schemas). Replay and
/// [`read`] ignore these channels: they are copies, for viewing only.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum FoxgloveImages {
    /// No mirror channels.
    Off,
    /// `foxglove.CompressedImage` for every `EncodedFrame` (the stored JPEG/PNG bytes).
    Compressed,
    /// Also `foxglove.RawImage` (`rgb8`) for every decoded `Frame` (large: base64 of the pixels).
    All,
}

impl std::str::FromStr for FoxgloveImages {
    type Err = String;
    fn from_str(s: &str) -> Result<FoxgloveImages, String> {
        match s {
            "off" => Ok(FoxgloveImages::Off),
            "compressed" => Ok(FoxgloveImages::Compressed),
            "all" => Ok(FoxgloveImages::All),
            _ => Err(format!(
                "unknown Foxglove image setting `{s}` (off, compressed, all)"
            )),
        }
    }
}

impl Default for RecordOptions {
    fn default() -> Self {
        // Measured with `hislam bench recorder` on the default graph (docs/benchmarks.md): zstd
        // level 1 costs about 30 % of a 2-core run's wall time for a file 28 % smaller, lz4 10 %
        // for 20 % smaller (decoded camera frames and flow grids compress poorly); only no
        // compression keeps the recorder under 5 %. Users who want smaller files pick zstd.
        RecordOptions {
            compression: Compression::None,
            level: 1,
            flush_every: 256,
            flush_bytes: 4 << 20,
            queue: 4096,
            foxglove: FoxgloveImages::Compressed,
            view: None,
            snapshot_every: 0,
        }
    }
}

/// Points of one `foxglove.PointCloud` mirror message, computed by a [`ViewGeometry`].
#[derive(Clone, Debug, PartialEq)]
pub struct ViewPoints {
    /// Pose of the points' frame in the world (`T_wc`: for a keyframe, its camera-to-world pose).
    pub pose: hislam_msgs::Pose,
    /// Points in that frame (a camera frame: x right, y down, z forward), world units.
    pub xyz: Vec<[f32; 3]>,
    /// One RGB colour per point, or empty when no colour is known.
    pub rgb: Vec<[u8; 3]>,
}

/// The geometry behind the recorder's point-cloud mirrors. The runtime knows no maths: the
/// binary passes an implementation built from the actors' helpers
/// (`hislam_actors::view::KeyframeClouds`). It runs on the recorder thread.
pub trait ViewGeometry: Send {
    /// Sees every recorded message in recording order (before its own mirror is made), to keep
    /// what later mirrors need (the colours of frames).
    fn observe(&mut self, msg: &Message);
    /// The points of a `Keyframe` message (none for a removed keyframe); `None`: no mirror
    /// message for it.
    fn keyframe_points(&mut self, msg: &Message) -> Option<ViewPoints>;
}

/// What the run metadata record holds.
#[derive(Clone, Debug)]
pub struct RunInfo {
    pub seed: u64,
    pub executor: String,
    /// The run's INPUT argument, if any.
    pub input: Option<PathBuf>,
}

/// Counts of a finished recording.
#[derive(Clone, Debug, Default)]
pub struct RecordStats {
    /// Records written (messages and input-order entries, mirrors not counted).
    pub messages: u64,
    /// Bytes of encoded hislam messages (before compression).
    pub bytes: u64,
    /// Foxglove mirror messages written.
    pub mirrors: u64,
    /// Wall time the recorder thread spent encoding, compressing and writing (not waiting for
    /// events), finishing the file included.
    pub busy: std::time::Duration,
}

/// A recorder running on its own thread.
pub struct Recorder {
    tx: Option<Sender<Event>>,
    snapshot_every: u64,
    end_tx: Sender<Option<String>>,
    handle: Option<JoinHandle<Result<RecordStats, RecordError>>>,
    path: PathBuf,
}

fn mcap_err(path: &Path, e: mcap::McapError) -> RecordError {
    RecordError::Mcap {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

fn schema_text(t: MsgType) -> String {
    format!(
        "hislam_msgs::Message with Payload::{} (postcard 1, hislam {})",
        t.name(),
        env!("CARGO_PKG_VERSION")
    )
}

impl Recorder {
    /// Creates `path` and starts the recorder thread. Send it events through [`Recorder::observer`].
    pub fn start(
        path: &Path,
        graph: &Graph,
        info: &RunInfo,
        opts: &RecordOptions,
    ) -> Result<Recorder, RecordError> {
        let file = File::create(path).map_err(|e| RecordError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let compression = match opts.compression {
            Compression::None => None,
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
        };
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .compression_level(opts.level)
            // Compression runs on the recorder thread itself: no extra workers competing with
            // the actors for cores.
            .compression_threads(0)
            .profile("hislam")
            .chunk_size(Some(opts.flush_bytes as u64))
            .create(BufWriter::new(file))
            .map_err(|e| mcap_err(path, e))?;
        let mut meta = BTreeMap::new();
        meta.insert("graph".to_string(), graph.text.clone());
        meta.insert("graph_file".to_string(), graph.file.clone());
        meta.insert("seed".to_string(), info.seed.to_string());
        meta.insert(
            "hislam_version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        );
        meta.insert("executor".to_string(), info.executor.clone());
        if let Some(i) = &info.input {
            meta.insert("input".to_string(), i.display().to_string());
        }
        w.write_metadata(&mcap::records::Metadata {
            name: "hislam.run".into(),
            metadata: meta,
        })
        .map_err(|e| mcap_err(path, e))?;
        // Schemas per message type, channels per output port and per actor's inputs.
        let mut schemas: BTreeMap<MsgType, u16> = BTreeMap::new();
        let mut out_ch: Vec<Vec<u16>> = Vec::new();
        let mut in_ch: Vec<Option<u16>> = Vec::new();
        let input_schema = w
            .add_schema(
                "hislam.InputOrder",
                "jsonschema",
                br#"{"type":"object","properties":{"port":{"type":"string"},"topic":{"type":"string"},"seq":{"type":"integer"}}}"#,
            )
            .map_err(|e| mcap_err(path, e))?;
        for (ai, a) in graph.actors.iter().enumerate() {
            let mut chans = Vec::new();
            for (pi, p) in a.factory.outputs.iter().enumerate() {
                let sid = match schemas.get(&p.msg) {
                    Some(s) => *s,
                    None => {
                        let s = w
                            .add_schema(
                                p.msg.name(),
                                SCHEMA_ENCODING,
                                schema_text(p.msg).as_bytes(),
                            )
                            .map_err(|e| mcap_err(path, e))?;
                        schemas.insert(p.msg, s);
                        s
                    }
                };
                let mut cm = BTreeMap::new();
                cm.insert("actor".to_string(), a.id.clone());
                cm.insert("port".to_string(), p.name.to_string());
                cm.insert("type".to_string(), a.type_name.clone());
                let c = w
                    .add_channel(sid, &graph.topic(ai, pi), MESSAGE_ENCODING, &cm)
                    .map_err(|e| mcap_err(path, e))?;
                chans.push(c);
            }
            out_ch.push(chans);
            if a.factory.inputs.is_empty() {
                in_ch.push(None);
            } else {
                let mut cm = BTreeMap::new();
                cm.insert("actor".to_string(), a.id.clone());
                let c = w
                    .add_channel(
                        input_schema,
                        &format!("{INPUTS_PREFIX}{}", a.id),
                        "json",
                        &cm,
                    )
                    .map_err(|e| mcap_err(path, e))?;
                in_ch.push(Some(c));
            }
        }
        // Foxglove mirrors of the camera frames, poses and keyframes.
        let mut mirror: Vec<Vec<Option<(u16, MirrorKind)>>> = Vec::new();
        let mut fox_schemas: BTreeMap<&'static str, u16> = BTreeMap::new();
        let connected = |ai: usize, pi: usize| graph.edges.iter().any(|e| e.from == (ai, pi));
        // The camera pose's child frame: `camera`, or the topic when several ports carry poses.
        let pose_ports = graph
            .actors
            .iter()
            .enumerate()
            .flat_map(|(ai, a)| {
                a.factory
                    .outputs
                    .iter()
                    .enumerate()
                    .filter(move |(pi, p)| p.msg == MsgType::Pose && connected(ai, *pi))
            })
            .count();
        for (ai, a) in graph.actors.iter().enumerate() {
            let mut m = Vec::new();
            for (pi, p) in a.factory.outputs.iter().enumerate() {
                let on = opts.foxglove != FoxgloveImages::Off;
                let kind = match (p.msg, opts.foxglove) {
                    (MsgType::EncodedFrame, FoxgloveImages::Compressed | FoxgloveImages::All) => {
                        Some(MirrorKind::Compressed)
                    }
                    (MsgType::Frame, FoxgloveImages::All) => Some(MirrorKind::Raw),
                    (MsgType::Pose, _) if on && connected(ai, pi) => {
                        Some(MirrorKind::Transform(if pose_ports == 1 {
                            "camera".into()
                        } else {
                            graph.topic(ai, pi)
                        }))
                    }
                    (MsgType::Keyframe, _) if on && opts.view.is_some() && connected(ai, pi) => {
                        Some(MirrorKind::Points)
                    }
                    _ => None,
                };
                let Some(kind) = kind else {
                    m.push(None);
                    continue;
                };
                let (name, schema) = kind.schema();
                let sid = match fox_schemas.get(name) {
                    Some(s) => *s,
                    None => {
                        let s = w
                            .add_schema(name, "jsonschema", schema.as_bytes())
                            .map_err(|e| mcap_err(path, e))?;
                        fox_schemas.insert(name, s);
                        s
                    }
                };
                let mut cm = BTreeMap::new();
                cm.insert("actor".to_string(), a.id.clone());
                cm.insert("port".to_string(), p.name.to_string());
                cm.insert("mirror_of".to_string(), graph.topic(ai, pi));
                let c = w
                    .add_channel(
                        sid,
                        &format!("{FOXGLOVE_PREFIX}{}", graph.topic(ai, pi)),
                        "json",
                        &cm,
                    )
                    .map_err(|e| mcap_err(path, e))?;
                m.push(Some((c, kind)));
            }
            mirror.push(m);
        }
        w.flush().map_err(|e| mcap_err(path, e))?;
        let topics: Vec<Vec<String>> = graph
            .actors
            .iter()
            .enumerate()
            .map(|(ai, a)| {
                (0..a.factory.outputs.len())
                    .map(|pi| graph.topic(ai, pi))
                    .collect()
            })
            .collect();
        let ids: Vec<String> = graph.actors.iter().map(|a| a.id.clone()).collect();
        let (tx, rx) = crossbeam_channel::bounded::<Event>(opts.queue.max(1));
        let (end_tx, end_rx) = crossbeam_channel::bounded::<Option<String>>(1);
        let p = path.to_path_buf();
        let snapshot_every = opts.snapshot_every;
        let opts = opts.clone();
        let handle = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                let chans = Chans {
                    out: out_ch,
                    inputs: in_ch,
                    mirror,
                    topics,
                    ids,
                };
                let view = opts.view.map(|make| make());
                writer_loop(w, &p, rx, end_rx, chans, view, opts)
            })
            .map_err(|e| RecordError::Io {
                path: path.to_path_buf(),
                source: e,
            })?;
        Ok(Recorder {
            tx: Some(tx),
            snapshot_every,
            end_tx,
            handle: Some(handle),
            path: path.to_path_buf(),
        })
    }

    /// An observer for the executor (drop every clone before [`Recorder::finish`]).
    pub fn observer(&self) -> Observer {
        match &self.tx {
            Some(tx) => Observer::new(tx.clone()).with_snapshots(self.snapshot_every),
            None => Observer::default(),
        }
    }

    /// Writes the end record (with the failure, if the run failed) and the MCAP summary.
    pub fn finish(mut self, failure: Option<String>) -> Result<RecordStats, RecordError> {
        self.tx = None;
        let _ = self.end_tx.send(failure);
        match self.handle.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            _ => Err(RecordError::Format {
                path: self.path.clone(),
                reason: "the recorder thread panicked".into(),
            }),
        }
    }
}

/// The channel ids of a recording.
struct Chans {
    /// Per actor, per output port.
    out: Vec<Vec<u16>>,
    /// Per actor: its input-order channel.
    inputs: Vec<Option<u16>>,
    /// Per actor, per output port: its Foxglove mirror channel.
    mirror: Vec<Vec<Option<(u16, MirrorKind)>>>,
    topics: Vec<Vec<String>>,
    /// Actor ids.
    ids: Vec<String>,
}

/// What a Foxglove mirror channel carries.
#[derive(Clone, Debug, PartialEq, Eq)]
enum MirrorKind {
    /// `foxglove.CompressedImage` of an `EncodedFrame`.
    Compressed,
    /// `foxglove.RawImage` (`rgb8`) of a `Frame`.
    Raw,
    /// `foxglove.FrameTransform` of a `Pose` (`T_wc`): parent `world`, this child frame.
    Transform(String),
    /// `foxglove.PointCloud` of a `Keyframe` (points from the [`ViewGeometry`]), in `world`.
    Points,
}

/// The JSON Schema of a `foxglove.Vector3` (`position`, `translation`).
const FOX_VEC3: &str = r#"{"type":"object","title":"foxglove.Vector3","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}}"#;
/// The JSON Schema of a `foxglove.Quaternion`.
const FOX_QUAT: &str = r#"{"type":"object","title":"foxglove.Quaternion","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}"#;

/// JSON Schema of the `timestamp` field of Foxglove messages.
const FOX_TIME: &str = r#""timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}}"#;

impl MirrorKind {
    /// Schema name and JSON Schema text (the fields of Foxglove's published schemas that the
    /// mirrors fill; `bytes` fields are base64 strings, as Foxglove's JSON encoding wants).
    fn schema(&self) -> (&'static str, String) {
        match self {
            MirrorKind::Compressed => (
                "foxglove.CompressedImage",
                format!(
                    r#"{{"title":"foxglove.CompressedImage","type":"object","properties":{{{FOX_TIME},"frame_id":{{"type":"string"}},"data":{{"type":"string","contentEncoding":"base64"}},"format":{{"type":"string"}}}}}}"#
                ),
            ),
            MirrorKind::Raw => (
                "foxglove.RawImage",
                format!(
                    r#"{{"title":"foxglove.RawImage","type":"object","properties":{{{FOX_TIME},"frame_id":{{"type":"string"}},"width":{{"type":"integer","minimum":0}},"height":{{"type":"integer","minimum":0}},"encoding":{{"type":"string"}},"step":{{"type":"integer","minimum":0}},"data":{{"type":"string","contentEncoding":"base64"}}}}}}"#
                ),
            ),
            MirrorKind::Transform(_) => (
                "foxglove.FrameTransform",
                format!(
                    r#"{{"title":"foxglove.FrameTransform","type":"object","properties":{{{FOX_TIME},"parent_frame_id":{{"type":"string"}},"child_frame_id":{{"type":"string"}},"translation":{FOX_VEC3},"rotation":{FOX_QUAT}}}}}"#
                ),
            ),
            MirrorKind::Points => (
                "foxglove.PointCloud",
                format!(
                    r#"{{"title":"foxglove.PointCloud","type":"object","properties":{{{FOX_TIME},"frame_id":{{"type":"string"}},"pose":{{"type":"object","title":"foxglove.Pose","properties":{{"position":{FOX_VEC3},"orientation":{FOX_QUAT}}}}},"point_stride":{{"type":"integer","minimum":0}},"fields":{{"type":"array","items":{{"type":"object","title":"foxglove.PackedElementField","properties":{{"name":{{"type":"string"}},"offset":{{"type":"integer","minimum":0}},"type":{{"type":"integer","description":"foxglove.NumericType: 1 UINT8, 7 FLOAT32"}}}}}}}},"data":{{"type":"string","contentEncoding":"base64"}}}}}}"#
                ),
            ),
        }
    }
}

/// Appends the JSON text of a Foxglove mirror message of `msg` to `out` (cleared first); false
/// when the payload is not the kind's image type.
fn mirror_json(kind: &MirrorKind, frame_id: &str, msg: &Message, out: &mut String) -> bool {
    use std::fmt::Write;
    out.clear();
    let ns = msg.meta.stamp_ns.max(0);
    let (sec, nsec) = (ns / 1_000_000_000, ns % 1_000_000_000);
    match (kind, &msg.payload) {
        (MirrorKind::Compressed, hislam_msgs::Payload::EncodedFrame(f)) => {
            let _ = write!(
                out,
                r#"{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{},"format":{},"data":""#,
                json_str(frame_id),
                json_str(&f.format)
            );
            base64_into(&f.data, out);
            out.push_str("\"}");
            true
        }
        (MirrorKind::Raw, hislam_msgs::Payload::Frame(f)) => {
            let im = &f.image;
            let _ = write!(
                out,
                r#"{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{},"width":{},"height":{},"encoding":"rgb8","step":{},"data":""#,
                json_str(frame_id),
                im.width,
                im.height,
                im.width as u64 * 3
            );
            base64_into(&im.data, out);
            out.push_str("\"}");
            true
        }
        (MirrorKind::Transform(child), hislam_msgs::Payload::Pose(p)) => {
            let (t, q) = (p.pose.t, p.pose.q);
            if !t.iter().chain(&q).all(|x| x.is_finite()) {
                return false;
            }
            let _ = write!(
                out,
                r#"{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"parent_frame_id":"world","child_frame_id":{},"translation":{{"x":{},"y":{},"z":{}}},"rotation":{{"x":{},"y":{},"z":{},"w":{}}}}}"#,
                json_str(child),
                t[0],
                t[1],
                t[2],
                q[0],
                q[1],
                q[2],
                q[3]
            );
            true
        }
        _ => false,
    }
}

/// Appends the JSON text of a `foxglove.PointCloud` of `points` (stamped like `msg`, in frame
/// `world`) to `out` (cleared first): x, y, z as FLOAT32 and, with colours, red, green, blue,
/// alpha as UINT8, packed little-endian; false when the pose is not finite. `buf` is scratch.
fn points_json(msg: &Message, points: &ViewPoints, buf: &mut Vec<u8>, out: &mut String) -> bool {
    use std::fmt::Write;
    out.clear();
    let (t, q) = (points.pose.t, points.pose.q);
    if !t.iter().chain(&q).all(|x| x.is_finite()) {
        return false;
    }
    let ns = msg.meta.stamp_ns.max(0);
    let (sec, nsec) = (ns / 1_000_000_000, ns % 1_000_000_000);
    let colour = !points.rgb.is_empty() && points.rgb.len() == points.xyz.len();
    let stride = if colour { 16 } else { 12 };
    let _ = write!(
        out,
        r#"{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":"world","pose":{{"position":{{"x":{},"y":{},"z":{}}},"orientation":{{"x":{},"y":{},"z":{},"w":{}}}}},"point_stride":{stride},"fields":[{{"name":"x","offset":0,"type":7}},{{"name":"y","offset":4,"type":7}},{{"name":"z","offset":8,"type":7}}"#,
        t[0], t[1], t[2], q[0], q[1], q[2], q[3]
    );
    if colour {
        for (k, c) in ["red", "green", "blue", "alpha"].iter().enumerate() {
            let _ = write!(out, r#",{{"name":"{c}","offset":{},"type":1}}"#, 12 + k);
        }
    }
    out.push_str(r#"],"data":""#);
    buf.clear();
    for (i, p) in points.xyz.iter().enumerate() {
        for x in p {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        if colour {
            buf.extend_from_slice(&points.rgb[i]);
            buf.push(255);
        }
    }
    base64_into(buf, out);
    out.push_str("\"}");
    true
}

fn json_str(s: &str) -> String {
    serde_json::Value::from(s).to_string()
}

const B64: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

/// Standard base64 (RFC 4648, with padding) of `data`, appended to `out`.
pub fn base64_into(data: &[u8], out: &mut String) {
    out.reserve(data.len().div_ceil(3) * 4);
    let mut chunks = data.chunks_exact(3);
    for c in &mut chunks {
        let n = (u32::from(c[0]) << 16) | (u32::from(c[1]) << 8) | u32::from(c[2]);
        for k in [18, 12, 6, 0] {
            out.push(B64[((n >> k) & 63) as usize] as char);
        }
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        let b1 = rest.get(1).copied().unwrap_or(0);
        let n = (u32::from(rest[0]) << 16) | (u32::from(b1) << 8);
        out.push(B64[((n >> 18) & 63) as usize] as char);
        out.push(B64[((n >> 12) & 63) as usize] as char);
        if rest.len() == 2 {
            out.push(B64[((n >> 6) & 63) as usize] as char);
        } else {
            out.push('=');
        }
        out.push('=');
    }
}

/// Writes one message, header `(channel, sequence, log time, publish time)`, and returns its
/// length.
fn put(
    w: &mut mcap::Writer<BufWriter<File>>,
    path: &Path,
    (channel_id, sequence, log_time, publish_time): (u16, u32, u64, u64),
    data: &[u8],
) -> Result<usize, RecordError> {
    let header = mcap::records::MessageHeader {
        channel_id,
        sequence,
        log_time,
        publish_time,
    };
    w.write_to_known_channel(&header, data)
        .map_err(|e| mcap_err(path, e))?;
    Ok(data.len())
}

fn writer_loop(
    mut w: mcap::Writer<BufWriter<File>>,
    path: &Path,
    rx: Receiver<Event>,
    end_rx: Receiver<Option<String>>,
    chans: Chans,
    mut view: Option<Box<dyn ViewGeometry>>,
    opts: RecordOptions,
) -> Result<RecordStats, RecordError> {
    let mut stats = RecordStats::default();
    let mut since_flush = 0usize;
    let mut bytes_since = 0usize;
    // Reused buffers: one allocation for the whole run, not one per message.
    let mut buf: Vec<u8> = Vec::new();
    let mut text = String::new();
    let mut scratch: Vec<u8> = Vec::new();
    // Snapshot channels, added at each actor's first snapshot.
    let mut snap_schema: Option<u16> = None;
    let mut snap_ch: BTreeMap<usize, u16> = BTreeMap::new();
    // Runs until every sender is gone.
    for ev in rx.iter() {
        let t0 = Instant::now();
        match ev {
            Event::Emit {
                counter,
                actor,
                port,
                msg,
            } => {
                buf.clear();
                buf = postcard::to_extend(&msg, std::mem::take(&mut buf)).map_err(|e| {
                    RecordError::Format {
                        path: path.to_path_buf(),
                        reason: format!(
                            "cannot encode a message of `{}`: {e}",
                            chans.topics[actor][port]
                        ),
                    }
                })?;
                let header = mcap::records::MessageHeader {
                    channel_id: chans.out[actor][port],
                    sequence: msg.meta.seq as u32,
                    log_time: msg.meta.stamp_ns.max(0) as u64,
                    publish_time: counter,
                };
                w.write_to_known_channel(&header, &buf)
                    .map_err(|e| mcap_err(path, e))?;
                bytes_since += buf.len();
                stats.bytes += buf.len() as u64;
                if let Some(v) = view.as_mut() {
                    v.observe(&msg);
                }
                let written = match &chans.mirror[actor][port] {
                    Some((ch, MirrorKind::Points)) => view
                        .as_mut()
                        .and_then(|v| v.keyframe_points(&msg))
                        .filter(|pts| points_json(&msg, pts, &mut scratch, &mut text))
                        .map(|_| *ch),
                    Some((ch, kind)) => {
                        mirror_json(kind, &chans.topics[actor][port], &msg, &mut text)
                            .then_some(*ch)
                    }
                    None => None,
                };
                if let Some(ch) = written {
                    let header = mcap::records::MessageHeader {
                        channel_id: ch,
                        ..header
                    };
                    w.write_to_known_channel(&header, text.as_bytes())
                        .map_err(|e| mcap_err(path, e))?;
                    bytes_since += text.len();
                    stats.mirrors += 1;
                }
            }
            Event::Consume {
                counter,
                actor,
                port,
                src_actor,
                src_port,
                seq,
                stamp_ns,
            } => {
                let Some(ch) = chans.inputs[actor] else {
                    continue;
                };
                // The JSON of an `InputRecord`, written directly (topics are graph ids:
                // `json_str` quotes them).
                text.clear();
                {
                    use std::fmt::Write;
                    let _ = write!(
                        text,
                        r#"{{"port":{port},"topic":{},"seq":{seq}}}"#,
                        json_str(&chans.topics[src_actor][src_port])
                    );
                }
                bytes_since += put(
                    &mut w,
                    path,
                    (ch, seq as u32, stamp_ns.max(0) as u64, counter),
                    text.as_bytes(),
                )?;
            }
            Event::Snapshot {
                counter,
                actor,
                state,
            } => {
                let ch = match snap_ch.get(&actor) {
                    Some(c) => *c,
                    None => {
                        let sid = match snap_schema {
                            Some(s) => s,
                            None => {
                                let s = w
                                    .add_schema(
                                        "hislam.SlotState",
                                        SCHEMA_ENCODING,
                                        b"hislam_runtime::exec::SlotState (postcard)",
                                    )
                                    .map_err(|e| mcap_err(path, e))?;
                                snap_schema = Some(s);
                                s
                            }
                        };
                        let mut cm = BTreeMap::new();
                        cm.insert("actor".to_string(), chans.ids[actor].clone());
                        let c = w
                            .add_channel(
                                sid,
                                &format!("{SNAPSHOTS_PREFIX}{}", chans.ids[actor]),
                                MESSAGE_ENCODING,
                                &cm,
                            )
                            .map_err(|e| mcap_err(path, e))?;
                        snap_ch.insert(actor, c);
                        c
                    }
                };
                let n = put(&mut w, path, (ch, 0, 0, counter), &state)?;
                bytes_since += n;
                stats.bytes += n as u64;
            }
            Event::EndOfInput { counter, actor } => {
                let Some(ch) = chans.inputs[actor] else {
                    continue;
                };
                let rec = InputRecord::end_of_input();
                let data = serde_json::to_vec(&rec).map_err(|e| RecordError::Format {
                    path: path.to_path_buf(),
                    reason: e.to_string(),
                })?;
                bytes_since += put(&mut w, path, (ch, 0, 0, counter), &data)?;
            }
        }
        stats.messages += 1;
        since_flush += 1;
        if since_flush >= opts.flush_every || bytes_since >= opts.flush_bytes {
            w.flush().map_err(|e| mcap_err(path, e))?;
            since_flush = 0;
            bytes_since = 0;
        }
        stats.busy += t0.elapsed();
    }
    let t0 = Instant::now();
    let failure = end_rx.recv().ok().flatten();
    let mut meta = BTreeMap::new();
    meta.insert("complete".to_string(), "true".to_string());
    meta.insert("messages".to_string(), stats.messages.to_string());
    if let Some(f) = failure {
        meta.insert("failure".to_string(), f);
    }
    w.write_metadata(&mcap::records::Metadata {
        name: "hislam.end".into(),
        metadata: meta,
    })
    .map_err(|e| mcap_err(path, e))?;
    w.finish().map_err(|e| mcap_err(path, e))?;
    stats.busy += t0.elapsed();
    Ok(stats)
}

/// One entry of an input-order channel: the actor consumed message `seq` of `topic` on its
/// input port (`port` is the input port's index in the actor type's declaration).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct InputRecord {
    pub port: usize,
    pub topic: String,
    pub seq: u64,
}

impl InputRecord {
    /// The marker of the point where the actor's non-feedback inputs ended and `flush` was called:
    /// an empty topic (`{"port":0,"topic":"","seq":0}`).
    pub fn end_of_input() -> InputRecord {
        InputRecord {
            port: 0,
            topic: String::new(),
            seq: 0,
        }
    }
    /// Whether this is the end-of-input marker.
    pub fn is_end_of_input(&self) -> bool {
        self.topic.is_empty()
    }
}

/// One recorded snapshot of an actor.
#[derive(Clone, Debug)]
pub struct RecordedSnapshot {
    /// Global counter (publish time): the snapshot follows every event with a smaller one.
    pub counter: u64,
    pub state: crate::exec::SlotState,
}

/// One recorded output message.
#[derive(Clone, Debug)]
pub struct RecordedMsg {
    /// Global emission counter (publish time).
    pub counter: u64,
    /// The postcard bytes as recorded; empty when read with [`Bytes::Drop`] (`msg` alone then:
    /// postcard's encoding is canonical, so `postcard::to_stdvec(&msg)` gives these bytes back,
    /// tested on the bundled recording).
    pub data: Vec<u8>,
    pub msg: Message,
}

/// Whether [`read_messages`] keeps each message's recorded bytes next to the decoded message
/// (twice the memory; what the byte-for-byte comparisons of tests want) or drops them (what
/// replay and verification need: the decoded messages).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bytes {
    Keep,
    Drop,
}

/// A recording read into memory.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    /// The `hislam.run` metadata.
    pub run: BTreeMap<String, String>,
    /// The `hislam.end` metadata; `None` when the run did not finish (killed, truncated file).
    pub end: Option<BTreeMap<String, String>>,
    /// Output messages by topic, in recorded order.
    pub topics: BTreeMap<String, Vec<RecordedMsg>>,
    /// Input order by actor id.
    pub inputs: BTreeMap<String, Vec<InputRecord>>,
    /// Snapshots by actor id, in recorded order.
    pub snapshots: BTreeMap<String, Vec<RecordedSnapshot>>,
    /// Number of messages read.
    pub messages: u64,
    /// Set when reading stopped early: why, and at which byte offset the last good data ended.
    pub truncated: Option<String>,
}

impl Recording {
    /// The graph.toml text of the run.
    pub fn graph_text(&self) -> Option<&str> {
        self.run.get("graph").map(String::as_str)
    }
    /// The run seed.
    pub fn seed(&self) -> Option<u64> {
        self.run.get("seed").and_then(|s| s.parse().ok())
    }
}

/// Reads a recording. A file cut short (a killed run) or damaged after some complete chunks is
/// read up to the damage, and [`Recording::truncated`] says so; a file that is not a hislam
/// recording at all is an error.
pub fn read(path: &Path) -> Result<Recording, RecordError> {
    read_filtered(path, &|_| true)
}

/// Largest uncompressed chunk size accepted when reading (bytes). The recorder writes 4 MiB chunks;
/// a larger declared size than this means a damaged length field.
const MAX_CHUNK_UNCOMPRESSED: u64 = 1 << 30;

/// Walks the top-level MCAP records of `bytes` (after the 8-byte magic) and returns how many bytes
/// can be handed to the mcap reader: everything before the first chunk whose header is damaged
/// (declared uncompressed size above [`MAX_CHUNK_UNCOMPRESSED`], or, for an uncompressed chunk,
/// different from its stored size), with the reason. A record that runs past the end of the file is
/// left to the reader, which reports it as truncation.
#[cfg(test)]
fn plausible_prefix(bytes: &[u8]) -> (usize, Option<String>) {
    let (n, why) = plausible_prefix_with(bytes.len() as u64, &mut |at, n| {
        let at = usize::try_from(at).ok()?;
        bytes.get(at..at.checked_add(n)?).map(<[u8]>::to_vec)
    });
    (n as usize, why)
}

/// [`plausible_prefix`] over a file of `len` bytes, read in small pieces (the record headers only).
fn plausible_prefix_file(f: &mut File, len: u64) -> (u64, Option<String>) {
    use std::io::{Read, Seek, SeekFrom};
    plausible_prefix_with(len, &mut |at, n| {
        f.seek(SeekFrom::Start(at)).ok()?;
        let mut b = vec![0u8; n];
        f.read_exact(&mut b).ok()?;
        Some(b)
    })
}

/// The walk of [`plausible_prefix`], with `read_at(offset, n)` giving `n` bytes at `offset` (or
/// `None` past the end).
fn plausible_prefix_with(
    len: u64,
    read_at: &mut dyn FnMut(u64, usize) -> Option<Vec<u8>>,
) -> (u64, Option<String>) {
    const CHUNK_OPCODE: u64 = 0x06;
    let mut le_at = |at: u64, n: usize| -> Option<u64> {
        let b = read_at(at, n)?;
        Some(b.iter().rev().fold(0u64, |v, &x| (v << 8) | u64::from(x)))
    };
    let mut pos = 8u64;
    while pos + 9 <= len {
        let (Some(op), Some(rlen)) = (le_at(pos, 1), le_at(pos + 1, 8)) else {
            break;
        };
        let body = pos + 9;
        let Some(end) = body.checked_add(rlen) else {
            break;
        };
        if end > len {
            // Cut short (a killed run) or a damaged length: the reader reports truncation, but a
            // declared size that is absurd on its own is named here.
            if op == CHUNK_OPCODE
                && let Some(d) = le_at(body + 16, 8).filter(|&d| d > MAX_CHUNK_UNCOMPRESSED)
            {
                return (
                    pos,
                    Some(format!(
                        "chunk at byte {pos} declares {d} uncompressed bytes (damaged)"
                    )),
                );
            }
            break;
        }
        if op == CHUNK_OPCODE {
            // message_start_time u64, message_end_time u64, uncompressed_size u64,
            // uncompressed_crc u32, compression (u32 length + text), records (u64 length + bytes).
            let declared = le_at(body + 16, 8);
            let comp_len = le_at(body + 28, 4);
            let stored = comp_len.and_then(|c| le_at(body + 32 + c, 8));
            let reason = match (declared, comp_len, stored) {
                (Some(d), _, _) if d > MAX_CHUNK_UNCOMPRESSED => Some(format!(
                    "chunk at byte {pos} declares {d} uncompressed bytes (damaged)"
                )),
                (Some(d), Some(0), Some(s)) if d != s => Some(format!(
                    "uncompressed chunk at byte {pos} declares {d} bytes but stores {s} (damaged)"
                )),
                (Some(_), Some(_), Some(_)) => None,
                _ => Some(format!("chunk at byte {pos} has a damaged header")),
            };
            if let Some(r) = reason {
                return (pos, Some(r));
            }
        }
        pos = end;
    }
    (len, None)
}

/// Record-length limit handed to the mcap reader (bytes): `ChunkFlattener` sets none, and then a
/// damaged length inside a chunk header that [`plausible_prefix`] could not see (one whose record
/// runs past the end of the file) made the reader reserve an absurd buffer and abort with
/// "capacity overflow". The limit is generous for real recordings (a compressed chunk may expand
/// past the file size) and bounded for damaged ones.
fn record_length_limit(file_len: usize) -> usize {
    let floor = 256usize << 20;
    file_len
        .saturating_mul(16)
        .clamp(floor, MAX_CHUNK_UNCOMPRESSED as usize)
}

/// The records of an MCAP file with chunks unpacked (as `mcap::read::ChunkFlattener`), end magic
/// optional, chunk CRCs checked, and every record length bounded by [`record_length_limit`], so
/// that a damaged file gives an error, never an abort. Reads the first `len` bytes of `src`
/// incrementally (the file is never held in memory as a whole).
struct BoundedRecords<R: std::io::Read> {
    src: R,
    left: u64,
    reader: mcap::sans_io::LinearReader,
}

impl<R: std::io::Read> BoundedRecords<R> {
    fn new(src: R, len: u64) -> Self {
        let options = mcap::sans_io::LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(record_length_limit(
                usize::try_from(len).unwrap_or(usize::MAX),
            ));
        Self {
            src,
            left: len,
            reader: mcap::sans_io::LinearReader::new_with_options(options),
        }
    }
}

impl<R: std::io::Read> Iterator for BoundedRecords<R> {
    type Item = Result<mcap::records::Record<'static>, mcap::McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        use mcap::sans_io::LinearReadEvent;
        while let Some(event) = self.reader.next_event() {
            match event {
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let len = (need as u64).min(self.left) as usize;
                    if let Err(e) = self.src.read_exact(self.reader.insert(len)) {
                        return Some(Err(mcap::McapError::Io(e)));
                    }
                    self.reader.notify_read(len);
                    self.left -= len as u64;
                }
                Ok(LinearReadEvent::Record { data, opcode }) => {
                    return Some(mcap::parse_record(opcode, data).map(|r| r.into_owned()));
                }
                Err(e) => return Some(Err(e)),
            }
        }
        None
    }
}

/// Reads only the `hislam.run` metadata of a recording (the graph, seed, input), which the
/// recorder writes before any message: from the first 64 MiB of the file, or the whole file when
/// it is not there. The returned [`Recording`] has no messages; use it to build the graph and
/// then [`read_filtered`] with the topics that are needed.
pub fn read_head(path: &Path) -> Result<Recording, RecordError> {
    use std::io::Read;
    const PREFIX: u64 = 64 << 20;
    let io = |e| RecordError::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let f = File::open(path).map_err(io)?;
    let mut bytes = Vec::new();
    f.take(PREFIX).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() < 8 || &bytes[..8] != mcap::MAGIC {
        return Err(RecordError::Format {
            path: path.to_path_buf(),
            reason: "not an MCAP file (bad magic)".into(),
        });
    }
    for r in BoundedRecords::new(&bytes[..], bytes.len() as u64) {
        // An error here is the cut at the prefix's end (or damage): fall back to a full read.
        let Ok(r) = r else { break };
        match r {
            mcap::records::Record::Metadata(m) if m.name == "hislam.run" => {
                return Ok(Recording {
                    run: m.metadata,
                    ..Recording::default()
                });
            }
            mcap::records::Record::Chunk { .. } | mcap::records::Record::Message { .. } => break,
            _ => {}
        }
    }
    let mut rec = read_filtered(path, &|_| false)?;
    rec.inputs.clear();
    Ok(rec)
}

/// Which snapshots [`read_messages`] keeps (they can be large: each holds an actor's state).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SnapshotFilter {
    /// None.
    None,
    /// Every snapshot.
    All,
    /// Per actor, only the last one (in recorded order) whose frame is at or before this one:
    /// the one [`crate::replay::verify_from`] continues from.
    LastAtOrBefore(u64),
}

/// [`read`], keeping only the output topics (and snapshot channels, by their full topic
/// `/hislam/snapshots/<actor>`) for which `keep(topic)` holds (input-order records are kept,
/// other messages are skipped undecoded).
pub fn read_filtered(path: &Path, keep: &dyn Fn(&str) -> bool) -> Result<Recording, RecordError> {
    read_messages(path, keep, SnapshotFilter::All, Bytes::Keep)
}

/// [`read_filtered`], keeping the snapshots that `snaps` selects and keeping or dropping the
/// messages' recorded bytes (`bytes`).
pub fn read_messages(
    path: &Path,
    keep: &dyn Fn(&str) -> bool,
    snaps: SnapshotFilter,
    bytes: Bytes,
) -> Result<Recording, RecordError> {
    use std::io::{Read, Seek};
    let io = |e| RecordError::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let mut f = File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut magic = [0u8; 8];
    if len < 8 || f.read_exact(&mut magic).is_err() || &magic[..] != mcap::MAGIC {
        return Err(RecordError::Format {
            path: path.to_path_buf(),
            reason: "not an MCAP file (bad magic)".into(),
        });
    }
    let mut rec = Recording::default();
    // The mcap reader reserves a chunk's declared uncompressed size before it checks anything, so a
    // damaged size field would abort the process; cut the file before such a chunk instead.
    let (usable, bad_chunk) = plausible_prefix_file(&mut f, len);
    f.rewind().map_err(io)?;
    let flat = BoundedRecords::new(std::io::BufReader::with_capacity(1 << 20, f), usable);
    let mut channels: BTreeMap<u16, String> = BTreeMap::new();
    for r in flat {
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                rec.truncated = Some(format!("{e}"));
                break;
            }
        };
        use mcap::records::Record;
        match r {
            Record::Metadata(m) if m.name == "hislam.run" => rec.run = m.metadata,
            Record::Metadata(m) if m.name == "hislam.end" => rec.end = Some(m.metadata),
            Record::Channel(c) => {
                channels.insert(c.id, c.topic.to_string());
            }
            Record::Message { header, data } => {
                let Some(topic) = channels.get(&header.channel_id) else {
                    rec.truncated =
                        Some(format!("message on unknown channel {}", header.channel_id));
                    break;
                };
                if topic.starts_with(FOXGLOVE_PREFIX) {
                    // Viewer copies of recorded messages: not part of the run.
                    continue;
                }
                rec.messages += 1;
                if let Some(actor) = topic.strip_prefix(SNAPSHOTS_PREFIX) {
                    if keep(topic) && snaps != SnapshotFilter::None {
                        let state: crate::exec::SlotState =
                            postcard::from_bytes(&data).map_err(|e| RecordError::Format {
                                path: path.to_path_buf(),
                                reason: format!(
                                    "corrupt snapshot on `{topic}` (publish time {}): {e}",
                                    header.publish_time
                                ),
                            })?;
                        let v = rec.snapshots.entry(actor.to_string()).or_default();
                        let s = RecordedSnapshot {
                            counter: header.publish_time,
                            state,
                        };
                        match snaps {
                            SnapshotFilter::LastAtOrBefore(f) => {
                                if s.state.frame.is_some_and(|x| x <= f) {
                                    v.clear();
                                    v.push(s);
                                }
                            }
                            _ => v.push(s),
                        }
                    }
                } else if let Some(actor) = topic.strip_prefix(INPUTS_PREFIX) {
                    let ir: InputRecord =
                        serde_json::from_slice(&data).map_err(|e| RecordError::Format {
                            path: path.to_path_buf(),
                            reason: format!("corrupt input-order record on `{topic}`: {e}"),
                        })?;
                    rec.inputs.entry(actor.to_string()).or_default().push(ir);
                } else if keep(topic) {
                    let msg: Message =
                        postcard::from_bytes(&data).map_err(|e| RecordError::Format {
                            path: path.to_path_buf(),
                            reason: format!(
                                "corrupt message on `{topic}` (publish time {}): {e}",
                                header.publish_time
                            ),
                        })?;
                    rec.topics
                        .entry(topic.clone())
                        .or_default()
                        .push(RecordedMsg {
                            counter: header.publish_time,
                            data: match bytes {
                                Bytes::Keep => data.into_owned(),
                                Bytes::Drop => Vec::new(),
                            },
                            msg,
                        });
                }
            }
            Record::DataEnd(_) => break,
            _ => {}
        }
    }
    if bad_chunk.is_some() {
        rec.truncated = bad_chunk;
    }
    if rec.run.is_empty() {
        return Err(RecordError::Format {
            path: path.to_path_buf(),
            reason: match &rec.truncated {
                Some(t) => format!("no hislam run metadata could be read ({t})"),
                None => "not a hislam recording (no `hislam.run` metadata)".into(),
            },
        });
    }
    if rec.end.is_none() && rec.truncated.is_none() {
        rec.truncated = Some("the recording ends before the run's end record".into());
    }
    Ok(rec)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small MCAP file with run metadata and one chunk of messages, compressed or not.
    fn small_mcap(compression: Option<mcap::Compression>) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        {
            let mut w = mcap::WriteOptions::new()
                .compression(compression)
                .create(&mut out)
                .expect("writer");
            let mut meta = BTreeMap::new();
            meta.insert("seed".to_string(), "1".to_string());
            w.write_metadata(&mcap::records::Metadata {
                name: "hislam.run".into(),
                metadata: meta,
            })
            .expect("metadata");
            let ch = w
                .add_channel(0, "/x.out", "postcard", &BTreeMap::new())
                .expect("channel");
            for i in 0..50u64 {
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: ch,
                        sequence: i as u32,
                        log_time: i,
                        publish_time: i,
                    },
                    &[7u8; 300],
                )
                .expect("message");
            }
            w.finish().expect("finish");
        }
        out.into_inner()
    }

    /// Like [`small_mcap`] with incompressible message bytes (fixed-seed generator), so that the
    /// compressors store them verbatim and a damaged byte there still decompresses.
    fn noisy_mcap(compression: Option<mcap::Compression>) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        let mut state = 0x2545_f491_4f6c_dd1du64;
        {
            let mut w = mcap::WriteOptions::new()
                .compression(compression)
                .create(&mut out)
                .expect("writer");
            w.write_metadata(&mcap::records::Metadata {
                name: "hislam.run".into(),
                metadata: BTreeMap::new(),
            })
            .expect("metadata");
            let ch = w
                .add_channel(0, "/x.out", "postcard", &BTreeMap::new())
                .expect("channel");
            for i in 0..8u64 {
                let data: Vec<u8> = (0..200)
                    .map(|_| {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        (state >> 24) as u8
                    })
                    .collect();
                let header = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: i as u32,
                    log_time: i,
                    publish_time: i,
                };
                w.write_to_known_channel(&header, &data).expect("message");
            }
            w.finish().expect("finish");
        }
        out.into_inner()
    }

    /// Damage at every byte of a recording (8 bytes XOR 0x5a) reads as an error or a truncated
    /// recording, never a panic or an abort. A damaged record length inside a compressed chunk
    /// used to make the mcap reader reserve that many bytes before the chunk CRC could be checked
    /// (CI aborted with "capacity overflow" when the random damage of the integration test hit
    /// such a field).
    #[test]
    fn damage_at_every_byte_never_panics() {
        let dir = std::env::temp_dir().join(format!("hislam-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.mcap");
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let good = noisy_mcap(compression);
            for at in 8..good.len() {
                let mut bad = good.clone();
                for b in bad.iter_mut().skip(at).take(8) {
                    *b ^= 0x5a;
                }
                std::fs::write(&p, &bad).unwrap();
                let _ = read(&p);
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn first_chunk(bytes: &[u8]) -> usize {
        let mut pos = 8;
        loop {
            if bytes[pos] == 0x06 {
                return pos;
            }
            let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap());
            pos += 9 + len as usize;
        }
    }

    /// A damaged chunk size field used to abort the process inside the mcap reader (capacity
    /// overflow); it must read as a recording truncated before that chunk.
    #[test]
    fn damaged_chunk_sizes_read_as_truncation_not_abort() {
        let dir = std::env::temp_dir().join(format!("hislam-chunk-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let good = small_mcap(compression);
            assert_eq!(plausible_prefix(&good), (good.len(), None));
            let c = first_chunk(&good);
            // uncompressed_size is the third u64 of the chunk body.
            for (k, value) in [u64::MAX, 0x5a5a_5a5a_5a5a_5a5a, (1 << 30) + 1]
                .into_iter()
                .enumerate()
            {
                let mut bad = good.clone();
                bad[c + 9 + 16..c + 9 + 24].copy_from_slice(&value.to_le_bytes());
                let (usable, why) = plausible_prefix(&bad);
                assert_eq!(usable, c, "{compression:?} {k}");
                assert!(why.as_deref().unwrap_or("").contains("damaged"), "{why:?}");
                let p = dir.join(format!("bad{k}.mcap"));
                std::fs::write(&p, &bad).unwrap();
                // Metadata precedes the chunk here, so the read succeeds and says truncated.
                let rec = read(&p).expect("metadata before the chunk is readable");
                assert_eq!(rec.messages, 0);
                assert!(rec.truncated.as_deref().unwrap_or("").contains("damaged"));
            }
        }
        // A damaged record length that runs past the end of the file, with a damaged size: the
        // walk cannot step over such a chunk, and the reader must bound what it reserves (this
        // aborted CI with "capacity overflow" when a random damage hit these fields).
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let good = small_mcap(compression);
            let c = first_chunk(&good);
            for (k, size) in [u64::MAX, 1 << 40, (1 << 30) - 1, 1 << 20]
                .into_iter()
                .enumerate()
            {
                let mut bad = good.clone();
                bad[c + 1..c + 9].copy_from_slice(&0x5a5a_5a5a_5a5a_5a5au64.to_le_bytes());
                bad[c + 9 + 16..c + 9 + 24].copy_from_slice(&size.to_le_bytes());
                let p = dir.join(format!("long{k}.mcap"));
                std::fs::write(&p, &bad).unwrap();
                let rec = read(&p).expect("metadata before the chunk is readable");
                assert_eq!(rec.messages, 0, "{compression:?} {k}");
                assert!(rec.truncated.is_some(), "{compression:?} {k}");
            }
        }
        // The reader's own bound, without the walk: a chunk that declares more than the limit is
        // an error, not an allocation.
        let good = small_mcap(Some(mcap::Compression::Zstd));
        let c = first_chunk(&good);
        let mut bad = good.clone();
        bad[c + 9 + 16..c + 9 + 24].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
        assert!(BoundedRecords::new(&bad[..], bad.len() as u64).any(|r| r.is_err()));
        // An uncompressed chunk whose sizes disagree is damaged too.
        let good = small_mcap(None);
        let c = first_chunk(&good);
        let mut bad = good.clone();
        bad[c + 9 + 16] ^= 1;
        assert_eq!(plausible_prefix(&bad).0, c);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
