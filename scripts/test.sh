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
# KNARPE_TEST_TIMEOUT (seconds before the run is interrupted; default 1200).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

# ---- set-up: the same block is in scripts/demo.sh ------------------------------------
VENV="${KNARPE_VENV:-$ROOT/.venv}"
TORCH_PIN="torch==2.13.0"
say() { printf '[%s] %s\n' "$(basename "$0")" "$*" >&2; }
pip_install() {  # quiet pip; drops this machine's harmless "Location ... is ignored" lines
  "$VPY" -m pip install --progress-bar off --disable-pip-version-check -q "$@" 2>&1 |
    { grep -v "is ignored: it is neither a file nor a directory" || true; } >&2
}
setup_venv() {
  local base="${PYTHON:-}"
  if [ -z "$base" ]; then
    for c in python3 python; do command -v "$c" >/dev/null 2>&1 && { base="$c"; break; }; done
  fi
  [ -n "$base" ] || { say "no python3 on PATH (set PYTHON=/path/to/python3.11)"; exit 2; }
  VPY="$VENV/bin/python"
  if [ ! -x "$VPY" ]; then
    "$base" -c 'import sys; sys.exit(sys.version_info < (3, 9))' ||
      { say "$base is older than Python 3.9"; exit 2; }
    # A GPU box whose python already has a CUDA torch: reuse it rather than install another.
    if "$base" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())' >/dev/null 2>&1; then
      if "$base" -c 'import sys; sys.exit(sys.prefix == sys.base_prefix)'; then
        # $base is itself a virtual environment, which --system-site-packages would skip:
        # make its package folders visible through a .pth file instead (ours stay first).
        say "creating $VENV on top of $base's packages (CUDA torch found there)"
        "$base" -m venv "$VENV" || { say "python -m venv failed (Debian: apt-get install python3-venv)"; exit 2; }
        "$base" -c 'import sys, os
for p in sys.path:
    if p.endswith(("site-packages", "dist-packages")) and os.path.isdir(p):
        print("import site; site.addsitedir(%r)" % p)' >"$("$VPY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/_knarpe_base_site.pth"
      else
        say "creating $VENV with --system-site-packages (CUDA torch found in $base)"
        "$base" -m venv --system-site-packages "$VENV" ||
          { say "python -m venv failed (Debian: apt-get install python3-venv)"; exit 2; }
      fi
    else
      say "creating $VENV"
      "$base" -m venv "$VENV" || { say "python -m venv failed (Debian: apt-get install python3-venv)"; exit 2; }
    fi
  fi
  probe
  if [ "$TORCH_VERSION" = none ]; then
    say "installing $TORCH_PIN"
    pip_install "$TORCH_PIN"
    probe
  fi
  # (Re)install the package when pyproject.toml/setup.py changed or the venv holds another checkout.
  local stamp="$VENV/.knarpe-installed" want
  want="$ROOT $(cat pyproject.toml setup.py | cksum)"
  if [ "$PKG_STATE" != ok ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    # Not isolated: the build sees this venv's torch (needed by the optional csrc/ extension)
    # and needs no download of its own; setuptools >= 64 and wheel make editable installs work.
    "$VPY" -c 'import sys, setuptools, wheel; sys.exit(int(setuptools.__version__.split(".")[0]) < 64)' >/dev/null 2>&1 ||
      pip_install "setuptools>=64" wheel
    say "installing knarpe_kernels (pip install -e .[test])"
    pip_install --no-build-isolation -e ".[test]"
    echo "$want" >"$stamp"
  fi
}
probe() {  # one interpreter start: torch version (or none), CUDA usable (0/1), where knarpe_kernels is
  read -r TORCH_VERSION HAVE_CUDA PKG_STATE < <("$VPY" - "$ROOT" <<'PY' 2>/dev/null || echo "none 0 missing"
import importlib.util, os, sys
try:
    import torch
except Exception:
    print("none 0 missing"); sys.exit()
sys.path = [p for p in sys.path if p not in ("", ".", os.getcwd())]  # not this folder: the installed one
spec = importlib.util.find_spec("knarpe_kernels")  # located, not imported
here = bool(spec and spec.origin) and os.path.realpath(spec.origin) == os.path.realpath(
    os.path.join(sys.argv[1], "knarpe_kernels", "__init__.py"))
print(torch.__version__, int(torch.cuda.is_available()), "ok" if here else "missing")
PY
  )
}
setup_venv
# ----------------------------------------------------------------------------------------

if [ -z "${TRITON_INTERPRET+x}" ] && [ "$HAVE_CUDA" != 1 ]; then
  export TRITON_INTERPRET=1  # no CUDA GPU: Triton kernels run on CPU tensors through the interpreter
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
