"""The KNN selection's two launch plans side by side (an A/B run of docs/perf-notes.md, v27).

    python benchmarks/knn_ab.py [--out DIR] [--shapes "1x64x1128x360,..."] [--rep-ms 100]

For each shape (B x M queries x N keys x k) and each plan of ``knn_select_triton``:

* ``streaming``: ``KNN_WHOLE_ROW_MAX_KEYS = 0``, the configs of ``knn_launch_config`` (BLOCK_M
  rows a program, the keys walked tile by tile);
* ``whole-row``: one program per query row, all of its keys as one tile (``knn_whole_row_config``),
  forced for every shape (``KNN_WHOLE_ROW_SM_SHARE = 0``);
* ``whole-row-threshold``: the same rows selected threshold first (``KNN_THRESHOLD_ROWS``: the
  K-th key's distance bits by binary search, then only the K kept keys through the network);

(``default_plan`` says which of the two the launcher's rule, ``whole_rows_pay``, picks there),

and, beside them, the dense reference (``reference.knn_select``: [B, M, N] distances +
``torch.topk``), times the call eagerly and as one CUDA-graph replay (the device time alone:
a selection is ~10-30 us of GPU work against ~20 us of host launch). Median ms of
``triton.testing.do_bench``. Both plans must give the same indices and masks (exact: the
selection is deterministic), and the reference the same unmasked neighbour sets; a mismatch is a
row's ``status``. Shapes default to the selections of HPTR's streaming step (64 agents, 40
lights, 1024 polylines; and at 512 agents), the intra-map layer (B = 1 and 3) and issue 3's
self-selection at 1128 tokens. Results go to ``<out>/knn-ab.json`` and a table is printed last.

On the CPU (``TRITON_INTERPRET=1``) the same code runs a smoke test on tiny shapes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Dict, List, Tuple

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

Shape = Tuple[int, int, int, int]

# (B, M, N, k) and what each is in HPTR (docs/knarpe-contract.md section 6)
DEFAULT_SHAPES: Dict[str, Shape] = {
    "agents self, 64": (1, 64, 64, 36),
    "lights self": (1, 40, 40, 36),
    "lights to map": (1, 40, 1024, 72),
    "agents to map + lights, 64": (1, 64, 1064, 144),
    "anchors to all, 64": (1, 64, 1128, 360),
    "anchors to all, 64, B=3": (3, 64, 1128, 360),
    "agents to map + lights, 512": (1, 512, 1064, 144),
    "anchors to all, 512": (1, 512, 1576, 360),
    "intra-map B=1": (1, 1024, 1024, 36),
    "intra-map B=3": (3, 1024, 1024, 36),
    "self-knn 1128 k=36": (1, 1128, 1128, 36),
    "self-knn 1128 k=360": (1, 1128, 1128, 360),
}
TINY_SHAPES: Dict[str, Shape] = {
    "tiny few rows": (1, 5, 70, 9),
    "tiny k > 16": (2, 6, 100, 20),
}
# (KNN_WHOLE_ROW_MAX_KEYS, KNN_WHOLE_ROW_SM_SHARE, KNN_THRESHOLD_ROWS) of each plan: never whole
# rows / whole rows always, through the network / threshold first
PLANS = {"streaming": (0, 0, False), "whole-row": (2048, 0, False), "whole-row-threshold": (2048, 0, True)}
KNOBS = ("KNN_WHOLE_ROW_MAX_KEYS", "KNN_WHOLE_ROW_SM_SHARE", "KNN_THRESHOLD_ROWS")


def parse_shapes(text: str) -> Dict[str, Shape]:
    """"BxMxNxk,..." -> {name: shape}; a ValueError names a bad item."""
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        parts = item.lower().split("x")
        try:
            shape = tuple(int(p) for p in parts)
        except ValueError:
            shape = ()
        if len(shape) != 4 or min(shape) < 1:
            raise ValueError(f"--shapes items must be BxMxNxk with positive integers, got {item!r}")
        out[item] = shape
    if not out:
        raise ValueError("--shapes names no shape")
    return out


def scene(shape: Shape, device: torch.device, seed: int):
    """Poses on a road-like spread (HPTR's scenes are ~200 m across) with 10 % invalid keys."""
    B, M, N, _ = shape
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(B, M, 3, generator=g) * 60.0
    kv = torch.randn(B, N, 3, generator=g) * 60.0
    inv = torch.rand(B, N, generator=g) < 0.1
    return q.to(device), kv.to(device), inv.to(device)


def run(shapes: Dict[str, Shape], device: torch.device, rep_ms: float, seed: int, log=print) -> List[Dict]:
    from benchmarks.bench_forward import bench as bench_ms
    from benchmarks.bench_forward import capture_graph
    from knarpe_kernels import reference
    from knarpe_kernels.triton import knn as knn_mod

    def graph_of(fn: Callable) -> Callable:
        return capture_graph(fn).replay

    # bench_forward.bench reads only these of its context
    timing = SimpleNamespace(is_cuda=device.type == "cuda", warmup_ms=10.0, rep_ms=rep_ms)

    def bench(fn: Callable) -> float:
        return bench_ms(timing, fn)["ms"]

    rows = []
    for name, shape in shapes.items():
        B, M, N, k = shape
        q, kv, inv = scene(shape, device, seed)
        row: Dict = {"name": name, "B": B, "M": M, "N": N, "k": k, "status": "ok"}
        results = {}
        row["default_plan"] = "whole-row" if knn_mod.knn_launch_plan(k, B, M, N, device)[-1] else "streaming"
        saved = [getattr(knn_mod, name) for name in KNOBS]
        try:
            for plan, values in PLANS.items():
                for name, value in zip(KNOBS, values):
                    setattr(knn_mod, name, value)
                call = lambda: knn_mod.knn_select_triton(q, kv, k, kv_invalid=inv)  # noqa: E731
                results[plan] = call()
                row[f"{plan}_ms"] = bench(call)
                if device.type == "cuda":
                    row[f"{plan}_graph_ms"] = bench(graph_of(call))
        finally:
            for name, value in zip(KNOBS, saved):
                setattr(knn_mod, name, value)
        dense = lambda: reference.knn_select(q, kv, k, kv_invalid=inv)  # noqa: E731
        ref_idx, ref_masked = dense()
        row["dense_topk_ms"] = bench(dense)
        if device.type == "cuda":
            row["dense_topk_graph_ms"] = bench(graph_of(dense))
        (a_idx, a_msk), (b_idx, b_msk) = results["streaming"], results["whole-row"]
        differ = [plan for plan, (idx, msk) in results.items() if not (torch.equal(a_idx, idx) and torch.equal(a_msk, msk))]
        if differ:
            row["status"] = f"plans differ: {', '.join(differ)} vs streaming"
        elif not torch.equal(ref_masked, b_msk) or not torch.equal(
                ref_idx.sort(-1).values.masked_fill(ref_masked, -1).sort(-1).values,
                b_idx.masked_fill(b_msk, -1).sort(-1).values):
            row["status"] = "reference differs"
        key = "graph_ms" if device.type == "cuda" else "ms"
        row["whole_row_speedup"] = row[f"streaming_{key}"] / row[f"whole-row_{key}"]
        row["threshold_speedup"] = row[f"whole-row_{key}"] / row[f"whole-row-threshold_{key}"]
        rows.append(row)
        log(f"{name}: {row['status']}, streaming {row[f'streaming_{key}']:.4f} ms, "
            f"whole-row {row[f'whole-row_{key}']:.4f} ms ({row['whole_row_speedup']:.2f}x), "
            f"threshold first {row[f'whole-row-threshold_{key}']:.4f} ms ({row['threshold_speedup']:.2f}x whole-row)")
    return rows


def table(rows: List[Dict], device: torch.device) -> str:
    graph = device.type == "cuda"
    head = "shape                           B    M     N    k  streaming  whole-row  threshold  dense+topk"
    head += ("   (graph: str / whole / thr / dense)  whole/str  thr/whole  status" if graph
             else "  whole/str  thr/whole  status")
    lines = [head]
    for r in rows:
        line = (f"{r['name'][:30]:30s} {r['B']:2d} {r['M']:4d} {r['N']:5d} {r['k']:4d} {r['streaming_ms']:10.4f} "
                f"{r['whole-row_ms']:10.4f} {r['whole-row-threshold_ms']:10.4f} {r['dense_topk_ms']:11.4f}")
        if graph:
            line += (f"   {r['streaming_graph_ms']:8.4f} / {r['whole-row_graph_ms']:8.4f} / "
                     f"{r['whole-row-threshold_graph_ms']:8.4f} / {r['dense_topk_graph_ms']:8.4f}")
        lines.append(line + f"  {r['whole_row_speedup']:8.2f}x  {r['threshold_speedup']:8.2f}x  {r['status']} "
                     f"(default: {r['default_plan']})")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.environ.get("OUT", "/tmp/knn_ab"), help="output folder")
    p.add_argument("--shapes", default=None, help='comma list of BxMxNxk (default: HPTR\'s selections; '
                   'tiny ones on the CPU)')
    p.add_argument("--rep-ms", type=float, default=100.0, help="do_bench rep (CUDA)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "cpu" and os.environ.get("TRITON_INTERPRET") != "1":
        p.error("no CUDA device: set TRITON_INTERPRET=1 to run the kernels through the interpreter")
    try:
        shapes = parse_shapes(args.shapes) if args.shapes else (DEFAULT_SHAPES if device.type == "cuda"
                                                                  else TINY_SHAPES)
    except ValueError as err:
        p.error(str(err))
    import triton

    rows = run(shapes, device, args.rep_ms, args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"device": torch.cuda.get_device_name() if device.type == "cuda" else "cpu (interpreter)",
            "torch": torch.__version__, "triton": triton.__version__,
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "knn-ab.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"device {meta['device']}; torch {meta['torch']}, triton {meta['triton']}")
    print(table(rows, device))
    return 0 if all(r["status"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
