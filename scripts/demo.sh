#!/usr/bin/env bash
# The main job on a built-in default, from a fresh machine: sets up .venv when needed, then
# runs benchmarks/demo.py (a synthetic HPTR scene through every KNARPE backend, side by side).
#
#   bash scripts/demo.sh                      # paper-size scene on a CUDA GPU, a small one on CPU
#   bash scripts/demo.sh --quick              # fewer repeats
#   TRITON_INTERPRET=1 bash scripts/demo.sh   # CPU: also run the Triton kernels (interpreter, tiny case)
#   bash scripts/demo.sh --help               # every flag (--device, --dtype, --size, ...)
#
# Knobs: PYTHON (interpreter that creates .venv), KNARPE_VENV (default .venv).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

source "$ROOT/scripts/setup_env.sh"

exec "$VPY" -m benchmarks.demo "$@" </dev/null
