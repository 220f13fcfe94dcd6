#!/usr/bin/env bash
# Run the test suite (tests/) from a fresh machine: sets up .venv when needed, then pytest.
#
#   bash scripts/test.sh                    # everything under tests/
#   bash scripts/test.sh -k knn             # extra arguments go to pytest
#   bash scripts/test.sh tests/test_x.py    # a path replaces tests/
#
# With no CUDA GPU, TRITON_INTERPRET=1 is exported (unless already set) so that the Triton
# kernels run on CPU tensors through Triton's interpreter. Exits non-zero on any failure,
# including "no tests collected" (pytest's exit code 5).
# Knobs: PYTHON (interpreter that creates .venv), KNARPE_VENV (default .venv),
# KNARPE_TEST_WORKERS (pytest-xdist workers; default 2 where there are >= 2 cores, 0 = off),
# KNARPE_TEST_TIMEOUT (seconds before the run is interrupted; default 1200),
# KNARPE_PLAIN_INTERPRETER=1 (Triton's interpreter without the tests' memo; tests/conftest.py).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

source "$ROOT/scripts/setup_env.sh"

if [ -z "${TRITON_INTERPRET+x}" ]; then
  if [ "$HAVE_CUDA" = 1 ]; then
    export TRITON_INTERPRET=0  # a CUDA GPU: the compiled kernels (the test modules alone would default to 1)
  else
    export TRITON_INTERPRET=1  # no CUDA GPU: Triton kernels run on CPU tensors through the interpreter
  fi
fi
say "$("$VPY" -V) | torch $TORCH_VERSION | CUDA GPU: $([ "$HAVE_CUDA" = 1 ] && echo yes || echo no) | TRITON_INTERPRET=${TRITON_INTERPRET:-unset}"

args=(-q -p no:cacheprovider --tb=short --durations=15)
have() { "$VPY" -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('$1') is None)"; }
cores="$(nproc 2>/dev/null || getconf _NPROCESSORS_ONLN 2>/dev/null || echo 1)"
workers="${KNARPE_TEST_WORKERS:-$([ "$cores" -ge 2 ] && echo 2 || echo 0)}"
if [ "$workers" -gt 1 ] && have xdist; then
  args+=(-n "$workers")
  # each worker gets its share of the cores instead of all of them (no oversubscription)
  export OMP_NUM_THREADS="${OMP_NUM_THREADS:-$(((cores + workers - 1) / workers))}"
fi
# Benchmarks are run separately (pytest benchmarks/ --benchmark-only); here a test that uses
# the benchmark fixture just runs once. Saying so also keeps pytest-benchmark quiet under xdist.
if have pytest_benchmark; then args+=(--benchmark-disable); fi

targets=(tests)
for a in "$@"; do
  case "$a" in -*) ;; *) if [ -e "${a%%::*}" ]; then targets=(); fi ;; esac
done

limit="${KNARPE_TEST_TIMEOUT:-1200}"
runner=()
if command -v timeout >/dev/null 2>&1 && [ "$limit" -gt 0 ]; then
  runner=(timeout --signal=INT --kill-after=60 "$limit")  # SIGINT: pytest still prints its summary
fi
say "pytest ${args[*]} ${targets[*]:-} $*"
set +e
${runner[@]+"${runner[@]}"} "$VPY" -m pytest "${args[@]}" ${targets[@]+"${targets[@]}"} "$@" </dev/null
rc=$?
set -e
case "$rc" in
  0) ;;
  5) say "FAILED: pytest collected no tests (exit code 5)"; exit 1 ;;
  124 | 137) say "FAILED: the test run was stopped after ${limit}s (KNARPE_TEST_TIMEOUT)"; exit 1 ;;
  *) say "FAILED: pytest exit code $rc" ;;
esac
exit "$rc"
