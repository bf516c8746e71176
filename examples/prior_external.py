#!/usr/bin/env python3
"""A depth-prior actor for hislam in Python: copy this file, replace `depth_fn`, and run

    hislam run --graph examples/prior_external.toml --out out recordings/tum_fr1_rpy_150.mcap

It needs only numpy and iceoryx2's Python bindings (`pip install numpy iceoryx2==0.10.0`),
nothing from hislam: it implements the wire protocol (docs/wire-protocol.md, section "A prior
actor in Python") for actor type `prior.external`, whose contract is the frontend's
PriorRequest / PriorReply (msgs/src/lib.rs).

The graph places the actor in its own process and names this file as that process's host:

    [[actor]]
    id = "prior"
    type = "prior.external"
    process = "prior"                 # any name; the process is started once for it
    host = "prior_external.py"        # this file (executable), relative to the graph file
    params = {}                       # keys of PARAMS below

hislam then starts `prior_external.py actor-host --process prior --service S --parent PID`, and
for each keyframe sends a PriorRequest (frame index, RGB image, pinhole intrinsics); this file
calls `depth_fn` and answers with a PriorReply. The reply may have any resolution (hislam
resamples it to its coarse grid) and any of three kinds (below); pixels `<= 0` or not finite are
"unknown". The frontend aligns the prior to its map (docs/priors.md): metric depth with a fixed
scale (RGB-D mode), relative kinds with JDSA's 2x2 scale grid (`prior_align = "auto"`).

THE DEFAULT `depth_fn` IS A DEMO, NOT A MONOCULAR NETWORK: an inverse depth that grows from the
top of the image to the bottom (like a floor seen from above it), modulated a little by the
brightness. It is deterministic and cheap, so the tests and the benchmark (docs/benchmarks.md)
can run it; it carries no real depth information. Put Depth Anything, Metric3D, Omnidata, ...
here instead (anything that maps an image to a depth map).

Determinism: hislam runs are bit-identical, and `hislam replay --verify` compares outputs byte
for byte; keep `depth_fn` deterministic (a fixed seed, no data races, a deterministic GPU mode)
if you want that to hold with your prior.

Test hook: with PRIOR_EXTERNAL_EXIT_AFTER=K in the environment the process exits (status 3,
like a crash) on request K+1, after answering K; tests/prior_external.rs uses it to check how a
run fails when its prior process dies.
"""

import ctypes
import os
import struct
import sys
import tomllib

import iceoryx2 as iox2
import numpy as np

# =============================================================================================
# The part to edit.

# The actor's params (`params = { ... }` in the graph) with their defaults; a graph that sets a
# key not listed here, or a value of another type, is refused with an error naming the actor.
# Your `depth_fn` reads them from PARAMS (e.g. a model path). The demo has one.
PARAMS = {"brightness_gain": 0.2}


def depth_fn(image, fx, fy, cx, cy):
    """The prior of one keyframe.

    image: numpy array (H, W, 3), uint8, RGB, row-major; the keyframe as the tracker sees it
      (undistorted and resized). Read-only.
    fx, fy, cx, cy: its pinhole intrinsics in pixels (pixel centres at integer coordinates,
      u right, v down).

    Returns (depth, kind) or (depth, kind, extras):
      depth: numpy array (h, w), float32 (any h, w covering the whole image; hislam resamples).
      kind: "metric_depth" (metres along the optical axis), "relative_depth" (depth up to an
        unknown scale) or "relative_inverse_depth" (disparity up to scale, possibly a shift).
      extras (optional dict): "normals" (h, w, 3) float32 unit normals in the camera frame (x
        right, y down, z forward) pointing towards the camera; "confidence" (h, w) float32 in
        [0, 1]. Both on the grid of `depth`.

    Demo (not a network): inverse depth 1 + 0.5 (v - cy) / fy, floored at 0.1, times
    (1 - g/2 + g * grey level) with g = PARAMS["brightness_gain"].
    """
    h, w, _ = image.shape
    v = (np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    rows = np.maximum(np.float32(1.0) + np.float32(0.5) * v, np.float32(0.1))
    grey = image.astype(np.float32).mean(axis=2) / np.float32(255.0)
    g = np.float32(PARAMS["brightness_gain"])
    inv = rows[:, None] * (np.float32(1.0) - g / np.float32(2.0) + g * grey)
    return inv.astype(np.float32), "relative_inverse_depth"


# =============================================================================================
# The wire protocol (docs/wire-protocol.md). Nothing below needs editing.

KINDS = {"metric_depth": 0, "relative_depth": 1, "relative_inverse_depth": 2}  # PriorKind


class Header(ctypes.Structure):
    """The 48-byte user header of every sample (docs/wire-protocol.md, "Header")."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint16),
        ("kind", ctypes.c_uint16),
        ("call", ctypes.c_uint64),
        ("port", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("frame", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_int64),
        ("seq", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "HislamWireHeader"


MAGIC = int.from_bytes(b"HSLM", "little")
REQ_START, REQ_POLL, REQ_STEP, REQ_STOP, REQ_SNAPSHOT, REQ_RESTORE, REQ_FLUSH = 1, 2, 3, 4, 5, 6, 7
REP_EMIT, REP_WARN, REP_DONE, REP_ERROR = 16, 17, 18, 19
CTL_READY, CTL_BUILD, CTL_SHUTDOWN = 32, 33, 34
# Done flags bit 0: this host understands Flush. Bit 1 (awaiting feedback) is never set: the
# prior has no feedback input.
DONE_HOOKS = 1
PAYLOAD_PRIOR_REQUEST, PAYLOAD_PRIOR_REPLY = 17, 18  # postcard variant indices of Payload


class Reader:
    """Just enough of postcard (docs/wire-protocol.md, "Payload encoding") to read a BuildSpec
    and a PriorRequest."""

    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def take(self, n: int) -> memoryview:
        if self.pos + n > len(self.data):
            raise ValueError("payload too short")
        out = memoryview(self.data)[self.pos : self.pos + n]
        self.pos += n
        return out

    def varint(self) -> int:
        shift = value = 0
        while True:
            b = self.take(1)[0]
            value |= (b & 0x7F) << shift
            shift += 7
            if b < 0x80:
                return value

    def f64(self) -> float:
        return struct.unpack("<d", self.take(8))[0]

    def string(self) -> str:
        return bytes(self.take(self.varint())).decode()


def varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def decode_request(body: bytes):
    """PriorRequest: frame varint, ImageRgb8 (width, height varints, pixel bytes), Camera
    (width, height varints, fx, fy, cx, cy f64, distortion Vec<f64>, empty here)."""
    r = Reader(body)
    if r.varint() != PAYLOAD_PRIOR_REQUEST:
        raise ValueError("input `requests`: expected a PriorRequest")
    frame = r.varint()
    w, h = r.varint(), r.varint()
    n = r.varint()
    if n != w * h * 3:
        raise ValueError(f"frame {frame}: {n} pixel bytes for a {w}x{h} RGB image")
    image = np.frombuffer(r.take(n), dtype=np.uint8).reshape(h, w, 3)
    r.varint(), r.varint()  # the camera's size (that of the image)
    fx, fy, cx, cy = r.f64(), r.f64(), r.f64(), r.f64()
    return frame, image, (fx, fy, cx, cy)


def f32_vec(a) -> bytes:
    """A Vec<f32> / F32s: varint count, then little-endian f32 values."""
    a = np.ascontiguousarray(a, dtype="<f4").reshape(-1)
    return varint(a.size) + a.tobytes()


def encode_reply(frame: int, out) -> bytes:
    """PriorReply: frame varint, kind varint, ImageF32 depth (width, height varints, Vec<f32>),
    normals Vec<f32>, confidence Vec<f32>; after the Payload tag 18."""
    if not isinstance(out, tuple) or len(out) not in (2, 3):
        raise ValueError("depth_fn must return (depth, kind) or (depth, kind, extras)")
    depth, kind = np.asarray(out[0]), out[1]
    extras = out[2] if len(out) == 3 else {}
    if kind not in KINDS:
        raise ValueError(f"depth_fn returned kind {kind!r}; use one of {', '.join(KINDS)}")
    if depth.ndim != 2:
        raise ValueError(f"depth_fn returned depth of shape {depth.shape}; want (h, w)")
    h, w = depth.shape
    unknown = set(extras) - {"normals", "confidence"}
    if unknown:
        raise ValueError(f"depth_fn returned unknown extras {sorted(unknown)}")
    normals = np.asarray(extras.get("normals", np.zeros(0, np.float32)))
    confidence = np.asarray(extras.get("confidence", np.zeros(0, np.float32)))
    if normals.size not in (0, 3 * h * w) or confidence.size not in (0, h * w):
        raise ValueError("normals must be (h, w, 3) and confidence (h, w), on depth's grid")
    return b"".join(
        [
            varint(PAYLOAD_PRIOR_REPLY),
            varint(frame),
            varint(KINDS[kind]),
            varint(w),
            varint(h),
            f32_vec(depth),
            f32_vec(normals),
            f32_vec(confidence),
        ]
    )


class Ports:
    """One service pair: we publish on `send_to` and subscribe to `recv_from` (created by the
    runner), with the wake-up events of the same names."""

    def __init__(self, node, send_to: str, recv_from: str):
        def open_service(name):
            return (
                node.service_builder(iox2.ServiceName.new(name))
                .publish_subscribe(iox2.Slice[ctypes.c_uint8])
                .user_header(Header)
                .open()
            )

        self.out_service = open_service(send_to)
        self.in_service = open_service(recv_from)
        self.tx = (
            self.out_service.publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered)
            .create()
        )
        self.rx = self.in_service.subscriber_builder().buffer_size(8).create()
        # Wakes the runner waiting on `send_to`; we wait on `recv_from`'s event when idle.
        self.wake_service = node.service_builder(iox2.ServiceName.new(send_to)).event().open()
        self.wake = self.wake_service.notifier_builder().create()
        self.wait_service = node.service_builder(iox2.ServiceName.new(recv_from)).event().open()
        self.waiter = self.wait_service.listener_builder().create()

    def send(self, kind, call, body=b"", port=0, frame=0, stamp_ns=0, flags=0):
        sample = self.tx.loan_slice_uninit(len(body))
        header = Header(MAGIC, 1, kind, call, port, flags, frame, stamp_ns, 0)
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(Header))
        if body:
            ctypes.memmove(sample.payload_ptr, body, len(body))
        sample.assume_init().send()
        self.wake.notify()

    def receive(self):
        """Returns (header copy, payload bytes) or None."""
        sample = self.rx.receive()
        if sample is None:
            return None
        header = Header.from_buffer_copy(sample.user_header().contents)
        body = bytes(sample.payload().as_memory_view())
        sample.delete()
        if header.magic != MAGIC or header.version != 1:
            raise RuntimeError(f"bad header {header.magic:#x} v{header.version}")
        return header, body


def check_params(params: dict) -> None:
    for k, v in params.items():
        if k not in PARAMS:
            known = ", ".join(PARAMS) or "none"
            raise ValueError(f"param `{k}`: unknown parameter (known: {known})")
        want = type(PARAMS[k])
        if not (isinstance(v, want) or (want is float and isinstance(v, int))):
            raise ValueError(f"param `{k}`: expected {want.__name__}, found {type(v).__name__}")
    PARAMS.update(params)


class PriorActor:
    """One `prior.external` actor: stateless (its snapshot is empty), one reply per request."""

    def __init__(self, actor_id: str, ports: Ports):
        self.id, self.ports = actor_id, ports
        self.answered = 0
        exit_after = os.environ.get("PRIOR_EXTERNAL_EXIT_AFTER")
        self.exit_after = int(exit_after) if exit_after else None

    def serve(self, h, body) -> None:
        ports, call = self.ports, h.call
        if h.kind == REQ_STEP:
            if self.exit_after is not None and self.answered >= self.exit_after:
                os._exit(3)  # the test hook: die like a crashed process
            try:
                frame, image, (fx, fy, cx, cy) = decode_request(body)
                reply = encode_reply(frame, depth_fn(image, fx, fy, cx, cy))
            except Exception as e:  # a bad request or a failing depth_fn stops the run
                ports.send(REP_ERROR, call, f"frame {h.frame}: {type(e).__name__}: {e}".encode())
                return
            self.answered += 1
            ports.send(REP_EMIT, call, reply, 0, h.frame, h.stamp_ns)
            ports.send(REP_DONE, call, flags=DONE_HOOKS)
        elif h.kind == REQ_SNAPSHOT:
            ports.send(REP_DONE, call, b"", flags=DONE_HOOKS)  # no state
        elif h.kind == REQ_RESTORE:
            if body:
                why = f"prior.external holds no state, got {len(body)} bytes"
                ports.send(REP_ERROR, call, why.encode())
            else:
                ports.send(REP_DONE, call, flags=DONE_HOOKS)
        elif h.kind in (REQ_START, REQ_POLL, REQ_FLUSH, REQ_STOP):
            # Nothing to emit; Poll (never sent: the actor has an input) answers "exhausted".
            ports.send(REP_DONE, call, flags=DONE_HOOKS)
        else:
            ports.send(REP_ERROR, call, f"unknown request kind {h.kind}".encode())


def arg(flag):
    return sys.argv[sys.argv.index(flag) + 1] if flag in sys.argv else None


def main() -> int:
    if len(sys.argv) < 2 or sys.argv[1] != "actor-host":
        print(__doc__)
        return 2
    base = f"{arg('--service')}/{arg('--process')}"
    parent = int(arg("--parent")) if arg("--parent") else None
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = (
        iox2.NodeBuilder.new()
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    control = Ports(node, f"{base}/control/rep", f"{base}/control/req")
    control.send(CTL_READY, 0)  # flags 0: this host does not map the blob arena
    actors = []
    last = control  # whose wake-up event to wait on when idle
    timeout = iox2.Duration.from_millis(1)
    # Exit when the runner is gone (docs/wire-protocol.md, "Processes").
    while parent is None or os.getppid() == parent:
        busy = False
        got = control.receive()
        if got is not None:
            busy = True
            h, body = got
            if h.kind == CTL_BUILD:
                r = Reader(body)
                actor_id, type_name, params = r.string(), r.string(), r.string()
                try:
                    if type_name != "prior.external":
                        raise ValueError(f"type `{type_name}` unknown to prior_external.py")
                    check_params(tomllib.loads(params))
                    a = f"{base}/actor/{actor_id}"
                    actors.append(PriorActor(actor_id, Ports(node, f"{a}/rep", f"{a}/req")))
                except Exception as e:
                    control.send(REP_ERROR, h.call, f"actor `{actor_id}`: {e}".encode())
                    continue
                control.send(REP_DONE, h.call)
            elif h.kind == CTL_SHUTDOWN:
                control.send(REP_DONE, h.call)
                return 0
        for a in actors:
            got = a.ports.receive()
            if got is not None:
                busy, last = True, a.ports
                a.serve(*got)
        if not busy:
            # Block until the runner notifies (at most 1 ms, then check the parent again).
            last.waiter.timed_wait(timeout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
