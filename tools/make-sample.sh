#!/usr/bin/env bash
# Makes recordings/tum_fr1_rpy_150.mcap from ../shared/data/tum_fr1_rpy: the first 150 frames
# (5 s, most of the sequence's 300 degrees of rotation), JPEG re-encoded at quality 75 with Pillow
# to keep the file at about 4 MB (the shared copy is quality 95), ground truth and calib.txt as
# they are. Usage: tools/make-sample.sh [DATA_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
data="${1:-../shared/data/tum_fr1_rpy}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python3 -c 'import PIL' 2>/dev/null || python3 -m pip install -q pillow
python3 - "$data" "$tmp" <<'PY'
import os, shutil, sys
from PIL import Image
src, dst = sys.argv[1], sys.argv[2]
os.makedirs(os.path.join(dst, "rgb"))
for f in ("calib.txt", "groundtruth.txt"):
    shutil.copy(os.path.join(src, f), dst)
lines = [l for l in open(os.path.join(src, "rgb.txt")) if not l.startswith("#")][:150]
with open(os.path.join(dst, "rgb.txt"), "w") as out:
    out.write("# timestamp filename (first 150 frames of fr1/rpy, JPEG quality 75)\n")
    for l in lines:
        stamp, name = l.split()
        Image.open(os.path.join(src, name)).save(os.path.join(dst, name), "JPEG", quality=75)
        out.write(f"{stamp} {name}\n")
PY
cargo run --release -q --bin hislam -- run --graph recordings/sample-source.toml \
    --record recordings/tum_fr1_rpy_150.mcap --out "$tmp/out" --quiet "$tmp"
ls -l recordings/tum_fr1_rpy_150.mcap
