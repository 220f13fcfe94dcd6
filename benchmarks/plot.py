"""Render the GPU check's results JSON into docs/benchmarks.md tables and PNG plots.

    python -m benchmarks.plot                         # every run found under benchmarks/results/
    python -m benchmarks.plot --results OUT [OUT2 ...] [--docs docs]

For each device (the ``slug`` in each file's meta) and each kind of table, the newest file of
that kind is rendered (a table from an older run than the section's header says so): device,
versions, date, the ceilings measured in the same run, the correctness summary, forward / KNN /
forward+backward tables, and plots (time and memory vs number of queries for the reference
eager / compiled and the Triton paths). Only numbers from the JSON are written: nothing
here states a result by itself. If docs/benchmarks.md has the markers
``<!-- BEGIN GENERATED -->`` / ``<!-- END GENERATED -->``, only the text between them is
replaced (hand-written text around them stays); otherwise the file is written whole.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Dict, List, Optional

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- BEGIN GENERATED -->", "<!-- END GENERATED -->"
KINDS = ("env", "check", "forward", "knn", "backward")
IMPL_STYLE = {  # label, colour, marker
    "ref-eager": ("reference eager", "tab:red", "o"),
    "ref-compiled": ("reference torch.compile", "tab:orange", "s"),
    "triton-fused": ("triton fused (knn inside)", "tab:blue", "^"),
    "triton-preknn": ("triton, knn given", "tab:cyan", "v"),
    # one CUDA-graph replay each: what the kernels cost without the host's launch path
    "ref-graph": ("reference, CUDA graph", "tab:brown", "D"),
    "triton-graph": ("triton fused, CUDA graph", "tab:green", "P"),
}


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------
def find_runs(paths: List[Path]) -> Dict[str, Dict[str, Dict]]:
    """device slug -> kind -> {"meta", "rows", (env: "ceilings"), "path"}: for each device and each
    kind, the newest file of that kind (by its run's date), so a later partial run (e.g. forward and
    backward only) replaces those tables and leaves the others to the run that last measured them."""
    files: List[Path] = []
    for p in paths:
        if p.is_file() and p.suffix == ".json":
            files.append(p)
        elif p.is_dir():
            files += sorted(p.rglob("*.json"))
    runs: Dict[str, Dict[str, Dict]] = {}
    for f in files:
        name = f.name[:-5]
        kind = next((k for k in KINDS if name.endswith("-" + k)), None)
        if kind is None:
            continue
        try:
            data = json.loads(f.read_text())
        except Exception as exc:  # noqa: BLE001
            print(f"skipping {f}: {exc}", file=sys.stderr)
            continue
        if not isinstance(data, dict) or not isinstance(data.get("meta"), dict) or not data["meta"].get("slug"):
            continue  # not a GPU-check phase file (a GPU test run's "...-gputests-knn.json", bench_hptr's check)
        data["path"] = str(f)
        device = data["meta"]["slug"]
        have = runs.setdefault(device, {}).get(kind)
        if have is None or _stamp(data) > _stamp(have):
            runs[device][kind] = data
    return runs


def _stamp(data: Dict) -> str:
    return str(data.get("meta", {}).get("date_utc", ""))


def _run_line(data: Dict, header_meta: Dict) -> List[str]:
    """A "measured in" line for a table whose run is not the one named at the top of the section."""
    meta = data.get("meta", {})
    if not data or meta.get("date_utc") == header_meta.get("date_utc"):
        return []
    return [f"From an earlier run: {meta.get('date_utc')}, commit {meta.get('git_head')}, "
            f"`{Path(data.get('path', '')).name}`.", ""]


def _num(x) -> Optional[float]:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    return float(x) if math.isfinite(x) else None


def _f(x, fmt="{:.3f}", na="–") -> str:
    v = _num(x)
    return na if v is None else fmt.format(v)


def _md_table(header: List[str], rows: List[List[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------
def section(slug: str, run: Dict[str, Dict], docs: Path, plots: bool) -> str:
    from benchmarks.gpu_check import forward_summary

    env = run.get("env", {})
    meta = env.get("meta") or next(iter(run.values())).get("meta", {})
    ceil = env.get("ceilings") or meta.get("ceilings", {})
    check = run.get("check", {}).get("rows", [])
    fwd = run.get("forward", {}).get("rows", [])
    knn = run.get("knn", {}).get("rows", [])
    bwd = run.get("backward", {}).get("rows", [])
    out: List[str] = []
    out.append(f"## {meta.get('device', slug)}")
    out.append("")
    out.append(f"torch {meta.get('torch')} (CUDA {meta.get('cuda')}), triton {meta.get('triton')}, "
               f"knarpe_kernels {meta.get('knarpe_kernels')}"
               + (f" at {meta.get('git_head')}" + (f" (+{meta.get('git_dirty_files')} changed files)"
                                                   if meta.get("git_dirty_files") else "")
                  if meta.get("git_head") else "")
               + f"; run {meta.get('date_utc')}, {'quick' if meta.get('quick') else 'full'} mode, "
               f"seed {meta.get('seed')}" + (f", {meta.get('sm_count')} SMs" if meta.get("sm_count") else "")
               + ".")
    files = ", ".join(sorted(Path(d["path"]).name for d in run.values() if "path" in d))
    out.append(f"Source: {files}.")
    out.append("")
    out.append("Ceilings measured in the same run: " + ", ".join([
        f"device copy {_f(ceil.get('copy_gbs'), '{:.0f}')} GB/s",
        f"L2-resident read {_f(ceil.get('l2_read_gbs'), '{:.0f}')} GB/s",
        f"matmul bf16 {_f(ceil.get('bf16_tflops'), '{:.0f}')} / fp32 {_f(ceil.get('fp32_tflops'), '{:.1f}')} / "
        f"tf32 {_f(ceil.get('tf32_tflops'), '{:.0f}')} TFLOP/s",
        f"sin+cos {_f(ceil.get('sincos_gps'), '{:.0f}')} G/s ({ceil.get('sincos_source', '?')})"]) + ".")
    out.append("")

    # correctness
    if check:
        att = [c for c in check if c.get("kind") == "attention" and c.get("path") in ("fused", "preknn")]
        sets = [c for c in check if c.get("kind") == "knn-set"]
        grads = [c for c in check if c.get("kind") == "grad-check"]
        out.append("### Correctness")
        out.append("")
        out += _run_line(run.get("check", {}), meta)
        out.append("Triton vs the reference in float64 on the same inputs and neighbour selection, rel err = "
                   "‖out − ref‖ / ‖ref‖ (bounds: fp32 1e-5, tf32 3e-4, bf16 1e-2; NaN fails); neighbour sets "
                   "vs the dense reference selection (ties at the k-th distance told apart).")
        out.append("")
        rows = []
        by_var: Dict[str, List[Dict]] = {}
        for c in att:
            by_var.setdefault(c.get("variant", "?"), []).append(c)
        for vname, cs in by_var.items():
            ok = [c for c in cs if c.get("pass") is True]
            bad = [c for c in cs if c.get("pass") is not True]
            worst = max((_num(c.get("rel_err")) or 0.0 for c in cs if c.get("status", "ok") == "ok"), default=None)
            ref = [_num(c.get("ref_err")) for c in cs if _num(c.get("ref_err")) is not None]
            rows.append([vname, len(ok), len(bad), _f(worst, "{:.2e}"), _f(max(ref) if ref else None, "{:.2e}")])
        if rows:
            out.append(_md_table(["variant", "pass", "fail / error", "worst rel err", "reference's own worst"], rows))
            out.append("")
        n_exact = sum(1 for s in sets if s.get("pass"))
        ties = sum(int(s.get("n_ties") or 0) for s in sets)
        out.append(" ".join(
            ([f"Neighbour sets: {n_exact} of {len(sets)} comparisons exact ({ties} tie queries)."] if sets else [])
            + ([f"Gradients: {sum(1 for g in grads if g.get('pass'))} of {len(grads)} within bounds."] if grads else [])))
        fails = [c for c in att + sets + grads if c.get("pass") is False]
        if fails:
            out.append("")
            out.append("Failures:")
            for c in fails[:20]:
                detail = (f"rel err {_f(c.get('rel_err') or c.get('max_rel_err'), '{:.2e}')}"
                          if c.get("kind") != "knn-set" else f"{c.get('n_errors')} of {c.get('n_queries')} queries")
                if c.get("status") not in (None, "ok"):
                    detail = f"{c.get('status')}: {str(c.get('error', ''))[:160]}"
                out.append(f"- {c.get('case')} {c.get('variant')} {c.get('kind')} {c.get('path', '')}: {detail}")
        out.append("")

    # forward
    summ = forward_summary(fwd, check)
    if summ:
        out.append("### Forward (one layer, inference)")
        out.append("")
        out += _run_line(run.get("forward", {}), meta)
        out.append("Median ms of `triton.testing.do_bench` (L2 flushed before each run). *ref* = dense distances + "
                   "torch.topk + the reference attention; *compiled* = the same under torch.compile; *fused* = "
                   "backend triton, selection inside the kernel; *knn given* = selection passed in; *graph* = fused "
                   "replayed from a CUDA graph; *ref graph* = the package's reference backend replayed so (the device time "
                   "without the host's); *module graphs* = fused called eagerly on `KnarpeAttention(cuda_graphs=True)`, which "
                   "replays its own graph of the call (host work and the input and output copies included). Memory = "
                   "peak allocated growth during the call (fused: the eager call's). Floor = max(bytes / "
                   "copy bandwidth, per-pair gathers / L2 bandwidth, sin+cos / rate, FLOPs / matmul rate) with the "
                   "ceilings above.")
        out.append("")
        rows = []
        for t in summ:
            if not t.get("headline"):
                continue
            p = " (knn given)" if t.get("triton_basis") == "triton-preknn" else ""
            rows.append([t["case"], t["variant"], _f(t.get("ref_eager_ms")), _f(t.get("ref_compiled_ms")),
                         _f(t.get("triton_ms")) if t.get("triton_ms") is not None else _status(t, "triton-fused"),
                         _f(t.get("triton_preknn_ms")), _f(t.get("triton_graph_ms")), _f(t.get("ref_graph_ms")),
                         _f(t.get("module_graphs_ms")),
                         _f(t.get("eager_over_triton"), "{:.2f}×") + p, _f(t.get("compiled_over_triton"), "{:.2f}×"),
                         _f(t.get("eager_over_module_graphs"), "{:.2f}×"),
                         _f(t.get("compiled_over_module_graphs"), "{:.2f}×"),
                         f"{_f(t.get('ref_eager_mib'), '{:.1f}')} / {_f(t.get('triton_mib'), '{:.1f}')}",
                         _f(t.get("floor_ms"), "{:.4f}") + (f" ({t.get('floor_bound_by')})" if t.get("floor_bound_by")
                                                           else ""),
                         _f(t.get("pct_floor"), "{:.0f}%"), _f(t.get("max_err"), "{:.1e}")])
        out.append(_md_table(["case", "precision", "ref ms", "compiled ms", "fused ms", "knn given ms", "graph ms",
                              "ref graph ms", "module graphs ms", "ref / triton", "compiled / triton",
                              "ref / module graphs", "compiled / module graphs", "MiB ref / triton", "floor ms",
                              "% of floor", "max rel err"], rows))
        out.append("")
        comp = [t for t in summ if t.get("compile_s")]
        if comp:
            out.append("torch.compile time of the reference: " + ", ".join(
                f"{t['case']} {t['variant']} {t['compile_s']:.0f} s" for t in comp) + ".")
            out.append("")
    # knn
    if knn:
        out.append("### Neighbour selection alone")
        out.append("")
        out += _run_line(run.get("knn", {}), meta)
        rows = []
        by: Dict[str, Dict[str, Dict]] = {}
        for r in knn:
            by.setdefault(r.get("case"), {})[r.get("impl")] = r
        for name, d in by.items():
            any_r = next(iter(d.values()))
            shape = f"B={any_r.get('B')} {any_r.get('M')}→{any_r.get('N')} k={any_r.get('k')}"

            def g(impl, key="ms"):
                r = d.get(impl)
                return r.get(key) if r and r.get("status") == "ok" else None
            agree = [r.get("agree_with_triton", {}).get("pass") for r in d.values() if r.get("agree_with_triton")]
            rows.append([name, shape, _f(g("triton")) if g("triton") is not None else _status_r(d.get("triton")),
                         _f(g("dense-topk")) if g("dense-topk") is not None else _status_r(d.get("dense-topk")),
                         _f(g("dense-topk-chunked")) if "dense-topk-chunked" in d else "",
                         f"{_f(g('triton', 'peak_mib'), '{:.1f}')} / {_f(g('dense-topk', 'peak_mib'), '{:.1f}')}",
                         ("exact" if all(agree) else "DIFFER") if agree else "–"])
        out.append(_md_table(["shape", "", "triton ms", "dense + topk ms", "dense + topk, chunked ms",
                              "MiB triton / dense", "sets"], rows))
        out.append("")
    # backward
    if bwd:
        out.append("### Forward + backward (one layer, training step)")
        out.append("")
        out += _run_line(run.get("backward", {}), meta)
        rows = []
        by2: Dict[tuple, Dict[str, Dict]] = {}
        for r in bwd:
            by2.setdefault((r.get("case"), r.get("variant")), {})[r.get("impl")] = r
        for (name, vname), d in by2.items():
            def g(impl, key="ms"):
                r = d.get(impl)
                return r.get(key) if r and r.get("status") == "ok" else None
            tri = d.get("triton") or {}
            note = ""
            if tri.get("status") in ("unavailable", "error", "skipped", "timeout", "crashed"):
                note = f"triton {tri.get('status')}: {str(tri.get('error', ''))[:100]}"
            elif tri.get("grad_check"):
                gc = tri["grad_check"]
                note = f"grad rel err {_f(gc.get('max_rel_err'), '{:.1e}')}"
            det = d.get("triton-det") or {}
            rows.append([name, vname, _f(g("ref-eager")), _f(g("ref-compiled")), _f(g("ref-eager-det")),
                         _f(g("triton")), _f(g("triton-det")),
                         str(det.get("bitwise_repeatable")) if det.get("status") == "ok" else "–",
                         _f(g("ref-graph")), _f(g("triton-graph")),
                         f"{_f(g('ref-eager', 'peak_mib'), '{:.0f}')} / {_f(g('triton', 'peak_mib'), '{:.0f}')}", note])
        out.append(_md_table(["case", "precision", "ref ms", "compiled ms", "ref det. ms", "triton ms",
                              "triton det. ms", "det. repeats bitwise", "ref graph ms", "triton graph ms",
                              "MiB ref / triton", "note"], rows))
        out.append("")
    # plots
    if plots and summ:
        names = make_plots(slug, summ, docs)
        for n in names:
            out.append(f"![{n}]({n})")
        out.append("")
    return "\n".join(out)


def _status(t, impl) -> str:
    return _status_r(t["impl"].get(impl))


def _status_r(r) -> str:
    if not r:
        return "–"
    return {"ok": "?", "error": "error", "unavailable": "n/a", "skipped": "skipped", "timeout": "timeout",
            "crashed": "crashed"}.get(r.get("status"), str(r.get("status")))


# --------------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------------
def make_plots(slug: str, summ: List[Dict], docs: Path) -> List[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception as exc:  # noqa: BLE001
        print(f"matplotlib unavailable ({exc}): no plots", file=sys.stderr)
        return []
    series = {"map": "map tokens (self-attention, k=36)", "agents": "agents × 6 anchors → all tokens (k=360)"}
    written = []
    for what, key, ylabel in (("time", "ms", "ms per call (median)"), ("memory", "peak_mib", "extra memory (MiB)")):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        any_data = False
        for ax, (sname, title) in zip(axes, series.items()):
            pts = [t for t in summ if t.get("series") == sname and (t.get("B") or 1) == 1]
            for vname, ls in (("bf16-autocast", "-"), ("fp32", "--")):
                for impl, (label, colour, marker) in IMPL_STYLE.items():
                    xy = sorted((t["M"], _num(t["impl"][impl].get(key))) for t in pts
                                if t["variant"] == vname and impl in t["impl"]
                                and t["impl"][impl].get("status") == "ok" and _num(t["impl"][impl].get(key)))
                    if not xy:
                        continue
                    any_data = True
                    ax.plot([p[0] for p in xy], [p[1] for p in xy], ls=ls, color=colour, marker=marker,
                            label=f"{label}, {vname}")
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xlabel("queries (map tokens)" if sname == "map" else "agents (× 6 anchor queries)")
            ax.set_ylabel(ylabel)
            ax.set_title(title, fontsize=10)
            ax.grid(True, which="both", alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=7)
        fig.suptitle(f"{slug}: KNARPE layer forward, {what}", fontsize=11)
        fig.tight_layout()
        if any_data:
            name = f"bench-{slug}-{what}.png"
            fig.savefig(docs / name, dpi=110)
            written.append(name)
        plt.close(fig)
    # headline cases: bars of time per implementation (bf16 autocast and fp32)
    heads = [t for t in summ if t.get("headline")]
    if heads:
        fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=False)
        any_data = False
        for ax, vname in zip(axes, ("bf16-autocast", "fp32")):
            rows = [t for t in heads if t["variant"] == vname]
            width = 0.8 / len(IMPL_STYLE)
            for i, (impl, (label, colour, _)) in enumerate(IMPL_STYLE.items()):
                vals = [_num((t["impl"].get(impl) or {}).get("ms")) if (t["impl"].get(impl) or {}).get("status") == "ok"
                        else None for t in rows]
                xs = [j + (i - (len(IMPL_STYLE) - 1) / 2) * width for j in range(len(rows))]
                ok = [(x, v) for x, v in zip(xs, vals) if v]
                if ok:
                    any_data = True
                    ax.bar([x for x, _ in ok], [v for _, v in ok], width, color=colour, label=label)
            ax.set_xticks(range(len(rows)))
            ax.set_xticklabels([t["case"] for t in rows], rotation=30, ha="right", fontsize=8)
            ax.set_yscale("log")
            ax.set_ylabel("ms per call (median)")
            ax.set_title(vname, fontsize=10)
            ax.grid(True, axis="y", which="both", alpha=0.3)
            if ax.patches:
                ax.legend(fontsize=7)
        fig.suptitle(f"{slug}: paper shapes", fontsize=11)
        fig.tight_layout()
        if any_data:
            name = f"bench-{slug}-cases.png"
            fig.savefig(docs / name, dpi=110)
            written.append(name)
        plt.close(fig)
    return written


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------
def render(runs: Dict[str, Dict[str, Dict]], docs: Path, plots: bool = True) -> str:
    parts = ["# Benchmarks", "",
             "Generated by `python -m benchmarks.plot` from the JSON that `benchmarks/gpu_check.py` writes; "
             "regenerate rather than edit. Every number below was measured in the run it is listed under.", ""]
    if not runs:
        parts.append("No results found.")
    for slug in sorted(runs):
        parts.append(section(slug, runs[slug], docs, plots))
    return "\n".join(parts).rstrip() + "\n"


def write_doc(text: str, path: Path) -> None:
    if path.exists():
        old = path.read_text()
        if BEGIN in old and END in old:
            head, rest = old.split(BEGIN, 1)
            _, tail = rest.split(END, 1)
            path.write_text(head + BEGIN + "\n" + text + END + tail)
            return
    path.write_text(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", nargs="*", default=[str(ROOT / "benchmarks" / "results")],
                   help="result folders or JSON files (searched recursively)")
    p.add_argument("--docs", default=str(ROOT / "docs"), help="where benchmarks.md and the PNGs go")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--device", default=None, help="only this slug (default: every device found)")
    args = p.parse_args(argv)
    runs = find_runs([Path(r) for r in args.results])
    if args.device:
        runs = {k: v for k, v in runs.items() if k == args.device}
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    text = render(runs, docs, plots=not args.no_plots)
    write_doc(text, docs / "benchmarks.md")
    print(f"wrote {docs / 'benchmarks.md'} ({len(runs)} device(s): {', '.join(sorted(runs)) or 'none'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
