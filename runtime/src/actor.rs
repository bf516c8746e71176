//! The actor contract.
//!
//! An actor is a deterministic state machine. It is built from its `[params]` table (unknown keys
//! are rejected), consumes messages from typed input ports and emits messages on typed output ports.
//!
//! Rules every actor follows (they are what makes replay exact):
//! - no wall-clock reads and no global state in [`Actor::step`]: time comes from [`Meta`];
//! - randomness only from [`Ctx::rng`], seeded by the runtime from the run seed and the actor id;
//! - no iteration over hash maps in an order that reaches an output.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hislam_msgs::{Message, Meta, MsgType, Payload};
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;

/// A typed port of an actor type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PortSpec {
    /// Port name, unique among the actor's inputs (or outputs).
    pub name: &'static str,
    /// The message type the port carries.
    pub msg: MsgType,
    /// For inputs: the graph is refused when no edge feeds it. For outputs: ignored.
    pub required: bool,
}

impl PortSpec {
    /// A required port.
    pub const fn required(name: &'static str, msg: MsgType) -> PortSpec {
        PortSpec {
            name,
            msg,
            required: true,
        }
    }
    /// An optional port.
    pub const fn optional(name: &'static str, msg: MsgType) -> PortSpec {
        PortSpec {
            name,
            msg,
            required: false,
        }
    }
}

/// Errors raised by actors while running.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Input data is malformed (a corrupt image, a bad line in a text file, wrong sizes, NaN).
    #[error("{}{}: {reason}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    Data {
        path: PathBuf,
        /// 1-based line number for text files.
        line: Option<usize>,
        reason: String,
    },
    /// A message on an input port is unusable (wrong size, NaN, unexpected type).
    #[error("input port `{port}`: {reason}")]
    Input { port: String, reason: String },
    /// The actor emitted on a port it does not declare, or with the wrong type.
    #[error("output port `{port}`: {reason}")]
    Output { port: String, reason: String },
    /// Snapshot/restore failed or is unsupported.
    #[error("snapshot: {0}")]
    Snapshot(String),
    /// Anything else.
    #[error("{0}")]
    Failed(String),
}

impl ActorError {
    /// Shorthand for [`ActorError::Failed`].
    pub fn failed(reason: impl std::fmt::Display) -> ActorError {
        ActorError::Failed(reason.to_string())
    }
    /// Shorthand for [`ActorError::Input`].
    pub fn input(port: &str, reason: impl std::fmt::Display) -> ActorError {
        ActorError::Input {
            port: port.to_string(),
            reason: reason.to_string(),
        }
    }
    /// Shorthand for [`ActorError::Data`].
    pub fn data(path: &Path, line: Option<usize>, reason: impl std::fmt::Display) -> ActorError {
        ActorError::Data {
            path: path.to_path_buf(),
            line,
            reason: reason.to_string(),
        }
    }
}

/// One message emitted by an actor during a call, before the runtime stamps its sequence number.
#[derive(Clone, Debug, PartialEq)]
pub struct Emitted {
    /// Index into the actor type's output ports.
    pub port: usize,
    pub frame: u64,
    pub stamp_ns: i64,
    pub payload: Payload,
}

/// Wall-clock time spent in each actor's calls so far, shared by the executor's threads: what a
/// viewer shows as per-actor timings. It differs from run to run, so nothing that reaches a
/// message may depend on it (only sinks that draw it read it: [`Ctx::live_timings`]).
#[derive(Debug)]
pub struct LiveTimings {
    ids: Vec<String>,
    call_ns: Vec<std::sync::atomic::AtomicU64>,
    calls: Vec<std::sync::atomic::AtomicU64>,
}

impl LiveTimings {
    /// Counters for the actors `ids` (graph order), all zero.
    pub fn new(ids: Vec<String>) -> LiveTimings {
        let n = ids.len();
        LiveTimings {
            ids,
            call_ns: (0..n).map(|_| Default::default()).collect(),
            calls: (0..n).map(|_| Default::default()).collect(),
        }
    }

    /// Adds one call of `dt_ns` nanoseconds to actor `index` (no-op for an unknown index).
    pub fn add(&self, index: usize, dt_ns: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        if let (Some(t), Some(c)) = (self.call_ns.get(index), self.calls.get(index)) {
            t.fetch_add(dt_ns, Relaxed);
            c.fetch_add(1, Relaxed);
        }
    }

    /// `(actor id, total call time in ns, calls)` per actor, in graph order.
    pub fn read(&self) -> Vec<(&str, u64, u64)> {
        use std::sync::atomic::Ordering::Relaxed;
        self.ids
            .iter()
            .zip(self.call_ns.iter().zip(&self.calls))
            .map(|(id, (t, c))| (id.as_str(), t.load(Relaxed), c.load(Relaxed)))
            .collect()
    }
}

/// What an actor sees of the runtime during a call.
pub struct Ctx<'a> {
    actor_id: &'a str,
    outputs: &'a [PortSpec],
    emitted: &'a mut Vec<Emitted>,
    rng: &'a mut ChaCha8Rng,
    warnings: &'a mut Vec<String>,
    /// Per output port: whether an edge of the graph leaves it (`None`: not known, all are).
    connected: Option<&'a [bool]>,
    live: Option<&'a LiveTimings>,
}

impl<'a> Ctx<'a> {
    /// Built by executors (and by actor unit tests).
    pub fn new(
        actor_id: &'a str,
        outputs: &'a [PortSpec],
        emitted: &'a mut Vec<Emitted>,
        rng: &'a mut ChaCha8Rng,
        warnings: &'a mut Vec<String>,
    ) -> Ctx<'a> {
        Ctx {
            actor_id,
            outputs,
            emitted,
            rng,
            warnings,
            connected: None,
            live: None,
        }
    }

    /// Tells the actor which of its outputs the graph consumes (executors and replay, from the
    /// graph; a context without it reports every output consumed).
    pub fn with_connected(mut self, connected: &'a [bool]) -> Ctx<'a> {
        self.connected = Some(connected);
        self
    }

    /// Gives the actor the run's live per-actor timings ([`Ctx::live_timings`]).
    pub fn with_live_timings(mut self, live: &'a LiveTimings) -> Ctx<'a> {
        self.live = Some(live);
        self
    }

    /// Whether an edge of the graph leaves output `port` (true when the runtime does not say, as
    /// for an actor in another process). Deterministic: it depends on the graph only, so an
    /// actor may skip building a message that nothing reads (`map.update`'s `map_progress`).
    pub fn is_connected(&self, port: &str) -> bool {
        match (
            self.connected,
            self.outputs.iter().position(|p| p.name == port),
        ) {
            (Some(c), Some(i)) => c.get(i).copied().unwrap_or(true),
            (Some(_), None) => false,
            (None, _) => true,
        }
    }

    /// The wall-clock time each actor of the run has spent in its calls so far, where the
    /// executor keeps it. **Not deterministic**: for sinks that show it (`sink.rerun`'s
    /// `timing/...` series); an actor whose messages depend on it breaks replay.
    pub fn live_timings(&self) -> Option<&LiveTimings> {
        self.live
    }

    /// The actor's id in the graph.
    pub fn actor_id(&self) -> &str {
        self.actor_id
    }

    /// Emits `payload` on output `port`, stamped like the input message `like` (same frame index
    /// and time of validity). The runtime assigns the sequence number.
    pub fn emit(&mut self, port: &str, like: &Meta, payload: Payload) -> Result<(), ActorError> {
        self.emit_at(port, like.frame, like.stamp_ns, payload)
    }

    /// Emits with an explicit frame index and time of validity (for sources).
    pub fn emit_at(
        &mut self,
        port: &str,
        frame: u64,
        stamp_ns: i64,
        payload: Payload,
    ) -> Result<(), ActorError> {
        let Some(idx) = self.outputs.iter().position(|p| p.name == port) else {
            return Err(ActorError::Output {
                port: port.to_string(),
                reason: "the actor type declares no such output".into(),
            });
        };
        let want = self.outputs[idx].msg;
        if payload.msg_type() != want {
            return Err(ActorError::Output {
                port: port.to_string(),
                reason: format!(
                    "emitted a {} message, the port carries {}",
                    payload.msg_type(),
                    want
                ),
            });
        }
        self.emitted.push(Emitted {
            port: idx,
            frame,
            stamp_ns,
            payload,
        });
        Ok(())
    }

    /// The actor's random generator, seeded from the run seed and the actor id.
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        self.rng
    }

    /// Records a warning for the run summary (e.g. "frame 120: tracking lost, pose propagated").
    pub fn warn(&mut self, warning: impl Into<String>) {
        self.warnings.push(warning.into());
    }
}

/// A deterministic actor. See the module documentation for the rules.
pub trait Actor: Send {
    /// Called once before any other call.
    fn start(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        Ok(())
    }

    /// Sources only (actors with no input ports): emit the next message(s). Return `Ok(false)` when
    /// the source is exhausted; it is not polled again.
    fn poll(&mut self, _ctx: &mut Ctx) -> Result<bool, ActorError> {
        Ok(false)
    }

    /// Consumes one message that arrived on input `port`.
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError>;

    /// Called once when every non-feedback input is exhausted (end of stream), before
    /// [`Actor::stop`]; may emit, e.g. requests around a feedback cycle whose replies it then
    /// awaits (see [`Actor::awaiting_feedback`]). Executors record the point at which it was called
    /// in the actor's input order, so replay calls it at the same point.
    fn flush(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        Ok(())
    }

    /// Whether the actor waits for a message on a feedback input (a reply to a request it sent).
    /// After [`Actor::flush`], executors keep delivering feedback messages while this is true,
    /// and only then call [`Actor::stop`]; an actor that still awaits feedback when nothing more
    /// can arrive fails the run.
    fn awaiting_feedback(&self) -> bool {
        false
    }

    /// Called once after all inputs are exhausted; may emit final messages (e.g. a trajectory).
    fn stop(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        Ok(())
    }

    /// Serialises the actor's whole state, so that replay can start mid-recording.
    fn snapshot(&self) -> Result<Vec<u8>, ActorError>;

    /// Restores a state written by [`Actor::snapshot`] on an actor built from the same params.
    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError>;
}

/// [`Actor::restore`] of an actor that holds no state between calls: only the empty snapshot
/// (what its `snapshot` returns) is accepted; `type_name` names it in the error.
pub fn restore_stateless(type_name: &str, state: &[u8]) -> Result<(), ActorError> {
    if state.is_empty() {
        Ok(())
    } else {
        Err(ActorError::Snapshot(format!(
            "{type_name} holds no state, got {} bytes",
            state.len()
        )))
    }
}

/// What a factory may know when building an actor.
#[derive(Clone, Debug, Default)]
pub struct BuildCtx {
    /// Directory of the graph file; relative paths in params are resolved against it.
    pub graph_dir: PathBuf,
    /// The run's INPUT argument (dataset directory or recording), for source actors.
    pub input: Option<PathBuf>,
    /// The run's output directory (`--out`), for sinks; relative sink paths resolve against it.
    pub out_dir: Option<PathBuf>,
    /// The actors are built to replay a recording (`hislam replay`): sinks must not overwrite
    /// the files of the run that was recorded ([`BuildCtx::output_path`]).
    pub replay: bool,
}

impl BuildCtx {
    /// Where a sink writes its output file `p` (a param): a relative path resolves against
    /// [`BuildCtx::out_dir`] (`.` without one); an absolute path is used as it is, except in a
    /// replay, where it is moved into the replay's output directory (same file name), so that
    /// `hislam replay` never rewrites what the recorded run wrote (`hislam run --rrd` records
    /// an absolute path).
    pub fn output_path(&self, p: &std::path::Path) -> PathBuf {
        let base = || self.out_dir.clone().unwrap_or_else(|| PathBuf::from("."));
        match (p.is_absolute(), self.replay, p.file_name()) {
            (false, _, _) => base().join(p),
            (true, true, Some(name)) => base().join(name),
            (true, _, _) => p.to_path_buf(),
        }
    }
}

/// A problem with an actor's `[params]`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{}{message}", key.as_ref().map(|k| format!("param `{k}`: ")).unwrap_or_default())]
pub struct ParamError {
    /// Dotted path of the offending key inside the params table, when known.
    pub key: Option<String>,
    pub message: String,
}

impl ParamError {
    pub fn new(key: Option<&str>, message: impl Into<String>) -> ParamError {
        ParamError {
            key: key.map(str::to_string),
            message: message.into(),
        }
    }
}

/// Deserialises an actor's params table. Unknown keys are errors (the first one, in key order);
/// a value of the wrong type names its key.
pub fn parse_params<T: DeserializeOwned>(table: &toml::Table) -> Result<T, ParamError> {
    let value = toml::Value::Table(table.clone());
    let mut unknown: Vec<String> = Vec::new();
    // First pass: find unknown keys.
    let first: Result<T, _> =
        serde_ignored::deserialize(value.clone(), |path| unknown.push(path.to_string()));
    if let Some(key) = unknown.into_iter().min() {
        return Err(ParamError::new(Some(&key), "unknown parameter"));
    }
    match first {
        Ok(v) => Ok(v),
        Err(_) => {
            // Second pass to learn where it failed.
            let r: Result<T, serde_path_to_error::Error<toml::de::Error>> =
                serde_path_to_error::deserialize(value);
            match r {
                Ok(v) => Ok(v),
                Err(e) => {
                    let path = e.path().to_string();
                    let key = if path == "." || path.is_empty() {
                        None
                    } else {
                        Some(path)
                    };
                    Err(ParamError {
                        key,
                        message: e.into_inner().message().to_string(),
                    })
                }
            }
        }
    }
}

/// Builds an actor from its params table.
pub type BuildFn = fn(&toml::Table, &BuildCtx) -> Result<Box<dyn Actor>, ParamError>;

/// How to build an actor type.
#[derive(Clone, Copy)]
pub struct ActorFactory {
    /// The `type` name used in `graph.toml`, e.g. `"source.dataset"`.
    pub type_name: &'static str,
    /// One line describing the actor (shown by `hislam schema` and diagnostics).
    pub doc: &'static str,
    pub inputs: &'static [PortSpec],
    pub outputs: &'static [PortSpec],
    /// JSON Schema of the params table.
    pub params_schema: fn() -> schemars::Schema,
    /// Builds the actor from its params table.
    pub build: BuildFn,
}

impl std::fmt::Debug for ActorFactory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActorFactory")
            .field("type_name", &self.type_name)
            .finish_non_exhaustive()
    }
}

/// The actor types known to a binary, by type name (sorted, so listings are deterministic).
#[derive(Clone, Debug, Default)]
pub struct Registry {
    factories: BTreeMap<&'static str, ActorFactory>,
    /// Types this binary was built without, with what would enable them (a cargo feature).
    unavailable: BTreeMap<&'static str, &'static str>,
}

impl Registry {
    pub fn new() -> Registry {
        Registry::default()
    }

    /// Adds a factory; a later registration of the same type name replaces the earlier one.
    pub fn register(&mut self, factory: ActorFactory) {
        self.factories.insert(factory.type_name, factory);
    }

    pub fn get(&self, type_name: &str) -> Option<&ActorFactory> {
        self.factories.get(type_name)
    }

    /// Declares a type that this build leaves out, with how to get it (e.g. "build with
    /// `--features depth-anything`"): a graph naming it gets that message instead of "unknown
    /// actor type". A later [`Registry::register`] of the type wins.
    pub fn register_unavailable(&mut self, type_name: &'static str, how_to_enable: &'static str) {
        self.unavailable.insert(type_name, how_to_enable);
    }

    /// How to enable a type declared with [`Registry::register_unavailable`] and not registered.
    pub fn unavailable(&self, type_name: &str) -> Option<&'static str> {
        if self.factories.contains_key(type_name) {
            return None;
        }
        self.unavailable.get(type_name).copied()
    }

    /// All factories, sorted by type name.
    pub fn iter(&self) -> impl Iterator<Item = &ActorFactory> {
        self.factories.values()
    }
}

/// What the runtime knows about an actor placed in another process (`process = "..."`).
#[derive(Debug)]
pub struct RemoteSpawn<'a> {
    /// The actor's id in the graph.
    pub actor_id: &'a str,
    /// Its type name (the remote process builds it from its own registry).
    pub type_name: &'a str,
    /// The process name from `graph.toml`; actors with the same name share one OS process.
    pub process: &'a str,
    /// The program to start for that process when it is not running yet (`host = "..."` in
    /// `graph.toml`, resolved against the graph directory); `None`: the remote host's default.
    pub host: Option<&'a std::path::Path>,
    /// The actor's params table, as written in `graph.toml`.
    pub params: &'a toml::Table,
    /// The factory of the type in this binary (for its port declarations).
    pub factory: &'a ActorFactory,
    /// The run seed (the remote actor derives its rng exactly as a local one would).
    pub seed: u64,
    pub build: &'a BuildCtx,
}

/// Builds the local stand-in (a proxy [`Actor`]) of an actor placed in another process. The proxy
/// forwards each input over the process boundary and returns that actor's outputs, so executors,
/// the recorder and replay treat it like any local actor.
pub trait RemoteHost: Send + Sync {
    fn spawn(&self, request: &RemoteSpawn) -> Result<Box<dyn Actor>, ActorError>;
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[derive(serde::Deserialize, Debug, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct P {
        threshold: f64,
        #[serde(default)]
        name: String,
    }

    fn table(s: &str) -> toml::Table {
        s.parse().unwrap()
    }

    #[test]
    fn output_paths_resolve_against_the_output_directory_and_stay_there_in_a_replay() {
        let mut b = BuildCtx {
            out_dir: Some(PathBuf::from("/o")),
            ..BuildCtx::default()
        };
        let abs = std::path::Path::new("/elsewhere/run.rrd");
        assert_eq!(
            b.output_path("a/t.tum".as_ref()),
            PathBuf::from("/o/a/t.tum")
        );
        assert_eq!(b.output_path(abs), abs);
        b.replay = true;
        assert_eq!(b.output_path(abs), PathBuf::from("/o/run.rrd"));
        assert_eq!(b.output_path("t.tum".as_ref()), PathBuf::from("/o/t.tum"));
        assert_eq!(
            BuildCtx::default().output_path("t".as_ref()),
            PathBuf::from("./t")
        );
    }

    #[test]
    fn params_ok_unknown_and_ill_typed() {
        let p: P = parse_params(&table("threshold = 2.5")).unwrap();
        assert_eq!(p.threshold, 2.5);
        let e = parse_params::<P>(&table("threshold = 1.0\nbogus = 3")).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("bogus"));
        let e = parse_params::<P>(&table("threshold = \"x\"")).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("threshold"));
        let e = parse_params::<P>(&table("name = \"a\"")).unwrap_err();
        assert!(e.message.contains("threshold"), "{e}");
    }

    #[test]
    fn ctx_checks_output_ports() {
        const OUT: &[PortSpec] = &[PortSpec::required("out", MsgType::Scalar)];
        let mut emitted = Vec::new();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut warnings = Vec::new();
        let mut ctx = Ctx::new("a", OUT, &mut emitted, &mut rng, &mut warnings);
        ctx.emit_at("out", 0, 0, Payload::Scalar(1.0)).unwrap();
        assert!(ctx.emit_at("nope", 0, 0, Payload::Scalar(1.0)).is_err());
        assert!(ctx.emit_at("out", 0, 0, Payload::Bytes(vec![])).is_err());
        assert_eq!(emitted.len(), 1);
    }
}
