//! Replay of recordings: re-running a graph from recorded source messages, and verification that
//! every actor reproduces its recorded outputs byte for byte when fed its recorded inputs in the
//! recorded order.

use std::collections::BTreeMap;
use std::path::Path;

use hislam_msgs::Message;

use crate::actor::{Actor, ActorError, BuildCtx, Ctx, Registry};
use crate::exec::{Call, Slot};
use crate::graph::{self, Graph};
use crate::record::Recording;

/// Errors of replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("{0}")]
    Graph(String),
    #[error("{0}")]
    Source(String),
}

/// The graph of a recording, checked against `registry` (diagnostics name `<FILE>:graph.toml`).
pub fn graph_of(rec: &Recording, file: &Path, registry: &Registry) -> Result<Graph, ReplayError> {
    let text = rec.graph_text().ok_or_else(|| {
        ReplayError::Graph(format!(
            "{}: the recording holds no graph.toml",
            file.display()
        ))
    })?;
    let name = format!("{}:graph.toml", file.display());
    graph::load_str(&name, Path::new("."), text, registry)
        .map_err(|e| ReplayError::Graph(e.to_string()))
}

/// The output topics of `graph`'s source actors (what [`swap_sources`] replays).
pub fn source_topics(graph: &Graph) -> Vec<String> {
    (0..graph.actors.len())
        .filter(|&a| graph.actors[a].is_source())
        .flat_map(|a| (0..graph.actors[a].factory.outputs.len()).map(move |p| (a, p)))
        .map(|(a, p)| graph.topic(a, p))
        .collect()
}

/// Reads from a recording only what [`swap_sources`] needs to replace `graph`'s sources: their
/// output topics (the rest of the file is streamed past undecoded).
pub fn read_sources(path: &Path, graph: &Graph) -> Result<Recording, crate::record::RecordError> {
    let t = source_topics(graph);
    crate::record::read_messages(
        path,
        &|topic| t.iter().any(|x| x == topic),
        crate::record::SnapshotFilter::None,
        crate::record::Bytes::Drop,
    )
}

/// A source that re-emits recorded messages of some topics, in recorded order, one per poll.
/// Output port `k` replays topic `topics[k]`.
pub struct RecordedSource {
    /// (output port, message), sorted by the global emission counter.
    queue: std::collections::VecDeque<(usize, Message)>,
    names: Vec<&'static str>,
}

impl RecordedSource {
    /// Replays, for actor `id` of `graph`, the recorded topics `id.port` of its outputs.
    pub fn new(
        graph: &Graph,
        actor: usize,
        rec: &Recording,
    ) -> Result<RecordedSource, ReplayError> {
        let spec = &graph.actors[actor];
        let mut all: Vec<(u64, usize, Message)> = Vec::new();
        let mut found = false;
        for (pi, _) in spec.factory.outputs.iter().enumerate() {
            let topic = graph.topic(actor, pi);
            if let Some(msgs) = rec.topics.get(&topic) {
                found = true;
                all.extend(msgs.iter().map(|m| (m.counter, pi, m.msg.clone())));
            }
        }
        if !found && !spec.factory.outputs.is_empty() {
            return Err(ReplayError::Source(format!(
                "the recording has no messages of source actor `{}` (topics `{}.*`)",
                spec.id, spec.id
            )));
        }
        all.sort_by_key(|(c, _, _)| *c);
        Ok(RecordedSource {
            queue: all.into_iter().map(|(_, p, m)| (p, m)).collect(),
            names: spec.factory.outputs.iter().map(|p| p.name).collect(),
        })
    }
}

impl Actor for RecordedSource {
    fn poll(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        if let Some((p, m)) = self.queue.pop_front() {
            ctx.emit_at(self.names[p], m.meta.frame, m.meta.stamp_ns, m.payload)?;
        }
        Ok(!self.queue.is_empty())
    }
    fn step(&mut self, port: &str, _msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        Err(ActorError::input(port, "a recorded source has no inputs"))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Err(ActorError::Snapshot(
            "recorded sources restart from the recording".into(),
        ))
    }
    fn restore(&mut self, _state: &[u8]) -> Result<(), ActorError> {
        Err(ActorError::Snapshot(
            "recorded sources restart from the recording".into(),
        ))
    }
}

/// Replaces every source actor (no inputs) of `graph` by a replayer of its recorded outputs.
/// This is the rule for `hislam run X.mcap` and `hislam replay X.mcap`: the graph's source
/// actors must have the same ids as in the recording.
pub fn swap_sources(
    graph: &Graph,
    actors: &mut [Box<dyn Actor>],
    rec: &Recording,
) -> Result<usize, ReplayError> {
    if let Some(why) = starved_inputs(graph, rec).into_iter().next() {
        return Err(ReplayError::Source(why));
    }
    let mut n = 0;
    for (i, a) in graph.actors.iter().enumerate() {
        if a.is_source() {
            actors[i] = Box::new(RecordedSource::new(graph, i, rec)?);
            n += 1;
        }
    }
    Ok(n)
}

/// Required inputs that the recorded sources can never feed: following one message type from a
/// recorded source topic with no messages (e.g. `source.depth` of a recording made without
/// depth), through every actor whose inputs of that type are all so fed (it cannot emit that
/// type either: `pre.depth`), to a required input fed only by such ports (`prior.depth` of the
/// RGB-D graph). Such a run would wait for those messages forever; each entry says why, naming
/// the topic and the actor. Optional inputs (evaluation depth) are not reported.
pub fn starved_inputs(graph: &Graph, rec: &Recording) -> Vec<String> {
    let n = graph.actors.len();
    // dead[a][q]: output q of actor a never emits (root: the empty recorded topic).
    let mut dead: Vec<Vec<Option<String>>> = graph
        .actors
        .iter()
        .map(|a| vec![None; a.factory.outputs.len()])
        .collect();
    for (i, a) in graph.actors.iter().enumerate() {
        if !a.is_source() {
            continue;
        }
        for (q, d) in dead[i].iter_mut().enumerate() {
            let topic = graph.topic(i, q);
            if rec.topics.get(&topic).is_none_or(|m| m.is_empty()) {
                *d = Some(topic);
            }
        }
    }
    let feeds = |b: usize, r: usize| graph.edges.iter().filter(move |e| e.to == (b, r));
    // An input is starved when it has edges and all come from dead outputs.
    let starved = |dead: &Vec<Vec<Option<String>>>, b: usize, r: usize| -> Option<String> {
        let mut root = None;
        for e in feeds(b, r) {
            match &dead[e.from.0][e.from.1] {
                Some(t) => root = Some(t.clone()),
                None => return None,
            }
        }
        root
    };
    loop {
        let mut changed = false;
        for b in 0..n {
            let a = &graph.actors[b];
            if a.is_source() {
                continue;
            }
            for (q, out) in a.factory.outputs.iter().enumerate() {
                if dead[b][q].is_some() {
                    continue;
                }
                let same: Vec<usize> = (0..a.factory.inputs.len())
                    .filter(|&r| a.factory.inputs[r].msg == out.msg)
                    .collect();
                if same.is_empty() {
                    continue;
                }
                let roots: Vec<Option<String>> =
                    same.iter().map(|&r| starved(&dead, b, r)).collect();
                let has_edges = same.iter().any(|&r| feeds(b, r).next().is_some());
                if has_edges && roots.iter().all(|x| x.is_some()) {
                    dead[b][q] = roots.into_iter().flatten().next();
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    let mut out = Vec::new();
    for (b, a) in graph.actors.iter().enumerate() {
        for (r, p) in a.factory.inputs.iter().enumerate() {
            if p.required
                && let Some(topic) = starved(&dead, b, r)
            {
                out.push(format!(
                    "the recording has no `{topic}` messages, and actor `{}` ({}) needs them on its required input `{}`: record the run with them (e.g. a dataset source with `depth = true`) or use a graph without that actor",
                    a.id, a.type_name, p.name
                ));
            }
        }
    }
    out
}

/// Outcome of [`verify`].
#[derive(Clone, Debug, Default)]
pub struct VerifyReport {
    /// Output messages compared.
    pub messages: u64,
    /// Actors verified.
    pub actors: usize,
    /// The earliest divergence (by recorded emission order): `actor X, port P, seq S: ...`.
    pub divergence: Option<String>,
    /// Actors that could not be rebuilt (e.g. a source whose dataset is not on this machine).
    pub skipped: Vec<String>,
    /// Set when the recording is incomplete: the comparison covered its complete part only.
    pub truncated: Option<String>,
    /// With a start frame ([`verify_from`]): per actor, where it was continued from
    /// (`frontend: snapshot after 412 inputs (frame 598)`) or that it ran from the start.
    pub resumed: Vec<String>,
}

/// The comparison of one output port's replayed messages with its recorded ones, as they are
/// emitted: the count, the first divergence (recorded counter, description) and the first
/// message beyond the recorded ones (seq, description).
struct PortCmp<'a> {
    want: &'a [crate::record::RecordedMsg],
    got: usize,
    first: Option<(u64, String)>,
    extra: Option<(u64, String)>,
}

impl<'a> PortCmp<'a> {
    fn new(want: &'a [crate::record::RecordedMsg]) -> Self {
        Self {
            want,
            got: 0,
            first: None,
            extra: None,
        }
    }

    /// Compares the next replayed message of port `p` of `spec` (until the port's first
    /// divergence; `messages` counts the comparisons).
    fn push(&mut self, m: &Message, spec: &crate::graph::ActorSpec, p: usize, messages: &mut u64) {
        let k = self.got;
        self.got += 1;
        match self.want.get(k) {
            Some(w) if self.first.is_none() => {
                *messages += 1;
                // Both encoded (the recorded bytes may have been dropped when reading; postcard
                // is canonical, so re-encoding the recorded message gives its recorded bytes).
                let got = postcard::to_stdvec(m).unwrap_or_default();
                let differs = if w.data.is_empty() {
                    postcard::to_stdvec(&w.msg).map_or(true, |b| b != got)
                } else {
                    got != w.data
                };
                if differs {
                    self.first = Some((
                        w.counter,
                        format!(
                            "actor {}, port {}, seq {}: recorded {}, replayed {}",
                            spec.id,
                            spec.factory.outputs[p].name,
                            w.msg.meta.seq,
                            describe(&w.msg),
                            describe(m)
                        ),
                    ));
                }
            }
            Some(_) => {}
            None => {
                if self.extra.is_none() {
                    self.extra = Some((m.meta.seq, describe(m)));
                }
            }
        }
    }
}

fn describe(m: &Message) -> String {
    let p = match &m.payload {
        hislam_msgs::Payload::Scalar(x) => format!("Scalar({x})"),
        other => format!("{}", other.msg_type()),
    };
    format!("frame {}, stamp {} ns, {p}", m.meta.frame, m.meta.stamp_ns)
}

/// Feeds each actor (or only `only`) its recorded inputs in recorded order and byte-compares its
/// outputs with the recorded ones. For a complete recording missing or extra outputs are
/// divergences; for a truncated one the common prefix is compared and inputs whose message was
/// not recorded end the actor's feed.
pub fn verify(
    graph: &Graph,
    rec: &Recording,
    build: &BuildCtx,
    only: Option<&str>,
) -> Result<VerifyReport, ReplayError> {
    verify_from(graph, rec, build, only, None)
}

/// [`verify`], with each actor continued from its last recorded snapshot taken at or before
/// source frame `from` (recorded with [`crate::exec::Observer::with_snapshots`]): the actor is
/// built and started, its [`crate::exec::SlotState`] restored, and it is fed the recorded inputs
/// after that point; its outputs are compared with the recorded ones from the snapshot's
/// sequence numbers on. An actor without such a snapshot runs from the start. A recording without
/// any snapshot is an error.
pub fn verify_from(
    graph: &Graph,
    rec: &Recording,
    build: &BuildCtx,
    only: Option<&str>,
    from: Option<u64>,
) -> Result<VerifyReport, ReplayError> {
    verify_with(graph, rec, build, only, from, None)
}

/// [`verify_from`], with the actors that another program implements (`host = "..."` in the
/// graph: e.g. a `prior.external` in Python) started again in that program through `remote`,
/// so that their outputs are verified too. Every other actor is rebuilt in this process, as is
/// every actor without `remote` (those of another program are then skipped: this binary cannot
/// build them).
pub fn verify_with(
    graph: &Graph,
    rec: &Recording,
    build: &BuildCtx,
    only: Option<&str>,
    from: Option<u64>,
    remote: Option<&dyn crate::RemoteHost>,
) -> Result<VerifyReport, ReplayError> {
    if from.is_some() && rec.snapshots.is_empty() {
        return Err(ReplayError::Source(
            "the recording holds no snapshots (record the run with `--snapshot-every N`)".into(),
        ));
    }
    let seed = rec.seed().unwrap_or(graph.seed);
    // A run that was killed, cut short or stopped by a failure only covers a prefix of what each
    // actor would have done: compare that prefix.
    let failed_run = rec.end.as_ref().is_some_and(|e| e.contains_key("failure"));
    let complete = rec.truncated.is_none() && rec.end.is_some() && !failed_run;
    let mut report = VerifyReport {
        truncated: rec.truncated.clone(),
        ..VerifyReport::default()
    };
    if let Some(o) = only
        && graph.actor_index(o).is_none()
    {
        let ids: Vec<&str> = graph.actors.iter().map(|a| a.id.as_str()).collect();
        return Err(ReplayError::Graph(format!(
            "no actor `{o}` in the recorded graph (actors: {})",
            ids.join(", ")
        )));
    }
    let mut earliest: Option<(u64, String)> = None;
    for &ai in &graph.order {
        let spec = &graph.actors[ai];
        if only.is_some_and(|o| o != spec.id) {
            continue;
        }
        // A run whose INPUT was itself a recording had its sources replaced by replayers of
        // that recording: their outputs are copies of it, there is no actor to re-run.
        if spec.factory.inputs.is_empty()
            && build
                .input
                .as_deref()
                .and_then(|p| p.extension())
                .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
        {
            report.skipped.push(format!(
                "{}: a source replayed from the recording the run read ({})",
                spec.id,
                build
                    .input
                    .as_deref()
                    .unwrap_or(std::path::Path::new(""))
                    .display()
            ));
            continue;
        }
        let external = match (&spec.process, &spec.host, remote) {
            (Some(p), Some(_), Some(host)) => Some(
                crate::exec::spawn_remote(spec, p, seed, build, host)
                    .map_err(|e| format!("cannot start it in process `{p}`: {e}")),
            ),
            _ => None,
        };
        let actor = match external {
            Some(Ok(a)) => a,
            Some(Err(e)) => {
                report
                    .skipped
                    .push(format!("{}: cannot rebuild it here: {e}", spec.id));
                continue;
            }
            None => match (spec.factory.build)(&spec.params, build) {
                Ok(a) => a,
                Err(e) => {
                    report.skipped.push(format!(
                        "{}: cannot rebuild it here: {}",
                        spec.id,
                        graph.param_diagnostic(ai, &e)
                    ));
                    continue;
                }
            },
        };
        let mut slot = Slot::new(graph, ai, actor, seed);
        let nports = spec.factory.outputs.len();
        // The snapshot to continue from, if any.
        let snap = from.and_then(|f| {
            rec.snapshots.get(&spec.id).and_then(|v| {
                v.iter()
                    .rev()
                    .find(|s| s.state.frame.is_some_and(|x| x <= f))
            })
        });
        if from.is_some() {
            report.resumed.push(match snap {
                Some(s) => format!(
                    "{}: snapshot after {} inputs, {} polls (frame {})",
                    spec.id,
                    s.state.inputs,
                    s.state.polls,
                    s.state.frame.map_or("-".into(), |f| f.to_string())
                ),
                None => format!(
                    "{}: no snapshot at or before that frame, from the start",
                    spec.id
                ),
            });
        }
        // Outputs before the snapshot are not re-emitted: compare from its sequence numbers on.
        let recorded: Vec<&[crate::record::RecordedMsg]> = (0..nports)
            .map(|p| {
                let all = rec
                    .topics
                    .get(&graph.topic(ai, p))
                    .map(Vec::as_slice)
                    .unwrap_or(&[]);
                let skip = snap.map_or(0, |s| s.state.seqs.get(p).copied().unwrap_or(0) as usize);
                &all[skip.min(all.len())..]
            })
            .collect();
        let rec_total: usize = recorded.iter().map(|r| r.len()).sum();
        // Outputs are compared as they are emitted (nothing is kept): memory stays at the
        // recording's, however long the run.
        let mut cmp: Vec<PortCmp> = recorded.iter().map(|w| PortCmp::new(w)).collect();
        let collect = |r: Result<(Vec<(usize, Message)>, bool), crate::exec::ActorFailure>,
                       discard: bool,
                       cmp: &mut [PortCmp],
                       messages: &mut u64|
         -> Result<bool, String> {
            match r {
                Ok((o, more)) => {
                    if !discard {
                        for (p, m) in o {
                            cmp[p].push(&m, spec, p, messages);
                        }
                    }
                    Ok(more)
                }
                Err(f) => Err(f.to_string()),
            }
        };
        let mut failed: Option<String> = None;
        let mut fed_all = true;
        let mut messages = 0u64;
        // What `start` emits was recorded before a snapshot the actor continues from.
        let before_snapshot = snap.is_some();
        if let Err(e) = collect(
            slot.call(Call::Start),
            before_snapshot,
            &mut cmp,
            &mut messages,
        ) {
            failed = Some(e);
        }
        let mut skip_inputs = 0usize;
        if let Some(s) = snap
            && failed.is_none()
        {
            skip_inputs = s.state.inputs as usize;
            if let Err(e) = slot.restore_state(&s.state) {
                failed = Some(format!("restoring its snapshot: {e}"));
            }
        }
        if failed.is_none() && spec.is_source() {
            loop {
                // A truncated recording: stop once the recorded part is covered.
                let have: usize = cmp.iter().map(|c| c.got).sum();
                if !complete && have >= rec_total {
                    fed_all = false;
                    break;
                }
                match collect(slot.call(Call::Poll), false, &mut cmp, &mut messages) {
                    Ok(true) => {}
                    Ok(false) => break,
                    Err(e) => {
                        failed = Some(e);
                        break;
                    }
                }
            }
        } else if failed.is_none() {
            let by_topic: BTreeMap<&str, &[crate::record::RecordedMsg]> = rec
                .topics
                .iter()
                .map(|(k, v)| (k.as_str(), v.as_slice()))
                .collect();
            let inputs = rec.inputs.get(&spec.id).map(Vec::as_slice).unwrap_or(&[]);
            for ir in &inputs[skip_inputs.min(inputs.len())..] {
                if ir.is_end_of_input() {
                    if let Err(e) = collect(slot.call(Call::Flush), false, &mut cmp, &mut messages)
                    {
                        failed = Some(e);
                        break;
                    }
                    continue;
                }
                let msg = by_topic.get(ir.topic.as_str()).and_then(|v| {
                    v.get(ir.seq as usize)
                        .filter(|m| m.msg.meta.seq == ir.seq)
                        .or_else(|| v.iter().find(|m| m.msg.meta.seq == ir.seq))
                });
                let Some(m) = msg else {
                    fed_all = false;
                    break;
                };
                if let Err(e) = collect(
                    slot.call(Call::Step(ir.port, &m.msg)),
                    false,
                    &mut cmp,
                    &mut messages,
                ) {
                    failed = Some(e);
                    break;
                }
            }
        }
        if failed.is_none()
            && fed_all
            && complete
            && let Err(e) = collect(slot.call(Call::Stop), false, &mut cmp, &mut messages)
        {
            failed = Some(e);
        }
        report.actors += 1;
        report.messages += messages;
        // Port by port (as emitted, see `PortCmp`); keep the divergence that came first in the
        // recording.
        let mut first: Option<(u64, String)> = None;
        for (p, c) in cmp.iter().enumerate() {
            if let Some(d) = &c.first
                && first.as_ref().is_none_or(|f| d.0 < f.0)
            {
                first = Some(d.clone());
            }
            if complete && c.got != c.want.len() && first.is_none() {
                let port = spec.factory.outputs[p].name;
                let d = if c.got > c.want.len() {
                    let (seq, what) = c.extra.clone().unwrap_or_default();
                    format!(
                        "actor {}, port {port}, seq {seq}: replay emitted a message the recording does not have ({what})",
                        spec.id,
                    )
                } else {
                    format!(
                        "actor {}, port {port}, seq {}: the recording has a message the replay did not emit ({})",
                        spec.id,
                        c.want[c.got].msg.meta.seq,
                        describe(&c.want[c.got].msg)
                    )
                };
                let k = c.want.get(c.got).map(|m| m.counter).unwrap_or(u64::MAX);
                first = Some((k, d));
            }
        }
        if let Some(f) = failed
            && first.is_none()
            && complete
        {
            first = Some((u64::MAX, format!("actor {}: replay failed: {f}", spec.id)));
        }
        if let Some(f) = first
            && earliest.as_ref().is_none_or(|e| f.0 < e.0)
        {
            earliest = Some(f);
        }
    }
    report.divergence = earliest.map(|e| e.1);
    Ok(report)
}

/// Params of `source.mcap`.
#[derive(Clone, Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct McapSourceParams {
    /// The recording (.mcap), relative to the graph file's directory; defaults to the run's
    /// INPUT.
    #[serde(default)]
    pub path: Option<std::path::PathBuf>,
    /// The source actor of the recorded run whose topics (`ACTOR.frames`, `ACTOR.gt`,
    /// `ACTOR.depth`) are replayed.
    #[serde(default = "default_source_actor")]
    pub actor: String,
}

fn default_source_actor() -> String {
    "source".into()
}

const MCAP_OUTPUTS: &[crate::PortSpec] = &[
    crate::PortSpec::required("frames", hislam_msgs::MsgType::EncodedFrame),
    crate::PortSpec::optional("gt", hislam_msgs::MsgType::GtPose),
    crate::PortSpec::optional("depth", hislam_msgs::MsgType::Depth),
];

/// The `source.mcap` actor type: the source topics of a recording, re-emitted in recorded
/// order with their recorded frame numbers and stamps (the ports of `source.dataset`).
pub const MCAP_SOURCE: crate::ActorFactory = crate::ActorFactory {
    type_name: "source.mcap",
    doc: "Streams the recorded source topics (frames, gt, depth) of an MCAP recording, in \
          recorded order",
    inputs: &[],
    outputs: MCAP_OUTPUTS,
    params_schema: || schemars::schema_for!(McapSourceParams),
    build: |table, ctx| Ok(Box::new(build_mcap_source(table, ctx)?)),
};

fn build_mcap_source(table: &toml::Table, ctx: &BuildCtx) -> Result<McapSource, crate::ParamError> {
    let p: McapSourceParams = crate::parse_params(table)?;
    let path = match (&p.path, &ctx.input) {
        (Some(f), _) if f.is_absolute() => f.clone(),
        (Some(f), _) => ctx.graph_dir.join(f),
        (None, Some(i)) => i.clone(),
        (None, None) => {
            return Err(crate::ParamError::new(
                Some("path"),
                "no recording: set `path` or give the run an INPUT .mcap",
            ));
        }
    };
    let key = if p.path.is_some() { Some("path") } else { None };
    McapSource::open(&path, &p.actor).map_err(|e| crate::ParamError::new(key, e))
}

/// A source replaying the recorded topics `ACTOR.frames|gt|depth` of a recording.
pub struct McapSource {
    queue: std::collections::VecDeque<(usize, Message)>,
    /// Set when the recording was cut short (reported as a warning at start).
    truncated: Option<String>,
    path: std::path::PathBuf,
}

impl McapSource {
    /// Reads `path` and keeps the messages of `actor`'s source topics. Errors name the file.
    pub fn open(path: &Path, actor: &str) -> Result<McapSource, String> {
        let topics: Vec<String> = MCAP_OUTPUTS
            .iter()
            .map(|p| format!("{actor}.{}", p.name))
            .collect();
        let rec = crate::record::read_messages(
            path,
            &|t| topics.iter().any(|x| x == t),
            crate::record::SnapshotFilter::None,
            crate::record::Bytes::Drop,
        )
        .map_err(|e| e.to_string())?;
        let mut all: Vec<(u64, usize, Message)> = Vec::new();
        for (pi, (port, topic)) in MCAP_OUTPUTS.iter().zip(&topics).enumerate() {
            for m in rec.topics.get(topic).map(Vec::as_slice).unwrap_or(&[]) {
                let t = m.msg.payload.msg_type();
                if t != port.msg {
                    return Err(format!(
                        "{}: topic `{topic}` holds {t} messages, port `{}` of source.mcap emits {}",
                        path.display(),
                        port.name,
                        port.msg
                    ));
                }
                all.push((m.counter, pi, m.msg.clone()));
            }
        }
        if all.is_empty() {
            return Err(format!(
                "{}: no messages on the source topics {} (set `actor` to the recorded source \
                 actor's id; the recorded graph's actors are listed by `hislam replay --verify`)",
                path.display(),
                topics
                    .iter()
                    .map(|t| format!("`{t}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        all.sort_by_key(|(c, _, _)| *c);
        Ok(McapSource {
            queue: all.into_iter().map(|(_, p, m)| (p, m)).collect(),
            truncated: rec.truncated,
            path: path.to_path_buf(),
        })
    }

    /// Messages still to emit.
    pub fn remaining(&self) -> usize {
        self.queue.len()
    }
}

impl Actor for McapSource {
    fn start(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if let Some(t) = &self.truncated {
            ctx.warn(format!(
                "{}: incomplete recording ({t}); replaying its complete part",
                self.path.display()
            ));
        }
        Ok(())
    }
    fn poll(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        if let Some((p, m)) = self.queue.pop_front() {
            ctx.emit_at(
                MCAP_OUTPUTS[p].name,
                m.meta.frame,
                m.meta.stamp_ns,
                m.payload,
            )?;
        }
        Ok(!self.queue.is_empty())
    }
    fn step(&mut self, port: &str, _msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        Err(ActorError::input(port, "source.mcap has no inputs"))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Err(ActorError::Snapshot(
            "source.mcap restarts from the recording".into(),
        ))
    }
    fn restore(&mut self, _state: &[u8]) -> Result<(), ActorError> {
        Err(ActorError::Snapshot(
            "source.mcap restarts from the recording".into(),
        ))
    }
}
