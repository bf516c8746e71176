#!/usr/bin/env python3
"""The `scale` actor of examples/external_scale.rs, in Python, with the iceoryx2 Python bindings
(`pip install iceoryx2==0.10.0`) and nothing from hislam: it implements docs/wire-protocol.md.

Actor type `scale` (params: `factor`, a float): input port 0 `in` (Scalar), output port 0 `out`
(Scalar); each input x gives factor * x; a NaN input emits nothing and warns. Snapshot: the number
of values scaled (u64 little-endian).

Started by hislam's IceoryxHost as `external_scale.py actor-host --process P --service S
[--parent PID]`.
"""

import ctypes
import math
import os
import struct
import sys
import time
import tomllib

import iceoryx2 as iox2


class Header(ctypes.Structure):
    """The 48-byte user header (docs/wire-protocol.md, "Header")."""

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
REQ_STEP, REQ_SNAPSHOT, REQ_RESTORE = 3, 5, 6
REP_EMIT, REP_WARN, REP_DONE, REP_ERROR = 16, 17, 18, 19
CTL_READY, CTL_BUILD, CTL_SHUTDOWN = 32, 33, 34
PAYLOAD_SCALAR = 5  # postcard variant index of Payload::Scalar


class Reader:
    """Just enough of postcard to read a BuildSpec."""

    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def varint(self) -> int:
        shift = value = 0
        while True:
            b = self.data[self.pos]
            self.pos += 1
            value |= (b & 0x7F) << shift
            shift += 7
            if b < 0x80:
                return value

    def string(self) -> str:
        n = self.varint()
        s = self.data[self.pos : self.pos + n].decode()
        self.pos += n
        return s

    def option_string(self):
        tag = self.data[self.pos]
        self.pos += 1
        return self.string() if tag == 1 else None


class Ports:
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
        # Wakes the proxy waiting on `send_to` (the event service of the same name).
        self.wake_service = node.service_builder(iox2.ServiceName.new(send_to)).event().open()
        self.wake = self.wake_service.notifier_builder().create()

    def send(self, kind, call, body=b"", port=0, frame=0, stamp_ns=0):
        sample = self.tx.loan_slice_uninit(len(body))
        header = Header(MAGIC, 1, kind, call, port, 0, frame, stamp_ns, 0)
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


def arg(flag):
    return sys.argv[sys.argv.index(flag) + 1] if flag in sys.argv else None


def main() -> int:
    if len(sys.argv) < 2 or sys.argv[1] != "actor-host":
        print("usage: external_scale.py actor-host --process P --service S [--parent PID]")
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
    control.send(CTL_READY, 0)
    actors = []  # [factor, count, ports]
    idle = 0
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
                    if type_name != "scale":
                        raise ValueError(f"type `{type_name}` unknown to external_scale.py")
                    p = tomllib.loads(params)
                    if set(p) != {"factor"} or not isinstance(p["factor"], (int, float)):
                        raise ValueError("params: want exactly `factor` (a float)")
                except (ValueError, tomllib.TOMLDecodeError) as e:
                    control.send(REP_ERROR, h.call, f"actor `{actor_id}`: {e}".encode())
                    continue
                a = f"{base}/actor/{actor_id}"
                actors.append([float(p["factor"]), 0, Ports(node, f"{a}/rep", f"{a}/req")])
                control.send(REP_DONE, h.call)
            elif h.kind == CTL_SHUTDOWN:
                control.send(REP_DONE, h.call)
                return 0
        for a in actors:
            got = a[2].receive()
            if got is None:
                continue
            busy = True
            h, body = got
            ports = a[2]
            if h.kind == REQ_STEP:
                if len(body) != 9 or body[0] != PAYLOAD_SCALAR:
                    ports.send(REP_ERROR, h.call, b"input `in`: expected a Scalar")
                    continue
                (x,) = struct.unpack("<d", body[1:])
                if math.isnan(x):
                    ports.send(REP_WARN, h.call, f"frame {h.frame}: NaN input dropped".encode())
                else:
                    a[1] += 1
                    out = bytes([PAYLOAD_SCALAR]) + struct.pack("<d", a[0] * x)
                    ports.send(REP_EMIT, h.call, out, 0, h.frame, h.stamp_ns)
                ports.send(REP_DONE, h.call)
            elif h.kind == REQ_SNAPSHOT:
                ports.send(REP_DONE, h.call, struct.pack("<Q", a[1]))
            elif h.kind == REQ_RESTORE:
                if len(body) != 8:
                    ports.send(REP_ERROR, h.call, b"snapshot: want 8 bytes")
                else:
                    (a[1],) = struct.unpack("<Q", body)
                    ports.send(REP_DONE, h.call)
            else:  # Start, Poll (exhausted), Stop
                ports.send(REP_DONE, h.call)
        if busy:
            idle = 0
        else:
            idle += 1
            time.sleep(0 if idle < 100 else 0.0002)
    return 0


if __name__ == "__main__":
    sys.exit(main())
