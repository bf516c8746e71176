//! Executors: a deterministic single-threaded one and a threaded one, over the same [`Graph`].
//!
//! Both build the actors the same way ([`instantiate`]), seed every actor's generator with
//! [`crate::rng::actor_rng`], number messages per output port from 0, time every call (actors never read
//! clocks) and report to an optional recorder ([`Observer`]).

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Select, Sender, TryRecvError, TrySendError};
use hislam_msgs::{Message, Meta};
use rand_chacha::ChaCha8Rng;

use crate::actor::{
    Actor, ActorError, BuildCtx, Ctx, Emitted, LiveTimings, PortSpec, RemoteHost, RemoteSpawn,
};
use crate::graph::{Graph, Policy};

/// Which executor ran a graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExecutorKind {
    Deterministic,
    Threaded,
}

impl ExecutorKind {
    pub fn name(self) -> &'static str {
        match self {
            ExecutorKind::Deterministic => "deterministic",
            ExecutorKind::Threaded => "threaded",
        }
    }
}

/// A failure of one actor while running; the graph was stopped.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("actor `{actor}`{}: {reason}", .context)]
pub struct ActorFailure {
    pub actor: String,
    /// `" (input `p`, seq S, frame F)"`, `" (poll)"`, `" (start)"` or `" (stop)"`.
    pub context: String,
    pub reason: String,
}

/// An error before or while running.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Build(String),
    #[error(transparent)]
    Actor(#[from] ActorFailure),
}

/// Counters of one actor in a run. `step_ns` is timing; the rest is deterministic for the
/// deterministic executor (and for the threaded one when no edge drops).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ActorStats {
    pub id: String,
    #[serde(rename = "type")]
    pub type_name: String,
    /// Calls of start/poll/step/stop.
    pub calls: u64,
    /// Total time inside the actor's calls, in nanoseconds (measured by the executor).
    #[serde(skip)]
    pub step_ns: u64,
    /// The part of `step_ns` from the end-of-input call on (the work an actor does at the end
    /// of the stream, e.g. the map's refinement).
    #[serde(skip)]
    pub end_ns: u64,
    pub messages_in: u64,
    pub messages_out: u64,
    pub warnings: Vec<String>,
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct RunReport {
    pub executor: ExecutorKind,
    pub seed: u64,
    /// Messages emitted by source actors on their first output port.
    pub frames: u64,
    pub wall: Duration,
    /// Per actor, in declaration order.
    pub actors: Vec<ActorStats>,
    /// Per edge, in declaration order: messages dropped by a drop-oldest queue, or sent to an
    /// actor that had already finished.
    pub edge_drops: Vec<u64>,
    /// The failure that stopped the run, if any.
    pub failure: Option<ActorFailure>,
}

/// Events for the recorder. `counter` is a global emission counter: it orders every event of a
/// run exactly (it becomes the MCAP publish time).
#[derive(Clone, Debug)]
pub enum Event {
    /// Actor `actor` emitted `msg` on output `port`.
    Emit {
        counter: u64,
        actor: usize,
        port: usize,
        msg: Message,
    },
    /// Actor `actor` consumed, on input `port`, message `seq` of output `(src_actor, src_port)`.
    Consume {
        counter: u64,
        actor: usize,
        port: usize,
        src_actor: usize,
        src_port: usize,
        seq: u64,
        /// Time of validity of the consumed message.
        stamp_ns: i64,
    },
    /// Actor `actor` reached the end of its non-feedback inputs and [`Actor::flush`] was called.
    EndOfInput { counter: u64, actor: usize },
    /// The state of actor `actor` after a call ([`SlotState`], postcard-encoded), taken every
    /// [`Observer::with_snapshots`] steps or polls.
    Snapshot {
        counter: u64,
        actor: usize,
        state: Vec<u8>,
    },
}

/// What an executor needs to continue an actor from the middle of a run: the actor's own
/// [`Actor::snapshot`] plus the runtime's part (input position, output sequence numbers, the
/// position of its random generator). Replay restores it with [`Slot::restore_state`].
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SlotState {
    /// Input records (steps and the end-of-input flush) handled so far.
    pub inputs: u64,
    /// Polls so far (sources).
    pub polls: u64,
    /// The source frame of the message last consumed (or, for a source, last emitted).
    pub frame: Option<u64>,
    /// Next sequence number per output port (= messages emitted so far per port).
    pub seqs: Vec<u64>,
    /// Word position of the actor's ChaCha8 generator.
    pub rng_word_pos: u128,
    /// [`Actor::snapshot`].
    pub actor: Vec<u8>,
}

/// Where executors report emissions and consumptions (cheap to clone; one per thread).
#[derive(Clone, Default)]
pub struct Observer {
    tx: Option<Sender<Event>>,
    counter: Arc<AtomicU64>,
    /// Which actors are sources (for the progress count), and the count of their first-port
    /// messages so far.
    sources: Arc<Vec<bool>>,
    frames: Arc<AtomicU64>,
    /// Take a [`SlotState`] every this many steps (or source polls) of each actor; 0 = never.
    snapshot_every: u64,
    /// Snapshots that failed (the actor's `snapshot` returned an error), for the run summary.
    snapshot_failures: Arc<Mutex<Vec<String>>>,
}

impl Observer {
    /// An observer sending to a recorder.
    pub fn new(tx: Sender<Event>) -> Observer {
        Observer {
            tx: Some(tx),
            ..Observer::default()
        }
    }

    /// Counts the messages that the sources of `graph` emit on their first port (see
    /// [`Observer::frames`]), for progress display.
    pub fn with_progress(mut self, graph: &Graph) -> Observer {
        self.sources = Arc::new(graph.actors.iter().map(|a| a.is_source()).collect());
        self
    }

    /// Records each actor's [`SlotState`] every `every` steps (sources: polls), so that replay can
    /// start from the middle of the recording; 0 disables it.
    pub fn with_snapshots(mut self, every: u64) -> Observer {
        self.snapshot_every = every;
        self
    }

    /// Actors whose `snapshot` failed, with the first error of each (in the order they failed).
    pub fn snapshot_failures(&self) -> Vec<String> {
        self.snapshot_failures
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// After a step or poll of `slot`: sends its state when the period is reached.
    fn after_call(&self, slot: &Slot) {
        let Some(tx) = &self.tx else { return };
        let n = slot.handled + slot.polls;
        if self.snapshot_every == 0 || n == 0 || !n.is_multiple_of(self.snapshot_every) {
            return;
        }
        let state = slot.state().and_then(|st| {
            postcard::to_stdvec(&st).map_err(|e| ActorError::Snapshot(e.to_string()))
        });
        match state {
            Ok(state) => {
                let counter = self.next();
                let _ = tx.send(Event::Snapshot {
                    counter,
                    actor: slot.index,
                    state,
                });
            }
            Err(e) => {
                let mut f = self
                    .snapshot_failures
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner);
                if !f.iter().any(|x| x.starts_with(&format!("{}:", slot.id))) {
                    f.push(format!("{}: {e}", slot.id));
                }
            }
        }
    }

    /// Frames emitted by sources so far (with [`Observer::with_progress`]).
    pub fn frames(&self) -> u64 {
        self.frames.load(Ordering::Relaxed)
    }
    fn next(&self) -> u64 {
        self.counter.fetch_add(1, Ordering::SeqCst)
    }
    fn emit(&self, actor: usize, port: usize, msg: &Message) {
        if port == 0 && self.sources.get(actor).copied().unwrap_or(false) {
            self.frames.fetch_add(1, Ordering::Relaxed);
        }
        if let Some(tx) = &self.tx {
            let counter = self.next();
            let _ = tx.send(Event::Emit {
                counter,
                actor,
                port,
                msg: msg.clone(),
            });
        }
    }
    fn end_of_input(&self, actor: usize) {
        if let Some(tx) = &self.tx {
            let counter = self.next();
            let _ = tx.send(Event::EndOfInput { counter, actor });
        }
    }
    fn consume(&self, actor: usize, port: usize, src: (usize, usize), meta: &Meta) {
        if let Some(tx) = &self.tx {
            let counter = self.next();
            let _ = tx.send(Event::Consume {
                counter,
                actor,
                port,
                src_actor: src.0,
                src_port: src.1,
                seq: meta.seq,
                stamp_ns: meta.stamp_ns,
            });
        }
    }
}

/// Builds every actor of the graph (in declaration order). Actors with a `process` are built by
/// `remote`; without one that is an error naming the actor.
pub fn instantiate(
    graph: &Graph,
    seed: u64,
    build: &BuildCtx,
    remote: Option<&dyn RemoteHost>,
) -> Result<Vec<Box<dyn Actor>>, RunError> {
    let mut out = Vec::with_capacity(graph.actors.len());
    for (i, a) in graph.actors.iter().enumerate() {
        let actor = match &a.process {
            None => (a.factory.build)(&a.params, build)
                .map_err(|e| RunError::Build(graph.param_diagnostic(i, &e).to_string()))?,
            Some(p) => {
                let Some(host) = remote else {
                    return Err(RunError::Build(format!(
                        "actor `{}` is placed in process `{p}`, but this run has no remote host \
                         (cross-process actors need the iceoryx2 transport)",
                        a.id
                    )));
                };
                spawn_remote(a, p, seed, build, host).map_err(|e| {
                    RunError::Build(format!(
                        "actor `{}`: cannot start it in process `{p}`: {e}",
                        a.id
                    ))
                })?
            }
        };
        out.push(actor);
    }
    Ok(out)
}

/// Builds actor `a`, placed in process `p`, through `host`; a `host = "..."` program is resolved
/// against the graph directory (`./` keeps a bare name from a `PATH` search).
pub(crate) fn spawn_remote(
    a: &crate::graph::ActorSpec,
    p: &str,
    seed: u64,
    build: &BuildCtx,
    host: &dyn RemoteHost,
) -> Result<Box<dyn Actor>, crate::ActorError> {
    let exe = a.host.as_deref().map(|h| {
        let dir = &build.graph_dir;
        if dir.as_os_str().is_empty() {
            std::path::Path::new(".").join(h)
        } else {
            dir.join(h)
        }
    });
    host.spawn(&RemoteSpawn {
        actor_id: &a.id,
        type_name: &a.type_name,
        process: p,
        host: exe.as_deref(),
        params: &a.params,
        factory: &a.factory,
        seed,
        build,
    })
}

/// One actor with what the executor keeps for it.
pub struct Slot {
    pub index: usize,
    pub id: String,
    pub actor: Box<dyn Actor>,
    pub outputs: &'static [PortSpec],
    pub inputs: &'static [PortSpec],
    rng: ChaCha8Rng,
    emitted: Vec<Emitted>,
    /// Next sequence number per output port.
    seqs: Vec<u64>,
    /// Input records handled (steps and flushes) and polls, and the last frame seen.
    handled: u64,
    polls: u64,
    frame: Option<u64>,
    /// The end-of-input call has been made (timing from then on also goes to `end_ns`).
    flushed: bool,
    pub stats: ActorStats,
    /// Per output port: whether an edge leaves it (all true for an actor in another process,
    /// which is not told; replay computes the same from the recorded graph).
    connected: Vec<bool>,
    /// The run's live per-actor timings (shared by all slots of a run).
    live: Arc<LiveTimings>,
}

thread_local! {
    static IN_ACTOR: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Installs a panic hook that stays silent for panics inside actor calls (they are caught and
/// reported as an [`ActorFailure`] naming the actor) and prints every other panic as before.
pub fn install_panic_hook() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !IN_ACTOR.with(|f| f.get()) {
            default(info);
        }
    }));
}

/// Which hook is called.
#[derive(Clone, Copy)]
pub enum Call<'m> {
    Start,
    Poll,
    Step(usize, &'m Message),
    Flush,
    Stop,
}

impl Slot {
    /// Wraps a built actor (graph actor `index`) with its seeded generator.
    pub fn new(graph: &Graph, index: usize, actor: Box<dyn Actor>, seed: u64) -> Slot {
        Slot::with_live(graph, index, actor, seed, live_timings_of(graph))
    }

    /// [`Slot::new`] sharing the run's live timings `live` (built for the graph's actors).
    pub fn with_live(
        graph: &Graph,
        index: usize,
        actor: Box<dyn Actor>,
        seed: u64,
        live: Arc<LiveTimings>,
    ) -> Slot {
        let spec = &graph.actors[index];
        let connected = (0..spec.factory.outputs.len())
            .map(|p| spec.process.is_some() || graph.edges.iter().any(|e| e.from == (index, p)))
            .collect();
        Slot {
            index,
            id: spec.id.clone(),
            actor,
            outputs: spec.factory.outputs,
            inputs: spec.factory.inputs,
            rng: crate::rng::actor_rng(seed, &spec.id),
            emitted: Vec::new(),
            seqs: vec![0; spec.factory.outputs.len()],
            handled: 0,
            polls: 0,
            frame: None,
            flushed: false,
            stats: ActorStats {
                id: spec.id.clone(),
                type_name: spec.type_name.clone(),
                ..ActorStats::default()
            },
            connected,
            live,
        }
    }

    /// Calls a hook, catching errors and panics. Returns the emitted messages stamped with their
    /// sequence numbers, as (output port, message), and for polls whether the source goes on.
    pub fn call(&mut self, call: Call) -> Result<(Vec<(usize, Message)>, bool), ActorFailure> {
        self.emitted.clear();
        let mut warnings = Vec::new();
        let t0 = Instant::now();
        let result = {
            let mut ctx = Ctx::new(
                &self.id,
                self.outputs,
                &mut self.emitted,
                &mut self.rng,
                &mut warnings,
            )
            .with_connected(&self.connected)
            .with_live_timings(&self.live);
            let actor = &mut self.actor;
            IN_ACTOR.with(|f| f.set(true));
            let r = catch_unwind(AssertUnwindSafe(|| match call {
                Call::Start => actor.start(&mut ctx).map(|_| true),
                Call::Poll => actor.poll(&mut ctx),
                Call::Step(p, m) => {
                    let name = self.inputs.get(p).map(|x| x.name).unwrap_or("?");
                    actor.step(name, m, &mut ctx).map(|_| true)
                }
                Call::Flush => actor.flush(&mut ctx).map(|_| true),
                Call::Stop => actor.stop(&mut ctx).map(|_| true),
            }));
            IN_ACTOR.with(|f| f.set(false));
            r
        };
        let dt = t0.elapsed().as_nanos() as u64;
        self.stats.step_ns += dt;
        self.live.add(self.index, dt);
        if matches!(call, Call::Flush) {
            self.flushed = true;
        }
        if self.flushed {
            self.stats.end_ns += dt;
        }
        self.stats.calls += 1;
        match call {
            Call::Step(_, m) => {
                self.stats.messages_in += 1;
                self.handled += 1;
                self.frame = Some(m.meta.frame);
            }
            Call::Flush => self.handled += 1,
            Call::Poll => self.polls += 1,
            Call::Start | Call::Stop => {}
        }
        self.stats.warnings.extend(warnings);
        let context = match call {
            Call::Start => " (start)".to_string(),
            Call::Poll => " (poll)".to_string(),
            Call::Stop => " (stop)".to_string(),
            Call::Flush => " (end of input)".to_string(),
            Call::Step(p, m) => format!(
                " (input `{}`, seq {}, frame {})",
                self.inputs.get(p).map(|x| x.name).unwrap_or("?"),
                m.meta.seq,
                m.meta.frame
            ),
        };
        let more = match result {
            Ok(Ok(more)) => more,
            Ok(Err(e)) => return Err(self.failure(context, &e)),
            Err(panic) => {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic payload".into());
                return Err(ActorFailure {
                    actor: self.id.clone(),
                    context,
                    reason: format!("panicked: {what}"),
                });
            }
        };
        let mut out = Vec::with_capacity(self.emitted.len());
        for e in self.emitted.drain(..) {
            let seq = self.seqs[e.port];
            self.seqs[e.port] += 1;
            out.push((
                e.port,
                Message {
                    meta: Meta {
                        seq,
                        frame: e.frame,
                        stamp_ns: e.stamp_ns,
                    },
                    payload: e.payload,
                },
            ));
        }
        self.stats.messages_out += out.len() as u64;
        if let Call::Poll = call
            && let Some(f) = out.iter().map(|(_, m)| m.meta.frame).max()
        {
            self.frame = Some(f);
        }
        Ok((out, more))
    }

    /// The actor's state with the runtime's part (see [`SlotState`]).
    pub fn state(&self) -> Result<SlotState, ActorError> {
        Ok(SlotState {
            inputs: self.handled,
            polls: self.polls,
            frame: self.frame,
            seqs: self.seqs.clone(),
            rng_word_pos: self.rng.get_word_pos(),
            actor: self.actor.snapshot()?,
        })
    }

    /// Continues from `st` (taken by [`Slot::state`] on an actor of the same graph and seed):
    /// restores the actor, its generator position and the output sequence numbers.
    pub fn restore_state(&mut self, st: &SlotState) -> Result<(), ActorError> {
        if st.seqs.len() != self.seqs.len() {
            return Err(ActorError::Snapshot(format!(
                "the snapshot has {} output ports, actor `{}` has {}",
                st.seqs.len(),
                self.id,
                self.seqs.len()
            )));
        }
        self.actor.restore(&st.actor)?;
        self.rng.set_word_pos(st.rng_word_pos);
        self.seqs.clone_from(&st.seqs);
        self.handled = st.inputs;
        self.polls = st.polls;
        self.frame = st.frame;
        Ok(())
    }

    fn failure(&self, context: String, e: &ActorError) -> ActorFailure {
        ActorFailure {
            actor: self.id.clone(),
            context,
            reason: e.to_string(),
        }
    }
}

/// Zeroed live timings for the actors of `graph`, in graph order.
fn live_timings_of(graph: &Graph) -> Arc<LiveTimings> {
    Arc::new(LiveTimings::new(
        graph.actors.iter().map(|a| a.id.clone()).collect(),
    ))
}

/// Builds the slots of a graph.
pub fn slots(graph: &Graph, actors: Vec<Box<dyn Actor>>, seed: u64) -> Vec<Slot> {
    let live = live_timings_of(graph);
    actors
        .into_iter()
        .enumerate()
        .map(|(i, a)| Slot::with_live(graph, i, a, seed, live.clone()))
        .collect()
}

/// Edges leaving each (actor, output port): `routes[actor][port]` = edge indices.
fn routes(graph: &Graph) -> Vec<Vec<Vec<usize>>> {
    let mut r: Vec<Vec<Vec<usize>>> = graph
        .actors
        .iter()
        .map(|a| vec![Vec::new(); a.factory.outputs.len()])
        .collect();
    for (ei, e) in graph.edges.iter().enumerate() {
        r[e.from.0][e.from.1].push(ei);
    }
    r
}

fn frames_of(graph: &Graph, counts: &[u64]) -> u64 {
    graph
        .actors
        .iter()
        .zip(counts)
        .filter(|(a, _)| a.is_source())
        .map(|(_, c)| *c)
        .sum()
}

/// A message on its way to an actor: (input port, message, source (actor, output port)).
type Item = (usize, Message, (usize, usize));

/// State of the deterministic executor.
struct Det<'g> {
    graph: &'g Graph,
    obs: &'g Observer,
    routes: Vec<Vec<Vec<usize>>>,
    slots: Vec<Slot>,
    pending: Vec<VecDeque<Item>>,
    /// Messages on feedback edges, delivered in the next round: (target actor, item).
    next_round: Vec<(usize, Item)>,
    edge_drops: Vec<u64>,
    stopped: Vec<bool>,
}

impl Det<'_> {
    fn deliver(&mut self, from: usize, out: Vec<(usize, Message)>) {
        for (port, msg) in out {
            self.obs.emit(from, port, &msg);
            for &ei in &self.routes[from][port] {
                let e = &self.graph.edges[ei];
                let item = (e.to.1, msg.clone(), (from, port));
                if self.stopped[e.to.0] {
                    self.edge_drops[ei] += 1;
                } else if e.feedback {
                    self.next_round.push((e.to.0, item));
                } else {
                    self.pending[e.to.0].push_back(item);
                }
            }
        }
    }

    fn call(&mut self, a: usize, call: Call) -> Result<bool, ActorFailure> {
        let (out, more) = self.slots[a].call(call)?;
        self.deliver(a, out);
        Ok(more)
    }

    /// Consumes every pending input of actor `a`, oldest first.
    fn drain(&mut self, a: usize) -> Result<(), ActorFailure> {
        while let Some((port, msg, src)) = self.pending[a].pop_front() {
            self.obs.consume(a, port, src, &msg.meta);
            self.call(a, Call::Step(port, &msg))?;
            self.obs.after_call(&self.slots[a]);
        }
        Ok(())
    }

    /// One round: feedback messages of the previous round become pending, then every actor in
    /// order consumes its pending inputs.
    fn round(&mut self) -> Result<(), ActorFailure> {
        for (to, item) in std::mem::take(&mut self.next_round) {
            self.pending[to].push_back(item);
        }
        for k in 0..self.graph.order.len() {
            self.drain(self.graph.order[k])?;
        }
        Ok(())
    }

    fn run(&mut self, source_frames: &mut [u64]) -> Result<(), ActorFailure> {
        let order = self.graph.order.clone();
        for &a in &order {
            self.call(a, Call::Start)?;
        }
        self.round()?;
        let sources: Vec<usize> = (0..self.slots.len())
            .filter(|&i| self.graph.actors[i].is_source())
            .collect();
        let mut live: Vec<bool> = vec![true; sources.len()];
        while live.iter().any(|l| *l) {
            for (si, &s) in sources.iter().enumerate() {
                if !live[si] {
                    continue;
                }
                let (out, more) = self.slots[s].call(Call::Poll)?;
                source_frames[s] += out.iter().filter(|(p, _)| *p == 0).count() as u64;
                live[si] = more;
                self.deliver(s, out);
                self.obs.after_call(&self.slots[s]);
                // Rounds until the cycles are quiet (a request/reply cycle completes before the
                // source is polled again).
                self.round()?;
                while !self.next_round.is_empty() {
                    self.round()?;
                }
            }
        }
        for &a in &order {
            self.drain(a)?;
            if !self.graph.actors[a].is_source() {
                // End of input: `flush`, then rounds until nothing is pending (replies to what
                // it sent come back while every later actor still runs).
                self.obs.end_of_input(a);
                self.call(a, Call::Flush)?;
                loop {
                    if !self.next_round.is_empty() || self.pending.iter().any(|p| !p.is_empty()) {
                        self.round()?;
                    } else {
                        break;
                    }
                }
                if self.slots[a].actor.awaiting_feedback() {
                    return Err(ActorFailure {
                        actor: self.slots[a].id.clone(),
                        context: " (end of input)".into(),
                        reason: "it awaits a feedback message but none is pending (is its feedback input wired?)".into(),
                    });
                }
            }
            self.stopped[a] = true;
            // Stopped actors receive nothing: what `stop` sends to them is counted as dropped.
            self.call(a, Call::Stop)?;
        }
        for (to, (_, _, src)) in std::mem::take(&mut self.next_round) {
            if let Some(ei) = self
                .graph
                .edges
                .iter()
                .position(|e| e.from == src && e.to.0 == to && e.feedback)
            {
                self.edge_drops[ei] += 1;
            }
        }
        Ok(())
    }
}

/// Runs the graph on one thread in the fixed order [`Graph::order`].
///
/// `start` is called in order (its outputs delivered in a first round). Sources are polled
/// round-robin in declaration order; after each poll the emitted messages are delivered through
/// the graph: each actor, in order, consumes all of its pending inputs, oldest first. Messages on
/// feedback edges wait for the next round. When every source is exhausted, rounds run until no
/// feedback message is pending; then, in order, each actor consumes what is pending and `stop`
/// is called, its outputs delivered downstream before the next actor stops (messages to actors
/// that already stopped are dropped and counted).
pub fn run_deterministic(
    graph: &Graph,
    actors: Vec<Box<dyn Actor>>,
    seed: u64,
    obs: &Observer,
) -> RunReport {
    let t0 = Instant::now();
    let n = graph.actors.len();
    let mut det = Det {
        graph,
        obs,
        routes: routes(graph),
        slots: slots(graph, actors, seed),
        pending: vec![VecDeque::new(); n],
        next_round: Vec::new(),
        edge_drops: vec![0; graph.edges.len()],
        stopped: vec![false; n],
    };
    let mut source_frames = vec![0u64; n];
    let failure = det.run(&mut source_frames).err();
    RunReport {
        executor: ExecutorKind::Deterministic,
        seed,
        frames: frames_of(graph, &source_frames),
        wall: t0.elapsed(),
        actors: det.slots.into_iter().map(|s| s.stats).collect(),
        edge_drops: det.edge_drops,
        failure,
    }
}

struct EdgeTx {
    tx: Sender<Item>,
    /// The target's input port.
    to_port: usize,
    /// For drop-oldest: a receiver to pop the oldest message when the queue is full.
    rx: Option<Receiver<Item>>,
    drops: Arc<AtomicU64>,
    /// Set when the target actor has finished (sends to it are counted as drops).
    closed: Arc<AtomicBool>,
}

impl EdgeTx {
    /// Sends; returns false when the receiving actor is gone.
    fn send(&self, item: Item, abort: &AtomicBool) -> bool {
        if self.closed.load(Ordering::SeqCst) {
            self.drops.fetch_add(1, Ordering::Relaxed);
            return true;
        }
        match &self.rx {
            None => {
                let mut item = item;
                loop {
                    match self.tx.send_timeout(item, Duration::from_millis(50)) {
                        Ok(()) => return true,
                        Err(crossbeam_channel::SendTimeoutError::Timeout(back)) => {
                            if abort.load(Ordering::SeqCst) || self.closed.load(Ordering::SeqCst) {
                                self.drops.fetch_add(1, Ordering::Relaxed);
                                return !abort.load(Ordering::SeqCst);
                            }
                            item = back;
                        }
                        Err(crossbeam_channel::SendTimeoutError::Disconnected(_)) => {
                            self.drops.fetch_add(1, Ordering::Relaxed);
                            return true;
                        }
                    }
                }
            }
            Some(rx) => {
                let mut item = item;
                loop {
                    match self.tx.try_send(item) {
                        Ok(()) => return true,
                        Err(TrySendError::Full(back)) => {
                            if rx.try_recv().is_ok() {
                                self.drops.fetch_add(1, Ordering::Relaxed);
                            }
                            item = back;
                        }
                        Err(TrySendError::Disconnected(_)) => {
                            self.drops.fetch_add(1, Ordering::Relaxed);
                            return true;
                        }
                    }
                }
            }
        }
    }
}

/// Runs the graph with one thread per actor and a bounded crossbeam channel per edge (the edge's
/// queue length and policy). An actor with several inputs takes whichever is ready (crossbeam
/// `Select`); the order it consumed them in is reported to the observer, so that replay can feed
/// the same order. A source thread polls until exhausted; an actor finishes when all of its
/// non-feedback inputs are closed and empty (it then drains its feedback inputs, calls `stop`
/// and closes its outputs). A failing or panicking actor sets a shared abort flag: every thread
/// stops without calling `stop`, all threads are joined, and the first failure is reported.
pub fn run_threaded(
    graph: &Graph,
    actors: Vec<Box<dyn Actor>>,
    seed: u64,
    obs: &Observer,
) -> RunReport {
    let t0 = Instant::now();
    let slots = slots(graph, actors, seed);
    let n = slots.len();
    let abort = Arc::new(AtomicBool::new(false));
    let failure: Arc<Mutex<Option<ActorFailure>>> = Arc::new(Mutex::new(None));
    let drops: Vec<Arc<AtomicU64>> = graph
        .edges
        .iter()
        .map(|_| Arc::new(AtomicU64::new(0)))
        .collect();
    let closed: Vec<Arc<AtomicBool>> = (0..n).map(|_| Arc::new(AtomicBool::new(false))).collect();
    // Channels.
    let mut txs: Vec<Option<EdgeTx>> = Vec::new();
    let mut rxs: Vec<Vec<(Receiver<Item>, bool)>> = (0..n).map(|_| Vec::new()).collect();
    for (ei, e) in graph.edges.iter().enumerate() {
        let (tx, rx) = crossbeam_channel::bounded::<Item>(e.queue);
        txs.push(Some(EdgeTx {
            tx,
            to_port: e.to.1,
            rx: (e.policy == Policy::DropOldest).then(|| rx.clone()),
            drops: drops[ei].clone(),
            closed: closed[e.to.0].clone(),
        }));
        rxs[e.to.0].push((rx, e.feedback));
    }
    // Per actor: its outgoing edge senders, per port.
    let mut outs: Vec<Vec<Vec<EdgeTx>>> = graph
        .actors
        .iter()
        .map(|a| (0..a.factory.outputs.len()).map(|_| Vec::new()).collect())
        .collect();
    for (ei, e) in graph.edges.iter().enumerate() {
        if let Some(t) = txs[ei].take() {
            outs[e.from.0][e.from.1].push(t);
        }
    }
    let mut frames_total = 0u64;
    let mut stats: Vec<Option<ActorStats>> = (0..n).map(|_| None).collect();
    std::thread::scope(|scope| {
        let mut handles = Vec::new();
        for ((mut slot, my_outs), my_rxs) in slots.into_iter().zip(outs).zip(rxs) {
            let t_abort = abort.clone();
            let t_failure = failure.clone();
            let obs = obs.clone();
            let my_closed = closed[slot.index].clone();
            let is_source = graph.actors[slot.index].is_source();
            let h = std::thread::Builder::new()
                .name(format!("actor-{}", slot.id))
                .spawn_scoped(scope, move || {
                    let abort = t_abort;
                    let failure = t_failure;
                    let me = slot.index;
                    let mut frames = 0u64;
                    let fail = |f: ActorFailure| {
                        let mut g = failure.lock().unwrap_or_else(PoisonError::into_inner);
                        if g.is_none() {
                            *g = Some(f);
                        }
                        abort.store(true, Ordering::SeqCst);
                    };
                    let send_all = |out: Vec<(usize, Message)>| -> bool {
                        for (port, msg) in out {
                            obs.emit(me, port, &msg);
                            for e in &my_outs[port] {
                                if !e.send((e.to_port, msg.clone(), (me, port)), &abort) {
                                    return false;
                                }
                            }
                        }
                        true
                    };
                    let mut body = || -> Result<(), ActorFailure> {
                        let (out, _) = slot.call(Call::Start)?;
                        if !send_all(out) {
                            return Ok(());
                        }
                        if is_source {
                            loop {
                                if abort.load(Ordering::SeqCst) {
                                    return Ok(());
                                }
                                let (out, more) = slot.call(Call::Poll)?;
                                frames += out.iter().filter(|(p, _)| *p == 0).count() as u64;
                                if !send_all(out) {
                                    return Ok(());
                                }
                                obs.after_call(&slot);
                                if !more {
                                    break;
                                }
                            }
                        } else {
                            let mut sel = Select::new();
                            for (rx, _) in &my_rxs {
                                sel.recv(rx);
                            }
                            let mut open: Vec<bool> = vec![true; my_rxs.len()];
                            let mut live_main = my_rxs.iter().filter(|(_, fb)| !*fb).count();
                            while live_main > 0 {
                                if abort.load(Ordering::SeqCst) {
                                    return Ok(());
                                }
                                let Ok(i) = sel.ready_timeout(Duration::from_millis(50)) else {
                                    continue;
                                };
                                match my_rxs[i].0.try_recv() {
                                    Ok(item) => {
                                        if !step_one(&mut slot, &obs, &my_rxs, i, item, &send_all)?
                                        {
                                            return Ok(());
                                        }
                                    }
                                    Err(TryRecvError::Empty) => {}
                                    Err(TryRecvError::Disconnected) => {
                                        sel.remove(i);
                                        open[i] = false;
                                        if !my_rxs[i].1 {
                                            live_main -= 1;
                                        }
                                    }
                                }
                            }
                            // End of input: `flush`, then wait on the feedback inputs while
                            // the actor awaits a reply.
                            obs.end_of_input(me);
                            let (out, _) = slot.call(Call::Flush)?;
                            if !send_all(out) {
                                return Ok(());
                            }
                            while slot.actor.awaiting_feedback() {
                                if abort.load(Ordering::SeqCst) {
                                    return Ok(());
                                }
                                if !my_rxs.iter().zip(&open).any(|((_, fb), o)| *fb && *o) {
                                    return Err(ActorFailure {
                                        actor: slot.id.clone(),
                                        context: " (end of input)".into(),
                                        reason: "it awaits a feedback message but its feedback inputs are closed or not wired".into(),
                                    });
                                }
                                let Ok(i) = sel.ready_timeout(Duration::from_millis(50)) else {
                                    continue;
                                };
                                match my_rxs[i].0.try_recv() {
                                    Ok(item) => {
                                        if !step_one(&mut slot, &obs, &my_rxs, i, item, &send_all)?
                                        {
                                            return Ok(());
                                        }
                                    }
                                    Err(TryRecvError::Empty) => {}
                                    Err(TryRecvError::Disconnected) => {
                                        sel.remove(i);
                                        open[i] = false;
                                    }
                                }
                            }
                            // Drain feedback inputs that are still open, without waiting.
                            for (i, (rx, fb)) in my_rxs.iter().enumerate() {
                                if *fb && open[i] {
                                    while let Ok(item) = rx.try_recv() {
                                        if !step_one(&mut slot, &obs, &my_rxs, i, item, &send_all)?
                                        {
                                            return Ok(());
                                        }
                                    }
                                }
                            }
                        }
                        my_closed.store(true, Ordering::SeqCst);
                        let (out, _) = slot.call(Call::Stop)?;
                        send_all(out);
                        Ok(())
                    };
                    let r = body();
                    my_closed.store(true, Ordering::SeqCst);
                    if let Err(f) = r {
                        fail(f);
                    }
                    (slot.index, slot.stats, frames)
                });
            match h {
                Ok(h) => handles.push(h),
                Err(e) => {
                    let mut g = failure.lock().unwrap_or_else(PoisonError::into_inner);
                    if g.is_none() {
                        *g = Some(ActorFailure {
                            actor: graph.actors[handles.len()].id.clone(),
                            context: " (start)".into(),
                            reason: format!("cannot spawn its thread: {e}"),
                        });
                    }
                    abort.store(true, Ordering::SeqCst);
                }
            }
        }
        for h in handles {
            // Panics inside actors are caught in `Slot::call`; a join error would be an
            // executor bug, reported as a failure rather than a crash.
            match h.join() {
                Ok((i, s, f)) => {
                    stats[i] = Some(s);
                    frames_total += f;
                }
                Err(_) => {
                    let mut g = failure.lock().unwrap_or_else(PoisonError::into_inner);
                    if g.is_none() {
                        *g = Some(ActorFailure {
                            actor: "?".into(),
                            context: String::new(),
                            reason: "an executor thread panicked".into(),
                        });
                    }
                }
            }
        }
    });
    let actors: Vec<ActorStats> = stats
        .into_iter()
        .enumerate()
        .map(|(i, s)| {
            s.unwrap_or_else(|| ActorStats {
                id: graph.actors[i].id.clone(),
                type_name: graph.actors[i].type_name.clone(),
                ..ActorStats::default()
            })
        })
        .collect();
    let failure = failure
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .clone();
    RunReport {
        executor: ExecutorKind::Threaded,
        seed,
        frames: frames_total,
        wall: t0.elapsed(),
        actors,
        edge_drops: drops.iter().map(|d| d.load(Ordering::SeqCst)).collect(),
        failure,
    }
}

fn step_one(
    slot: &mut Slot,
    obs: &Observer,
    rxs: &[(Receiver<Item>, bool)],
    _i: usize,
    item: Item,
    send_all: &dyn Fn(Vec<(usize, Message)>) -> bool,
) -> Result<bool, ActorFailure> {
    let _ = rxs;
    let (port, msg, src) = item;
    obs.consume(slot.index, port, src, &msg.meta);
    let (out, _) = slot.call(Call::Step(port, &msg))?;
    let sent = send_all(out);
    obs.after_call(slot);
    Ok(sent)
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use hislam_msgs::{MsgType, Payload};

    use super::*;
    use crate::actor::{ActorFactory, Registry};
    use crate::graph::load_str;

    /// Emits three scalars on `out`, and on `extra` only while the graph consumes `extra`;
    /// `seen` counts what the live timings showed it about the other actors.
    struct Src {
        left: u32,
        seen_sink_calls: Arc<AtomicU64>,
    }
    impl Actor for Src {
        fn step(&mut self, _: &str, _: &Message, _: &mut Ctx) -> Result<(), ActorError> {
            Ok(())
        }
        fn poll(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
            if self.left == 0 {
                return Ok(false);
            }
            self.left -= 1;
            let f = u64::from(3 - self.left);
            ctx.emit_at("out", f, 0, Payload::Scalar(f as f64))?;
            if ctx.is_connected("extra") {
                ctx.emit_at("extra", f, 0, Payload::Scalar(f as f64))?;
            }
            if let Some(live) = ctx.live_timings() {
                let calls = live
                    .read()
                    .iter()
                    .find(|(id, _, _)| *id == "b")
                    .map_or(0, |t| t.2);
                self.seen_sink_calls.store(calls, Ordering::SeqCst);
            }
            Ok(true)
        }
        fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
            Ok(Vec::new())
        }
        fn restore(&mut self, _: &[u8]) -> Result<(), ActorError> {
            Ok(())
        }
    }
    struct Sink;
    impl Actor for Sink {
        fn step(&mut self, _: &str, _: &Message, _: &mut Ctx) -> Result<(), ActorError> {
            Ok(())
        }
        fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
            Ok(Vec::new())
        }
        fn restore(&mut self, _: &[u8]) -> Result<(), ActorError> {
            Ok(())
        }
    }
    const SRC_OUT: &[PortSpec] = &[
        PortSpec::optional("out", MsgType::Scalar),
        PortSpec::optional("extra", MsgType::Scalar),
    ];
    const SINK_IN: &[PortSpec] = &[
        PortSpec::optional("x", MsgType::Scalar),
        PortSpec::optional("y", MsgType::Scalar),
    ];

    fn graph(extra: bool) -> Graph {
        let mut reg = Registry::new();
        reg.register(ActorFactory {
            type_name: "t.src",
            doc: "",
            inputs: &[],
            outputs: SRC_OUT,
            params_schema: || schemars::schema_for!(()),
            build: |_, _| Ok(Box::new(Sink)),
        });
        reg.register(ActorFactory {
            type_name: "t.sink",
            doc: "",
            inputs: SINK_IN,
            outputs: &[],
            params_schema: || schemars::schema_for!(()),
            build: |_, _| Ok(Box::new(Sink)),
        });
        let mut t = String::from(
            "version = 1\n[[actor]]\nid = \"a\"\ntype = \"t.src\"\n[[actor]]\nid = \"b\"\n\
             type = \"t.sink\"\n[[edge]]\nfrom = \"a.out\"\nto = \"b.x\"\n",
        );
        if extra {
            t.push_str("[[edge]]\nfrom = \"a.extra\"\nto = \"b.y\"\n");
        }
        load_str("g.toml", Path::new(""), &t, &reg).unwrap()
    }

    fn run(extra: bool) -> (RunReport, u64) {
        let g = graph(extra);
        let seen = Arc::new(AtomicU64::new(0));
        let actors: Vec<Box<dyn Actor>> = vec![
            Box::new(Src {
                left: 3,
                seen_sink_calls: seen.clone(),
            }),
            Box::new(Sink),
        ];
        let r = run_deterministic(&g, actors, 0, &Observer::default());
        (r, seen.load(Ordering::SeqCst))
    }

    #[test]
    fn actors_see_which_outputs_the_graph_consumes_and_the_live_timings() {
        let (with, seen) = run(true);
        assert_eq!(with.actors[0].messages_out, 6);
        assert_eq!(with.actors[1].messages_in, 6);
        // The sink's start and the two scalars of each earlier poll had been counted when the
        // source's third poll read the live timings.
        assert!(seen >= 3, "{seen}");
        let (without, _) = run(false);
        assert_eq!(without.actors[0].messages_out, 3);
        assert_eq!(without.actors[1].messages_in, 3);
    }

    #[test]
    fn a_context_without_the_graph_reports_every_output_consumed() {
        let mut emitted = Vec::new();
        let mut rng = crate::rng::actor_rng(0, "a");
        let mut warnings = Vec::new();
        let ctx = Ctx::new("a", SRC_OUT, &mut emitted, &mut rng, &mut warnings);
        assert!(ctx.is_connected("extra") && ctx.live_timings().is_none());
        let c = [true, false];
        let ctx = ctx.with_connected(&c);
        assert!(ctx.is_connected("out") && !ctx.is_connected("extra"));
        assert!(!ctx.is_connected("no such port"));
    }
}
