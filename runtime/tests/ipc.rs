//! Cross-process actors over iceoryx2 (harness = false).
//!
//! This binary is both the test runner and the actor host: started as `ipc actor-host ...` by
//! [`IceoryxHost`] it serves the test actors below from its own registry.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use hislam_runtime::ipc::{HostArgs, IceoryxHost, host_main};
use hislam_runtime::msgs::{Camera, Frame, ImageRgb8, Message, Meta, MsgType, Payload};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, Emitted, ParamError, PortSpec, Registry,
    RemoteHost, RemoteSpawn, actor_rng, parse_params,
};
use rand::Rng;

// ---------------------------------------------------------------------------------------------
// Test actors

/// Adds seeded noise to each frame, emits it and a running pixel sum; warns every third frame.
struct Noise {
    gain: u8,
    count: u64,
    total: f64,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct NoiseParams {
    gain: u8,
}

const NOISE_IN: &[PortSpec] = &[
    PortSpec::required("frame", MsgType::Frame),
    PortSpec::optional("bias", MsgType::Scalar),
];
const NOISE_OUT: &[PortSpec] = &[
    PortSpec::required("frame", MsgType::Frame),
    PortSpec::required("sum", MsgType::Scalar),
];

impl Actor for Noise {
    fn start(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        ctx.emit_at("sum", 0, 0, Payload::Scalar(-1.0))
    }
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        match (&msg.payload, port) {
            (Payload::Scalar(b), "bias") => {
                if b.is_nan() {
                    return Err(ActorError::input("bias", "NaN bias"));
                }
                self.total += b;
                Ok(())
            }
            (Payload::Frame(f), "frame") => {
                let mut out = (**f).clone();
                for p in out.image.data.make_mut().iter_mut() {
                    *p = p.wrapping_add(ctx.rng().random_range(0..=self.gain));
                }
                self.total += out.image.data.iter().map(|&v| f64::from(v)).sum::<f64>();
                self.count += 1;
                if self.count.is_multiple_of(3) {
                    ctx.warn(format!("frame {}: third frame", msg.meta.frame));
                }
                ctx.emit("frame", &msg.meta, Payload::Frame(Arc::new(out)))?;
                ctx.emit("sum", &msg.meta, Payload::Scalar(self.total))
            }
            _ => Err(ActorError::input(port, "unexpected message")),
        }
    }
    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        ctx.emit_at("sum", self.count, 0, Payload::Scalar(self.total))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        let mut v = self.count.to_le_bytes().to_vec();
        v.extend_from_slice(&self.total.to_le_bytes());
        Ok(v)
    }
    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        if state.len() != 16 {
            return Err(ActorError::Snapshot(format!(
                "{} bytes, want 16",
                state.len()
            )));
        }
        let (a, b) = state.split_at(8);
        self.count = u64::from_le_bytes(a.try_into().map_err(ActorError::failed)?);
        self.total = f64::from_le_bytes(b.try_into().map_err(ActorError::failed)?);
        Ok(())
    }
}

/// Echoes each frame and emits 1.0 on `shared` when the input's pixels were borrowed from the
/// shared-memory sample (not copied), else 0.0.
struct EchoFrame;

const FRAME_IN: &[PortSpec] = &[PortSpec::required("in", MsgType::Frame)];
const ECHO_OUT: &[PortSpec] = &[
    PortSpec::required("out", MsgType::Frame),
    PortSpec::required("shared", MsgType::Scalar),
];

impl Actor for EchoFrame {
    fn step(&mut self, _port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::Frame(f) = &msg.payload else {
            return Err(ActorError::input("in", "not a frame"));
        };
        let shared = if f.image.data.is_shared() { 1.0 } else { 0.0 };
        ctx.emit("out", &msg.meta, msg.payload.clone())?;
        ctx.emit("shared", &msg.meta, Payload::Scalar(shared))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(vec![])
    }
    fn restore(&mut self, _: &[u8]) -> Result<(), ActorError> {
        Ok(())
    }
}

fn echo_frame_factory() -> ActorFactory {
    ActorFactory {
        type_name: "test.echo_frame",
        doc: "echoes frames, tells whether they were borrowed",
        inputs: FRAME_IN,
        outputs: ECHO_OUT,
        params_schema: schema,
        build: |_, _| Ok(Box::new(EchoFrame)),
    }
}

/// Sleeps `ms` milliseconds in each step (to be killed mid-call), then echoes.
struct Slow {
    ms: u64,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct SlowParams {
    ms: u64,
}

const SCALAR_IN: &[PortSpec] = &[PortSpec::required("in", MsgType::Scalar)];
const SCALAR_OUT: &[PortSpec] = &[PortSpec::required("out", MsgType::Scalar)];

impl Actor for Slow {
    fn step(&mut self, _port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        std::thread::sleep(Duration::from_millis(self.ms));
        ctx.emit("out", &msg.meta, msg.payload.clone())
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(vec![])
    }
    fn restore(&mut self, _: &[u8]) -> Result<(), ActorError> {
        Ok(())
    }
}

/// A source counting to `n`.
struct Count {
    n: u64,
    i: u64,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CountParams {
    n: u64,
}

impl Actor for Count {
    fn poll(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        if self.i >= self.n {
            return Ok(false);
        }
        ctx.emit_at(
            "out",
            self.i,
            self.i as i64 * 10,
            Payload::Scalar(self.i as f64),
        )?;
        self.i += 1;
        Ok(true)
    }
    fn step(&mut self, port: &str, _: &Message, _: &mut Ctx) -> Result<(), ActorError> {
        Err(ActorError::input(port, "a source has no inputs"))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Err(ActorError::Snapshot("count does not snapshot".into()))
    }
    fn restore(&mut self, _: &[u8]) -> Result<(), ActorError> {
        Ok(())
    }
}

fn schema() -> schemars::Schema {
    schemars::json_schema!({ "type": "object" })
}

fn noise_factory() -> ActorFactory {
    ActorFactory {
        type_name: "test.noise",
        doc: "adds seeded noise",
        inputs: NOISE_IN,
        outputs: NOISE_OUT,
        params_schema: schema,
        build: |t, _| {
            let p: NoiseParams = parse_params(t)?;
            Ok(Box::new(Noise {
                gain: p.gain,
                count: 0,
                total: 0.0,
            }))
        },
    }
}

/// Echoes depth maps (f32 buffers: the path of flow fields and inverse-depth grids).
struct EchoDepth;

const DEPTH_IN: &[PortSpec] = &[PortSpec::required("in", MsgType::Depth)];
const DEPTH_OUT: &[PortSpec] = &[PortSpec::required("out", MsgType::Depth)];

impl Actor for EchoDepth {
    fn step(&mut self, _port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        ctx.emit("out", &msg.meta, msg.payload.clone())
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(vec![])
    }
    fn restore(&mut self, _: &[u8]) -> Result<(), ActorError> {
        Ok(())
    }
}

fn echo_depth_factory() -> ActorFactory {
    ActorFactory {
        type_name: "test.echo_depth",
        doc: "echoes depth maps",
        inputs: DEPTH_IN,
        outputs: DEPTH_OUT,
        params_schema: schema,
        build: |_, _| Ok(Box::new(EchoDepth)),
    }
}

fn registry() -> Registry {
    let mut r = Registry::new();
    r.register(noise_factory());
    r.register(echo_frame_factory());
    r.register(echo_depth_factory());
    r.register(ActorFactory {
        type_name: "test.slow",
        doc: "sleeps",
        inputs: SCALAR_IN,
        outputs: SCALAR_OUT,
        params_schema: schema,
        build: |t, _| {
            let p: SlowParams = parse_params(t)?;
            Ok(Box::new(Slow { ms: p.ms }))
        },
    });
    r.register(ActorFactory {
        type_name: "test.count",
        doc: "counts",
        inputs: &[],
        outputs: SCALAR_OUT,
        params_schema: schema,
        build: |t, _| {
            let p: CountParams = parse_params(t)?;
            Ok(Box::new(Count { n: p.n, i: 0 }))
        },
    });
    r
}

/// A factory the parent knows but the host executable does not.
fn parent_only_factory() -> ActorFactory {
    ActorFactory {
        type_name: "test.parent_only",
        doc: "not in the host registry",
        inputs: SCALAR_IN,
        outputs: SCALAR_OUT,
        params_schema: schema,
        build: |_, _| Err(ParamError::new(None, "parent only")),
    }
}

/// The factory of the external example's `scale` actor (ports only; it only runs remotely).
fn scale_factory() -> ActorFactory {
    ActorFactory {
        type_name: "scale",
        doc: "multiplies scalars (examples/external_scale.rs)",
        inputs: SCALAR_IN,
        outputs: SCALAR_OUT,
        params_schema: schema,
        build: |_, _| {
            Err(ParamError::new(
                None,
                "runs in examples/external_scale only",
            ))
        },
    }
}

// ---------------------------------------------------------------------------------------------
// Helpers

fn table(s: &str) -> toml::Table {
    s.parse().expect("test params parse")
}

fn host() -> IceoryxHost {
    IceoryxHost::new(std::env::current_exe().expect("current exe"))
}

fn spawn(
    host: &IceoryxHost,
    factory: &ActorFactory,
    id: &str,
    process: &str,
    params: &toml::Table,
) -> Result<Box<dyn Actor>, ActorError> {
    host.spawn(&RemoteSpawn {
        actor_id: id,
        type_name: factory.type_name,
        process,
        host: None,
        params,
        factory,
        seed: 42,
        build: &BuildCtx::default(),
    })
}

/// Runs one call with a fresh context; returns (emitted encoded, warnings).
type Out = (Vec<(usize, u64, i64, Vec<u8>)>, Vec<String>);

fn run(
    id: &str,
    outputs: &[PortSpec],
    rng: &mut rand_chacha::ChaCha8Rng,
    f: impl FnOnce(&mut Ctx) -> Result<(), ActorError>,
) -> Result<Out, ActorError> {
    let mut emitted: Vec<Emitted> = Vec::new();
    let mut warnings = Vec::new();
    let mut ctx = Ctx::new(id, outputs, &mut emitted, rng, &mut warnings);
    f(&mut ctx)?;
    let enc = emitted
        .into_iter()
        .map(|e| {
            (
                e.port,
                e.frame,
                e.stamp_ns,
                e.payload.encode().expect("encode"),
            )
        })
        .collect();
    Ok((enc, warnings))
}

fn frame_msg(i: u64, w: u32, h: u32) -> Message {
    let data: Vec<u8> = (0..w * h * 3).map(|k| (k as u64 * 7 + i) as u8).collect();
    Message {
        meta: Meta {
            seq: i,
            frame: i,
            stamp_ns: 1_000_000 * i as i64,
        },
        payload: Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: w,
                height: h,
                data: data.into(),
            },
            camera: Camera {
                width: w,
                height: h,
                fx: 500.0,
                fy: 500.0,
                cx: w as f64 / 2.0,
                cy: h as f64 / 2.0,
                distortion: vec![],
            },
        })),
    }
}

fn scalar_msg(i: u64, v: f64) -> Message {
    Message {
        meta: Meta {
            seq: i,
            frame: i,
            stamp_ns: i as i64,
        },
        payload: Payload::Scalar(v),
    }
}

/// Services whose names start with `prefix` that still exist.
fn services_with_prefix(prefix: &str) -> Vec<String> {
    use iceoryx2::prelude::*;
    let mut names = Vec::new();
    let _ = ipc_threadsafe::Service::list(Config::global_config(), |s| {
        let n = s.static_details.name().to_string();
        if n.starts_with(prefix) {
            names.push(n);
        }
        CallbackProgression::Continue
    });
    names.sort();
    names
}

fn is_reaped(pid: u32) -> bool {
    // A zombie keeps its /proc entry until reaped.
    !PathBuf::from(format!("/proc/{pid}")).exists()
}

// ---------------------------------------------------------------------------------------------
// Tests

/// Same inputs, same bytes: a remote actor emits exactly what the same actor emits in-process,
/// including rng draws, warnings, start/stop messages, snapshot and restore.
fn remote_outputs_equal_local() {
    let f = noise_factory();
    let params = table("gain = 9");
    let host = host();
    let mut remote = spawn(&host, &f, "noise", "worker", &params).expect("spawn");
    let mut local = (f.build)(&params, &BuildCtx::default()).expect("build");
    let mut lrng = actor_rng(42, "noise");
    let mut rrng = actor_rng(0, "unused-by-the-proxy");
    let id = "noise";

    let l = run(id, f.outputs, &mut lrng, |c| local.start(c)).expect("local start");
    let r = run(id, f.outputs, &mut rrng, |c| remote.start(c)).expect("remote start");
    assert_eq!(l, r);
    for i in 0..5 {
        // Frames of the benchmark size on the first call, small ones after.
        let (w, h) = if i == 0 { (640, 480) } else { (32, 24) };
        let msg = frame_msg(i, w, h);
        let l = run(id, f.outputs, &mut lrng, |c| local.step("frame", &msg, c)).expect("local");
        let r = run(id, f.outputs, &mut rrng, |c| remote.step("frame", &msg, c)).expect("remote");
        assert_eq!(l.0.len(), 2);
        assert_eq!(l, r, "call {i}");
    }
    let snap = local.snapshot().expect("local snapshot");
    assert_eq!(snap, remote.snapshot().expect("remote snapshot"));
    // Diverge the remote state, then restore it from the local snapshot.
    let bias = scalar_msg(9, 1000.0);
    run(id, f.outputs, &mut rrng, |c| remote.step("bias", &bias, c)).expect("bias");
    assert_ne!(snap, remote.snapshot().expect("snapshot"));
    remote.restore(&snap).expect("restore");
    assert_eq!(snap, remote.snapshot().expect("snapshot"));
    assert!(remote.restore(&[1, 2, 3]).is_err());
    let l = run(id, f.outputs, &mut lrng, |c| local.stop(c)).expect("local stop");
    let r = run(id, f.outputs, &mut rrng, |c| remote.stop(c)).expect("remote stop");
    assert_eq!(l, r);
    // A remote actor error comes back as an error naming actor and process; the actor lives on.
    let nan = scalar_msg(10, f64::NAN);
    let e = run(id, f.outputs, &mut rrng, |c| remote.step("bias", &nan, c)).unwrap_err();
    let s = e.to_string();
    assert!(
        s.contains("NaN bias") && s.contains("noise") && s.contains("worker"),
        "{s}"
    );
    assert!(remote.snapshot().is_ok());
    // Unknown input port: refused locally.
    assert!(run(id, f.outputs, &mut rrng, |c| remote.step("nope", &nan, c)).is_err());
    let prefix = host.prefix().to_string();
    let pid = host.child_pid("worker").expect("running");
    drop(remote);
    drop(host);
    assert!(is_reaped(pid), "child {pid} not reaped");
    assert_eq!(services_with_prefix(&prefix), Vec::<String>::new());
}

/// Received frames borrow their pixels from the shared-memory sample on both sides (no copy on
/// receive); when the receiver holds too many samples, further frames are copied instead, with
/// the same content; releasing them makes borrowing resume.
/// (This is the path without the blob arena, as with peers that do not map it.)
fn frames_are_borrowed_not_copied() {
    let f = echo_frame_factory();
    let host = host().with_arena(false);
    assert!(!host.has_arena());
    let mut remote = spawn(&host, &f, "echo", "zc", &toml::Table::new()).expect("spawn");
    let mut rng = actor_rng(0, "echo");
    let mut step = |i: u64| -> (Payload, Payload) {
        let msg = frame_msg(i, 640, 480);
        let mut emitted: Vec<Emitted> = Vec::new();
        let mut warnings = Vec::new();
        let mut ctx = Ctx::new("echo", f.outputs, &mut emitted, &mut rng, &mut warnings);
        remote.step("in", &msg, &mut ctx).expect("step");
        assert_eq!(emitted.len(), 2);
        assert_eq!(emitted[0].payload, msg.payload, "frame {i}");
        let flag = emitted.pop().expect("flag").payload;
        (emitted.pop().expect("frame").payload, flag)
    };
    let is_shared = |p: &Payload| matches!(p, Payload::Frame(f) if f.image.data.is_shared());
    // Keep every echoed frame alive: the proxy's subscriber runs out of borrowable samples.
    let mut kept = Vec::new();
    for i in 0..12 {
        let (frame, flag) = step(i);
        // The host borrowed the request every time (it never keeps them).
        assert_eq!(flag, Payload::Scalar(1.0), "frame {i}");
        kept.push(frame);
    }
    let shared: Vec<bool> = kept.iter().map(is_shared).collect();
    let n_shared = shared.iter().filter(|&&s| s).count();
    assert!(shared[0], "{shared:?}");
    assert!((1..12).contains(&n_shared), "{shared:?}");
    assert!(shared.windows(2).all(|w| w[0] || !w[1]), "{shared:?}");
    for (i, p) in kept.iter().enumerate() {
        assert_eq!(*p, frame_msg(i as u64, 640, 480).payload, "frame {i}");
    }
    drop(kept);
    let (frame, _) = step(99);
    assert!(is_shared(&frame));
    // A borrowed frame outlives its proxy and host process.
    drop(remote);
    drop(host);
    assert_eq!(frame, frame_msg(99, 640, 480).payload);
}

/// With the blob arena (the default), frames cross processes as references to arena slots: the
/// runner's heap frame is copied into a slot once, the host borrows it, echoing it back sends
/// the same slot again (the pixels the runner gets back are at the address it sent from), and
/// forwarding a received frame copies nothing at all. When the slots of a size class are all
/// held, frames still arrive intact (copied into the sample). Dropping every frame frees every
/// slot.
fn arena_passes_frames_by_reference() {
    let f = echo_frame_factory();
    let host = host();
    assert!(host.has_arena());
    let mut remote = spawn(&host, &f, "echo", "arena", &toml::Table::new()).expect("spawn");
    let mut rng = actor_rng(0, "echo");
    let mut step = |msg: &Message| -> Payload {
        let mut emitted: Vec<Emitted> = Vec::new();
        let mut warnings = Vec::new();
        let mut ctx = Ctx::new("echo", f.outputs, &mut emitted, &mut rng, &mut warnings);
        remote.step("in", msg, &mut ctx).expect("step");
        assert_eq!(emitted.len(), 2);
        assert_eq!(emitted[0].payload, msg.payload);
        // The host saw a shared (not copied) frame.
        assert_eq!(emitted[1].payload, Payload::Scalar(1.0));
        emitted.swap_remove(0).payload
    };
    let pixels = |p: &Payload| match p {
        Payload::Frame(f) => f.image.data.clone(),
        _ => panic!("not a frame"),
    };
    let first = step(&frame_msg(1, 640, 480));
    let px = pixels(&first);
    assert!(px.is_shared());
    assert_eq!(
        host.arena_slots_in_use(),
        1,
        "one slot, held by the runner's copy"
    );
    // Forward the received frame: same slot, same address, no new slot.
    let msg = Message {
        meta: frame_msg(2, 1, 1).meta,
        payload: first.clone(),
    };
    let again = step(&msg);
    assert_eq!(pixels(&again).as_ptr(), px.as_ptr());
    assert_eq!(host.arena_slots_in_use(), 1);
    drop((first, again, px, msg));
    assert_eq!(host.arena_slots_in_use(), 0);
    // Hold more frames than a size class has slots (32 of 1 MiB).
    let kept: Vec<Payload> = (0..40).map(|i| step(&frame_msg(i, 640, 480))).collect();
    for (i, p) in kept.iter().enumerate() {
        assert_eq!(*p, frame_msg(i as u64, 640, 480).payload, "frame {i}");
    }
    assert_eq!(host.arena_slots_in_use(), 32);
    drop(kept);
    assert_eq!(host.arena_slots_in_use(), 0);
    // A frame outlives its proxy and host process (the mapping stays while the blob lives).
    let last = step(&frame_msg(77, 640, 480));
    drop(remote);
    drop(host);
    assert_eq!(last, frame_msg(77, 640, 480).payload);
}

/// f32 buffers (depth maps here; flow fields, targets and weights use the same `F32s` type)
/// cross by reference too: the echoed values are a view of the arena slot they were copied
/// into once, forwarding them again copies nothing, and small maps stay inline.
fn arena_passes_f32_buffers_by_reference() {
    use hislam_runtime::msgs::ImageF32;
    let f = echo_depth_factory();
    let host = host();
    let mut remote = spawn(&host, &f, "echo", "arena_f32", &toml::Table::new()).expect("spawn");
    let mut rng = actor_rng(0, "echo");
    let mut step = |p: &Payload| -> Payload {
        let mut emitted: Vec<Emitted> = Vec::new();
        let mut warnings = Vec::new();
        let mut ctx = Ctx::new("echo", f.outputs, &mut emitted, &mut rng, &mut warnings);
        let msg = Message {
            meta: frame_msg(0, 1, 1).meta,
            payload: p.clone(),
        };
        remote.step("in", &msg, &mut ctx).expect("step");
        assert_eq!(emitted.len(), 1);
        assert_eq!(emitted[0].payload, *p);
        emitted.swap_remove(0).payload
    };
    let depth = |w: u32, h: u32| {
        Payload::Depth(Arc::new(ImageF32 {
            width: w,
            height: h,
            data: (0..w * h).map(|i| i as f32 * 0.001 + 0.5).collect(),
        }))
    };
    let values = |p: &Payload| match p {
        Payload::Depth(d) => d.data.clone(),
        _ => panic!("not a depth map"),
    };
    let big = depth(640, 480);
    let back = step(&big);
    let v = values(&back);
    assert!(v.is_shared(), "the values are a view of an arena slot");
    assert_eq!(host.arena_slots_in_use(), 1);
    let again = step(&back);
    assert_eq!(
        values(&again).as_ptr(),
        v.as_ptr(),
        "forwarded without a copy"
    );
    let small = depth(10, 10);
    assert!(!values(&step(&small)).is_shared());
    drop((back, again, v));
    assert_eq!(host.arena_slots_in_use(), 0);
}

/// Actors with the same process name share one child; other names get their own.
fn processes_are_shared_by_name() {
    let host = host();
    let count = registry().get("test.count").copied().expect("count");
    let params = table("n = 3");
    let mut a = spawn(&host, &count, "a", "p1", &params).expect("a");
    let pid1 = host.child_pid("p1").expect("p1");
    let mut b = spawn(&host, &count, "b", "p1", &params).expect("b");
    assert_eq!(host.child_pid("p1"), Some(pid1));
    let mut c = spawn(&host, &count, "c", "p2", &params).expect("c");
    let pid2 = host.child_pid("p2").expect("p2");
    assert_ne!(pid1, pid2);
    let mut rng = actor_rng(1, "x");
    // Sources: poll until exhausted; interleave the actors.
    let mut seen = Vec::new();
    for actor in [&mut a, &mut b, &mut c] {
        loop {
            let mut more = false;
            let out = run("s", SCALAR_OUT, &mut rng, |ctx| {
                more = actor.poll(ctx)?;
                Ok(())
            })
            .expect("poll");
            seen.push(out.0.len());
            if !more {
                break;
            }
        }
    }
    assert_eq!(seen, [1, 1, 1, 0, 1, 1, 1, 0, 1, 1, 1, 0]);
    // The source's snapshot error comes through.
    let e = a.snapshot().unwrap_err().to_string();
    assert!(e.contains("count does not snapshot"), "{e}");
    drop((a, b));
    // p1 is gone once its last proxy is dropped; p2 still runs.
    assert!(host.child_pid("p1").is_none());
    assert!(is_reaped(pid1));
    assert_eq!(host.child_pid("p2"), Some(pid2));
    drop(c);
    assert!(is_reaped(pid2));
}

/// Two actors in one process, called from two threads at once, run in parallel (each hosted
/// actor has its own thread), and each gets its own outputs.
fn actors_in_one_process_run_in_parallel() {
    let host = host();
    let slow = registry().get("test.slow").copied().expect("slow");
    let a = spawn(&host, &slow, "s1", "shared", &table("ms = 400")).expect("s1");
    let b = spawn(&host, &slow, "s2", "shared", &table("ms = 400")).expect("s2");
    let t0 = Instant::now();
    let threads: Vec<_> = [(a, 1.0), (b, 2.0)]
        .into_iter()
        .map(|(mut actor, v)| {
            std::thread::spawn(move || {
                let mut rng = actor_rng(1, "s");
                let out = run("s", SCALAR_OUT, &mut rng, |c| {
                    actor.step("in", &scalar_msg(0, v), c)
                })
                .expect("step");
                (out, actor)
            })
        })
        .collect();
    let outs: Vec<_> = threads
        .into_iter()
        .map(|t| t.join().expect("join"))
        .collect();
    let took = t0.elapsed();
    assert!(
        took < Duration::from_millis(750),
        "took {took:?}: calls were serialised"
    );
    for ((out, _), v) in outs.iter().zip([1.0, 2.0]) {
        assert_eq!(out.0.len(), 1);
        assert_eq!(
            Payload::decode(&out.0[0].3).expect("decode"),
            Payload::Scalar(v)
        );
    }
}

/// Build errors in the child come back as spawn errors naming the actor.
fn build_errors_are_reported() {
    let host = host();
    let e = spawn(&host, &parent_only_factory(), "orphan", "p", &table(""))
        .err()
        .expect("unknown type must fail")
        .to_string();
    assert!(
        e.contains("orphan") && e.contains("test.parent_only"),
        "{e}"
    );
    let e = spawn(
        &host,
        &noise_factory(),
        "n",
        "p",
        &table("gain = 1\nbogus = 2"),
    )
    .err()
    .expect("bad params must fail")
    .to_string();
    assert!(e.contains("bogus") && e.contains("`n`"), "{e}");
    // The process still serves other actors.
    assert!(spawn(&host, &noise_factory(), "n2", "p", &table("gain = 1")).is_ok());
    let bad = IceoryxHost::new("/nonexistent/hislam-host");
    let e = spawn(&bad, &noise_factory(), "n", "p", &table("gain = 1"))
        .err()
        .expect("missing exe")
        .to_string();
    assert!(e.contains("/nonexistent/hislam-host"), "{e}");
    // An executable that does not speak the protocol: it exits, and spawn says so at once.
    let not_a_host = IceoryxHost::new("/bin/true");
    let t0 = Instant::now();
    let e = spawn(&not_a_host, &noise_factory(), "n", "p", &table("gain = 1"))
        .err()
        .expect("not a host")
        .to_string();
    assert!(
        e.contains("`n`") && e.contains("exited with status 0"),
        "{e}"
    );
    assert!(t0.elapsed() < Duration::from_secs(2));
    // A host whose parent is not the given pid refuses to run.
    let args = HostArgs {
        process: "p".into(),
        service: "hislam/test-orphan".into(),
        parent: Some(u32::MAX),
    };
    let e = host_main(args, &registry()).unwrap_err().to_string();
    assert!(e.contains("parent"), "{e}");
}

/// kill -9 of the child during a call: the proxy reports actor, process and signal promptly.
fn killed_child_is_reported() {
    let host = host();
    let slow = registry().get("test.slow").copied().expect("slow");
    let mut a = spawn(&host, &slow, "sleepy", "doomed", &table("ms = 3000")).expect("spawn");
    let pid = host.child_pid("doomed").expect("pid");
    let killer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(150));
        std::process::Command::new("kill")
            .args(["-9", &pid.to_string()])
            .status()
            .expect("kill")
    });
    let mut rng = actor_rng(1, "sleepy");
    let t0 = Instant::now();
    let e = run("sleepy", SCALAR_OUT, &mut rng, |c| {
        a.step("in", &scalar_msg(0, 1.0), c)
    })
    .unwrap_err()
    .to_string();
    let took = t0.elapsed();
    assert!(killer.join().expect("killer").success());
    assert!(
        e.contains("sleepy") && e.contains("doomed") && e.contains("signal 9"),
        "{e}"
    );
    assert!(took < Duration::from_millis(1500), "noticed after {took:?}");
    // Later calls fail at once with the same cause.
    let t0 = Instant::now();
    let e2 = a.snapshot().unwrap_err().to_string();
    assert!(e2.contains("signal 9"), "{e2}");
    assert!(t0.elapsed() < Duration::from_millis(100));
    let prefix = host.prefix().to_string();
    drop(a);
    drop(host);
    assert!(is_reaped(pid));
    assert_eq!(services_with_prefix(&prefix), Vec::<String>::new());
}

/// A call timeout bounds the wait even when the child lives.
fn call_timeout_is_enforced() {
    let host = host().with_call_timeout(Some(Duration::from_millis(100)));
    let slow = registry().get("test.slow").copied().expect("slow");
    let mut a = spawn(&host, &slow, "late", "p", &table("ms = 500")).expect("spawn");
    let mut rng = actor_rng(1, "late");
    let t0 = Instant::now();
    let e = run("late", SCALAR_OUT, &mut rng, |c| {
        a.step("in", &scalar_msg(0, 1.0), c)
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("no reply within") && e.contains("late"), "{e}");
    assert!(t0.elapsed() < Duration::from_millis(400));
}

/// The external actor (examples/external_scale.rs: iceoryx2 + hislam-msgs only, no runtime) runs
/// in a second OS process behind the ordinary proxy.
fn external_example_actor() {
    let exe = std::env::current_exe().expect("exe");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target dir");
    let example = dir.join("examples").join("external_scale");
    assert!(
        example.exists(),
        "{} is missing: build it with `cargo build -p hislam-runtime --example external_scale` \
         (plain `cargo test` builds it)",
        example.display()
    );
    check_scale_actor(IceoryxHost::new(&example));
}

/// The same actor in Python (examples/external_scale.py, iceoryx2's Python bindings only).
/// Runs when `python3 -c "import iceoryx2"` works; with `HISLAM_TEST_PYTHON=1` a missing Python
/// or binding is a failure instead of a skip.
fn external_python_actor() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = root.join("examples").join("external_scale.py");
    assert!(script.exists(), "{} is missing", script.display());
    let have = std::process::Command::new("python3")
        .args(["-c", "import iceoryx2"])
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !have {
        assert!(
            std::env::var("HISLAM_TEST_PYTHON").as_deref() != Ok("1"),
            "HISLAM_TEST_PYTHON=1 but `python3 -c 'import iceoryx2'` fails: \
             pip install iceoryx2==0.10.0"
        );
        println!("  skipped: python3 with the iceoryx2 bindings is not installed");
        return;
    }
    check_scale_actor(IceoryxHost::new(&script));
}

/// Drives the `scale` actor of the external examples through a proxy.
fn check_scale_actor(host: IceoryxHost) {
    let f = scale_factory();
    let mut a = spawn(&host, &f, "triple", "ext", &table("factor = 3.0")).expect("spawn");
    let mut rng = actor_rng(1, "triple");
    let mut got = Vec::new();
    for (i, v) in [1.0, -2.5, 1e10].into_iter().enumerate() {
        let out = run("triple", SCALAR_OUT, &mut rng, |c| {
            a.step("in", &scalar_msg(i as u64, v), c)
        })
        .expect("step");
        assert!(out.1.is_empty());
        for (port, frame, stamp, bytes) in out.0 {
            assert_eq!((port, frame, stamp), (0, i as u64, i as i64));
            got.push(Payload::decode(&bytes).expect("decode"));
        }
    }
    assert_eq!(
        got,
        [
            Payload::Scalar(3.0),
            Payload::Scalar(-7.5),
            Payload::Scalar(3e10)
        ]
    );
    // NaN: the example emits nothing and warns.
    let out = run("triple", SCALAR_OUT, &mut rng, |c| {
        a.step("in", &scalar_msg(3, f64::NAN), c)
    })
    .expect("nan step");
    assert!(out.0.is_empty());
    assert_eq!(out.1, ["frame 3: NaN input dropped"]);
    // Its state is the count of values scaled.
    assert_eq!(a.snapshot().expect("snapshot"), 3u64.to_le_bytes());
    let e = spawn(&host, &f, "bad", "ext", &table("factor = \"x\""))
        .err()
        .expect("bad params")
        .to_string();
    assert!(e.contains("factor"), "{e}");
    a.restore(&7u64.to_le_bytes()).expect("restore");
    assert_eq!(a.snapshot().expect("snapshot"), 7u64.to_le_bytes());
    assert!(a.restore(&[1]).is_err());
    let pid = host.child_pid("ext").expect("running");
    let prefix = host.prefix().to_string();
    drop(a);
    drop(host);
    assert!(is_reaped(pid));
    assert_eq!(services_with_prefix(&prefix), Vec::<String>::new());
}

/// Whether process `pid` has exited (gone, or a zombie nobody reaps: in containers pid 1 may not).
fn has_exited(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
    }
}

/// Runner mode of this binary for [`runner_killed_leaves_no_orphans`]: spawns one remote actor,
/// prints its host's pid and prefix, then waits to be killed.
fn orphan_runner() -> ! {
    let host = host();
    let f = noise_factory();
    let actor = spawn(&host, &f, "orphan", "left", &table("gain = 1"));
    match (&actor, host.child_pid("left")) {
        (Ok(_), Some(pid)) => println!("{pid} {}", host.prefix()),
        _ => println!("spawn failed"),
    }
    std::thread::sleep(Duration::from_secs(30));
    std::process::exit(3)
}

/// SIGKILL of the runner: its host notices the parent is gone and exits; the next runner's
/// start-up removes the services the killed runner left behind.
fn runner_killed_leaves_no_orphans() {
    use std::io::BufRead;
    let mut runner = std::process::Command::new(std::env::current_exe().expect("exe"))
        .arg("orphan-runner")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start runner");
    let mut line = String::new();
    std::io::BufReader::new(runner.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("read runner output");
    let mut it = line.split_whitespace();
    let pid: u32 = it.next().and_then(|p| p.parse().ok()).expect("host pid");
    let prefix = it.next().expect("prefix").to_string();
    runner.kill().expect("kill runner");
    runner.wait().expect("reap runner");
    let t0 = Instant::now();
    while !has_exited(pid) && t0.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(has_exited(pid), "host {pid} outlived its killed runner");
    // Whatever the killed runner left (iceoryx2 may already have removed it once the host's
    // node went away) is gone once a new runner has started a child (it cleans up dead nodes).
    let host = host();
    let _a = spawn(&host, &noise_factory(), "n", "p", &table("gain = 1")).expect("spawn");
    assert_eq!(services_with_prefix(&prefix), Vec::<String>::new());
}

fn host_args_parse() {
    let a = HostArgs::parse(&["--process", "p", "--service", "hislam/1-0", "--parent", "7"])
        .expect("parse");
    assert_eq!(a.parent, Some(7));
    assert_eq!(HostArgs::parse(&a.to_args()).expect("roundtrip"), a);
    for bad in [
        &["--process", "p"][..],
        &["--service", "s"][..],
        &["--process", "p", "--service", "s", "--parent", "x"][..],
        &["--process", "p", "--service", "s", "--bogus", "1"][..],
        &["--process"][..],
    ] {
        assert!(HostArgs::parse(bad).is_err(), "{bad:?}");
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("actor-host") {
        let code = match HostArgs::parse(&args[2..]).and_then(|a| host_main(a, &registry())) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("actor-host: {e}");
                2
            }
        };
        std::process::exit(code);
    }
    if args.get(1).map(String::as_str) == Some("orphan-runner") {
        orphan_runner();
    }
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let tests: &[(&str, fn())] = &[
        ("host_args_parse", host_args_parse),
        ("remote_outputs_equal_local", remote_outputs_equal_local),
        ("processes_are_shared_by_name", processes_are_shared_by_name),
        (
            "frames_are_borrowed_not_copied",
            frames_are_borrowed_not_copied,
        ),
        (
            "arena_passes_frames_by_reference",
            arena_passes_frames_by_reference,
        ),
        (
            "arena_passes_f32_buffers_by_reference",
            arena_passes_f32_buffers_by_reference,
        ),
        ("build_errors_are_reported", build_errors_are_reported),
        (
            "actors_in_one_process_run_in_parallel",
            actors_in_one_process_run_in_parallel,
        ),
        ("killed_child_is_reported", killed_child_is_reported),
        ("call_timeout_is_enforced", call_timeout_is_enforced),
        (
            "runner_killed_leaves_no_orphans",
            runner_killed_leaves_no_orphans,
        ),
        ("external_example_actor", external_example_actor),
        ("external_python_actor", external_python_actor),
    ];
    let filters: Vec<&String> = args[1..].iter().filter(|a| !a.starts_with('-')).collect();
    let mut failed = Vec::new();
    for (name, t) in tests {
        if !filters.is_empty() && !filters.iter().any(|f| name.contains(f.as_str())) {
            continue;
        }
        let t0 = Instant::now();
        let ok = std::panic::catch_unwind(t).is_ok();
        println!(
            "test {name} ... {} ({:.2} s)",
            if ok { "ok" } else { "FAILED" },
            t0.elapsed().as_secs_f64()
        );
        if !ok {
            failed.push(*name);
        }
    }
    if !failed.is_empty() {
        println!("failed: {failed:?}");
        std::process::exit(1);
    }
}
