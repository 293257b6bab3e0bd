#!/usr/bin/env bash
# robofl against its PyTorch replica on this machine: build the Rust side (release), export
# the three cases (pretrain, LoRA r16, routed experts E=8 top-2) with robofl's outputs,
# check that the replica agrees to 1e-5, then time both, alternating.
# Usage: bench/torch/run.sh [VENV_DIR] [-- compare.py time options, e.g. --rounds 5 --compile]
# Not part of the tests: it installs PyTorch (≈ 5 GB) into VENV_DIR (default /tmp/robofl-torch-venv).
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
venv="${1:-/tmp/robofl-torch-venv}"
shift || true
[ "${1:-}" = "--" ] && shift
if ! [ -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import torch, safetensors" 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$repo/bench/torch/requirements.txt"
fi
cd "$repo"
cargo build --release --quiet -p robofl-model --example torch_parity
bin="${CARGO_TARGET_DIR:-$repo/target}/release/examples/torch_parity"
cases="$(mktemp -d)"
trap 'rm -rf "$cases"' EXIT
"$bin" export "$cases"
cd "$repo/bench/torch"
"$venv/bin/python" compare.py check "$cases"
"$venv/bin/python" compare.py time "$cases" "$bin" "$@"
