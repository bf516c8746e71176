//! An actor written outside hislam's runtime: it speaks the wire protocol of
//! `docs/wire-protocol.md` using only iceoryx2, postcard/serde and the message types of
//! `hislam-msgs` (no `Actor` trait, no runtime code).
//!
//! Actor type `scale` (params: `factor`, a float): input port 0 `in` (Scalar), output port 0 `out`
//! (Scalar). Each input `x` gives `factor * x`; a NaN input emits nothing and sends a warning. Its
//! snapshot is the number of values scaled (u64, little-endian).
//!
//! Started by hislam's `IceoryxHost` as `external_scale actor-host --process P --service S
//! [--parent PID]`, exactly like `hislam actor-host`.

use std::time::Duration;

use hislam_msgs::Payload;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

/// The 48-byte header of every sample (docs/wire-protocol.md, "Header").
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[type_name("HislamWireHeader")]
#[repr(C)]
struct Header {
    magic: u32,
    version: u16,
    kind: u16,
    call: u64,
    port: u32,
    flags: u32,
    frame: u64,
    stamp_ns: i64,
    seq: u64,
}

const MAGIC: u32 = u32::from_le_bytes(*b"HSLM");
const REQ_STEP: u16 = 3;
const REQ_SNAPSHOT: u16 = 5;
const REQ_RESTORE: u16 = 6;
const REP_EMIT: u16 = 16;
const REP_WARN: u16 = 17;
const REP_DONE: u16 = 18;
const REP_ERROR: u16 = 19;
const CTL_READY: u16 = 32;
const CTL_BUILD: u16 = 33;
const CTL_SHUTDOWN: u16 = 34;

/// The Build request payload (postcard, fields in this order).
#[derive(serde::Deserialize)]
#[allow(dead_code)]
struct BuildSpec {
    actor_id: String,
    type_name: String,
    params_toml: String,
    seed: u64,
    graph_dir: String,
    input: Option<String>,
    out_dir: Option<String>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Params {
    factor: f64,
}

type Svc = ipc_threadsafe::Service;
type Pub = Publisher<Svc, [u8], Header>;
type Sub = Subscriber<Svc, [u8], Header>;
type Error = Box<dyn std::error::Error>;

type Notifier = iceoryx2::port::notifier::Notifier<Svc>;

struct Ports {
    tx: Pub,
    rx: Sub,
    /// Wakes the proxy waiting on `send_to` (the event service of the same name).
    wake: Notifier,
}

fn ports(node: &Node<Svc>, send_to: &str, recv_from: &str) -> Result<Ports, Error> {
    let wake = node
        .service_builder(&ServiceName::new(send_to)?)
        .event()
        .open()
        .map_err(|e| format!("open event `{send_to}`: {e:?}"))?
        .notifier_builder()
        .create()?;
    let open = |name: &str| {
        node.service_builder(&ServiceName::new(name)?)
            .publish_subscribe::<[u8]>()
            .user_header::<Header>()
            .open()
            .map_err(|e| format!("open `{name}`: {e:?}").into())
    };
    let out: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], Header> =
        open(send_to).map_err(|e: Error| e)?;
    let inp = open(recv_from).map_err(|e: Error| e)?;
    let tx = out
        .publisher_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()?;
    let rx = inp.subscriber_builder().buffer_size(8).create()?;
    Ok(Ports { tx, rx, wake })
}

fn send(
    p: &Ports,
    kind: u16,
    call: u64,
    port: u32,
    frame: u64,
    stamp_ns: i64,
    body: &[u8],
) -> Result<(), Error> {
    let mut s = p.tx.loan_slice_uninit(body.len())?;
    *s.user_header_mut() = Header {
        magic: MAGIC,
        version: 1,
        kind,
        call,
        port,
        frame,
        stamp_ns,
        ..Header::default()
    };
    s.write_from_slice(body).send()?;
    p.wake.notify()?;
    Ok(())
}

struct Scale {
    factor: f64,
    count: u64,
    ports: Ports,
}

fn main() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    if args.get(1).map(String::as_str) != Some("actor-host") {
        return Err(
            "usage: external_scale actor-host --process P --service S [--parent PID]".into(),
        );
    }
    let (Some(process), Some(service)) = (arg("--process"), arg("--service")) else {
        return Err("--process and --service are required".into());
    };
    let parent: Option<u32> = arg("--parent").map(|p| p.parse()).transpose()?;
    let parent_alive = || parent.is_none_or(|p| std::os::unix::process::parent_id() == p);
    let base = format!("{service}/{process}");
    set_log_level_from_env_or(LogLevel::Error);
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()?;
    let control = ports(
        &node,
        &format!("{base}/control/rep"),
        &format!("{base}/control/req"),
    )?;
    send(&control, CTL_READY, 0, 0, 0, 0, &[])?;
    let mut actors: Vec<Scale> = Vec::new();
    let mut idle = 0u32;
    while parent_alive() {
        let mut busy = false;
        if let Some(s) = control.rx.receive()? {
            busy = true;
            let h = *s.user_header();
            match h.kind {
                CTL_BUILD => {
                    let spec: BuildSpec = postcard::from_bytes(s.payload())?;
                    let built = if spec.type_name != "scale" {
                        Err(format!(
                            "type `{}` unknown to external_scale",
                            spec.type_name
                        ))
                    } else {
                        toml::from_str::<Params>(&spec.params_toml)
                            .map_err(|e| format!("actor `{}`: params: {e}", spec.actor_id))
                    };
                    match built {
                        Ok(p) => {
                            let a = format!("{base}/actor/{}", spec.actor_id);
                            let ports = ports(&node, &format!("{a}/rep"), &format!("{a}/req"))?;
                            actors.push(Scale {
                                factor: p.factor,
                                count: 0,
                                ports,
                            });
                            send(&control, REP_DONE, h.call, 0, 0, 0, &[])?;
                        }
                        Err(msg) => send(&control, REP_ERROR, h.call, 0, 0, 0, msg.as_bytes())?,
                    }
                }
                CTL_SHUTDOWN => {
                    send(&control, REP_DONE, h.call, 0, 0, 0, &[])?;
                    return Ok(());
                }
                k => return Err(format!("unknown control kind {k}").into()),
            }
        }
        for a in &mut actors {
            let Some(s) = a.ports.rx.receive()? else {
                continue;
            };
            busy = true;
            let h = *s.user_header();
            let tx = &a.ports;
            match h.kind {
                REQ_STEP => match Payload::decode(s.payload()) {
                    Ok(Payload::Scalar(x)) if x.is_nan() => {
                        let w = format!("frame {}: NaN input dropped", h.frame);
                        send(tx, REP_WARN, h.call, 0, 0, 0, w.as_bytes())?;
                        send(tx, REP_DONE, h.call, 0, 0, 0, &[])?;
                    }
                    Ok(Payload::Scalar(x)) => {
                        a.count += 1;
                        let out = Payload::Scalar(a.factor * x).encode()?;
                        send(tx, REP_EMIT, h.call, 0, h.frame, h.stamp_ns, &out)?;
                        send(tx, REP_DONE, h.call, 0, 0, 0, &[])?;
                    }
                    _ => send(
                        tx,
                        REP_ERROR,
                        h.call,
                        0,
                        0,
                        0,
                        b"input `in`: expected a Scalar",
                    )?,
                },
                REQ_SNAPSHOT => send(tx, REP_DONE, h.call, 0, 0, 0, &a.count.to_le_bytes())?,
                REQ_RESTORE => match <[u8; 8]>::try_from(s.payload()) {
                    Ok(b) => {
                        a.count = u64::from_le_bytes(b);
                        send(tx, REP_DONE, h.call, 0, 0, 0, &[])?;
                    }
                    Err(_) => send(tx, REP_ERROR, h.call, 0, 0, 0, b"snapshot: want 8 bytes")?,
                },
                // Start, Poll, Stop: nothing to do. (Done after Poll with port 0: no more output.)
                _ => send(tx, REP_DONE, h.call, 0, 0, 0, &[])?,
            }
        }
        if busy {
            idle = 0;
        } else {
            idle = idle.saturating_add(1);
            if idle < 100 {
                std::thread::yield_now();
            } else {
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    }
    Ok(())
}
