#!/usr/bin/env bash
# The GPU check (issue #13): one short run on a machine with an NVIDIA GPU, e.g. the one the
# `device` tool lends. Each step records what it found in $OUT/summary.txt and goes on when a
# prerequisite is missing (it says which), so one run shows everything:
#   1. the machine: nvidia-smi, Vulkan ICDs, Rust, the CUDA toolkit;
#   2. `simgap adapters` and the render benchmark on the GPU's Vulkan driver (a carried
#      release binary works: the renderer needs no CUDA);
#   3. `cargo build --release --features cuda`, then tests/gpu.rs: three ViL-T training
#      steps on the GPU against the CPU on the same batch and weights;
#   4. experiments/paper-scale.toml on the GPU, stopped after SIMGAP_GPU_EXPERIMENT_S
#      seconds (default 240): its log shows how far it got and at what speed.
# Usage: OUT=/some/dir deploy/gpu/check.sh   (default OUT: out/gpu-check)
set -uo pipefail
cd "$(dirname "$0")/../.."
out="${OUT:-out/gpu-check}"
mkdir -p "$out"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
note() { echo "$*" | tee -a "$out/summary.txt"; }
step() { note ""; note "== $1 ($(date -u +%H:%M:%S))"; }
# Runs a command with a time limit, its output to $out/$1.log; notes the exit status.
run() {
    local name=$1 limit=$2; shift 2
    timeout "$limit" "$@" > "$out/$name.log" 2>&1
    local rc=$?
    note "$name: exit $rc$([ $rc = 124 ] && echo ' (time limit)'), log $out/$name.log"
    tail -n 5 "$out/$name.log" | sed 's/^/    /' | tee -a "$out/summary.txt"
}

step "machine"
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"; } | tee -a "$out/summary.txt"
note "vulkan ICDs: $(ls /usr/share/vulkan/icd.d /etc/vulkan/icd.d 2>/dev/null | tr '\n' ' ')"
note "cargo: $(command -v cargo || echo missing); nvcc: $(command -v nvcc || echo missing)"

bin=target/release/simgap
step "renderer on the GPU's Vulkan driver"
if [ -x "$bin" ]; then
    run adapters 60 "$bin" adapters
    run preview 120 "$bin" preview scenes/office_corridor.toml --out "$out/preview.png"
else
    note "no $bin (build it, or carry target/release/simgap)"
fi
if command -v cargo >/dev/null; then
    run render-bench 300 cargo bench --locked --bench render
fi

step "training on the GPU (candle's CUDA backend)"
if command -v cargo >/dev/null && command -v nvcc >/dev/null; then
    run build-cuda 900 cargo build --release --locked --features cuda
    run gpu-test 600 cargo test --release --locked --features cuda --test gpu -- --nocapture
    step "paper-scale experiment, time-limited"
    run paper-scale "${SIMGAP_GPU_EXPERIMENT_S:-240}" target/release/simgap workbench experiments/paper-scale.toml --out "$out/paper-scale"
else
    note "skipped: the CUDA build needs cargo (with the crates vendored or reachable) and the CUDA toolkit (nvcc)"
fi
note ""
note "done $(date -u +%H:%M:%S)"
