"""benchmarks/gpu_check.py's kernel A/B phase on the CPU through the Triton interpreter: the
variants the GPU run compares (heads vs tensor-core kernel, split vs whole lists) must compute
the reference's function, so the one GPU call of a session never spends its time on a broken
script."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("TRITON_INTERPRET", "1")  # before triton is first imported in this process

import pytest  # noqa: E402

from helpers import fresh_seed  # noqa: E402

pytest.importorskip("triton")

ROOT = Path(__file__).resolve().parents[1]
MEMO_SITE = Path(__file__).resolve().parent / "interpreter_memo_site"


def _interpreter_env():
    """TRITON_INTERPRET=1, and the interpreter memo (see triton_interpreter_memo.py) in the script
    and in the phase processes it starts."""
    return dict(os.environ, TRITON_INTERPRET="1",
                PYTHONPATH=os.pathsep.join(filter(None, [str(MEMO_SITE), os.environ.get("PYTHONPATH")])))


def test_ab_phase_runs_and_every_variant_matches_the_reference(tmp_path):
    env = _interpreter_env()
    seed = fresh_seed() % (1 << 24)
    cmd = [sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--device", "cpu", "--quick", "--only", "ab",
           "--out", str(tmp_path), "--budget-s", "400", "--rep-ms", "0", "--warmup-ms", "0",
           "--cases", "enhance-TL,anchor-to-all B=1", "--seed", str(seed)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (path,) = tmp_path.glob("*-ab.json")
    rows = json.loads(path.read_text())["rows"]
    kernels = {(r["case"], r["variant"], r["kernel"]) for r in rows}
    assert len(kernels) == 14, kernels  # 2 dtypes x (G = 1: 2 kernels and v33's absorbed path, G = 6: 4 variants)
    assert {k for k in kernels if k[2] == "absorbed"} == {("enhance-TL", v, "absorbed") for v in ("fp32", "bf16-autocast")}
    for r in rows:
        assert r["status"] == "ok", f"--seed {seed}: {r}"
        bound = 1e-5 if r["variant"] == "fp32" else 1e-2
        assert r["rel_err"] <= bound, f"--seed {seed}: {r}"
        assert r["dtype"] == ("torch.float32" if r["variant"] == "fp32" else "torch.bfloat16"), f"--seed {seed}: {r}"
        if r["case"].startswith("anchor"):  # G = 6: forward + backward too
            assert r["grad_rel_err"] <= (1e-4 if r["variant"] == "fp32" else 2e-2), f"--seed {seed}: {r}"
    assert "KERNEL VARIANTS" in (tmp_path / "summary.txt").read_text()


def test_sanitize_case_runs_every_kernel_path():
    """The script compute-sanitizer runs on the GPU (memcheck, racecheck) must itself work."""
    env = _interpreter_env()
    proc = subprocess.run([sys.executable, "-m", "benchmarks.sanitize_case", "--device", "cpu", "--tiny"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    assert lines[-1] == "sanitize case done"
    assert sum(ln.startswith("forward") for ln in lines) == 8 and sum(ln.startswith("backward") for ln in lines) == 16
    assert all(ln.endswith("finite True") for ln in lines[:-1]), lines


def test_host_time_script_runs():
    """benchmarks/host_time.py (host cost of eager calls, kernels stubbed) prints a row per call."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "host_time.py"), "--iters", "2"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = [ln for ln in proc.stdout.splitlines() if ln.startswith("  ") and ln.strip()[-1].isdigit()]
    assert len(rows) == 6, proc.stdout


def test_host_time_of_module_graph_replays():
    """host_time.py --module-graphs: every timed call replayed (the script checks the counts)."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "host_time.py"), "--module-graphs", "--iters", "2"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = [ln for ln in proc.stdout.splitlines() if "through the module's graphs" in ln]
    assert len(rows) == 2 and all(ln.split()[-1].isdigit() and ln.split()[-2].isdigit() for ln in rows), proc.stdout


def test_eager_host_script_writes_a_row_per_case_pass_and_backend(tmp_path):
    """benchmarks/eager_host.py (an eager call's host time on the GPU machine) runs end to end
    on the CPU through the interpreter (--smoke): both passes, both backends, v24's eager training
    path beside the layer node (forward + backward), and the profiles."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "eager_host.py"), "--smoke", "--cases", "enhance-TL",
                           "--dtype", "fp32", "--iters", "1", "--out", str(tmp_path)], cwd=ROOT, env=_interpreter_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = json.loads((tmp_path / "eager-host.json").read_text())["rows"]
    assert {(r["pass"], r["backend"]) for r in rows} == {(p, b) for p in ("forward", "forward+backward")
                                                         for b in ("triton", "reference")} | {
        ("forward+backward", "triton-autograd-layer")}
    assert all(r["host_us"] > 0 and r["synced_us"] >= r["host_us"] for r in rows)
    assert (tmp_path / "eager-host-profiles.txt").read_text().count("==== enhance-TL") == 3


def test_knn_ab_script_times_every_plan_and_checks_them(tmp_path):
    """benchmarks/knn_ab.py (the selection's streaming, whole-row and threshold-first whole-row
    plans side by side) runs on the CPU through the interpreter: a row per shape with every plan
    and the dense reference timed, the plans equal, and a bad --shapes item named."""
    script = str(ROOT / "benchmarks" / "knn_ab.py")
    proc = subprocess.run([sys.executable, script, "--shapes", "1x3x40x5,2x2x70x20", "--out", str(tmp_path)], cwd=ROOT,
                          env=_interpreter_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = json.loads((tmp_path / "knn-ab.json").read_text())["rows"]
    assert [(r["B"], r["M"], r["N"], r["k"]) for r in rows] == [(1, 3, 40, 5), (2, 2, 70, 20)]
    assert all(r["status"] == "ok" and r["streaming_ms"] > 0 and r["whole-row_ms"] > 0
               and r["whole-row-threshold_ms"] > 0 and r["dense_topk_ms"] > 0 for r in rows)
    bad = subprocess.run([sys.executable, script, "--shapes", "1x3x40"], cwd=ROOT, env=_interpreter_env(),
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "BxMxNxk" in bad.stderr and "'1x3x40'" in bad.stderr


def test_knn_threshold_environment_knob():
    """KNARPE_KNN_THRESHOLD_ROWS=1 turns the threshold-first whole rows on for a process (and its
    children: the A/B runs' switch); a value that is not a count fails at import, naming it."""
    code = "from knarpe_kernels.triton import knn; print(knn.KNN_THRESHOLD_ROWS)"
    for value, expect in (("1", "True"), ("0", "False")):
        ok = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                            env=dict(_interpreter_env(), KNARPE_KNN_THRESHOLD_ROWS=value))
        assert ok.returncode == 0 and ok.stdout.split()[-1] == expect, ok.stderr[-2000:]
    bad = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env=dict(_interpreter_env(), KNARPE_KNN_THRESHOLD_ROWS="yes"))
    assert bad.returncode != 0 and "KNARPE_KNN_THRESHOLD_ROWS" in bad.stderr


def test_knn_whole_row_environment_knob_is_checked():
    """KNARPE_KNN_WHOLE_ROW_MAX_KEYS (the A/B runs' switch for child processes) sets the limit at
    import, and a value that is not a key count fails there, naming the variable."""
    code = "from knarpe_kernels.triton import knn; print(knn.KNN_WHOLE_ROW_MAX_KEYS)"
    ok = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                        env=dict(_interpreter_env(), KNARPE_KNN_WHOLE_ROW_MAX_KEYS="0"))
    assert ok.returncode == 0 and ok.stdout.split()[-1] == "0", ok.stderr[-2000:]
    bad = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env=dict(_interpreter_env(), KNARPE_KNN_WHOLE_ROW_MAX_KEYS="lots"))
    assert bad.returncode != 0 and "KNARPE_KNN_WHOLE_ROW_MAX_KEYS must be a non-negative integer" in bad.stderr


def test_heads_probe_script_records_every_variant(tmp_path):
    """benchmarks/heads_probe.py (the heads kernels per layer shape: configs, atomics vs
    coefficient stores, split backward lists) runs every kind of record on a tiny shape."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "heads_probe.py"), "--tiny", "--layers",
                           "tiny-cross", "--splits", "2", "--out", str(tmp_path)], cwd=ROOT, env=_interpreter_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    records = json.loads((tmp_path / "heads_probe.json").read_text())["records"]
    kinds = {r["kind"] for r in records}
    assert {"fwd core (whole)", "fwd core (graph-split)", "bwd core (deterministic)", "bwd core (atomics, whole)",
            "bwd core (atomics, heuristic)", "bwd core (atomics, x2)"} <= kinds, kinds
    assert sum(k.startswith("bwd kernel atomic") for k in kinds) == sum(k.startswith("bwd kernel coef") for k in kinds) > 0
    assert all(r["us"] > 0 for r in records)
    assert proc.stdout.splitlines()[-1].startswith("tiny-cross"), proc.stdout[-500:]


def test_group_probe_script_records_every_variant(tmp_path):
    """benchmarks/group_probe.py (the G = 6 anchor cores per layout and list split) runs every kind
    of record on a tiny shape through the interpreter."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "group_probe.py"), "--tiny", "--out", str(tmp_path)],
                          cwd=ROOT, env=_interpreter_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    records = json.loads((tmp_path / "group_probe.json").read_text())["records"]
    kinds = {r["kind"] for r in records}
    forward = {f"fwd core p={p} {layout} ({plan})" for p in ("0", "0.1") for layout in ("block", "compact")
               for plan in ("whole", "graph-split")}
    backward = {f"bwd core p=0.1 {layout} ({split})" for layout in ("block", "compact") for split in ("whole", "v23 split")}
    assert forward | backward | {"bwd core p=0.1 deterministic"} == kinds, kinds
    assert all(r["us"] > 0 and r["G"] == 6 and (r["D"], r["H"]) == (32, 2) for r in records)
    # the layout each launch ran is the one asked (v38's compact-first fp32 backward switched off for "block")
    assert all(r["ran"] == r["layout"] for r in records if "layout" in r), records


def test_group_probe_times_half_the_heads(tmp_path):
    """--heads 2,1: the tiny shape's cores also at one head of two (d_head kept), v36's probe; a
    head count that does not divide the shape's is refused by name."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "group_probe.py"), "--tiny", "--out", str(tmp_path)]
    proc = subprocess.run(cmd + ["--heads", "2,1", "--dropout", "0"], cwd=ROOT, env=_interpreter_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    records = json.loads((tmp_path / "group_probe.json").read_text())["records"]
    assert {(r["D"], r["H"]) for r in records} == {(32, 2), (16, 1)}
    assert all(r["us"] > 0 for r in records)
    bad = subprocess.run(cmd + ["--heads", "3"], cwd=ROOT, env=_interpreter_env(), capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "--heads" in bad.stderr


def test_group_probe_once_runs_each_core_once_for_a_profiler(tmp_path):
    """--once (for ncu): each dtype's forward and backward core once, untimed, no records written."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "group_probe.py"), "--tiny", "--once", "--dropout", "0",
           "--dtypes", "fp32,bf16", "--out", str(tmp_path)]
    proc = subprocess.run(cmd, cwd=ROOT, env=_interpreter_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("group_probe --once")]
    assert len(lines) == 2 and all("gradients finite: True" in line for line in lines), proc.stdout
    assert not (tmp_path / "group_probe.json").exists()


def test_group_probe_times_launch_configs_against_the_first(tmp_path):
    """--configs: the G = 6 forward and backward at each launch config, each checked against the
    first config's outputs and gradients (fp32: equal to rounding), with the layout each ran; a
    malformed config is refused."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "group_probe.py"), "--tiny", "--dtypes", "fp32",
           "--out", str(tmp_path)]
    proc = subprocess.run(cmd + ["--configs", "16x4x1,32x4x2"], cwd=ROOT, env=_interpreter_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    records = json.loads((tmp_path / "group_probe.json").read_text())["records"]
    # with the layout each ran: fp32, so the backward's is v38's compact one
    assert {r["kind"] for r in records} == {f"{kind} core p=0 config {c} {layout}" for kind, layout in
                                            (("fwd", "block"), ("bwd", "compact")) for c in ("16x4x1", "32x4x2")}
    assert all(r["us"] > 0 and r["rel_diff"] < 1e-5 and r["grad_rel_diff"] < 1e-5 for r in records), records
    bad = subprocess.run(cmd + ["--configs", "24x4x1"], cwd=ROOT, env=_interpreter_env(), capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and "--configs" in bad.stderr


def test_gputests_phase_reads_pytest_verbose_lines(monkeypatch):
    """The gputests phase counts what finished from pytest -v lines, so a run stopped by its time
    share still reports which tests passed and which failed."""
    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.gpu_check import outcomes_of_tests

    lines = ["tests/test_ops.py::test_a[cuda-bf16] PASSED                      [  1%]",
             "tests/test_x.py::test_b SKIPPED (needs a GPU)                       [  2%]",
             "tests/test_x.py::test_c FAILED                                      [  3%]",
             "FAILED tests/test_x.py::test_c - AssertionError: boom",
             "tests/test_x.py::test_d ERROR                                       [  4%]",
             "=========== 1 failed, 1 passed in 3.2s ==========="]
    found = outcomes_of_tests(lines)
    assert found["PASSED"] == ["tests/test_ops.py::test_a[cuda-bf16]"]
    assert found["SKIPPED"] == ["tests/test_x.py::test_b"]
    assert found["FAILED"] == ["tests/test_x.py::test_c"]
    assert found["ERROR"] == ["tests/test_x.py::test_d"]


def test_bench_hptr_plans_chosen_scenes_and_batches():
    """bench_hptr's --scenes / --batch: the items carry the scenes asked for, in that order, and
    the batch (in the scene name too, so rows of different batches never share a key); bad
    values are refused by name."""
    import argparse

    from benchmarks import bench_hptr

    items = bench_hptr.plan(False, False, "cpu", measures=["train"], dtypes=["bf16"],
                            scenes=bench_hptr._scene_list("64x4096,512x1024"), batch=3)
    assert [(it["agents"], it["map"], it["batch"]) for it in items] == [(64, 4096, 3)] * 2 + [(512, 1024, 3)] * 2
    assert {it["scene"] for it in items} == {"A64-M4096-B3", "A512-M1024-B3"}
    assert [it["scene"] for it in bench_hptr.plan(True, False, "cpu", measures=["check"], dtypes=["fp32"])] == [
        "A64-M1024", "A256-M1024"]
    assert bench_hptr._scene_list(" 64X4096, ") == [(64, 4096)]
    for bad in ("64", "64x", "x10", "0x10", "ax3", ","):
        with pytest.raises(argparse.ArgumentTypeError, match="--scenes"):
            bench_hptr._scene_list(bad)
    with pytest.raises(ValueError, match="batch"):
        bench_hptr.plan(True, False, "cpu", batch=0)


def test_bench_hptr_isolated_children_run(tmp_path):
    """bench_hptr's default on CUDA: every item in a child process (argv built by _run_isolated).
    Session 32's first GPU run lost every bench_hptr part to a NameError on that path, which no
    CPU run had taken; --isolate takes it here."""
    out = tmp_path / "iso"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_hptr.py"), "--tiny", "--device", "cpu",
                           "--isolate", "--backends", "reference", "--measures", "offline", "--dtypes", "fp32",
                           "--budget-s", "300", "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, env=_interpreter_env())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = json.loads(next(out.glob("*-hptr.json")).read_text())["rows"]
    assert rows and all(r["status"] == "ok" and r["backend"] == "reference" for r in rows), rows


def test_bench_error_rows_name_the_first_error(monkeypatch):
    """An exception raised while another was handled (a CUDA-graph capture whose end reports only
    'a previous error during capture') keeps the first one: root_cause walks the chain."""
    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.bench_forward import root_cause

    def capture():
        try:
            raise RuntimeError("Triton Error [CUDA]: operation not permitted when stream is capturing")
        except RuntimeError:  # as torch.cuda.graph's __exit__ does: capture_end raises its own
            raise RuntimeError("operation failed due to a previous error during capture")  # noqa: B904

    with pytest.raises(RuntimeError) as info:
        capture()
    assert "not permitted" in str(root_cause(info.value))
    plain = ValueError("x")
    assert root_cause(plain) is plain
    looped = ValueError("a")
    looped.__context__ = looped
    assert root_cause(looped) is looped


def test_item_alarm_ends_the_item_and_a_budget_cut_is_not_a_failure(tmp_path, monkeypatch):
    """An item's alarm escapes the ``except Exception`` of its sub-steps (check_one's per-path
    handlers once recorded it as that path's error and ran the next paths with no alarm left) and
    ends the item: "timeout" when the item's own limit ran out, "skipped" (not a failure) when
    the phase's budget cut the item short (session 42's check counted one such cut as a fail)."""
    import argparse
    import time

    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.bench_forward import Ctx

    swallowed = []

    def item_with_sub_steps():
        for step in range(2):
            try:
                time.sleep(30)
            except Exception:  # noqa: BLE001 - what a sub-step's handler does
                swallowed.append(step)

    def run(deadline, timeout_s):
        args = argparse.Namespace(device="cpu", quick=True, out=str(tmp_path / str(timeout_s)), slug="cpu",
                                  deadline=deadline, warmup_ms=1, rep_ms=1)
        ctx = Ctx(args, "check")
        t0 = time.time()
        assert ctx.item("case|fp32", "check", {"case": "case"}, item_with_sub_steps, timeout_s=timeout_s) is None
        return ctx.results("check").rows, time.time() - t0

    rows, took = run(None, 5.0)
    assert [r["status"] for r in rows] == ["timeout"] and "longer than 5 s" in rows[0]["error"] and took < 8
    rows, took = run(time.time() + 1.5, 60.0)  # the phase has ~1.5 s left: the item gets the 5 s floor
    assert [r["status"] for r in rows] == ["skipped"] and "budget ran out" in rows[0]["error"] and took < 8
    assert swallowed == []


def test_summary_counts_budget_cut_items_as_not_finished(tmp_path, monkeypatch):
    """The check summary lists an item the phase's budget cut short as not finished (counted
    among the skipped), never as a FAIL or a whole-item error; a real whole-item error stays both."""
    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.gpu_check import render_summary

    rows = [{"kind": "attention", "path": "fused", "case": "a", "variant": "fp32", "rel_err": 1e-7, "bound": 1e-5,
             "pass": True, "status": "ok"},
            {"case": "random 3", "variant": "bf16-autocast", "status": "skipped",
             "error": "the phase's time budget ran out 9 s into the item (its own limit 90 s)"},
            {"case": "random 4", "variant": "fp32", "status": "timeout", "error": "item took longer than 90 s"}]
    (tmp_path / "cpu-check.json").write_text(json.dumps({"meta": {}, "rows": rows}))
    text = render_summary(tmp_path, "cpu", {}, 1.0)
    assert "CHECK attention: 1 pass, 0 fail/error, 1 skipped" in text
    assert "1 whole-item errors" in text
    assert "FAIL random 4" in text and "FAIL random 3" not in text
    assert "not finished (the phase's budget): random 3" in text


def test_back_to_back_timing_runs_the_calls_and_the_summary_shows_it(tmp_path, monkeypatch):
    """``back_to_back``: a warm-up call, then the timed calls in a row; the backward table shows
    the caller's graph and the module's graphs back to back beside do_bench's medians."""
    import argparse

    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.bench_forward import Ctx, back_to_back
    from benchmarks.gpu_check import render_summary

    args = argparse.Namespace(device="cpu", quick=True, out=str(tmp_path), slug="cpu", deadline=None,
                              warmup_ms=1, rep_ms=1)
    calls = []
    timing = back_to_back(Ctx(args, "backward"), lambda: calls.append(1), calls=7)
    assert len(calls) == 8 and set(timing) == {"back_to_back_ms", "back_to_back_host_ms"}
    assert all(v >= 0.0 for v in timing.values())
    base = {"kind": "backward", "case": "intra-map B=3", "variant": "bf16-autocast", "status": "ok"}
    rows = [{**base, "impl": "ref-eager", "ms": 10.0, "peak_mib": 900.0},
            {**base, "impl": "triton", "ms": 8.0, "peak_mib": 60.0},
            {**base, "impl": "triton-graph", "ms": 0.664, "back_to_back_ms": 0.651},
            {**base, "impl": "triton-module-graphs", "ms": 0.833, "back_to_back_ms": 0.702},
            {**base, "impl": "triton-graph-v23", "ms": 0.604, "graph_grad_rel_err_vs_eager": 2e-7,
             "group_backward_splits": True}]
    (tmp_path / "cpu-backward.json").write_text(json.dumps({"meta": {}, "rows": rows}))
    text = render_summary(tmp_path, "cpu", {}, 1.0)
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("intra-map B=3"))
    assert "0.833" in line and "12.0x" in line and "0.651/0.702" in line
    v23 = next(ln for ln in text.splitlines() if "v23" in ln)
    assert "whole lists 0.664 -> split 0.604 ms (1.10x)" in v23 and "2.0e-07" in v23
    rows[-1].update(ms=0.730, group_backward_splits=False)  # the default splits: the row ran whole lists
    (tmp_path / "cpu-backward.json").write_text(json.dumps({"meta": {}, "rows": rows}))
    v23 = next(ln for ln in render_summary(tmp_path, "cpu", {}, 1.0).splitlines() if "v23" in ln)
    assert "whole lists 0.730 -> split 0.664 ms (1.10x)" in v23


def test_kernel_profile_ranks_kernels_by_device_time_and_logs_one_line(tmp_path, monkeypatch):
    """A graph row's kernel breakdown: kernels summed by name and ranked by device time, one log
    line, and the summary's top three; nothing on the CPU (no CUDA kernels to profile)."""
    import argparse
    from types import SimpleNamespace

    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.bench_forward import Ctx, kernel_line, kernel_profile, top_kernels

    events = [SimpleNamespace(name="_knarpe_fwd_kernel", device_time_total=60.0),
              SimpleNamespace(name="knn_select_kernel", device_time_total=20.0),
              SimpleNamespace(name="_knarpe_fwd_kernel", device_time_total=30.0),
              SimpleNamespace(name="gemm", device_time_total=None)]
    ranked = top_kernels(events)
    assert [(k["name"], k["calls"], k["us"]) for k in ranked] == [
        ("_knarpe_fwd_kernel", 2, 90.0), ("knn_select_kernel", 1, 20.0), ("gemm", 1, 0.0)]
    line = kernel_line({"kernels": 4, "kernel_us": 110.0, "top_kernels": ranked})
    assert line.startswith("    kernels 4, 110.0 us:") and "_knarpe_fwd_kernel x2 90.0" in line
    assert kernel_line({"ms": 1.0}) is None and kernel_line(None) is None
    args = argparse.Namespace(device="cpu", quick=True, out=str(tmp_path), slug="cpu", deadline=None,
                              warmup_ms=1, rep_ms=1)
    assert kernel_profile(Ctx(args, "forward"), lambda: None) == {}
    # the summary lists each headline row's graph kernels under the forward table
    from benchmarks.gpu_check import render_summary

    base = {"kind": "forward", "case": "anchor-to-all B=1", "variant": "bf16-autocast", "status": "ok", "headline": True}
    rows = [{**base, "impl": "ref-eager", "ms": 2.0}, {**base, "impl": "triton-fused", "ms": 0.9},
            {**base, "impl": "triton-graph", "ms": 0.126, "kernels": 4, "kernel_us": 110.0, "top_kernels": ranked}]
    (tmp_path / "cpu-forward.json").write_text(json.dumps({"meta": {}, "rows": rows}))
    text = render_summary(tmp_path, "cpu", {}, 1.0)
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("anchor-to-all B=1") and "_knarpe" in ln)
    assert "110.0" in line and "_knarpe_fwd_kernel 90.0; knn_select_kernel 20.0; gemm 0.0" in line


def test_cases_option_takes_case_and_family_names_and_reports_the_rest(monkeypatch):
    """--cases: a case's own name or its family's (no " B=" suffix: every batch size), in the
    phase's order; names that match no case come back, for the phase's log (session 51's forward
    phase ran one case of three, "anchor-to-all" naming none of its B = 1 / B = 3 cases)."""
    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks import cases as C

    picked, unmatched = C.pick_cases(C.CASES, "anchor-to-all, many agents,intra-map B=3,no such case")
    assert [c.name for c in picked] == [c.name for c in C.CASES if c.name in (
        "anchor-to-all B=1", "anchor-to-all B=3", "many agents", "intra-map B=3")]
    assert len(picked) == 4 and unmatched == ["no such case"]
    assert C.case_family(C.find_case("anchor-to-all B=3")) == "anchor-to-all"
    assert C.case_family(C.find_case("many agents")) == "many agents"
    b3 = [c.with_batch(3) for c in C.CASES]
    assert {c.name for c in C.pick_cases(b3, "anchor-to-all")[0]} == {"anchor-to-all B=3"}


def test_gpu_ab_script_runs_every_part_in_order(tmp_path):
    """benchmarks/gpu_ab.sh (one device call: tests, G = 6 probe on both trees, whole-model A/B,
    extra scenes, eager host profile) with every knob set, its commands stubbed: each part runs
    once, in order, in the right tree, the probe files are copied into the baseline, and no part
    gets a non-positive budget."""
    bin_dir, out, base = tmp_path / "bin", tmp_path / "out", tmp_path / "base"
    bin_dir.mkdir()
    (base / "knarpe_kernels").mkdir(parents=True)
    (base / "benchmarks").mkdir()
    log = tmp_path / "calls.txt"
    (bin_dir / "python").write_text(f'#!/bin/bash\necho "$(basename "$PWD") $*" >> {log}\n')
    (bin_dir / "nvidia-smi").write_text("#!/bin/bash\necho stub-gpu\n")
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}", OUT=str(out), PROBE_AGENTS="64,512",
               EAGER_HOST="1", EXTRA_SCENES="512x1024", NEW_ENV="KNARPE_GROUP_BACKWARD_SPLITS=1")
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_ab.sh"), str(base), "575"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    calls = log.read_text().splitlines()
    parts = [("pytest", ROOT.name), ("group_probe.py", ROOT.name), ("group_probe.py", "base"),
             ("bench_hptr.py", ROOT.name), ("bench_hptr.py", "base"), ("bench_hptr.py --scenes 512x1024", ROOT.name),
             ("eager_host.py", ROOT.name)]
    assert len(calls) == len(parts), calls
    for call, (what, tree) in zip(calls, parts):
        assert call.startswith(tree + " ") and what in call, (call, what, tree)
        budgets = [int(v) for k, v in zip(call.split(), call.split()[1:]) if k == "--budget-s"]
        assert all(b > 0 for b in budgets), call
    assert {p.name for p in (base / "benchmarks").iterdir()} == {"group_probe.py", "heads_probe.py"}
    assert (out / "all.tgz").is_file()
