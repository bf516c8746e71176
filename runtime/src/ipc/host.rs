//! The hosting side: `hislam actor-host`, the OS process that runs actors placed with
//! `process = "NAME"` and answers their proxies.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

use hislam_msgs::{Message, Meta};
use rand_chacha::ChaCha8Rng;

use super::IpcError;
use super::arena::{ARENA_ENV, Arena, ArenaAlloc};
use super::chan::{Backoff, Duplex, InSample, Svc, node};
use super::wire::{self, BuildSpec, Names, WireHeader};
use crate::actor::{Actor, ActorError, ActorFactory, BuildCtx, Ctx, Emitted, Registry};
use crate::rng::actor_rng;

/// Command-line arguments of `<exe> actor-host`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HostArgs {
    /// `--process NAME`: the process name from `graph.toml`.
    pub process: String,
    /// `--service PREFIX`: the run's unique service prefix (`hislam/<pid>-<n>`).
    pub service: String,
    /// `--parent PID`: the host exits when its parent process is no longer this pid.
    pub parent: Option<u32>,
}

impl HostArgs {
    /// Parses the arguments after `actor-host` (`--process NAME --service PREFIX [--parent PID]`).
    pub fn parse<S: AsRef<str>>(args: &[S]) -> Result<HostArgs, IpcError> {
        let mut process = None;
        let mut service = None;
        let mut parent = None;
        let mut it = args.iter().map(AsRef::as_ref);
        while let Some(flag) = it.next() {
            let mut value = || {
                it.next()
                    .map(str::to_string)
                    .ok_or_else(|| IpcError::Args(format!("{flag} needs a value")))
            };
            match flag {
                "--process" => process = Some(value()?),
                "--service" => service = Some(value()?),
                "--parent" => {
                    let v = value()?;
                    parent = Some(v.parse::<u32>().map_err(|_| {
                        IpcError::Args(format!("--parent `{v}` is not a process id"))
                    })?);
                }
                other => return Err(IpcError::Args(format!("unknown argument `{other}`"))),
            }
        }
        Ok(HostArgs {
            process: process.ok_or_else(|| IpcError::Args("--process is required".into()))?,
            service: service.ok_or_else(|| IpcError::Args("--service is required".into()))?,
            parent,
        })
    }

    /// The arguments as passed on a command line (after `actor-host`).
    pub fn to_args(&self) -> Vec<String> {
        let mut v = vec![
            "--process".to_string(),
            self.process.clone(),
            "--service".to_string(),
            self.service.clone(),
        ];
        if let Some(p) = self.parent {
            v.push("--parent".into());
            v.push(p.to_string());
        }
        v
    }
}

/// Maps the blob arena whose descriptor the runner passed in [`ARENA_ENV`], if any. A missing
/// variable means no arena (large payloads are then copied into each sample); a bad one is
/// reported on stderr and treated the same way.
fn inherited_arena() -> Option<Arc<Arena>> {
    let v = std::env::var(ARENA_ENV).ok()?;
    let Ok(fd) = v.trim().parse::<i32>() else {
        eprintln!("actor-host: {ARENA_ENV}=`{v}` is not a file descriptor; copying payloads");
        return None;
    };
    // A descriptor this process does not have open must not be adopted (it could be reused).
    // SAFETY: fcntl(F_GETFD) only queries the descriptor table.
    if fd < 0 || unsafe { libc::fcntl(fd, libc::F_GETFD) } < 0 {
        eprintln!("actor-host: {ARENA_ENV}={fd} is not open here; copying payloads");
        return None;
    }
    // SAFETY: the runner passed this inherited descriptor for the arena only; nothing else in
    // this process owns it.
    match unsafe { Arena::open_fd(fd) } {
        Ok(a) => Some(Arc::new(a)),
        Err(e) => {
            eprintln!("actor-host: {e}; copying payloads");
            None
        }
    }
}

struct Hosted {
    id: String,
    factory: ActorFactory,
    actor: Box<dyn Actor>,
    rng: ChaCha8Rng,
    chan: Duplex,
}

fn parent_alive(parent: Option<u32>) -> bool {
    parent.is_none_or(|p| std::os::unix::process::parent_id() == p)
}

/// Runs the actor host until the proxy sends Shutdown or the parent process is gone.
/// `registry` must know every actor type the graph places in this process.
///
/// The calling thread serves the control channel; each actor built gets a thread of its own that
/// serves its calls in order, so actors sharing a process run in parallel (as in the threaded
/// executor) and one busy actor never delays another. If an actor thread fails at the transport
/// level, `host_main` returns that error (the process should then exit, which the proxies see).
pub fn host_main(args: HostArgs, registry: &Registry) -> Result<(), IpcError> {
    let names = Names::new(&args.service, &args.process);
    let parent = args.parent;
    if !parent_alive(parent) {
        return Err(IpcError::ParentGone);
    }
    let node = node()?;
    let arena = inherited_arena();
    // Actors here write large outputs straight into the arena (`Blob::try_build`).
    let alloc: Option<Arc<dyn hislam_msgs::BlobAlloc>> = arena
        .as_ref()
        .map(|a| Arc::new(ArenaAlloc(Arc::clone(a))) as Arc<dyn hislam_msgs::BlobAlloc>);
    hislam_msgs::set_blob_alloc(alloc.as_ref().map(Arc::downgrade));
    let control = Duplex::new(
        &node,
        &names.control_rep(),
        &names.control_req(),
        false,
        move || parent_alive(parent),
    )?;
    let mut ready = WireHeader::new(wire::CTL_READY, 0);
    if arena.is_some() {
        ready.flags = wire::READY_ARENA;
    }
    let reached = control.send_raw(ready, &[])?;
    if reached == 0 {
        return Err(IpcError::Protocol(
            "no proxy listens on the control service".into(),
        ));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let mut threads: Vec<(String, JoinHandle<Result<(), IpcError>>)> = Vec::new();
    let result = control_loop(
        &node,
        &names,
        registry,
        &control,
        parent,
        arena.as_ref(),
        &stop,
        &mut threads,
    );
    stop.store(true, Ordering::Relaxed);
    let mut first_err = result.err();
    for (_, t) in threads {
        match t.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                first_err.get_or_insert(e);
            }
            Err(_) => {
                first_err.get_or_insert(IpcError::Protocol("an actor thread panicked".into()));
            }
        }
    }
    match first_err {
        None => Ok(()),
        Some(e) => Err(e),
    }
}

/// Serves control requests until Shutdown (Ok), parent death or a failed actor thread (Err).
#[allow(clippy::too_many_arguments)]
fn control_loop(
    node: &iceoryx2::node::Node<Svc>,
    names: &Names,
    registry: &Registry,
    control: &Duplex,
    parent: Option<u32>,
    arena: Option<&Arc<Arena>>,
    stop: &Arc<AtomicBool>,
    threads: &mut Vec<(String, JoinHandle<Result<(), IpcError>>)>,
) -> Result<(), IpcError> {
    let mut backoff = Backoff::new();
    loop {
        if let Some(s) = control.try_recv()? {
            backoff.reset();
            let h = *s.user_header();
            match h.kind {
                wire::CTL_BUILD => {
                    let built = build(node, names, registry, &s, parent, arena);
                    drop(s);
                    match built {
                        Ok(a) => {
                            let id = a.id.clone();
                            let stop = Arc::clone(stop);
                            let t = std::thread::Builder::new()
                                .name(format!("actor {id}"))
                                .spawn(move || actor_loop(a, parent, &stop))
                                .map_err(|e| IpcError::Protocol(format!("thread: {e}")))?;
                            threads.push((id, t));
                            control.send_raw(WireHeader::new(wire::REP_DONE, h.call), &[])?;
                        }
                        Err(msg) => {
                            control.send_raw(
                                WireHeader::new(wire::REP_ERROR, h.call),
                                msg.as_bytes(),
                            )?;
                        }
                    }
                }
                wire::CTL_SHUTDOWN => {
                    drop(s);
                    stop.store(true, Ordering::Relaxed);
                    for (_, t) in threads.drain(..) {
                        let _ = t.join();
                    }
                    control.send_raw(WireHeader::new(wire::REP_DONE, h.call), &[])?;
                    return Ok(());
                }
                k => return Err(IpcError::Protocol(format!("unknown control kind {k}"))),
            }
            continue;
        }
        if backoff.wait(&control.wake)? {
            if !parent_alive(parent) {
                return Err(IpcError::ParentGone);
            }
            if let Some(i) = threads.iter().position(|(_, t)| t.is_finished()) {
                let (id, t) = threads.swap_remove(i);
                return Err(match t.join() {
                    Ok(Err(e)) => e,
                    _ => IpcError::Protocol(format!("the thread of actor `{id}` ended")),
                });
            }
        }
    }
}

/// Serves one actor's calls, in order, until `stop` or the parent is gone.
fn actor_loop(mut a: Hosted, parent: Option<u32>, stop: &AtomicBool) -> Result<(), IpcError> {
    let mut backoff = Backoff::new();
    while !stop.load(Ordering::Relaxed) {
        if let Some(s) = a.chan.try_recv()? {
            backoff.reset();
            serve(&mut a, s)?;
        } else if backoff.wait(&a.chan.wake)? && !parent_alive(parent) {
            return Err(IpcError::ParentGone);
        }
    }
    Ok(())
}

/// Builds the actor of a Build request; errors are returned as text for the reply.
fn build(
    node: &iceoryx2::node::Node<Svc>,
    names: &Names,
    registry: &Registry,
    s: &InSample,
    parent: Option<u32>,
    arena: Option<&Arc<Arena>>,
) -> Result<Hosted, String> {
    let spec: BuildSpec =
        postcard::from_bytes(s.payload()).map_err(|e| format!("corrupt build request: {e}"))?;
    let factory = *registry.get(&spec.type_name).ok_or_else(|| {
        format!(
            "actor `{}`: type `{}` is not known to the host executable",
            spec.actor_id, spec.type_name
        )
    })?;
    let params: toml::Table = spec
        .params_toml
        .parse()
        .map_err(|e| format!("actor `{}`: params: {e}", spec.actor_id))?;
    let ctx = BuildCtx {
        graph_dir: PathBuf::from(&spec.graph_dir),
        input: spec.input.as_ref().map(PathBuf::from),
        out_dir: spec.out_dir.as_ref().map(PathBuf::from),
        replay: spec.replay,
    };
    let actor =
        (factory.build)(&params, &ctx).map_err(|e| format!("actor `{}`: {e}", spec.actor_id))?;
    let chan = Duplex::new(
        node,
        &names.actor_rep(&spec.actor_id),
        &names.actor_req(&spec.actor_id),
        false,
        move || parent_alive(parent),
    )
    .map_err(|e| format!("actor `{}`: {e}", spec.actor_id))?
    .with_arena(arena.cloned());
    // The runner created the arena, so it always resolves references.
    chan.set_send_refs(true);
    Ok(Hosted {
        rng: actor_rng(spec.seed, &spec.actor_id),
        id: spec.actor_id,
        factory,
        actor,
        chan,
    })
}

/// Runs one request on a hosted actor and sends its replies: Emit* Warn* then Done or Error.
fn serve(a: &mut Hosted, s: InSample) -> Result<(), IpcError> {
    let h = *s.user_header();
    // A Step's sample moves into its decoded payload (the pixels are not copied, see
    // `Duplex::decode`); other kinds read it in place.
    let mut sample = Some(s);
    let mut emitted: Vec<Emitted> = Vec::new();
    let mut warnings: Vec<String> = Vec::new();
    let mut done = WireHeader::new(wire::REP_DONE, h.call);
    let mut done_body: Vec<u8> = Vec::new();
    let result: Result<(), ActorError> = {
        let mut ctx = Ctx::new(
            &a.id,
            a.factory.outputs,
            &mut emitted,
            &mut a.rng,
            &mut warnings,
        );
        match h.kind {
            wire::REQ_START => a.actor.start(&mut ctx),
            wire::REQ_POLL => a
                .actor
                .poll(&mut ctx)
                .map(|more| done.port = u32::from(more)),
            wire::REQ_STEP => match a.factory.inputs.get(h.port as usize) {
                None => Err(ActorError::failed(format!(
                    "step on input port index {} (the type has {})",
                    h.port,
                    a.factory.inputs.len()
                ))),
                Some(port) => match sample.take().map(|s| a.chan.decode(s)) {
                    None => Err(ActorError::failed("step without its sample")),
                    Some(Err(e)) => Err(ActorError::input(port.name, e)),
                    Some(Ok(payload)) => {
                        let msg = Message {
                            meta: Meta {
                                seq: h.seq,
                                frame: h.frame,
                                stamp_ns: h.stamp_ns,
                            },
                            payload,
                        };
                        a.actor.step(port.name, &msg, &mut ctx)
                    }
                },
            },
            wire::REQ_FLUSH => a.actor.flush(&mut ctx),
            wire::REQ_STOP => a.actor.stop(&mut ctx),
            wire::REQ_SNAPSHOT => a.actor.snapshot().map(|state| done_body = state),
            wire::REQ_RESTORE => match &sample {
                Some(s) => a.actor.restore(s.payload()),
                None => Err(ActorError::failed("restore without its sample")),
            },
            k => Err(ActorError::failed(format!("unknown request kind {k}"))),
        }
    };
    drop(sample);
    for e in &emitted {
        let mut eh = WireHeader::new(wire::REP_EMIT, h.call);
        eh.port = u32::try_from(e.port).map_err(|_| IpcError::Protocol("port index".into()))?;
        eh.frame = e.frame;
        eh.stamp_ns = e.stamp_ns;
        a.chan.send_payload(eh, &e.payload)?;
    }
    // Release what the call emitted before Done, so that when the proxy sees Done this process
    // holds no arena slot for the call's messages any more.
    drop(emitted);
    for w in &warnings {
        a.chan
            .send_raw(WireHeader::new(wire::REP_WARN, h.call), w.as_bytes())?;
    }
    done.flags = wire::DONE_HOOKS
        | if a.actor.awaiting_feedback() {
            wire::DONE_AWAITING_FEEDBACK
        } else {
            0
        };
    match result {
        Ok(()) => a.chan.send_raw(done, &done_body)?,
        Err(e) => a.chan.send_raw(
            WireHeader::new(wire::REP_ERROR, h.call),
            e.to_string().as_bytes(),
        )?,
    };
    Ok(())
}
