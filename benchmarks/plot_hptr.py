"""Plot and tabulate a ``bench_hptr.py`` result: latency vs agents, and a markdown table.

    python benchmarks/plot_hptr.py RESULT.json                       # -> docs/hptr-latency.png, docs/hptr-benchmarks.md
    python benchmarks/plot_hptr.py OUT_DIR                           # the *-hptr.json in that folder
    python benchmarks/plot_hptr.py RESULT.json --png /tmp/x.png --md /tmp/x.md   # elsewhere (CPU smoke output!)

The PNG has one panel per (dtype, map polylines): median latency (log scale) against agents for
the offline forward, the eager streaming step and the CUDA-graphed step, reference backend
dashed, Triton solid. The markdown holds the device and versions, the table of every measure
(reference / Triton / speedup / peak memory), the correctness check, the targets and the
agent scaling. matplotlib is needed for the PNG only (``pip install matplotlib``); without it
the markdown is still written. A result whose device is a CPU is labelled as a smoke test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PNG = ROOT / "docs" / "hptr-latency.png"
DEFAULT_MD = ROOT / "docs" / "hptr-benchmarks.md"
PLOTTED = ("offline", "offline_graphed", "stream", "stream_graphed")
LABELS = {"offline": "offline forward", "offline_graphed": "offline forward (CUDA graph)",
          "stream": "streaming step (eager)", "stream_graphed": "streaming step (CUDA graph)", "train": "training step",
          "train_graphed": "training step (CUDA graph)"}
COLORS = {"offline": "tab:blue", "offline_graphed": "tab:purple", "stream": "tab:orange", "stream_graphed": "tab:green",
          "train": "tab:red", "train_graphed": "tab:brown"}


def load(path: Path) -> Dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("*-hptr.json"))
        if not found:
            raise SystemExit(f"no *-hptr.json in {path}")
        if len(found) > 1:
            print(f"[plot_hptr] several results in {path}; using {found[-1].name}", file=sys.stderr)
        path = found[-1]
    doc = json.loads(path.read_text())
    if "rows" not in doc:
        raise SystemExit(f"{path} is not a bench_hptr result (no 'rows')")
    doc["_path"] = str(path)
    return doc


def is_smoke(doc) -> bool:
    meta = doc.get("meta", {})
    return meta.get("device_type") == "cpu" or str(meta.get("device", "")).startswith("cpu") or meta.get("tiny")


def _ok(r) -> bool:
    return r.get("status") == "ok" and isinstance(r.get("ms"), (int, float))


def series(rows, dtype: str, map_n: int, backend: str, measure: str):
    pts = sorted((r["agents"], r["ms"]) for r in rows if r["dtype"] == dtype and r["map"] == map_n
                 and r["backend"] == backend and r["measure"] == measure and _ok(r))
    return [p[0] for p in pts], [p[1] for p in pts]


def title(doc) -> str:
    meta = doc.get("meta", {})
    t = f"HPTR on {meta.get('device', '?')} (torch {meta.get('torch', '?')}, triton {meta.get('triton', '?')})"
    return t + (" - CPU SMOKE TEST, not GPU numbers" if is_smoke(doc) else "")


def plot(doc, png: Path) -> Optional[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception as exc:  # noqa: BLE001
        return f"matplotlib is not available ({exc}); no PNG written"
    rows = doc["rows"]
    dtypes = [d for d in ("bf16", "fp32") if any(r["dtype"] == d for r in rows)]
    maps = sorted({r["map"] for r in rows})
    if not dtypes or not maps:
        return "no rows to plot"
    fig, axes = plt.subplots(len(dtypes), len(maps), figsize=(5.2 * len(maps), 4.0 * len(dtypes)), squeeze=False)
    for i, dtype in enumerate(dtypes):
        for j, map_n in enumerate(maps):
            ax = axes[i][j]
            drawn = False
            for measure in PLOTTED:
                for backend, style in (("reference", "--"), ("triton", "-")):
                    x, y = series(rows, dtype, map_n, backend, measure)
                    if not x:
                        continue
                    ax.plot(x, y, style, marker="o", color=COLORS[measure], label=f"{backend}: {LABELS[measure]}")
                    drawn = True
            ax.set_title(f"{dtype}, {map_n} map polylines", fontsize=10)
            ax.set_xlabel("agents")
            ax.set_ylabel("median latency (ms)")
            if drawn:
                ax.set_xscale("log", base=2)
                ax.set_yscale("log")
                agents = sorted({r["agents"] for r in rows if r["map"] == map_n})
                ax.set_xticks(agents)
                ax.set_xticklabels([str(a) for a in agents])
                ax.grid(True, which="both", alpha=0.3)
                ax.legend(fontsize=7)
            elif any(r["dtype"] == dtype and r["map"] == map_n for r in rows):
                ax.text(0.5, 0.5, "no successful rows", ha="center", va="center", transform=ax.transAxes)
            else:  # a (dtype, polylines) pair the run did not measure: no panel
                fig.delaxes(ax)
    fig.suptitle(title(doc), fontsize=11)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return None


def _f(x, spec=".3f") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, float)):
        return format(x, spec)
    return str(x)


def _cell(r: Optional[Dict[str, Any]], key: str = "ms") -> str:
    if not r:
        return "-"
    if r.get("status") != "ok":
        return r.get("status", "?")
    v = r.get(key)
    if v is None:
        return "-"
    return _f(v, ".3f" if v < 10 else ".1f")


def markdown(doc, png: Optional[Path], md_path: Path) -> str:
    meta, rows = doc.get("meta", {}), doc["rows"]
    summary = doc.get("summary") or {}
    idx = {(r["scene"], r["dtype"], r["backend"], r["measure"]): r for r in rows}
    out: List[str] = ["# HPTR whole-model benchmarks: reference vs Triton backend", ""]
    if is_smoke(doc):
        out += ["> **CPU smoke test** (tiny scenes/model): these numbers only show that the benchmark runs; "
                "they are not GPU results.", ""]
    out += [f"Device: **{meta.get('device', '?')}**; torch {meta.get('torch', '?')} (CUDA {meta.get('cuda')}), "
            f"triton {meta.get('triton', '?')}; git {meta.get('git', '?')}; run {meta.get('started', '?')}, "
            f"{meta.get('wall_s', '?')} s; {'quick' if meta.get('quick') else 'full'} plan; "
            f"model {meta.get('model_parameters', '?')} parameters.", "",
            f"Source: `{Path(doc['_path']).name}` (generated by `benchmarks/bench_hptr.py`, this file by "
            f"`benchmarks/plot_hptr.py`).", ""]
    if png is not None and png.exists():
        try:
            rel = png.resolve().relative_to(md_path.resolve().parent)
        except ValueError:
            rel = png
        out += [f"![latency vs agents]({rel})", ""]
    notes = doc.get("notes", {})
    out += ["Scenes: B = 1, 20 nodes per map polyline, traffic lights and 11 history steps as in each row's "
            "scene (A = agents, M = map polylines), road-like synthetic layout with padding. "
            f"bf16 = {notes.get('bf16', 'autocast')}. Timing: {notes.get('timing', '')}. "
            f"Memory: {notes.get('memory', '')}. Training: {notes.get('train_loss', '')}.", ""]
    out += ["| scene | dtype | measure | reference ms | triton ms | speedup | reference peak MiB | triton peak MiB | "
            "memory ratio |", "|---|---|---|---|---|---|---|---|---|"]
    for e in summary.get("speedups", []):
        rr = idx.get((e["scene"], e["dtype"], "reference", e["measure"]))
        rt = idx.get((e["scene"], e["dtype"], "triton", e["measure"]))
        sp = e.get("speedup")
        if e["measure"] in ("stream_graphed", "offline_graphed") and e.get("speedup_vs_reference_eager"):
            sp_txt = f"{_f(sp, '.1f')} (vs eager ref {_f(e['speedup_vs_reference_eager'], '.1f')})"
        else:
            sp_txt = _f(sp, ".1f")
        out.append(f"| {e['scene']} | {e['dtype']} | {e['measure']} | {_cell(rr)} | {_cell(rt)} | {sp_txt} | "
                   f"{_cell(rr, 'peak_mib')} | {_cell(rt, 'peak_mib')} | {_f(e.get('memory_ratio'), '.2f')} |")
    out.append("")
    graphed = [r for r in rows if r["measure"] == "stream_graphed" and r.get("status") == "ok"]
    if graphed:
        out += ["CUDA-graphed steps (capture time, static memory of the graph, replay == eager):", "",
                "| scene | dtype | backend | capture s | static MiB | pool reserved MiB | equal to eager | pred rel err |",
                "|---|---|---|---|---|---|---|---|"]
        for r in graphed:
            err = (r.get("graphed_vs_eager_rel_err") or {}).get("pred")
            out.append(f"| {r['scene']} | {r['dtype']} | {r['backend']} | {_f(r.get('capture_s'), '.2f')} | "
                       f"{_f(r.get('static_mib'), '.1f')} | {_f(r.get('static_reserved_mib'), '.1f')} | "
                       f"{_f(r.get('graphed_equals_eager'))} | {_f(err, '.1e')} |")
        out += ["", "The triton rows are not bitwise the eager step because a captured call splits each "
                "neighbour list over several programs (`attention_fwd.SPLIT_IN_GRAPHS`: more programs for "
                "the GPU, partial softmax states merged after), a different summation order: its error is "
                "that of one rounding chain (fp32 ~1e-6, bf16 ~1e-2), while the reference backend replays "
                "the same kernels as its eager step.", ""]
    checks = [r for r in rows if r["measure"] == "check" and r.get("status") not in ("skipped",)]
    if checks:
        out += ["Correctness (offline outputs vs the reference backend in fp32, same weights; "
                "rel err = ||out - ref|| / ||ref||):", "",
                "| scene | dtype | status | backend | conf | pred | stream == offline |", "|---|---|---|---|---|---|---|"]
        for r in checks:
            for b, v in (r.get("rel_err_vs_reference_fp32") or {}).items():
                if "conf" in v:
                    out.append(f"| {r['scene']} | {r['dtype']} | {r['status']} | {b} | {_f(v.get('conf'), '.1e')} | "
                               f"{_f(v.get('pred'), '.1e')} | {_f(v.get('stream_equals_offline'))} |")
                else:
                    out.append(f"| {r['scene']} | {r['dtype']} | {r['status']} | {b} | "
                               f"{v.get('error') or v.get('unavailable')} | | |")
        out.append("")
    kern = [r for r in rows if r["measure"] == "kernels" and r.get("status") == "ok"]
    if kern:
        out += ["Kernels per eager call (profiler):", "", "| scene | dtype | backend | step kernels | step kernel us | "
                "offline kernels | offline kernel us |", "|---|---|---|---|---|---|---|"]
        for r in kern:
            out.append(f"| {r['scene']} | {r['dtype']} | {r['backend']} | {r.get('stream_kernels')} | "
                       f"{r.get('stream_kernel_us')} | {r.get('offline_kernels')} | {r.get('offline_kernel_us')} |")
        out.append("")
    graphed = [r for r in rows if r["measure"] == "stream_graphed" and r.get("graph_top_kernels")]
    if graphed:
        out += ["Where a graphed streaming step's device time goes (profiler, one replay; the kernels taking "
                "the most time, by name):", "", "| scene | dtype | backend | kernels | kernel us | top kernels "
                "(calls, us) |", "|---|---|---|---|---|---|"]
        for r in graphed:
            top = "; ".join(f"{k['name'][:60]} ({k['calls']}, {k['us']})" for k in r["graph_top_kernels"][:5])
            out.append(f"| {r['scene']} | {r['dtype']} | {r['backend']} | {r.get('graph_kernels')} | "
                       f"{r.get('graph_kernel_us')} | {top} |")
        out.append("")
    if summary.get("targets"):
        out += ["Targets (H100, bf16):", ""]
        for t in summary["targets"]:
            mark = {True: "pass", False: "**miss**", None: "n/a"}[t.get("ok")]
            out.append(f"- {t['target']}: {_f(t.get('value'))} ({mark})" + (f"; {t['note']}" if t.get("note") else ""))
        out.append("")
    if summary.get("scaling"):
        out += ["Scaling in agents (time ratio from the fewest to the most agents; marginal cost per agent "
                "between neighbouring points):", "", "| backend | dtype | measure | map | time ratio | agent ratio | "
                "marginal us/agent | at most linear |", "|---|---|---|---|---|---|---|---|"]
        for s in summary["scaling"]:
            out.append(f"| {s['backend']} | {s['dtype']} | {s['measure']} | {s['map']} | {_f(s['time_ratio'], '.2f')} | "
                       f"{_f(s['agent_ratio'], '.0f')} | {', '.join(str(m) for m in s['marginal_us_per_agent'])} | "
                       f"{_f(s['at_most_linear'])} |")
        out.append("")
    problems = [r for r in rows if r.get("status") not in ("ok", "skipped", "unavailable")]
    if problems:
        out += ["Rows that did not run cleanly:", ""]
        for r in problems:
            out.append(f"- {r['scene']} {r['dtype']} {r['backend']} {r['measure']}: {r['status']}: "
                       f"{str(r.get('error') or r.get('reason') or '')[:300]}")
        out.append("")
    unavailable = sorted({f"{r['backend']} {r['measure']}: {r.get('reason')}" for r in rows
                          if r.get("status") in ("unavailable", "skipped")})
    if unavailable:
        out += ["Not run:", ""] + [f"- {u}" for u in unavailable] + [""]
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("result", help="a *-hptr.json from bench_hptr.py, or the folder holding it")
    p.add_argument("--png", default=str(DEFAULT_PNG), help=f"PNG path (default {DEFAULT_PNG.relative_to(ROOT)})")
    p.add_argument("--md", default=str(DEFAULT_MD), help=f"markdown path (default {DEFAULT_MD.relative_to(ROOT)})")
    args = p.parse_args(argv)
    doc = load(Path(args.result))
    png, md = Path(args.png), Path(args.md)
    if is_smoke(doc) and (png.resolve() == DEFAULT_PNG.resolve() or md.resolve() == DEFAULT_MD.resolve()):
        print("[plot_hptr] warning: a CPU smoke-test result is being written to docs/; these are not GPU numbers "
              "(use --png/--md to write elsewhere)", file=sys.stderr)
    why = plot(doc, png)
    if why:
        print(f"[plot_hptr] {why}", file=sys.stderr)
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(markdown(doc, None if why else png, md) + "\n")
    print(f"[plot_hptr] wrote {md}" + ("" if why else f" and {png}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
