//! `graph.toml`: parsing with source positions, validation, and the checked graph.
//!
//! The format is documented in `docs/graph-toml.md`. [`load`] parses a file and validates it
//! against a [`Registry`] before anything runs; every problem becomes a [`Diagnostic`] with a
//! 1-based line and column, printed as `FILE:LINE:COL: error: MESSAGE`.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use hislam_msgs::MsgType;
use toml::Spanned;
use toml::de::{DeTable, DeValue};

use crate::actor::{ActorFactory, ParamError, Registry};

/// The graph-file format version this runtime reads.
pub const GRAPH_VERSION: i64 = 1;

/// One problem found in a graph file, at a 1-based line and column.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Diagnostic {
    /// The graph file as given by the caller.
    pub file: String,
    /// 1-based line.
    pub line: usize,
    /// 1-based column (in characters).
    pub col: usize,
    pub message: String,
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}:{}:{}: error: {}",
            self.file, self.line, self.col, self.message
        )
    }
}

/// Every problem of a graph file, in the order of the checks (see [`load_str`]).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub struct GraphErrors(pub Vec<Diagnostic>);

impl fmt::Display for GraphErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, d) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{d}")?;
        }
        Ok(())
    }
}

/// What to do when an edge's queue is full (threaded executor).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Policy {
    /// The sender waits (back pressure).
    Block,
    /// The oldest queued message is dropped (counted in the summary).
    DropOldest,
}

/// A checked actor declaration.
#[derive(Clone, Debug)]
pub struct ActorSpec {
    pub id: String,
    pub type_name: String,
    /// `Some(name)`: built in the named separate process through a `RemoteHost`.
    pub process: Option<String>,
    /// The program that hosts that process (`host = "..."`, as written: relative to the graph
    /// file's directory); `None`: the runner's own host program (`hislam actor-host`). Every
    /// actor of one process names the same host (checked).
    pub host: Option<String>,
    pub params: toml::Table,
    pub factory: ActorFactory,
    /// Byte span of the `[[actor]]` entry, for diagnostics raised later (build errors).
    pub span: std::ops::Range<usize>,
    /// Byte spans of the param keys and values (key, value), by key.
    pub param_spans: BTreeMap<String, (std::ops::Range<usize>, std::ops::Range<usize>)>,
}

impl ActorSpec {
    /// True when the actor type has no input ports (it is polled).
    pub fn is_source(&self) -> bool {
        self.factory.inputs.is_empty()
    }
}

/// A checked edge: output `from` of one actor to input `to` of another.
#[derive(Clone, Debug)]
pub struct EdgeSpec {
    /// (actor index, output port index).
    pub from: (usize, usize),
    /// (actor index, input port index).
    pub to: (usize, usize),
    /// Bounded queue length (threaded executor).
    pub queue: usize,
    pub policy: Policy,
    /// Closes a cycle; delivered in the next round by the deterministic executor.
    pub feedback: bool,
    pub msg: MsgType,
}

/// A graph file that passed every check.
#[derive(Clone, Debug)]
pub struct Graph {
    /// The file name used in diagnostics.
    pub file: String,
    /// The graph file's directory (relative params resolve against it).
    pub dir: PathBuf,
    /// The file's text (recorded verbatim in MCAP metadata).
    pub text: String,
    /// Default run seed.
    pub seed: u64,
    pub actors: Vec<ActorSpec>,
    pub edges: Vec<EdgeSpec>,
    /// Execution order: topological over non-feedback edges, ties broken by declaration order.
    pub order: Vec<usize>,
}

/// Default queue length of an edge.
pub const DEFAULT_QUEUE: usize = 16;

impl Graph {
    /// The topic name of an output port: `actor.port`.
    pub fn topic(&self, actor: usize, port: usize) -> String {
        let a = &self.actors[actor];
        format!("{}.{}", a.id, a.factory.outputs[port].name)
    }

    /// The actor index by id.
    pub fn actor_index(&self, id: &str) -> Option<usize> {
        self.actors.iter().position(|a| a.id == id)
    }

    /// A diagnostic at the position of actor `idx`'s param `key` (or the actor entry).
    pub fn param_diagnostic(&self, idx: usize, e: &ParamError) -> Diagnostic {
        let a = &self.actors[idx];
        let span = e
            .key
            .as_ref()
            .and_then(|k| {
                let top = k.split(['.', '[']).next().unwrap_or(k);
                a.param_spans.get(top)
            })
            .map(|(k, _)| k.clone())
            .unwrap_or_else(|| a.span.clone());
        diag_at(
            &self.file,
            &self.text,
            span.start,
            format!("actor `{}` ({}): {e}", a.id, a.type_name),
        )
    }
}

/// Reads and checks a graph file.
pub fn load(path: &Path, registry: &Registry) -> Result<Graph, GraphErrors> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| {
        GraphErrors(vec![Diagnostic {
            file: file.clone(),
            line: 1,
            col: 1,
            message: format!("cannot read the graph file: {e}"),
        }])
    })?;
    let dir = path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    load_str(&file, &dir, &text, registry)
}

/// Byte offset to 1-based (line, column in characters).
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map(|i| i + 1).unwrap_or(0);
    let col = text[line_start..offset].chars().count() + 1;
    (line, col)
}

fn diag_at(file: &str, text: &str, offset: usize, message: String) -> Diagnostic {
    let (line, col) = line_col(text, offset);
    Diagnostic {
        file: file.to_string(),
        line,
        col,
        message,
    }
}

/// Levenshtein distance, for "did you mean" suggestions.
fn edit_distance(a: &str, b: &str) -> usize {
    let a: Vec<char> = a.chars().collect();
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.iter().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

/// The nearest candidate within a small distance, formatted as a suggestion.
fn suggest<'a>(name: &str, candidates: impl Iterator<Item = &'a str>) -> String {
    let best = candidates
        .map(|c| (edit_distance(name, c), c))
        .min_by(|x, y| x.0.cmp(&y.0).then(x.1.cmp(y.1)));
    match best {
        Some((d, c)) if d <= (name.chars().count() / 3).max(1) => {
            format!(" (did you mean `{c}`?)")
        }
        _ => String::new(),
    }
}

fn valid_id(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

type Span = std::ops::Range<usize>;

fn entries<'a, 'i>(t: &'a DeTable<'i>) -> Vec<(&'a str, Span, &'a Spanned<DeValue<'i>>)> {
    t.iter()
        .map(|(k, v)| (k.get_ref().as_ref(), k.span(), v))
        .collect()
}

struct Checker<'t> {
    file: String,
    text: &'t str,
    diags: Vec<Diagnostic>,
}

impl Checker<'_> {
    fn err(&mut self, offset: usize, message: String) {
        let d = diag_at(&self.file, self.text, offset, message);
        self.diags.push(d);
    }
}

/// A parsed `[[actor]]` entry (before cross-checks).
struct RawActor {
    id: Option<(String, Span)>,
    factory: Option<ActorFactory>,
    spec: Option<ActorSpec>,
}

/// A parsed `[[edge]]` entry.
struct RawEdge {
    span: Span,
    from: Option<(String, Span)>,
    to: Option<(String, Span)>,
    queue: usize,
    policy: Policy,
    feedback: bool,
}

fn value_str<'a>(v: &'a Spanned<DeValue>) -> Option<&'a str> {
    v.get_ref().as_str()
}

/// Parses and checks graph text. `file` names it in diagnostics; `dir` is where relative params
/// resolve. Checks, each reporting every instance: TOML syntax; unknown keys; version; actor ids
/// (format, duplicates), types (with a suggestion), process names, params (against the type's
/// params schema: unknown keys, types, minimum); edges (endpoint syntax, unknown actor or port,
/// direction, queue, policy, message types); unconnected required inputs; unmarked cycles.
pub fn load_str(
    file: &str,
    dir: &Path,
    text: &str,
    registry: &Registry,
) -> Result<Graph, GraphErrors> {
    let mut ck = Checker {
        file: file.to_string(),
        text,
        diags: Vec::new(),
    };
    let root = match DeTable::parse(text) {
        Ok(r) => r,
        Err(e) => {
            let off = e.span().map(|s| s.start).unwrap_or(0);
            let msg = e.message().trim().to_string();
            ck.err(off, format!("invalid TOML: {msg}"));
            return Err(GraphErrors(ck.diags));
        }
    };
    let plain: toml::Table = match text.parse() {
        Ok(t) => t,
        Err(e) => {
            ck.err(0, format!("invalid TOML: {e}"));
            return Err(GraphErrors(ck.diags));
        }
    };

    let mut version: Option<i64> = None;
    let mut seed: u64 = 0;
    let mut raw_actors: Vec<RawActor> = Vec::new();
    let mut raw_edges: Vec<RawEdge> = Vec::new();

    for (key, kspan, v) in entries(root.get_ref()) {
        match key {
            "version" => match v
                .get_ref()
                .as_integer()
                .and_then(|i| i.as_str().parse().ok())
            {
                Some(n) if n == GRAPH_VERSION => version = Some(n),
                Some(n) => {
                    version = Some(n);
                    ck.err(
                        v.span().start,
                        format!("unsupported graph version {n} (this hislam reads version {GRAPH_VERSION})"),
                    )
                }
                None => {
                    version = Some(-1);
                    ck.err(v.span().start, "`version` must be an integer".into())
                }
            },
            "seed" => match v
                .get_ref()
                .as_integer()
                .and_then(|i| i.as_str().parse().ok())
            {
                Some(n) => seed = n,
                None => ck.err(
                    v.span().start,
                    "`seed` must be a non-negative integer".into(),
                ),
            },
            "actor" => match v.get_ref().as_array() {
                Some(items) => {
                    for (i, item) in items.iter().enumerate() {
                        let params = plain
                            .get("actor")
                            .and_then(|a| a.as_array())
                            .and_then(|a| a.get(i))
                            .and_then(|a| a.get("params"))
                            .and_then(|p| p.as_table())
                            .cloned()
                            .unwrap_or_default();
                        raw_actors.push(parse_actor(&mut ck, item, params, registry));
                    }
                }
                None => ck.err(
                    v.span().start,
                    "`actor` must be an array of tables ([[actor]])".into(),
                ),
            },
            "edge" => match v.get_ref().as_array() {
                Some(items) => {
                    for item in items.iter() {
                        if let Some(e) = parse_edge(&mut ck, item) {
                            raw_edges.push(e);
                        }
                    }
                }
                None => ck.err(
                    v.span().start,
                    "`edge` must be an array of tables ([[edge]])".into(),
                ),
            },
            other => ck.err(
                kspan.start,
                format!(
                    "unknown key `{other}`{} (expected version, seed, actor, edge)",
                    suggest(other, ["version", "seed", "actor", "edge"].into_iter())
                ),
            ),
        }
    }
    if version.is_none() {
        ck.err(0, format!("missing `version = {GRAPH_VERSION}`"));
    }

    // Duplicate ids.
    let mut first_at: BTreeMap<String, Span> = BTreeMap::new();
    for ra in &raw_actors {
        if let Some((id, span)) = &ra.id {
            if let Some(prev) = first_at.get(id) {
                let (l, c) = line_col(text, prev.start);
                ck.err(
                    span.start,
                    format!("duplicate actor id `{id}` (first defined at {l}:{c})"),
                );
            } else {
                first_at.insert(id.clone(), span.clone());
            }
        }
    }
    let id_index: BTreeMap<String, usize> = {
        let mut m = BTreeMap::new();
        for (i, ra) in raw_actors.iter().enumerate() {
            if let Some((id, _)) = &ra.id {
                m.entry(id.clone()).or_insert(i);
            }
        }
        m
    };

    // Edges.
    let mut edges: Vec<Option<EdgeSpec>> = Vec::new();
    let mut connected: Vec<Vec<bool>> = raw_actors
        .iter()
        .map(|ra| vec![false; ra.factory.map(|f| f.inputs.len()).unwrap_or(0)])
        .collect();
    let mut edge_spans: Vec<Span> = Vec::new();
    for re in &raw_edges {
        let from = re
            .from
            .as_ref()
            .and_then(|(s, sp)| resolve_endpoint(&mut ck, &raw_actors, &id_index, s, sp, true));
        let to = re
            .to
            .as_ref()
            .and_then(|(s, sp)| resolve_endpoint(&mut ck, &raw_actors, &id_index, s, sp, false));
        if let Some((ta, tp)) = to {
            connected[ta][tp] = true;
        }
        let (Some((fa, fp)), Some((ta, tp))) = (from, to) else {
            edges.push(None);
            edge_spans.push(re.span.clone());
            continue;
        };
        let (Some(ff), Some(tf)) = (raw_actors[fa].factory, raw_actors[ta].factory) else {
            continue;
        };
        let fm = ff.outputs[fp].msg;
        let tm = tf.inputs[tp].msg;
        if fm != tm {
            let sp = re.to.as_ref().map(|t| t.1.start).unwrap_or(re.span.start);
            ck.err(
                sp,
                format!(
                    "message type mismatch: `{}` carries {fm}, `{}` expects {tm}",
                    re.from.as_ref().map(|f| f.0.as_str()).unwrap_or(""),
                    re.to.as_ref().map(|t| t.0.as_str()).unwrap_or("")
                ),
            );
        }
        edges.push(Some(EdgeSpec {
            from: (fa, fp),
            to: (ta, tp),
            queue: re.queue,
            policy: re.policy,
            feedback: re.feedback,
            msg: fm,
        }));
        edge_spans.push(re.span.clone());
    }

    // Unconnected required inputs.
    for (i, ra) in raw_actors.iter().enumerate() {
        let (Some(f), Some((id, span))) = (ra.factory, &ra.id) else {
            continue;
        };
        for (p, port) in f.inputs.iter().enumerate() {
            if port.required && !connected[i][p] {
                ck.err(
                    span.start,
                    format!(
                        "actor `{id}`: required input `{}` ({}) is not connected",
                        port.name, port.msg
                    ),
                );
            }
        }
    }

    // Cycles over non-feedback edges, and the execution order.
    let n = raw_actors.len();
    let mut succ: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
    for (ei, e) in edges.iter().enumerate() {
        if let Some(e) = e
            && !e.feedback
        {
            succ[e.from.0].push((e.to.0, ei));
        }
    }
    let order = topo_order(n, &succ);
    if order.len() < n {
        for cycle in find_cycles(n, &succ, &order) {
            let names: Vec<String> = cycle
                .iter()
                .map(|(a, _)| {
                    raw_actors[*a]
                        .id
                        .as_ref()
                        .map(|x| x.0.clone())
                        .unwrap_or_default()
                })
                .collect();
            let first_edge = cycle.iter().map(|(_, e)| *e).min().unwrap_or(0);
            let mut path = names.join(" -> ");
            if let Some(n0) = names.first() {
                path.push_str(" -> ");
                path.push_str(n0);
            }
            ck.err(
                edge_spans.get(first_edge).map(|s| s.start).unwrap_or(0),
                format!("cycle without a feedback edge: {path} (mark one of its edges `feedback = true`)"),
            );
        }
    }

    // One host program per process: the process is started once, by its first actor.
    let mut hosts: BTreeMap<&str, (&str, Option<&str>, usize)> = BTreeMap::new();
    for spec in raw_actors.iter().filter_map(|r| r.spec.as_ref()) {
        let Some(p) = spec.process.as_deref() else {
            continue;
        };
        let h = spec.host.as_deref();
        match hosts.get(p) {
            None => {
                hosts.insert(p, (spec.id.as_str(), h, spec.span.start));
            }
            Some(&(first, fh, at)) if fh != h => {
                let (l, c) = line_col(text, at);
                let name = |h: Option<&str>| {
                    h.map_or("the runner's own host program".to_string(), |h| {
                        format!("`{h}`")
                    })
                };
                ck.err(
                    spec.span.start,
                    format!(
                        "actor `{}`: process `{p}` is hosted by {} (actor `{first}` at {l}:{c}), \
                         this actor names {}: every actor of a process names the same `host`",
                        spec.id,
                        name(fh),
                        name(h)
                    ),
                );
            }
            Some(_) => {}
        }
    }

    if !ck.diags.is_empty() {
        // By position; problems at the same position keep the order of the checks.
        ck.diags.sort_by_key(|d| (d.line, d.col));
        return Err(GraphErrors(ck.diags));
    }
    let actors: Vec<ActorSpec> = raw_actors.into_iter().filter_map(|r| r.spec).collect();
    let edges: Vec<EdgeSpec> = edges.into_iter().flatten().collect();
    Ok(Graph {
        file: file.to_string(),
        dir: dir.to_path_buf(),
        text: text.to_string(),
        seed,
        actors,
        edges,
        order,
    })
}

fn parse_actor(
    ck: &mut Checker,
    item: &Spanned<DeValue>,
    params: toml::Table,
    registry: &Registry,
) -> RawActor {
    let span = item.span();
    let mut out = RawActor {
        id: None,
        factory: None,
        spec: None,
    };
    let Some(t) = item.get_ref().as_table() else {
        ck.err(span.start, "each [[actor]] must be a table".into());
        return out;
    };
    let mut type_name: Option<String> = None;
    let mut process: Option<String> = None;
    let mut host: Option<(String, Span)> = None;
    let mut param_spans = BTreeMap::new();
    let mut params_span: Option<Span> = None;
    for (key, kspan, v) in entries(t) {
        match key {
            "id" => match value_str(v) {
                Some(s) if valid_id(s) => out.id = Some((s.to_string(), v.span())),
                Some(s) => {
                    ck.err(
                        v.span().start,
                        format!("invalid actor id `{s}`: use lower-case letters, digits and `_`"),
                    );
                    out.id = Some((s.to_string(), v.span()));
                }
                None => ck.err(v.span().start, "`id` must be a string".into()),
            },
            "type" => match value_str(v) {
                Some(s) => match registry.get(s) {
                    Some(f) => {
                        out.factory = Some(*f);
                        type_name = Some(s.to_string());
                    }
                    None => match registry.unavailable(s) {
                        Some(how) => ck.err(
                            v.span().start,
                            format!("actor type `{s}` is not in this build: {how}"),
                        ),
                        None => ck.err(
                            v.span().start,
                            format!(
                                "unknown actor type `{s}`{}",
                                suggest(s, registry.iter().map(|f| f.type_name))
                            ),
                        ),
                    },
                },
                None => ck.err(v.span().start, "`type` must be a string".into()),
            },
            "process" => match value_str(v) {
                Some(s) if valid_id(s) => process = Some(s.to_string()),
                _ => ck.err(
                    v.span().start,
                    "`process` must be a string of lower-case letters, digits and `_`".into(),
                ),
            },
            "host" => match value_str(v) {
                Some(s) if !s.trim().is_empty() => host = Some((s.to_string(), v.span())),
                _ => ck.err(
                    v.span().start,
                    "`host` must be a non-empty string: the path of the program hosting the \
                     actor's process, relative to the graph file"
                        .into(),
                ),
            },
            "params" => match v.get_ref().as_table() {
                Some(pt) => {
                    params_span = Some(v.span());
                    for (pk, pks, pv) in entries(pt) {
                        param_spans.insert(pk.to_string(), (pks, pv.span()));
                    }
                }
                None => ck.err(v.span().start, "`params` must be a table".into()),
            },
            other => ck.err(
                kspan.start,
                format!(
                    "unknown key `{other}` in [[actor]]{} (expected id, type, process, host, params)",
                    suggest(other, ["id", "type", "process", "host", "params"].into_iter())
                ),
            ),
        }
    }
    if out.id.is_none() && !t.iter().any(|(k, _)| k.get_ref() == "id") {
        ck.err(span.start, "[[actor]] without `id`".into());
    }
    if type_name.is_none() && !t.iter().any(|(k, _)| k.get_ref() == "type") {
        ck.err(span.start, "[[actor]] without `type`".into());
    }
    if let (Some((_, hs)), None) = (&host, &process) {
        ck.err(
            hs.start,
            "`host` needs `process`: the host program runs the actor's separate process".into(),
        );
    }
    if let Some(f) = out.factory {
        let id = out.id.as_ref().map(|x| x.0.as_str()).unwrap_or("?");
        check_params(
            ck,
            id,
            &f,
            &params,
            &param_spans,
            params_span.as_ref().map(|s| s.start).unwrap_or(span.start),
        );
    }
    if let (Some((id, _)), Some(f), Some(tn)) = (&out.id, out.factory, type_name) {
        out.spec = Some(ActorSpec {
            id: id.clone(),
            type_name: tn,
            process,
            host: host.map(|h| h.0),
            params,
            factory: f,
            span: span.clone(),
            param_spans,
        });
    }
    out
}

/// Checks a params table against the type's JSON Schema (top-level properties): unknown keys
/// (when the schema forbids additional properties), missing required keys, value types and
/// numeric minimum/maximum. The full check runs again when the actor is built (`parse_params`).
fn check_params(
    ck: &mut Checker,
    id: &str,
    f: &ActorFactory,
    params: &toml::Table,
    spans: &BTreeMap<String, (Span, Span)>,
    table_at: usize,
) {
    let schema = (f.params_schema)();
    let sv = schema.as_value();
    let props = sv.get("properties").and_then(|p| p.as_object());
    let closed = sv.get("additionalProperties") == Some(&serde_json::Value::Bool(false));
    let prefix = format!("actor `{id}` ({}): param", f.type_name);
    for (k, v) in params {
        let (ks, vs) = spans.get(k).cloned().unwrap_or((0..0, 0..0));
        let Some(prop) = props.and_then(|p| p.get(k)) else {
            if closed || props.is_some_and(|p| p.is_empty()) {
                let known: Vec<&str> = props
                    .map(|p| p.keys().map(String::as_str).collect())
                    .unwrap_or_default();
                ck.err(
                    ks.start,
                    format!(
                        "{prefix} `{k}`: unknown parameter{}{}",
                        suggest(k, known.iter().copied()),
                        if known.is_empty() {
                            " (the type takes no parameters)".to_string()
                        } else {
                            format!(" (known: {})", known.join(", "))
                        }
                    ),
                );
            }
            continue;
        };
        let types: Vec<&str> = match prop.get("type") {
            Some(serde_json::Value::String(s)) => vec![s.as_str()],
            Some(serde_json::Value::Array(a)) => a.iter().filter_map(|x| x.as_str()).collect(),
            _ => Vec::new(),
        };
        let got = match v {
            toml::Value::String(_) | toml::Value::Datetime(_) => "string",
            toml::Value::Integer(_) => "integer",
            toml::Value::Float(_) => "number",
            toml::Value::Boolean(_) => "boolean",
            toml::Value::Array(_) => "array",
            toml::Value::Table(_) => "object",
        };
        let ok = types.is_empty()
            || types.contains(&got)
            || (got == "integer" && types.contains(&"number"));
        if !ok {
            ck.err(
                vs.start,
                format!(
                    "{prefix} `{k}`: expected {}, found {}",
                    types.join(" or "),
                    got
                ),
            );
            continue;
        }
        let num = match v {
            toml::Value::Integer(i) => Some(*i as f64),
            toml::Value::Float(x) => Some(*x),
            _ => None,
        };
        if let Some(x) = num {
            if let Some(min) = prop.get("minimum").and_then(|m| m.as_f64())
                && x < min
            {
                ck.err(
                    vs.start,
                    format!("{prefix} `{k}`: {x} is below the minimum {min}"),
                );
            }
            if let Some(max) = prop.get("maximum").and_then(|m| m.as_f64())
                && x > max
            {
                ck.err(
                    vs.start,
                    format!("{prefix} `{k}`: {x} is above the maximum {max}"),
                );
            }
        }
    }
    if let Some(req) = sv.get("required").and_then(|r| r.as_array()) {
        for r in req.iter().filter_map(|r| r.as_str()) {
            if !params.contains_key(r) {
                ck.err(
                    table_at,
                    format!("{prefix} `{r}`: missing required parameter"),
                );
            }
        }
    }
}

fn parse_edge(ck: &mut Checker, item: &Spanned<DeValue>) -> Option<RawEdge> {
    let span = item.span();
    let Some(t) = item.get_ref().as_table() else {
        ck.err(span.start, "each [[edge]] must be a table".into());
        return None;
    };
    let mut e = RawEdge {
        span: span.clone(),
        from: None,
        to: None,
        queue: DEFAULT_QUEUE,
        policy: Policy::Block,
        feedback: false,
    };
    for (key, kspan, v) in entries(t) {
        match key {
            "from" | "to" => match value_str(v) {
                Some(s) => {
                    let x = Some((s.to_string(), v.span()));
                    if key == "from" {
                        e.from = x
                    } else {
                        e.to = x
                    }
                }
                None => ck.err(
                    v.span().start,
                    format!("`{key}` must be a string \"actor.port\""),
                ),
            },
            "queue" => match v
                .get_ref()
                .as_integer()
                .and_then(|i| i.as_str().parse::<i64>().ok())
            {
                Some(q) if q >= 1 => e.queue = q as usize,
                Some(q) => ck.err(v.span().start, format!("bad queue length {q}: must be at least 1")),
                None => ck.err(v.span().start, "`queue` must be an integer".into()),
            },
            "policy" => match value_str(v) {
                Some("block") => e.policy = Policy::Block,
                Some("drop-oldest") => e.policy = Policy::DropOldest,
                Some(s) => ck.err(
                    v.span().start,
                    format!(
                        "bad policy `{s}`{} (expected \"block\" or \"drop-oldest\")",
                        suggest(s, ["block", "drop-oldest"].into_iter())
                    ),
                ),
                None => ck.err(v.span().start, "`policy` must be a string".into()),
            },
            "feedback" => match v.get_ref().as_bool() {
                Some(b) => e.feedback = b,
                None => ck.err(v.span().start, "`feedback` must be true or false".into()),
            },
            other => ck.err(
                kspan.start,
                format!(
                    "unknown key `{other}` in [[edge]]{} (expected from, to, queue, policy, feedback)",
                    suggest(other, ["from", "to", "queue", "policy", "feedback"].into_iter())
                ),
            ),
        }
    }
    if e.from.is_none() && !t.iter().any(|(k, _)| k.get_ref() == "from") {
        ck.err(span.start, "[[edge]] without `from`".into());
    }
    if e.to.is_none() && !t.iter().any(|(k, _)| k.get_ref() == "to") {
        ck.err(span.start, "[[edge]] without `to`".into());
    }
    Some(e)
}

fn resolve_endpoint(
    ck: &mut Checker,
    actors: &[RawActor],
    ids: &BTreeMap<String, usize>,
    s: &str,
    span: &Span,
    is_from: bool,
) -> Option<(usize, usize)> {
    let Some((aid, port)) = s.split_once('.') else {
        ck.err(
            span.start,
            format!("bad endpoint `{s}`: expected \"actor.port\""),
        );
        return None;
    };
    let Some(&ai) = ids.get(aid) else {
        ck.err(
            span.start,
            format!(
                "unknown actor `{aid}` in `{s}`{}",
                suggest(aid, ids.keys().map(String::as_str))
            ),
        );
        return None;
    };
    let f = actors[ai].factory?;
    let (want, other, dir, odir) = if is_from {
        (f.outputs, f.inputs, "output", "input")
    } else {
        (f.inputs, f.outputs, "input", "output")
    };
    if let Some(p) = want.iter().position(|p| p.name == port) {
        return Some((ai, p));
    }
    if other.iter().any(|p| p.name == port) {
        ck.err(
            span.start,
            format!(
                "`{s}` is an {odir} port; `{}` must name an {dir}",
                if is_from { "from" } else { "to" }
            ),
        );
        return None;
    }
    let names: Vec<&str> = want.iter().map(|p| p.name).collect();
    ck.err(
        span.start,
        format!(
            "actor `{aid}` ({}) has no {dir} port `{port}`{} ({dir}s: {})",
            f.type_name,
            suggest(port, names.iter().copied()),
            if names.is_empty() {
                "none".to_string()
            } else {
                names.join(", ")
            }
        ),
    );
    None
}

/// Kahn's algorithm, always taking the lowest-index ready actor (declaration order breaks ties).
/// Returns fewer than `n` actors when there is a cycle.
fn topo_order(n: usize, succ: &[Vec<(usize, usize)>]) -> Vec<usize> {
    let mut indeg = vec![0usize; n];
    for s in succ {
        for (t, _) in s {
            indeg[*t] += 1;
        }
    }
    let mut ready: std::collections::BTreeSet<usize> = (0..n).filter(|&i| indeg[i] == 0).collect();
    let mut order = Vec::with_capacity(n);
    while let Some(&i) = ready.iter().next() {
        ready.remove(&i);
        order.push(i);
        for (t, _) in &succ[i] {
            indeg[*t] -= 1;
            if indeg[*t] == 0 {
                ready.insert(*t);
            }
        }
    }
    order
}

/// One simple cycle per strongly connected component among the actors left out of the order:
/// a list of (actor, edge leaving it) starting at the component's lowest actor index.
fn find_cycles(
    n: usize,
    succ: &[Vec<(usize, usize)>],
    order: &[usize],
) -> Vec<Vec<(usize, usize)>> {
    let mut in_order = vec![false; n];
    for &i in order {
        in_order[i] = true;
    }
    let mut covered = vec![false; n];
    let mut cycles = Vec::new();
    for start in 0..n {
        if in_order[start] || covered[start] {
            continue;
        }
        // DFS from `start` for a path back to `start` over remaining actors.
        let mut stack: Vec<(usize, usize)> = vec![(start, 0)];
        let mut path: Vec<(usize, usize)> = Vec::new();
        let mut seen = vec![false; n];
        seen[start] = true;
        let mut found = false;
        while let Some((node, next)) = stack.pop() {
            let Some(&(t, e)) = succ[node].get(next) else {
                path.pop();
                continue;
            };
            stack.push((node, next + 1));
            if in_order[t] {
                continue;
            }
            if t == start {
                path.push((node, e));
                found = true;
                break;
            }
            if !seen[t] {
                seen[t] = true;
                path.push((node, e));
                stack.push((t, 0));
            }
        }
        if found {
            for (a, _) in &path {
                covered[*a] = true;
            }
            cycles.push(path);
        } else {
            covered[start] = true;
        }
    }
    cycles
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_col_is_one_based_in_characters() {
        let t = "ab\nçd = 1\n";
        assert_eq!(line_col(t, 0), (1, 1));
        assert_eq!(line_col(t, 3), (2, 1));
        assert_eq!(line_col(t, 5), (2, 2)); // after the 2-byte `ç`
    }

    #[test]
    fn suggestions_need_a_near_name() {
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(
            suggest("test.countr", ["test.counter", "test.sum"].into_iter()),
            " (did you mean `test.counter`?)"
        );
        assert_eq!(suggest("colour", ["actor", "edge"].into_iter()), "");
    }

    #[test]
    fn a_type_left_out_of_the_build_says_how_to_enable_it() {
        let mut reg = Registry::new();
        reg.register_unavailable("t.heavy", "it needs the cargo feature `heavy`");
        let t = "version = 1\n[[actor]]\nid = \"a\"\ntype = \"t.heavy\"\n";
        let e = load_str("g.toml", Path::new(""), t, &reg)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(
                "actor type `t.heavy` is not in this build: it needs the cargo feature `heavy`"
            ),
            "{e}"
        );
        assert!(reg.unavailable("t.heavy").is_some() && reg.unavailable("t.other").is_none());
    }

    #[test]
    fn host_needs_a_process_and_one_program_per_process() {
        let mut reg = Registry::new();
        reg.register(ActorFactory {
            type_name: "t.src",
            doc: "",
            inputs: &[],
            outputs: &[],
            params_schema: || schemars::json_schema!({"type": "object"}),
            build: |_, _| Err(ParamError::new(None, "not built in this test")),
        });
        let graph = |actors: &[&str]| {
            let mut t = String::from("version = 1\n");
            for (i, a) in actors.iter().enumerate() {
                t.push_str(&format!(
                    "[[actor]]\nid = \"a{i}\"\ntype = \"t.src\"\n{a}\n"
                ));
            }
            load_str("g.toml", Path::new(""), &t, &reg)
        };
        let g = graph(&[
            "process = \"p\"\nhost = \"x.py\"",
            "process = \"p\"\nhost = \"x.py\"",
        ])
        .expect("consistent hosts");
        assert_eq!(g.actors[1].host.as_deref(), Some("x.py"));
        assert_eq!(
            graph(&["process = \"p\""]).expect("no host").actors[0].host,
            None
        );
        let e = graph(&["host = \"x.py\""]).expect_err("host without process");
        assert!(e.to_string().contains("`host` needs `process`"), "{e}");
        let e =
            graph(&["process = \"p\"\nhost = \"x.py\"", "process = \"p\""]).expect_err("two hosts");
        let msg = e.to_string();
        assert!(
            msg.contains("actor `a1`: process `p` is hosted by `x.py` (actor `a0` at ")
                && msg.contains("the runner's own host program"),
            "{msg}"
        );
        let e = graph(&["process = \"p\"\nhost = \"\""]).expect_err("empty host");
        assert!(e.to_string().contains("non-empty string"), "{e}");
    }
}
