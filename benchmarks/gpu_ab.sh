#!/usr/bin/env bash
# One short device call that checks a kernel change and times it beside the commit before it
# (docs/perf-notes.md, "Next planned command"): the CUDA tests of the backward (the compiled
# kernels' gradients against the reference), then the HPTR model's graphed training step,
# streaming step and offline forward on this tree and on the baseline tree, same card, same call;
# then, with the time left, the extra scenes (optional parts: the G = 6 cores alone on both trees
# right after the tests, PROBE_AGENTS; the eager host profile last, EAGER_HOST). Each part writes straight under $OUT (a cut-off run
# still brings back what finished), packed into $OUT/all.tgz at the end.
#
#   bash benchmarks/gpu_ab.sh BASELINE_DIR [TOTAL_S]
#
# BASELINE_DIR: `git archive <commit> knarpe_kernels benchmarks hptr | tar -x -C DIR`, carried to the
# device (an untracked folder the tree does not ignore, e.g. under .scratch/). KNARPE_REFERENCE_DIR
# must name a copy of ../shared/reference there too. Knobs:
#   AB_SCENES / AB_MEASURES   the A/B rows (64x1024; train_graphed,stream_graphed,offline_graphed)
#   AB_MIN_S                  the least the tree's A/B rows get (220 s: their first items compile and autotune)
#   GT_K                      pytest -k of the backward tests ("grads_match_reference or deterministic";
#                             "none" skips them)
#   EXTRA_SCENES / EXTRA_MEASURES / EXTRA_DTYPES   the last part, both backends (none by default)
#   NEW_ENV                   VAR=value assignments for the tree's A/B rows only, e.g.
#                             KNARPE_GROUP_BACKWARD_SPLITS=1 beside a baseline that is this commit
#   PROBE_AGENTS              e.g. 64,512: after the tests, benchmarks/group_probe.py (the G = 6 cores
#                             alone, every layout / split variant) on the tree, then on BASE (the
#                             probe and heads_probe.py, its helpers, are copied there); PROBE_S
#                             seconds for the tree's (default 100), 80 % of that for BASE's
#   EAGER_HOST                1: keep EAGER_S seconds (default 60) at the end for benchmarks/eager_host.py
# Never edit the tree while the call may be starting: the device copies it when the machine comes
# up (session 37 lost a call's training rows to a copy taken between two edits).
set -u
BASE=${1:?usage: gpu_ab.sh BASELINE_DIR [TOTAL_S]}
TOTAL=${2:-330}
[ -d "$BASE/knarpe_kernels" ] || { echo "gpu_ab.sh: $BASE holds no knarpe_kernels (git archive <commit> knarpe_kernels benchmarks hptr)"; exit 2; }
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
left() { echo $(( TOTAL - $(el) )); }
SCENES=${AB_SCENES:-64x1024}
MEASURES=${AB_MEASURES:-train_graphed,stream_graphed,offline_graphed}
mkdir -p "$OUT"/new "$OUT"/old "$OUT"/extra
nvidia-smi --query-gpu=name,clocks.max.sm --format=csv > "$OUT"/smi.txt 2>&1
K=${GT_K:-grads_match_reference or deterministic}
if [ "$K" != "none" ]; then
  TRITON_INTERPRET=0 timeout $(( TOTAL * 25 / 100 )) python -m pytest -q -p no:cacheprovider -rfE \
    tests/test_triton_backward.py -k "$K" > "$OUT"/gt.log 2>&1
  echo "gt rc $? t $(el)"; tail -4 "$OUT"/gt.log
fi
if [ -n "${PROBE_AGENTS:-}" ]; then
  P=${PROBE_S:-100}
  mkdir -p "$OUT"/probe_new "$OUT"/probe_old
  timeout "$P" python benchmarks/group_probe.py --agents "$PROBE_AGENTS" --dtypes bf16 --budget-s $(( P - 15 )) \
    --out "$OUT"/probe_new > "$OUT"/probe_new.log 2>&1; echo "probe new rc $? t $(el)"
  cp benchmarks/group_probe.py benchmarks/heads_probe.py "$BASE"/benchmarks/
  (cd "$BASE" && timeout $(( P * 80 / 100 )) python benchmarks/group_probe.py --agents "$PROBE_AGENTS" --dtypes bf16 \
    --budget-s $(( P * 80 / 100 - 15 )) --out "$OUT"/probe_old > "$OUT"/probe_old.log 2>&1); echo "probe old rc $? t $(el)"
fi
RESERVE=0
[ "${EAGER_HOST:-0}" = "1" ] && RESERVE=${EAGER_S:-60}
# the first item of each tree compiles and autotunes its kernels (~60-100 s on an H100 / H200), and
# its first training item the backward's (as long again): the tree's rows get at least AB_MIN_S
# (default 220; session 40's 124 s share lost both training rows)
B=$(( ($(left) - RESERVE) * 55 / 100 ))
MIN=${AB_MIN_S:-220}
[ "$B" -lt "$MIN" ] && B=$(( $(left) - RESERVE < MIN ? $(left) - RESERVE : MIN ))
env ${NEW_ENV:-} timeout "$B" python benchmarks/bench_hptr.py --scenes "$SCENES" --measures "$MEASURES" --dtypes bf16 \
  --budget-s $(( B - 10 )) --out "$OUT"/new > "$OUT"/new.log 2>&1; echo "new rc $? t $(el)"
B=$(( $(left) - RESERVE - 10 ))
[ -n "${EXTRA_SCENES:-}" ] && B=$(( ($(left) - RESERVE) * 60 / 100 ))
(cd "$BASE" && timeout "$B" python benchmarks/bench_hptr.py --scenes "$SCENES" --measures "$MEASURES" \
  --dtypes bf16 --backends triton --budget-s $(( B - 10 )) --out "$OUT"/old > "$OUT"/old.log 2>&1)
echo "old rc $? t $(el)"
if [ -n "${EXTRA_SCENES:-}" ] && [ $(( $(left) - RESERVE )) -gt 40 ]; then
  timeout $(( $(left) - RESERVE - 5 )) python benchmarks/bench_hptr.py --scenes "$EXTRA_SCENES" \
    --measures "${EXTRA_MEASURES:-train_graphed}" --dtypes "${EXTRA_DTYPES:-bf16}" \
    --budget-s $(( $(left) - RESERVE - 15 )) --out "$OUT"/extra > "$OUT"/extra.log 2>&1; echo "extra rc $? t $(el)"
fi
if [ "$RESERVE" -gt 0 ] && [ "$(left)" -gt 25 ]; then
  mkdir -p "$OUT"/eager_host
  timeout $(( $(left) - 5 )) python benchmarks/eager_host.py --cases "intra-map B=1,anchor-to-all B=1" --dtype bf16 \
    --iters 30 --out "$OUT"/eager_host > "$OUT"/eager_host.log 2>&1; echo "eager host rc $? t $(el)"
  tail -10 "$OUT"/eager_host.log
fi
for f in probe_new probe_old; do [ -f "$OUT/$f.log" ] && { echo "== $f"; sed -n '/^G = 6 cores/,$p' "$OUT/$f.log"; }; done
grep -hE "^A[0-9]" "$OUT"/new.log "$OUT"/old.log "$OUT"/extra.log 2>/dev/null
(cd "$OUT" && tar czf /tmp/gpu_ab.tgz . && mv /tmp/gpu_ab.tgz all.tgz)
