#!/usr/bin/env bash
# One device call for a session (docs/perf-notes.md, "Next"): the model check and the graphed
# streaming step (beside a baseline tree's on the same card when one is given), the GPU tests a
# previous call did not reach, the layer benchmarks of issues 3 and 4 (compiled reference, graphed
# rows), the training rows, then the scenes the quick runs leave out; each part gets a share of
# TOTAL seconds and writes straight under $OUT (a cut-off run still brings back what finished),
# packed into $OUT/all.tgz (the device tool returns few files).
#
#   bash benchmarks/gpu_session.sh TOTAL_S [BASELINE_DIR]
#
# BASELINE_DIR: a copy of an older commit's knarpe_kernels, benchmarks and hptr (e.g.
# `git archive <commit> knarpe_kernels benchmarks hptr | tar -x -C .scratch/base`), carried to
# the device; KNARPE_REFERENCE_DIR must name a copy of ../shared/reference there too.
# Knobs (defaults: what sessions 34 and 35 left unmeasured or unconfirmed):
#   GT_FILES / GT_K   test files (comma list) and pytest -k of the GPU-test part
#                     (test_hptr_graphs.py,test_ops.py; "cuda": every capture test, now inside
#                     gc_paused, the side-stream selections, the compiled calls)
#   LAYER_SHARE       the layer part's share (percent) of the time left when it starts (45; 0: skip;
#                     it needs ~370 s for every row: session 34)
#   FROZEN_MEASURES   compiled streaming steps, triton backend (empty by default: session 32
#                     measured them slower than the plain graphed step)
#   TRAIN_SCENES / TRAIN_MEASURES   the training part (64x1024,256x1024;
#                     train,train_graphed,train_compiled_graphed: the eager row's peak memory
#                     checks session 35's prediction (peak memory, unlike time, compares across
#                     calls: session 34 measured 272 vs 767 MiB), the compiled one never measured)
#   TRAIN_SHARE       its share (percent) of the time left when it starts (55)
#   BIG_SCENES / BIG_MEASURES   the last part (512x1024,64x4096,128x1024;
#                     stream_graphed,offline_graphed,train_graphed)
# The first part (check + graphed step) runs only when TOTAL >= 450.
set -u
TOTAL=${1:-540}
BASE=${2:-}
T0=$(date +%s)
left() { echo $(( TOTAL - ($(date +%s) - T0) )); }
cap() { local want=$1 max=$2; [ "$want" -gt "$max" ] && want=$max; echo "$want"; }
mkdir -p "$OUT"/hn "$OUT"/ho "$OUT"/gt "$OUT"/fg "$OUT"/hf "$OUT"/ht "$OUT"/hb
nvidia-smi > "$OUT"/smi.txt 2>&1
if [ "$TOTAL" -ge 450 ]; then
  B=$(cap $(( TOTAL * 20 / 100 )) 110)
  timeout $((B + 10)) python benchmarks/bench_hptr.py --quick --measures check,stream_graphed,kernels \
    --dtypes bf16 --budget-s "$B" --out "$OUT"/hn > "$OUT"/hn.log 2>&1; echo "hn rc $? left $(left)"
fi
if [ -n "$BASE" ] && [ -d "$BASE" ]; then
  B=$(cap $(( TOTAL * 15 / 100 )) 95)  # its first item compiles the tree's kernels (~60 s, session 34)
  (cd "$BASE" && timeout $((B + 10)) python benchmarks/bench_hptr.py --quick --measures stream_graphed,kernels \
    --dtypes bf16 --budget-s "$B" --out "$OUT"/ho > "$OUT"/ho.log 2>&1); echo "ho rc $? left $(left)"
fi
L=$(left); B=$(cap $(( L * 38 / 100 )) 200)
if [ "$B" -gt 50 ]; then
  KNARPE_GPU_TEST_FILES=${GT_FILES:-tests/test_hptr_graphs.py,tests/test_ops.py} \
    KNARPE_GPU_TEST_K=${GT_K:-cuda} \
    timeout "$B" python benchmarks/gpu_check.py --out "$OUT"/gt --quick --no-compile --only gputests \
    --budget-s $((B - 10)) > "$OUT"/gt.log 2>&1; echo "gt rc $? left $(left)"
fi
# one layer at the forward issue's shapes: reference eager / compiled / graphed beside the
# Triton backend eager / graphed, forward and forward + backward (issues 3 and 4)
L=$(left); B=$(cap $(( L * ${LAYER_SHARE:-45} / 100 )) 260)
if [ "$B" -gt 80 ]; then
  timeout "$B" python benchmarks/gpu_check.py --out "$OUT"/fg --quick --only forward,backward --max-compiled 2 \
    --max-compiled-bwd 1 --budget-s $((B - 15)) > "$OUT"/fg.log 2>&1; echo "fg rc $? left $(left)"
fi
# the streaming step compiled by inductor (with freezing: weight casts folded) and captured,
# triton backend only: ~40 s of compilation each
L=$(left); B=$(cap $(( L * 40 / 100 )) 100)
if [ -n "${FROZEN_MEASURES:-}" ] && [ "$B" -gt 50 ]; then
  timeout "$B" python benchmarks/bench_hptr.py --scenes 64x1024 --backends triton --dtypes bf16 \
    --measures "$FROZEN_MEASURES" \
    --budget-s $((B - 10)) --out "$OUT"/hf > "$OUT"/hf.log 2>&1; echo "hf rc $? left $(left)"
fi
# the first training item compiles and autotunes the backward (~60 s): the bench's own budget
# stops starting items well before the timeout
# (session 36: a 96 s share ran only the first item, and the call ended 110 s early; so the
# training part takes at least 170 s of what is left, and the last part gets the rest)
L=$(left); B=$(( L * ${TRAIN_SHARE:-55} / 100 ))
[ "$B" -lt 170 ] && B=$(cap 170 $(( L - 10 )))
if [ "$B" -gt 80 ]; then
  timeout "$B" python benchmarks/bench_hptr.py --scenes "${TRAIN_SCENES:-64x1024,256x1024}" \
    --measures "${TRAIN_MEASURES:-train,train_graphed,train_compiled_graphed}" --dtypes bf16 \
    --budget-s $((B - 50)) --out "$OUT"/ht > "$OUT"/ht.log 2>&1; echo "ht rc $? left $(left)"
fi
L=$(left); B=$(( L - 15 ))
if [ "$B" -gt 100 ]; then
  timeout "$B" python benchmarks/bench_hptr.py --scenes "${BIG_SCENES:-512x1024,64x4096,128x1024}" \
    --measures "${BIG_MEASURES:-stream_graphed,offline_graphed,train_graphed}" --dtypes bf16 \
    --budget-s $((B - 25)) --out "$OUT"/hb > "$OUT"/hb.log 2>&1; echo "hb rc $? left $(left)"
fi
tar czf "$OUT"/all.tgz -C "$OUT" hn ho gt fg hf ht hb hn.log ho.log gt.log fg.log hf.log ht.log hb.log smi.txt 2>/dev/null
for f in hn ho gt fg hf ht hb; do echo "== $f"; grep -v -i warn "$OUT/$f.log" 2>/dev/null | cut -c1-200 | tail -16; done
