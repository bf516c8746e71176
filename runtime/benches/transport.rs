//! Transport benchmark: per-hop latency and throughput of 640x480 RGB frames (`Payload::Frame`)
//! (a) in-process over crossbeam channels (Arc payload, the threaded executor's path) and
//! (b) across processes over iceoryx2 through the real proxy (`IceoryxHost`, a child OS process
//! hosting an echo actor): without the blob arena (one pixel copy per hop), with the arena and
//! heap frames (the runner copies into a slot, the echo goes back by reference), and with frames
//! built in the arena by their producer (no pixel copy; the row checks that the echoed pixels are
//! at the address they were sent from), with several wait strategies (spin-then-block, pure
//! event wait). All are ping-pong: a hop is half a round trip. Same-run baselines: a memcpy of
//! one frame ("one copy"), postcard encode + copying decode, postcard encode + `decode_shared`.
//! A small message (`Payload::Pose`, 65 bytes) shows the fixed per-hop overhead.
//!
//! Run: `cargo bench -p hislam-runtime --bench transport [-- FRAMES]` (default 2000 after 200
//! warm-up frames). This binary is also the actor host of (b) (`transport actor-host ...`).

use std::sync::Arc;
use std::time::{Duration, Instant};

use hislam_runtime::ipc::{HostArgs, IceoryxHost, host_main, set_spin};
use hislam_runtime::msgs::{
    Camera, Frame, ImageRgb8, MIN_SHARED, Message, Meta, MsgType, Payload, Pose, PoseStamped,
    SharedBytes,
};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, Emitted, PortSpec, Registry, RemoteHost,
    RemoteSpawn, actor_rng,
};

const W: u32 = 640;
const H: u32 = 480;
const WARMUP: usize = 200;

const IN: &[PortSpec] = &[PortSpec::required("in", MsgType::Frame)];
const OUT: &[PortSpec] = &[PortSpec::required("out", MsgType::Frame)];
const IN_POSE: &[PortSpec] = &[PortSpec::required("in", MsgType::Pose)];
const OUT_POSE: &[PortSpec] = &[PortSpec::required("out", MsgType::Pose)];

/// Emits every input message unchanged.
struct Echo;

impl Actor for Echo {
    fn step(&mut self, _: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        ctx.emit("out", &msg.meta, msg.payload.clone())
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(vec![])
    }
    fn restore(&mut self, _: &[u8]) -> Result<(), ActorError> {
        Ok(())
    }
}

fn echo_factory() -> ActorFactory {
    ActorFactory {
        type_name: "bench.echo",
        doc: "echoes frames",
        inputs: IN,
        outputs: OUT,
        params_schema: || schemars::json_schema!({ "type": "object" }),
        build: |_, _| Ok(Box::new(Echo)),
    }
}

fn echo_pose_factory() -> ActorFactory {
    ActorFactory {
        type_name: "bench.echo_pose",
        doc: "echoes poses",
        inputs: IN_POSE,
        outputs: OUT_POSE,
        params_schema: || schemars::json_schema!({ "type": "object" }),
        build: |_, _| Ok(Box::new(Echo)),
    }
}

fn pose(i: u64) -> Message {
    Message {
        meta: Meta {
            seq: i,
            frame: i,
            stamp_ns: i as i64 * 33_000_000,
        },
        payload: Payload::Pose(PoseStamped {
            stamp_s: i as f64 * 0.033,
            pose: Pose {
                t: [i as f64, 0.5, -0.25],
                ..Pose::IDENTITY
            },
        }),
    }
}

fn frame(i: u64) -> Message {
    let data: Vec<u8> = (0..(W * H * 3) as usize)
        .map(|k| (k as u64 ^ i) as u8)
        .collect();
    Message {
        meta: Meta {
            seq: i,
            frame: i,
            stamp_ns: i as i64 * 33_000_000,
        },
        payload: Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: W,
                height: H,
                data: data.into(),
            },
            camera: Camera {
                width: W,
                height: H,
                fx: 525.0,
                fy: 525.0,
                cx: 319.5,
                cy: 239.5,
                distortion: vec![],
            },
        })),
    }
}

struct Row {
    name: String,
    /// Per-hop times.
    hops: Vec<Duration>,
    /// Wall time of the measured loop.
    total: Duration,
    /// Hops made in `total`.
    n_hops: usize,
    /// Bytes that count for GB/s (pixels of a frame, wire bytes of a pose).
    bytes: usize,
}

fn pct(sorted: &[Duration], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

fn print(rows: &mut [Row]) {
    println!(
        "{:<58} {:>9} {:>9} {:>9} {:>11} {:>8}",
        "path (1 hop)", "p50 us", "p90 us", "p99 us", "msgs/s", "GB/s"
    );
    for r in rows.iter_mut() {
        r.hops.sort();
        let per_s = r.n_hops as f64 / r.total.as_secs_f64();
        println!(
            "{:<58} {:>9.2} {:>9.2} {:>9.2} {:>11.0} {:>8.3}",
            r.name,
            pct(&r.hops, 0.5),
            pct(&r.hops, 0.9),
            pct(&r.hops, 0.99),
            per_s,
            per_s * r.bytes as f64 / 1e9
        );
    }
}

fn bench_memcpy(n: usize, src: &[u8]) -> Row {
    let mut dst = vec![0u8; src.len()];
    let mut hops = Vec::with_capacity(n);
    let mut t0 = Instant::now();
    for i in 0..n + WARMUP {
        if i == WARMUP {
            t0 = Instant::now();
        }
        let t = Instant::now();
        dst.copy_from_slice(src);
        std::hint::black_box(&mut dst);
        if i >= WARMUP {
            hops.push(t.elapsed());
        }
    }
    let total = t0.elapsed();
    Row {
        name: "baseline: memcpy of the pixels (one copy)".into(),
        hops,
        total,
        n_hops: n,
        bytes: src.len(),
    }
}

/// Bytes of a reused buffer, as a decode source.
#[derive(Debug)]
struct Buf(Vec<u8>);

impl SharedBytes for Buf {
    fn bytes(&self) -> &[u8] {
        &self.0
    }
}

/// The codec work of a cross-process hop, without any transport: postcard-encode the frame into
/// a reused buffer (copy 1), then decode it into a fresh `Payload`: copying (`shared = false`,
/// copy 2: what a hop did before receive-side zero copy) or borrowing the pixels from the buffer
/// (`shared = true`: what a hop does now).
fn bench_codec(n: usize, msgs: &[Message], shared: bool, bytes: usize) -> Result<Row, String> {
    let mut buf: Vec<u8> = Vec::new();
    let mut hops = Vec::with_capacity(n);
    let mut t0 = Instant::now();
    for i in 0..n + WARMUP {
        if i == WARMUP {
            t0 = Instant::now();
        }
        let m = &msgs[i % msgs.len()];
        let t = Instant::now();
        buf.clear();
        postcard::to_io(&m.payload, &mut buf).map_err(|e| e.to_string())?;
        let dt = if shared {
            let src = Arc::new(Buf(std::mem::take(&mut buf)));
            let dyn_src: Arc<dyn SharedBytes> = src.clone();
            let back = Payload::decode_shared(&dyn_src).map_err(|e| e.to_string())?;
            let dt = t.elapsed();
            std::hint::black_box(&back);
            drop((back, dyn_src));
            // Take the buffer back for reuse (not timed).
            buf = Arc::try_unwrap(src).map(|b| b.0).unwrap_or_default();
            dt
        } else {
            let back = Payload::decode(&buf).map_err(|e| e.to_string())?;
            let dt = t.elapsed();
            std::hint::black_box(&back);
            dt
        };
        if i >= WARMUP {
            hops.push(dt);
        }
    }
    Ok(Row {
        name: if shared {
            "baseline: postcard encode + decode_shared (1 copy)".into()
        } else {
            "baseline: postcard encode + decode (2 copies)".into()
        },
        hops,
        total: t0.elapsed(),
        n_hops: n,
        bytes,
    })
}

fn bench_crossbeam(n: usize, msgs: &[Message], what: &str, bytes: usize) -> Row {
    let (to_tx, to_rx) = crossbeam_channel::bounded::<Message>(1);
    let (back_tx, back_rx) = crossbeam_channel::bounded::<Message>(1);
    let echo = std::thread::spawn(move || {
        while let Ok(m) = to_rx.recv() {
            if back_tx.send(m).is_err() {
                break;
            }
        }
    });
    let mut hops = Vec::with_capacity(n);
    let mut t0 = Instant::now();
    for i in 0..n + WARMUP {
        if i == WARMUP {
            t0 = Instant::now();
        }
        let m = msgs[i % msgs.len()].clone(); // Arc clone: no pixel copy
        let t = Instant::now();
        if to_tx.send(m).is_err() {
            break;
        }
        let back = back_rx.recv();
        let rtt = t.elapsed();
        std::hint::black_box(&back);
        if i >= WARMUP {
            hops.push(rtt / 2);
        }
    }
    let total = t0.elapsed();
    drop(to_tx);
    let _ = echo.join();
    Row {
        name: format!("(a) {what}: crossbeam, in-process"),
        hops,
        total,
        n_hops: 2 * n,
        bytes,
    }
}

/// How a cross-process row moves the frame's pixels.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Pixels {
    /// Blob arena off: every hop copies the pixels into the sample (peers without the arena).
    Copied,
    /// Arena on, the runner's frames on the heap: the runner -> host hop copies them into an
    /// arena slot, the host -> runner hop passes the slot by reference.
    Heap,
    /// Arena on, the frames built in the arena by their producer (`Blob::try_build`): both hops
    /// pass references, no pixel is copied.
    Arena,
}

/// Rebuilds `m` with its pixels written by `Blob::try_build` (into the arena when registered).
fn rebuilt(m: &Message) -> Result<Message, String> {
    let Payload::Frame(f) = &m.payload else {
        return Ok(m.clone());
    };
    let data = hislam_runtime::msgs::Blob::try_build(f.image.data.len(), |b| {
        b.copy_from_slice(&f.image.data);
        Ok::<(), String>(())
    })?;
    if !data.is_shared() {
        return Err("the frame was not built in the arena".into());
    }
    let mut fr = (**f).clone();
    fr.image.data = data;
    Ok(Message {
        meta: m.meta,
        payload: Payload::Frame(Arc::new(fr)),
    })
}

/// Ping-pong through the proxy with the wait loops spinning `spin` before they block.
fn bench_iceoryx(
    n: usize,
    msgs: &[Message],
    f: ActorFactory,
    spin: Duration,
    what: &str,
    bytes: usize,
    pixels: Pixels,
) -> Result<Row, String> {
    set_spin(spin);
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let host = IceoryxHost::new(exe).with_arena(pixels != Pixels::Copied);
    let built: Vec<Message>;
    let msgs = if pixels == Pixels::Arena {
        built = msgs.iter().map(rebuilt).collect::<Result<_, _>>()?;
        &built[..]
    } else {
        msgs
    };
    let params = toml::Table::new();
    let mut proxy = host
        .spawn(&RemoteSpawn {
            actor_id: "echo",
            type_name: f.type_name,
            process: "bench",
            host: None,
            params: &params,
            factory: &f,
            seed: 0,
            build: &BuildCtx::default(),
        })
        .map_err(|e| e.to_string())?;
    let mut rng = actor_rng(0, "echo");
    let mut emitted: Vec<Emitted> = Vec::with_capacity(1);
    let mut warnings = Vec::new();
    let mut hops = Vec::with_capacity(n);
    let mut t0 = Instant::now();
    for i in 0..n + WARMUP {
        if i == WARMUP {
            t0 = Instant::now();
        }
        let m = &msgs[i % msgs.len()];
        emitted.clear();
        let t = Instant::now();
        {
            let mut ctx = Ctx::new("echo", f.outputs, &mut emitted, &mut rng, &mut warnings);
            proxy.step("in", m, &mut ctx).map_err(|e| e.to_string())?;
        }
        let rtt = t.elapsed();
        if emitted.len() != 1 || emitted[0].payload != m.payload {
            return Err(format!("message {i}: echo differs"));
        }
        if let Payload::Frame(fr) = &emitted[0].payload
            && i >= WARMUP
            && !fr.image.data.is_shared()
        {
            return Err(format!("frame {i}: pixels were copied on receive"));
        }
        if let (Payload::Frame(a), Payload::Frame(b)) = (&emitted[0].payload, &m.payload)
            && pixels == Pixels::Arena
            && a.image.data.as_ptr() != b.image.data.as_ptr()
        {
            return Err(format!(
                "frame {i}: pixels moved (copied) on an arena round trip"
            ));
        }
        if i >= WARMUP {
            hops.push(rtt / 2);
        }
    }
    let total = t0.elapsed();
    let how = match pixels {
        Pixels::Copied if bytes < MIN_SHARED => "no blob",
        Pixels::Copied => "no arena (1 copy/hop)",
        Pixels::Heap => "arena, heap frames (1 copy/2 hops)",
        Pixels::Arena => "arena-built frames (0 copies)",
    };
    Ok(Row {
        name: format!("(b) {what}: iceoryx2, {how}, spin {} us", spin.as_micros()),
        hops,
        total,
        n_hops: 2 * n,
        bytes,
    })
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("actor-host") {
        let mut registry = Registry::new();
        registry.register(echo_factory());
        registry.register(echo_pose_factory());
        let code = match HostArgs::parse(&args[2..]).and_then(|a| host_main(a, &registry)) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("actor-host: {e}");
                2
            }
        };
        std::process::exit(code);
    }
    let n: usize = args
        .iter()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(2000);
    let msgs: Vec<Message> = (0..4).map(frame).collect();
    let poses: Vec<Message> = (0..4).map(pose).collect();
    let bytes = match &msgs[0].payload {
        Payload::Frame(f) => f.image.data.to_vec(),
        _ => Vec::new(),
    };
    let px = bytes.len();
    let wire_len = msgs[0].payload.encode().map(|v| v.len()).unwrap_or(0);
    let pose_len = poses[0].payload.encode().map(|v| v.len()).unwrap_or(0);
    println!(
        "transport: {n} messages after {WARMUP} warm-up, {} cores available, frame {wire_len} B \
         on the wire ({px} B pixels), pose {pose_len} B",
        std::thread::available_parallelism().map_or(0, |p| p.get()),
    );
    let us = Duration::from_micros;
    let mut rows = vec![bench_memcpy(n, &bytes)];
    let frame = "frame";
    let results = [
        bench_codec(n, &msgs, false, px),
        bench_codec(n, &msgs, true, px),
        Ok(bench_crossbeam(n, &msgs, frame, px)),
        bench_iceoryx(n, &msgs, echo_factory(), us(20), frame, px, Pixels::Copied),
        bench_iceoryx(n, &msgs, echo_factory(), us(20), frame, px, Pixels::Heap),
        bench_iceoryx(n, &msgs, echo_factory(), us(0), frame, px, Pixels::Arena),
        bench_iceoryx(n, &msgs, echo_factory(), us(20), frame, px, Pixels::Arena),
        bench_iceoryx(n, &msgs, echo_factory(), us(200), frame, px, Pixels::Arena),
        Ok(bench_crossbeam(n, &poses, "pose", pose_len)),
        bench_iceoryx(
            n,
            &poses,
            echo_pose_factory(),
            us(0),
            "pose",
            pose_len,
            Pixels::Copied,
        ),
        bench_iceoryx(
            n,
            &poses,
            echo_pose_factory(),
            us(20),
            "pose",
            pose_len,
            Pixels::Copied,
        ),
        bench_iceoryx(
            n,
            &poses,
            echo_pose_factory(),
            us(200),
            "pose",
            pose_len,
            Pixels::Copied,
        ),
    ];
    for r in results {
        match r {
            Ok(r) => rows.push(r),
            Err(e) => {
                eprintln!("transport benchmark failed: {e}");
                std::process::exit(1);
            }
        }
    }
    print(&mut rows);
    println!(
        "hop = half a ping-pong round trip; msgs/s = hops per second of the measured loop; \
         GB/s = msgs/s x {px} B of pixels (frames) or {pose_len} B (poses). Without the arena a \
         frame hop copies the pixels once (postcard into the loaned sample) and the receiver \
         borrows them; with it, pixels in an arena slot travel as a 24-byte reference."
    );
}
