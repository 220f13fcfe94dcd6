#!/usr/bin/env bash
# One device call for a session (docs/perf-notes.md, "Next"): the tree's HPTR streaming step,
# offline forward and kernel profile (beside a baseline tree's on the same card when one is
# given), the GPU tests a previous call did not reach, the graphed training step with its kernel
# profile, then the kernels against the reference and the A/B rows; each part gets a share of
# TOTAL seconds and writes straight under $OUT (a cut-off run still brings back what finished),
# packed into $OUT/all.tgz (the device tool returns few files).
#
#   bash benchmarks/gpu_session.sh TOTAL_S [BASELINE_DIR]
#
# BASELINE_DIR: a copy of an older commit's knarpe_kernels, benchmarks and hptr (e.g.
# `git archive <commit> knarpe_kernels benchmarks hptr | tar -x -C .scratch/base`), carried to
# the device; KNARPE_REFERENCE_DIR must name a copy of ../shared/reference there too.
# GT_FILES / GT_K: the test files and pytest -k expression of the GPU-test part (defaults: what
# session 29 did not reach: the CUDA tests of test_hptr_graphs.py and test_triton_knn.py);
# HT_MEASURES: the training part's measures (default train,train_graphed,train_compiled).
set -u
TOTAL=${1:-560}
BASE=${2:-}
T0=$(date +%s)
left() { echo $(( TOTAL - ($(date +%s) - T0) )); }
cap() { local want=$1 max=$2; [ "$want" -gt "$max" ] && want=$max; echo "$want"; }
mkdir -p "$OUT"/hn "$OUT"/ho "$OUT"/ht "$OUT"/gc "$OUT"/gt
nvidia-smi > "$OUT"/smi.txt 2>&1
B=$(cap $(( TOTAL * 30 / 100 )) 150)
timeout $((B + 10)) python benchmarks/bench_hptr.py --quick --measures check,stream_graphed,offline_graphed,kernels \
  --dtypes bf16 --budget-s "$B" --out "$OUT"/hn > "$OUT"/hn.log 2>&1; echo "hn rc $? left $(left)"
if [ -n "$BASE" ] && [ -d "$BASE" ]; then
  B=$(cap $(( TOTAL * 12 / 100 )) 70)
  (cd "$BASE" && timeout $((B + 10)) python benchmarks/bench_hptr.py --quick --measures stream_graphed,kernels \
    --dtypes bf16 --budget-s "$B" --out "$OUT"/ho > "$OUT"/ho.log 2>&1); echo "ho rc $? left $(left)"
fi
L=$(left); B=$(cap $(( L * 40 / 100 )) 220)
if [ "$B" -gt 60 ]; then
  KNARPE_GPU_TEST_FILES=${GT_FILES:-tests/test_hptr_graphs.py,tests/test_triton_knn.py} \
    KNARPE_GPU_TEST_K=${GT_K:-cuda or gpu or split} \
    timeout "$B" python benchmarks/gpu_check.py --out "$OUT"/gt --quick --no-compile --only gputests \
    --budget-s $((B - 10)) > "$OUT"/gt.log 2>&1; echo "gt rc $? left $(left)"
fi
# the first training item compiles and autotunes the backward (~60 s): the bench's own budget
# stops starting items well before the timeout
L=$(left); B=$(cap $(( L * 50 / 100 )) 200)
if [ "$B" -gt 60 ]; then
  timeout "$B" python benchmarks/bench_hptr.py --quick --measures "${HT_MEASURES:-train,train_graphed,train_compiled}" --dtypes bf16 \
    --budget-s $((B - 50)) --out "$OUT"/ht > "$OUT"/ht.log 2>&1; echo "ht rc $? left $(left)"
fi
L=$(left); B=$(( L - 20 ))
if [ "$B" -gt 60 ]; then
  timeout "$B" python benchmarks/gpu_check.py --out "$OUT"/gc --quick --no-compile --only check,ab --weights ab=0.6 \
    --budget-s $((B - 10)) > "$OUT"/gc.log 2>&1; echo "gc rc $? left $(left)"
fi
tar czf "$OUT"/all.tgz -C "$OUT" hn ho ht gc gt hn.log ho.log ht.log gt.log gc.log smi.txt 2>/dev/null
for f in hn ho gt ht gc; do echo "== $f"; grep -v -i warn "$OUT/$f.log" 2>/dev/null | cut -c1-200 | tail -22; done
