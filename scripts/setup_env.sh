#!/usr/bin/env bash
# Shared set-up of scripts/demo.sh and scripts/test.sh, sourced by both (needs ROOT set):
# creates the virtual environment when missing, installs torch==2.13.0 where no torch is
# importable (a GPU box reuses its own CUDA torch), then pip install -e .[test] when
# pyproject.toml or setup.py changed. Leaves VPY (the venv python), TORCH_VERSION, HAVE_CUDA.
# Knobs: PYTHON (interpreter that creates the venv), KNARPE_VENV (default .venv).
if [ -z "${ROOT:-}" ]; then  # run directly rather than sourced: set up the repository it lives in
  ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
fi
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
