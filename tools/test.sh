#!/usr/bin/env bash
# The test command of the README: every test of the workspace, built once with every optional
# feature (the WGSL kernels on the first Vulkan device, lavapipe on a machine without a GPU:
# `apt-get install mesa-vulkan-drivers`; the Depth Anything V2 prior; the rerun sink).
#
# One `cargo test` invocation on purpose: cargo resolves features per invocation, and a second
# invocation with other packages or features (`-p hislam-splat --features gpu`, `--features
# rerun`) changes the features of shared low-level crates (libc, syn, serde_core, log, ...), which
# re-compiles most of the dependency tree once more (docs/benchmarks.md, "Test build").
set -euo pipefail
cd "$(dirname "$0")/.."
# lavapipe (software Vulkan) for the WGSL tests, when no Vulkan driver is installed yet.
if ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 \
    && [ "$(id -u)" = 0 ]; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
fi
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 0700 "$XDG_RUNTIME_DIR"
# - `gpu`: the WGSL kernels against their CPU references, `hislam fit-map --backend gpu`;
# - `depth-anything`: `prior.depth_anything_v2` (candle; its PyTorch comparison, the actor and
#   graphs/mono_prior.toml with random weights);
# - `rerun`: `sink.rerun` and `hislam run --rrd` (tests/rerun.rs, `rerun rrd verify`).
# The builds without a feature are checked by `.ci/run`'s clippy of the default features.
cargo test --workspace \
    --features hislam/gpu,hislam/depth-anything,hislam/rerun,hislam-splat/gpu "$@"
