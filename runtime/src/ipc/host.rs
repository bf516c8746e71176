//! The hosting side: `hislam actor-host`, the OS process that runs actors placed with
//! `process = "NAME"` and answers their proxies.

use std::path::PathBuf;

use hislam_msgs::{Message, Meta, Payload};
use rand_chacha::ChaCha8Rng;

use super::IpcError;
use super::chan::{Backoff, Duplex, InSample, Svc, Wake, node};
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
pub fn host_main(args: HostArgs, registry: &Registry) -> Result<(), IpcError> {
    let names = Names::new(&args.service, &args.process);
    let parent = args.parent;
    if !parent_alive(parent) {
        return Err(IpcError::ParentGone);
    }
    let node = node()?;
    let wake = Wake::new(&node, &names.host_wake(), false)?;
    let control = Duplex::new(
        &node,
        &names.control_rep(),
        &names.control_req(),
        false,
        &names.control_rep(),
        None,
        move || parent_alive(parent),
    )?;
    let reached = control.send_raw(WireHeader::new(wire::CTL_READY, 0), &[])?;
    if reached == 0 {
        return Err(IpcError::Protocol(
            "no proxy listens on the control service".into(),
        ));
    }
    let mut actors: Vec<Hosted> = Vec::new();
    let mut backoff = Backoff::new();
    loop {
        let mut busy = false;
        if let Some(s) = control.try_recv()? {
            busy = true;
            let h = *s.user_header();
            match h.kind {
                wire::CTL_BUILD => {
                    let built = build(&node, &names, registry, &s, parent);
                    drop(s);
                    match built {
                        Ok(a) => {
                            actors.push(a);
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
                    drop(actors);
                    control.send_raw(WireHeader::new(wire::REP_DONE, h.call), &[])?;
                    return Ok(());
                }
                k => return Err(IpcError::Protocol(format!("unknown control kind {k}"))),
            }
        }
        for a in &mut actors {
            if let Some(s) = a.chan.try_recv()? {
                busy = true;
                serve(a, s)?;
            }
        }
        if busy {
            backoff.reset();
        } else if backoff.wait(Some(&wake))? && !parent_alive(parent) {
            return Err(IpcError::ParentGone);
        }
    }
}

/// Builds the actor of a Build request; errors are returned as text for the reply.
fn build(
    node: &iceoryx2::node::Node<Svc>,
    names: &Names,
    registry: &Registry,
    s: &InSample,
    parent: Option<u32>,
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
    };
    let actor =
        (factory.build)(&params, &ctx).map_err(|e| format!("actor `{}`: {e}", spec.actor_id))?;
    let rep = names.actor_rep(&spec.actor_id);
    let chan = Duplex::new(
        node,
        &rep,
        &names.actor_req(&spec.actor_id),
        false,
        &rep,
        None,
        move || parent_alive(parent),
    )
    .map_err(|e| format!("actor `{}`: {e}", spec.actor_id))?;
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
                Some(port) => match Payload::decode(s.payload()) {
                    Err(e) => Err(ActorError::input(port.name, e)),
                    Ok(payload) => {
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
            wire::REQ_STOP => a.actor.stop(&mut ctx),
            wire::REQ_SNAPSHOT => a.actor.snapshot().map(|state| done_body = state),
            wire::REQ_RESTORE => a.actor.restore(s.payload()),
            k => Err(ActorError::failed(format!("unknown request kind {k}"))),
        }
    };
    drop(s);
    for e in &emitted {
        let mut eh = WireHeader::new(wire::REP_EMIT, h.call);
        eh.port = u32::try_from(e.port).map_err(|_| IpcError::Protocol("port index".into()))?;
        eh.frame = e.frame;
        eh.stamp_ns = e.stamp_ns;
        a.chan.send_ser(eh, &e.payload)?;
    }
    for w in &warnings {
        a.chan
            .send_raw(WireHeader::new(wire::REP_WARN, h.call), w.as_bytes())?;
    }
    match result {
        Ok(()) => a.chan.send_raw(done, &done_body)?,
        Err(e) => a.chan.send_raw(
            WireHeader::new(wire::REP_ERROR, h.call),
            e.to_string().as_bytes(),
        )?,
    };
    Ok(())
}
