#!/usr/bin/env bash
# The prepared check of the WGSL splatting kernels on a real GPU, for a session that is lent a
# device machine (see docs/benchmarks-splat-gpu.md, "On a real GPU"). It measures what the
# issue-4 real-time target needs (forward+backward at 616x344 with 200k Gaussians, budget 12 ms)
# and checks the WGSL kernels against the CPU reference on that GPU.
#
#   tools/device-check.sh prepare   # here: builds, strips and collects into .device/ (< 64 MiB)
#   tools/device-check.sh run       # there, through the device tool with carry [".device"]:
#                                   # writes its reports under $OUT (or /tmp/device-check)
#
# `run` needs no Rust toolchain and no shared data: the stripped `hislam` (feature gpu) and the
# hislam-splat test binaries travel in .device/bin, the Vulkan loader packages in .device/gl,
# a copy of the 20 Replica frames in .device/data (46 MB in all).
# It also runs here (on lavapipe) to try it out, smaller:
#   OUT=/tmp/dc REPS=1 N_LARGE=50000 FIT_ITERS=2 FIT_SCALE=0.125 tools/device-check.sh run
set -euo pipefail
cd "$(dirname "$0")/.."

prepare() {
    mkdir -p .device/bin .device/gl
    cargo build --release --features gpu --bin hislam
    cp target/release/hislam .device/bin/hislam
    # The test binaries of hislam-splat with the gpu feature (unit tests incl. the WGSL ones, and
    # tests/gpu_vs_cpu.rs): their paths from cargo's JSON messages.
    cargo test --release -p hislam-splat --features gpu --no-run --message-format=json \
        | python3 -c '
import json, sys, shutil
for line in sys.stdin:
    m = json.loads(line)
    exe = m.get("executable")
    name = m.get("target", {}).get("name")
    kinds = m.get("target", {}).get("kind", [])
    if exe and m.get("profile", {}).get("test") and (name == "gpu_vs_cpu" or "lib" in kinds):
        dst = ".device/bin/splat_" + ("lib" if "lib" in kinds else name)
        shutil.copy(exe, dst)
        print("test binary:", dst)
'
    strip .device/bin/*
    # The 20 Replica frames (17 MB, git-ignored here too) for a fit on the device.
    local replica=../shared/data/replica_room0_20
    if [ -d "$replica" ]; then
        mkdir -p .device/data
        rm -rf .device/data/replica_room0_20
        cp -r "$replica" .device/data/
    fi
    # The Vulkan loader and GL/EGL libraries (the device machine has the NVIDIA driver but maybe
    # no loader; see the device tool's README).
    if ! ls .device/gl/libvulkan1_*.deb >/dev/null 2>&1; then
        local o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
        mkdir -p /tmp/amd64/partial
        # shellcheck disable=SC2086
        apt-get $o update -qq
        # shellcheck disable=SC2086
        (cd .device/gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 \
            libglx0 libgles2)
    fi
    du -sh .device
}

run() {
    local out="${OUT:-/tmp/device-check}"
    mkdir -p "$out"
    if ! ldconfig -p | grep -q libvulkan.so.1; then
        for f in .device/gl/*.deb; do dpkg -x "$f" /; done
        ldconfig
    fi
    local icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    if [ -f "$icd" ] && [ -z "${VK_DRIVER_FILES:-}" ]; then
        export VK_DRIVER_FILES="$icd"
    fi
    export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime}"
    mkdir -p "$XDG_RUNTIME_DIR" && chmod 0700 "$XDG_RUNTIME_DIR"
    { date -u; uname -a; nproc; nvidia-smi -L 2>&1 || true; } >"$out/machine.txt"
    local rc=0
    # 1. The WGSL kernels against the CPU reference on this GPU (every test of the crate's lib
    #    and tests/gpu_vs_cpu.rs; the Replica-based training tests are not carried).
    timeout 240 .device/bin/splat_gpu_vs_cpu >"$out/gpu_vs_cpu.txt" 2>&1 || rc=1
    timeout 240 .device/bin/splat_lib gpu >"$out/splat_lib_gpu.txt" 2>&1 || rc=1
    # 2. The issue-4 configuration: 616x344, 200k Gaussians (and 1M), CPU on every core vs WGSL.
    local reps="${REPS:-5}" large="${N_LARGE:-1000000}"
    timeout 240 .device/bin/hislam bench splat --backends cpu,gpu --gaussians 200000 \
        --reps "$reps" >"$out/bench_200k.txt" 2>&1 || rc=1
    timeout 240 .device/bin/hislam bench splat --backends gpu --gaussians "$large" \
        --reps "$reps" >"$out/bench_large.txt" 2>&1 || rc=1
    # 3. A real map: fit-map on the 20 Replica frames at half resolution, WGSL and CPU trainer
    #    (same seed, same steps), then the kernels on that map's training views.
    local data=.device/data/replica_room0_20
    if [ -d "$data" ]; then
        local iters="${FIT_ITERS:-100}" scale="${FIT_SCALE:-0.5}"
        for backend in gpu cpu; do
            timeout 240 .device/bin/hislam fit-map --poses gt --depth gt --scale "$scale" \
                --init-downsample 4 --iters "$iters" --backend "$backend" --quiet \
                --out "/tmp/device-check-fit-$backend" "$data" >"$out/fit_$backend.txt" 2>&1 || rc=1
            cp "/tmp/device-check-fit-$backend/metrics.json" "$out/fit_$backend.json" 2>/dev/null || rc=1
        done
        timeout 240 .device/bin/hislam bench splat --map /tmp/device-check-fit-cpu --input "$data" \
            --backends cpu,gpu --views 2 --reps "$reps" >"$out/bench_map.txt" 2>&1 || rc=1
    fi
    tail -n 3 "$out"/gpu_vs_cpu.txt "$out"/splat_lib_gpu.txt
    cat "$out/bench_200k.txt" "$out/bench_large.txt" "$out/bench_map.txt" 2>/dev/null || true
    python3 - "$out" <<'PY' || true
import json, sys
for b in ("gpu", "cpu"):
    try:
        m = json.load(open(f"{sys.argv[1]}/fit_{b}.json"))
        print(f"fit-map {b}: PSNR {m['psnr']:.2f} dB, depth L1 {100 * (m['depth_l1_m'] or 0):.2f} cm, "
              f"{m['gaussians']} Gaussians, {m['iterations']} steps, {m['seconds']:.1f} s")
    except Exception as e:
        print(f"fit-map {b}: {e}")
PY
    return $rc
}

case "${1:-}" in
prepare) prepare ;;
run) run ;;
*)
    echo "usage: $0 prepare|run" >&2
    exit 2
    ;;
esac
