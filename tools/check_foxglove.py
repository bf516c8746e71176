#!/usr/bin/env python3
"""Checks, with the reference MCAP reader (PyPI `mcap`), that a hislam recording's Foxglove image
mirror channels are readable by other tools: the channels exist with the foxglove.* JSON schemas,
and every image message decodes (JSON, base64 data, a JPEG/PNG signature or rgb8 of the stated
size). Prints `ok: N CompressedImage, M RawImage` and exits 0; exits 1 with a reason otherwise,
and 77 when the `mcap` package is not installed (the Rust test then skips).

Usage: tools/check_foxglove.py RECORDING.mcap
"""
import base64
import json
import sys

try:
    from mcap.reader import make_reader
except ImportError:
    print("skip: the Python package `mcap` is not installed (pip install mcap)")
    sys.exit(77)


def fail(msg):
    print(f"error: {msg}")
    sys.exit(1)


def main(path):
    counts = {"foxglove.CompressedImage": 0, "foxglove.RawImage": 0}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if schema is None or schema.name not in counts:
                continue
            if schema.encoding != "jsonschema" or channel.message_encoding != "json":
                fail(f"{channel.topic}: schema {schema.encoding}, messages {channel.message_encoding}")
            json.loads(schema.data)
            m = json.loads(message.data)
            ts = m["timestamp"]
            if not (isinstance(ts["sec"], int) and 0 <= ts["nsec"] < 1_000_000_000):
                fail(f"{channel.topic}: bad timestamp {ts}")
            if ts["sec"] * 1_000_000_000 + ts["nsec"] != message.log_time:
                fail(f"{channel.topic}: timestamp {ts} != log time {message.log_time}")
            data = base64.b64decode(m["data"], validate=True)
            if schema.name == "foxglove.CompressedImage":
                magic = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG"}.get(m["format"])
                if magic is None or not data.startswith(magic):
                    fail(f"{channel.topic}: format {m['format']!r}, data starts {data[:4]!r}")
            else:
                if m["encoding"] != "rgb8" or m["step"] != 3 * m["width"]:
                    fail(f"{channel.topic}: encoding {m['encoding']}, step {m['step']}")
                if len(data) != m["step"] * m["height"]:
                    fail(f"{channel.topic}: {len(data)} bytes for {m['width']}x{m['height']}")
            counts[schema.name] += 1
    if counts["foxglove.CompressedImage"] + counts["foxglove.RawImage"] == 0:
        fail("no Foxglove image messages")
    print(f"ok: {counts['foxglove.CompressedImage']} CompressedImage, "
          f"{counts['foxglove.RawImage']} RawImage")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__)
        sys.exit(2)
    main(sys.argv[1])
