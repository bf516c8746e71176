//! The proxy side: [`IceoryxHost`] starts hosting processes and returns proxy actors.

use std::cell::Cell;
use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, Weak};
use std::time::{Duration, Instant};

use hislam_msgs::{Message, Payload};
use iceoryx2::node::Node;

use super::IpcError;
use super::arena::{ARENA_ENV, Arena, ArenaAlloc};
use super::chan::{Backoff, Duplex, InSample, SPIN_ENV, Svc, node, spin};
use super::host::HostArgs;
use super::wire::{self, BuildSpec, Names, WireHeader};
use crate::actor::{Actor, ActorError, Ctx, PortSpec, RemoteHost, RemoteSpawn};

/// Environment variable: `off` disables the blob arena of every [`IceoryxHost`] created in this
/// process (payload bytes are then copied into each sample, as with peers without the arena).
pub const ARENA_OFF_ENV: &str = "HISLAM_IPC_ARENA";

/// Distinguishes the service prefixes of several hosts in one process.
static HOST_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Starts actor-hosting child processes and hands out proxies ([`RemoteHost`]).
///
/// Each distinct `process` name gets one child OS process, started on the first spawn for that
/// name and shared by all its actors; it is shut down (and, if it does not exit within 1 s,
/// killed) and reaped when the last proxy of that process is dropped.
pub struct IceoryxHost {
    host_exe: PathBuf,
    prefix: String,
    /// Longest wait for one call's completion; `None`: wait as long as the child lives.
    call_timeout: Option<Duration>,
    /// Longest wait for a new child to report ready, and for a build.
    start_timeout: Duration,
    processes: Mutex<BTreeMap<String, Weak<HostProcess>>>,
    /// The blob arena shared with every host started (`None`: disabled or unavailable; large
    /// payloads are then copied into each sample).
    arena: Option<Arc<Arena>>,
    /// The arena as this process's [`hislam_msgs::BlobAlloc`] (registered weakly while this
    /// host lives), so that producers in the runner write large outputs straight into it.
    alloc: Option<Arc<dyn hislam_msgs::BlobAlloc>>,
}

impl IceoryxHost {
    /// A host that starts `<host_exe> actor-host ...` children. The service prefix is unique per
    /// run: `hislam/<pid>-<counter>`. It shares a blob arena with its children unless
    /// [`ARENA_OFF_ENV`] is `off` (see [`IceoryxHost::with_arena`]).
    pub fn new(host_exe: impl Into<PathBuf>) -> IceoryxHost {
        let n = HOST_COUNTER.fetch_add(1, Ordering::Relaxed);
        IceoryxHost {
            host_exe: host_exe.into(),
            prefix: format!("hislam/{}-{n}", std::process::id()),
            call_timeout: None,
            start_timeout: Duration::from_secs(10),
            processes: Mutex::new(BTreeMap::new()),
            arena: None,
            alloc: None,
        }
        .with_arena(
            std::env::var(ARENA_OFF_ENV)
                .ok()
                .is_none_or(|v| v.trim() != "off"),
        )
    }

    /// Turns the blob arena off (`false`): every payload's bytes are then copied into its sample,
    /// as with hosts that do not map the arena. For benchmarks and tests of that path.
    pub fn with_arena(mut self, on: bool) -> IceoryxHost {
        if !on {
            self.arena = None;
            self.alloc = None;
        } else if self.arena.is_none() {
            // An arena that cannot be created (no memfd) only costs copies.
            self.arena = Arena::create().ok().map(Arc::new);
            if let Some(a) = &self.arena {
                let alloc: Arc<dyn hislam_msgs::BlobAlloc> = Arc::new(ArenaAlloc(Arc::clone(a)));
                hislam_msgs::set_blob_alloc(Some(Arc::downgrade(&alloc)));
                self.alloc = Some(alloc);
            }
        }
        self
    }

    /// Whether this host shares a blob arena with its children.
    pub fn has_arena(&self) -> bool {
        self.arena.is_some()
    }

    /// Slots of the blob arena currently held by some process (0 without an arena): large
    /// payloads passed by reference and still alive somewhere.
    pub fn arena_slots_in_use(&self) -> usize {
        self.arena.as_ref().map_or(0, |a| a.in_use())
    }

    /// Limits the wait for each call's reply (default: no limit; a dead child is always noticed).
    pub fn with_call_timeout(mut self, timeout: Option<Duration>) -> IceoryxHost {
        self.call_timeout = timeout;
        self
    }

    /// Limits the wait for a child to start and build an actor (default 10 s).
    pub fn with_start_timeout(mut self, timeout: Duration) -> IceoryxHost {
        self.start_timeout = timeout;
        self
    }

    /// The service-name prefix of this host's services.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The OS process id of the child hosting `process`, while it is running.
    pub fn child_pid(&self, process: &str) -> Option<u32> {
        let procs = self.processes.lock().ok()?;
        procs.get(process)?.upgrade().map(|p| p.pid)
    }

    /// The child hosting process `name`, started on first use with `exe` (`None`: this host's
    /// `host_exe`); a running child is shared whatever `exe` later spawns name.
    fn process(
        &self,
        name: &str,
        actor: &str,
        exe: Option<&Path>,
    ) -> Result<Arc<HostProcess>, IpcError> {
        let mut procs = self.processes.lock().map_err(|_| IpcError::Poisoned)?;
        if let Some(p) = procs.get(name).and_then(Weak::upgrade) {
            return Ok(p);
        }
        let exe = exe.unwrap_or(&self.host_exe);
        let p = Arc::new(HostProcess::start(self, exe, name, actor)?);
        procs.insert(name.to_string(), Arc::downgrade(&p));
        Ok(p)
    }
}

impl std::fmt::Debug for IceoryxHost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IceoryxHost")
            .field("host_exe", &self.host_exe)
            .field("prefix", &self.prefix)
            .finish_non_exhaustive()
    }
}

fn path_str(p: &Path, what: &str) -> Result<String, ActorError> {
    p.to_str()
        .map(str::to_string)
        .ok_or_else(|| ActorError::failed(format!("{what} `{}` is not UTF-8", p.display())))
}

impl RemoteHost for IceoryxHost {
    fn spawn(&self, request: &RemoteSpawn) -> Result<Box<dyn Actor>, ActorError> {
        let process = self.process(request.process, request.actor_id, request.host)?;
        let spec = BuildSpec {
            actor_id: request.actor_id.to_string(),
            type_name: request.type_name.to_string(),
            params_toml: toml::to_string(request.params)
                .map_err(|e| ActorError::failed(format!("params: {e}")))?,
            seed: request.seed,
            graph_dir: path_str(&request.build.graph_dir, "graph directory")?,
            input: request
                .build
                .input
                .as_deref()
                .map(|p| path_str(p, "input"))
                .transpose()?,
            out_dir: request
                .build
                .out_dir
                .as_deref()
                .map(|p| path_str(p, "output directory"))
                .transpose()?,
            replay: request.build.replay,
        };
        let chan = {
            let node = process.node.lock().map_err(|_| IpcError::Poisoned)?;
            Duplex::new(
                &node,
                &process.names.actor_req(request.actor_id),
                &process.names.actor_rep(request.actor_id),
                true,
                || true,
            )?
            .with_arena(self.arena.clone())
        };
        chan.set_send_refs(process.maps_arena);
        process.control_call(request.actor_id, wire::CTL_BUILD, &spec, self.start_timeout)?;
        Ok(Box::new(Proxy {
            chan,
            call: Cell::new(0),
            hooks: Cell::new(false),
            awaiting: Cell::new(false),
            actor_id: request.actor_id.to_string(),
            inputs: request.factory.inputs,
            outputs: request.factory.outputs,
            timeout: self.call_timeout,
            process,
        }))
    }
}

struct Control {
    chan: Duplex,
    call: u64,
}

/// One child OS process hosting actors.
struct HostProcess {
    name: String,
    names: Names,
    pid: u32,
    control: Mutex<Control>,
    child: Mutex<Child>,
    node: Mutex<Node<Svc>>,
    /// The child mapped the blob arena (its Ready carried [`wire::READY_ARENA`]).
    maps_arena: bool,
}

fn describe(status: ExitStatus) -> String {
    if let Some(sig) = status.signal() {
        let name = match sig {
            6 => " (SIGABRT)",
            9 => " (SIGKILL)",
            11 => " (SIGSEGV)",
            15 => " (SIGTERM)",
            _ => "",
        };
        format!("killed by signal {sig}{name}")
    } else if let Some(code) = status.code() {
        format!("exited with status {code}")
    } else {
        status.to_string()
    }
}

impl HostProcess {
    /// Starts the child for process `name` (on behalf of actor `actor`, for error messages).
    fn start(
        host: &IceoryxHost,
        exe: &Path,
        name: &str,
        actor: &str,
    ) -> Result<HostProcess, IpcError> {
        let node = node()?;
        // Remove what crashed or killed runs left behind (their nodes are dead).
        let _ = node.try_cleanup_dead_nodes();
        let names = Names::new(&host.prefix, name);
        let control = Duplex::new(
            &node,
            &names.control_req(),
            &names.control_rep(),
            true,
            || true,
        )?;
        let args = HostArgs {
            process: name.to_string(),
            service: host.prefix.clone(),
            parent: Some(std::process::id()),
        };
        let mut cmd = Command::new(exe);
        cmd.arg("actor-host")
            .args(args.to_args())
            .env(SPIN_ENV, spin().as_micros().to_string())
            .stdin(Stdio::null());
        if let Some(arena) = &host.arena {
            let fd = arena.fd();
            cmd.env(ARENA_ENV, fd.to_string());
            // SAFETY: the closure runs in the forked child before exec and only calls fcntl
            // (async-signal-safe) to let this one descriptor survive the exec.
            unsafe {
                std::os::unix::process::CommandExt::pre_exec(&mut cmd, move || {
                    if libc::fcntl(fd, libc::F_SETFD, 0) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
        } else {
            cmd.env_remove(ARENA_ENV);
        }
        let child = cmd.spawn().map_err(|source| IpcError::Spawn {
            exe: exe.to_path_buf(),
            source,
        })?;
        let mut p = HostProcess {
            name: name.to_string(),
            names,
            pid: child.id(),
            control: Mutex::new(Control {
                chan: control,
                call: 0,
            }),
            child: Mutex::new(child),
            node: Mutex::new(node),
            maps_arena: false,
        };
        let ready = {
            let c = p.control.lock().map_err(|_| IpcError::Poisoned)?;
            let (h, _) = p.await_done(&c.chan, 0, actor, Some(host.start_timeout), |_| {
                Err(IpcError::Protocol("unexpected reply before ready".into()))
            })?;
            if h.kind != wire::CTL_READY {
                return Err(IpcError::Protocol(format!(
                    "host `{name}` sent kind {} instead of Ready",
                    h.kind
                )));
            }
            h
        };
        p.maps_arena = host.arena.is_some() && ready.flags & wire::READY_ARENA != 0;
        Ok(p)
    }

    /// The child's exit status, if it has exited.
    fn exited(&self) -> Result<Option<String>, IpcError> {
        let mut child = self.lock_child()?;
        match child.try_wait() {
            Ok(Some(status)) => Ok(Some(describe(status))),
            Ok(None) => Ok(None),
            Err(e) => Ok(Some(format!("cannot query its status: {e}"))),
        }
    }

    fn lock_child(&self) -> Result<MutexGuard<'_, Child>, IpcError> {
        self.child.lock().map_err(|_| IpcError::Poisoned)
    }

    fn check_alive(&self, actor: &str) -> Result<(), IpcError> {
        match self.exited()? {
            Some(status) => Err(IpcError::Died {
                actor: actor.to_string(),
                process: self.name.clone(),
                status,
            }),
            None => Ok(()),
        }
    }

    /// Sends a control request and waits for its Done.
    fn control_call(
        &self,
        actor: &str,
        kind: u16,
        spec: &BuildSpec,
        timeout: Duration,
    ) -> Result<(), IpcError> {
        let mut c = self.control.lock().map_err(|_| IpcError::Poisoned)?;
        c.call += 1;
        let call = c.call;
        self.check_alive(actor)?;
        if c.chan.send_ser(WireHeader::new(kind, call), spec)? == 0 {
            self.check_alive(actor)?;
            return Err(IpcError::Protocol(format!(
                "host `{}` does not listen on `{}`",
                self.name, c.chan.out_name
            )));
        }
        self.await_done(&c.chan, call, actor, Some(timeout), |_| {
            Err(IpcError::Protocol("unexpected control reply".into()))
        })?;
        Ok(())
    }

    /// Waits for the Done (or Error) reply of call `call` on `chan`, handing every Emit/Warn
    /// sample of that call to `on_item` in arrival order (which may keep the sample alive). Returns the Done header and payload.
    /// Notices a dead child within about a millisecond.
    fn await_done(
        &self,
        chan: &Duplex,
        call: u64,
        actor: &str,
        timeout: Option<Duration>,
        mut on_item: impl FnMut(InSample) -> Result<(), IpcError>,
    ) -> Result<(WireHeader, Vec<u8>), IpcError> {
        let began = Instant::now();
        let mut backoff = Backoff::new();
        loop {
            if let Some(s) = chan.try_recv()? {
                backoff.reset();
                let h = *s.user_header();
                if h.call < call {
                    continue; // a late reply of an abandoned (timed-out) call
                }
                if h.call > call {
                    return Err(IpcError::Protocol(format!(
                        "reply to call {} while waiting for call {call}",
                        h.call
                    )));
                }
                match h.kind {
                    wire::REP_DONE | wire::CTL_READY => return Ok((h, s.payload().to_vec())),
                    wire::REP_ERROR => {
                        return Err(IpcError::Remote {
                            actor: actor.to_string(),
                            process: self.name.clone(),
                            message: String::from_utf8_lossy(s.payload()).into_owned(),
                        });
                    }
                    _ => on_item(s)?,
                }
                continue;
            }
            if backoff.wait(&chan.wake)? {
                self.check_alive(actor)?;
                if let Some(after) = timeout
                    && began.elapsed() > after
                {
                    return Err(IpcError::Timeout {
                        actor: actor.to_string(),
                        process: self.name.clone(),
                        after,
                    });
                }
            }
        }
    }
}

impl Drop for HostProcess {
    fn drop(&mut self) {
        // Ask politely, then kill; always reap, then remove what a killed child left behind.
        if let Ok(mut c) = self.control.lock() {
            c.call += 1;
            let _ = c
                .chan
                .send_raw(WireHeader::new(wire::CTL_SHUTDOWN, c.call), &[]);
        }
        let mut child = match self.child.lock() {
            Ok(c) => c,
            Err(poisoned) => poisoned.into_inner(),
        };
        let deadline = Instant::now() + Duration::from_secs(1);
        loop {
            match child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(1))
                }
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    break;
                }
            }
        }
        drop(child);
        if let Ok(node) = self.node.lock() {
            let _ = node.try_cleanup_dead_nodes();
        }
    }
}

/// The local stand-in of an actor hosted in another process.
struct Proxy {
    // Field order matters: the ports drop before the process (which reaps the child).
    chan: Duplex,
    call: Cell<u64>,
    /// From the last Done: the host understands Flush ([`wire::DONE_HOOKS`]) ...
    hooks: Cell<bool>,
    /// ... and its actor awaits feedback ([`wire::DONE_AWAITING_FEEDBACK`]).
    awaiting: Cell<bool>,
    actor_id: String,
    inputs: &'static [PortSpec],
    outputs: &'static [PortSpec],
    timeout: Option<Duration>,
    process: Arc<HostProcess>,
}

impl Proxy {
    /// Runs one remote call. Emitted messages and warnings go to `ctx` (in the order the actor
    /// produced them); returns the Done header and payload.
    fn call(
        &self,
        header: WireHeader,
        body: Body,
        mut ctx: Option<&mut Ctx>,
    ) -> Result<(WireHeader, Vec<u8>), ActorError> {
        let call = self.call.get() + 1;
        self.call.set(call);
        let mut header = header;
        header.call = call;
        let p = &self.process;
        p.check_alive(&self.actor_id)?;
        let reached = match body {
            Body::Empty => self.chan.send_raw(header, &[])?,
            Body::Raw(b) => self.chan.send_raw(header, b)?,
            Body::Payload(x) => self.chan.send_payload(header, x)?,
        };
        if reached == 0 {
            p.check_alive(&self.actor_id)?;
            return Err(IpcError::Protocol(format!(
                "actor `{}`: nobody listens on `{}`",
                self.actor_id, self.chan.out_name
            ))
            .into());
        }
        let outputs = self.outputs;
        let chan = &self.chan;
        let mut item_err: Option<ActorError> = None;
        let done = p.await_done(&self.chan, call, &self.actor_id, self.timeout, |s| {
            let h = *s.user_header();
            let Some(ctx) = ctx.as_deref_mut() else {
                return Err(IpcError::Protocol(format!(
                    "kind {} in reply to a call that emits nothing",
                    h.kind
                )));
            };
            match h.kind {
                wire::REP_EMIT => {
                    // Pixels stay in the sample (no copy), see `Duplex::decode`.
                    let payload = chan.decode(s).map_err(IpcError::Protocol)?;
                    let Some(port) = outputs.get(h.port as usize) else {
                        return Err(IpcError::Protocol(format!(
                            "emit on output port index {}",
                            h.port
                        )));
                    };
                    if let Err(e) = ctx.emit_at(port.name, h.frame, h.stamp_ns, payload)
                        && item_err.is_none()
                    {
                        item_err = Some(e);
                    }
                }
                wire::REP_WARN => ctx.warn(String::from_utf8_lossy(s.payload()).into_owned()),
                k => return Err(IpcError::Protocol(format!("unknown reply kind {k}"))),
            }
            Ok(())
        })?;
        // The hooks state travels in every Done (no extra round trip for `awaiting_feedback`).
        self.hooks.set(done.0.flags & wire::DONE_HOOKS != 0);
        self.awaiting
            .set(done.0.flags & wire::DONE_AWAITING_FEEDBACK != 0);
        match item_err {
            Some(e) => Err(e),
            None => Ok(done),
        }
    }
}

enum Body<'a> {
    Empty,
    Raw(&'a [u8]),
    Payload(&'a Payload),
}

impl Actor for Proxy {
    fn start(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.call(WireHeader::new(wire::REQ_START, 0), Body::Empty, Some(ctx))?;
        Ok(())
    }

    fn poll(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        let (h, _) = self.call(WireHeader::new(wire::REQ_POLL, 0), Body::Empty, Some(ctx))?;
        Ok(h.port != 0)
    }

    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Some(idx) = self.inputs.iter().position(|p| p.name == port) else {
            return Err(ActorError::input(
                port,
                "the actor type declares no such input",
            ));
        };
        let mut h = WireHeader::new(wire::REQ_STEP, 0);
        h.port = u32::try_from(idx).map_err(|_| ActorError::input(port, "port index"))?;
        h.frame = msg.meta.frame;
        h.stamp_ns = msg.meta.stamp_ns;
        h.seq = msg.meta.seq;
        self.call(h, Body::Payload(&msg.payload), Some(ctx))?;
        Ok(())
    }

    fn flush(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        // A peer that never declared the hooks (e.g. an external actor written before protocol
        // revision 3) has nothing to flush.
        if self.hooks.get() {
            self.call(WireHeader::new(wire::REQ_FLUSH, 0), Body::Empty, Some(ctx))?;
        }
        Ok(())
    }

    fn awaiting_feedback(&self) -> bool {
        self.awaiting.get()
    }

    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.call(WireHeader::new(wire::REQ_STOP, 0), Body::Empty, Some(ctx))?;
        Ok(())
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        let (_, state) = self.call(WireHeader::new(wire::REQ_SNAPSHOT, 0), Body::Empty, None)?;
        Ok(state)
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.call(
            WireHeader::new(wire::REQ_RESTORE, 0),
            Body::Raw(state),
            None,
        )?;
        Ok(())
    }
}
