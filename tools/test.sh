#!/usr/bin/env bash
# The test command of the README: every test of the workspace, then the WGSL kernels on the first
# Vulkan device (lavapipe on a machine without a GPU: `apt-get install mesa-vulkan-drivers`).
set -euo pipefail
cd "$(dirname "$0")/.."
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 0700 "$XDG_RUNTIME_DIR"
cargo test --workspace
cargo test -p hislam-splat --features gpu
