#!/usr/bin/env bash
# The test command of the README: every test of the workspace, then the WGSL kernels on the first
# Vulkan device (lavapipe on a machine without a GPU: `apt-get install mesa-vulkan-drivers`).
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
cargo test --workspace
cargo test -p hislam-splat --features gpu
# One build of the binary with its optional features but rerun (each feature set re-builds the
# actor crates and the binary):
# - `gpu`: `hislam fit-map --backend gpu` (GPU vs CPU fit and GPU determinism);
# - `depth-anything`: `prior.depth_anything_v2` (the model's PyTorch comparison runs in the
#   workspace tests above): the actor (params, errors, replies) and graphs/mono_prior.toml with
#   random weights.
cargo test -p hislam --features gpu,depth-anything --test fit_map --test depth_anything
