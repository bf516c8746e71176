#!/usr/bin/env python3
"""Checks, with the reference MCAP reader (PyPI `mcap`), that a hislam recording's Foxglove mirror
channels are readable by other tools:

- every mirror message validates (PyPI `jsonschema`) against Foxglove's own JSON schema of its
  type (from the npm package `@foxglove/schemas`, which `--setup` stores next to the venv), and
  against the schema the recording itself carries;
- CompressedImage: base64 data with a JPEG/PNG signature; RawImage: rgb8 of the stated size;
- FrameTransform: parent `world`, a unit quaternion, finite translation;
- PointCloud: frame `world`, x/y/z FLOAT32 (and red/green/blue/alpha UINT8) fields, data a whole
  number of points, every point finite and in front of its camera (z > 0 in the cloud's frame);
  an empty cloud withdraws a removed keyframe; the last cloud of each keyframe has the pose of that frame's FrameTransform (the trajectory
  passes through its keyframes' final estimates).

Prints `ok: N CompressedImage, M RawImage, T FrameTransform, P PointCloud (Q points, C coloured)`
and exits 0; exits 1 with a reason otherwise, and 77 when the packages or the Foxglove schemas
are missing (the Rust test then skips, unless HISLAM_TEST_FOXGLOVE_CHECK=1).

Usage: tools/check_foxglove.py [--schemas FILE] RECORDING.mcap
       tools/check_foxglove.py --setup VENV   (venv with the pinned packages + the schemas)
"""
import base64
import json
import math
import os
import struct
import subprocess
import sys
import tempfile

# Pinned versions of the setup.
PACKAGES = ["mcap==1.6.0", "jsonschema==4.26.0"]
SCHEMAS_NPM = "@foxglove/schemas@2.1.0"
SCHEMAS_FILE = "foxglove-schemas.json"
TYPES = ["CompressedImage", "RawImage", "FrameTransform", "PointCloud"]


def fail(msg):
    print(f"error: {msg}")
    sys.exit(1)


def skip(msg):
    print(f"skip: {msg}")
    sys.exit(77)


def setup(venv):
    """Creates VENV with PACKAGES and writes VENV/foxglove-schemas.json: the JSON schemas of
    TYPES as the npm package publishes them (npm pack, then node reads its jsonschema module)."""
    out = os.path.join(venv, SCHEMAS_FILE)
    py = os.path.join(venv, "bin", "python")
    if not os.path.isfile(py):
        subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    subprocess.run([py, "-m", "pip", "install", "-q", *PACKAGES], check=True)
    if not os.path.isfile(out):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run(["npm", "pack", "-q", SCHEMAS_NPM], cwd=tmp, check=True,
                           stdout=subprocess.DEVNULL)
            tgz = [f for f in os.listdir(tmp) if f.endswith(".tgz")][0]
            subprocess.run(["tar", "xzf", tgz], cwd=tmp, check=True)
            js = os.path.join(tmp, "package", "dist", "jsonschema", "index.js")
            names = json.dumps(TYPES)
            text = subprocess.run(
                ["node", "-e",
                 f"const s = require({json.dumps(js)}); const o = {{}};"
                 f" for (const n of {names}) o['foxglove.' + n] = s[n];"
                 " console.log(JSON.stringify(o));"],
                check=True, capture_output=True, text=True).stdout
        schemas = json.loads(text)
        missing = [n for n, s in schemas.items() if not s]
        if missing:
            fail(f"{SCHEMAS_NPM} has no JSON schema for {missing}")
        with open(out + ".tmp", "w") as f:
            json.dump(schemas, f)
        os.replace(out + ".tmp", out)
    print(f"ok: {venv} ({', '.join(PACKAGES)}, {SCHEMAS_NPM})")


def finite(*xs):
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


def check_cloud(topic, m):
    if m["frame_id"] != "world":
        fail(f"{topic}: frame {m['frame_id']!r}")
    fields = {f["name"]: (f["offset"], f["type"]) for f in m["fields"]}
    if [fields.get(c) for c in "xyz"] != [(0, 7), (4, 7), (8, 7)]:
        fail(f"{topic}: fields {m['fields']}")
    colour = "red" in fields
    if colour and [fields.get(c) for c in ("red", "green", "blue", "alpha")] != [
            (12, 1), (13, 1), (14, 1), (15, 1)]:
        fail(f"{topic}: colour fields {m['fields']}")
    stride = m["point_stride"]
    if stride != (16 if colour else 12):
        fail(f"{topic}: stride {stride}")
    data = base64.b64decode(m["data"], validate=True)
    if len(data) % stride:
        fail(f"{topic}: {len(data)} bytes is not a whole number of {stride}-byte points")
    n = len(data) // stride
    for i in range(n):
        x, y, z = struct.unpack_from("<3f", data, i * stride)
        if not (finite(x, y, z) and z > 0):
            fail(f"{topic}: point {i} = {(x, y, z)}")
    p, q = m["pose"]["position"], m["pose"]["orientation"]
    if not finite(p["x"], p["y"], p["z"]) or abs(math.hypot(q["x"], q["y"], q["z"], q["w"]) - 1) > 1e-6:
        fail(f"{topic}: pose {m['pose']}")
    return n, colour


def main(path, schemas_path):
    try:
        import jsonschema
        from mcap.reader import make_reader
    except ImportError as e:
        skip(f"a Python package is missing ({e}); run `{sys.argv[0]} --setup VENV`")
    if schemas_path is None:
        schemas_path = os.path.join(sys.prefix, SCHEMAS_FILE)
    if not os.path.isfile(schemas_path):
        skip(f"no Foxglove schemas at {schemas_path}; run `{sys.argv[0]} --setup VENV`")
    with open(schemas_path) as f:
        official = {n: jsonschema.Draft7Validator(s) for n, s in json.load(f).items()}
    own = {}
    counts = {f"foxglove.{t}": 0 for t in TYPES}
    points = coloured = 0
    transforms = {}  # stamp ns -> (translation, rotation) of the child frame `camera`
    last_cloud = {}  # stamp ns -> pose of the last cloud at that stamp
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if not channel.topic.startswith("/foxglove/"):
                continue
            if schema is None or schema.name not in counts:
                fail(f"{channel.topic}: schema {schema and schema.name}")
            if schema.encoding != "jsonschema" or channel.message_encoding != "json":
                fail(f"{channel.topic}: schema {schema.encoding}, messages {channel.message_encoding}")
            if schema.id not in own:
                own[schema.id] = jsonschema.Draft7Validator(json.loads(schema.data))
            m = json.loads(message.data)
            for who, v in (("Foxglove's", official[schema.name]), ("the recorded", own[schema.id])):
                err = next(iter(v.iter_errors(m)), None)
                if err is not None:
                    fail(f"{channel.topic}: not valid under {who} {schema.name} schema: "
                         f"{err.message[:200]} at {list(err.absolute_path)}")
            ts = m["timestamp"]
            stamp = ts["sec"] * 1_000_000_000 + ts["nsec"]
            if stamp != message.log_time:
                fail(f"{channel.topic}: timestamp {ts} != log time {message.log_time}")
            name = schema.name
            if name == "foxglove.CompressedImage":
                data = base64.b64decode(m["data"], validate=True)
                magic = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG"}.get(m["format"])
                if magic is None or not data.startswith(magic):
                    fail(f"{channel.topic}: format {m['format']!r}, data starts {data[:4]!r}")
            elif name == "foxglove.RawImage":
                data = base64.b64decode(m["data"], validate=True)
                if m["encoding"] != "rgb8" or m["step"] != 3 * m["width"]:
                    fail(f"{channel.topic}: encoding {m['encoding']}, step {m['step']}")
                if len(data) != m["step"] * m["height"]:
                    fail(f"{channel.topic}: {len(data)} bytes for {m['width']}x{m['height']}")
            elif name == "foxglove.FrameTransform":
                t, q = m["translation"], m["rotation"]
                if m["parent_frame_id"] != "world" or not m["child_frame_id"]:
                    fail(f"{channel.topic}: frames {m['parent_frame_id']} -> {m['child_frame_id']}")
                if not finite(t["x"], t["y"], t["z"]) or abs(math.hypot(q["x"], q["y"], q["z"], q["w"]) - 1) > 1e-6:
                    fail(f"{channel.topic}: transform {t} {q}")
                if m["child_frame_id"] == "camera":
                    transforms[stamp] = (t, q)
            else:
                n, c = check_cloud(channel.topic, m)
                points += n
                coloured += c
                last_cloud[stamp] = m["pose"] if n else None
            counts[name] += 1
    if sum(counts.values()) == 0:
        fail("no Foxglove messages")
    # Keyframes lie on the trajectory: the final estimate of each keyframe is the camera's pose.
    matched = 0
    for stamp, pose in sorted(last_cloud.items()):
        if pose is None or stamp not in transforms:  # a removed keyframe: an empty cloud
            continue
        t, q = transforms[stamp]
        p, o = pose["position"], pose["orientation"]
        dt = max(abs(p[k] - t[k]) for k in "xyz")
        dq = min(max(abs(o[k] - q[k]) for k in "xyzw"), max(abs(o[k] + q[k]) for k in "xyzw"))
        if dt > 1e-9 or dq > 1e-9:
            fail(f"keyframe at {stamp} ns: cloud pose {pose} != camera transform {t} {q}")
        matched += 1
    if transforms and last_cloud and matched == 0:
        fail("no keyframe cloud shares a stamp with a camera transform")
    print(f"ok: {counts['foxglove.CompressedImage']} CompressedImage, "
          f"{counts['foxglove.RawImage']} RawImage, "
          f"{counts['foxglove.FrameTransform']} FrameTransform, "
          f"{counts['foxglove.PointCloud']} PointCloud ({points} points, {coloured} coloured), "
          f"{matched} keyframe poses on the trajectory")


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) == 2 and args[0] == "--setup":
        setup(args[1])
    elif len(args) == 1:
        main(args[0], None)
    elif len(args) == 3 and args[0] == "--schemas":
        main(args[2], args[1])
    else:
        print(__doc__)
        sys.exit(2)
