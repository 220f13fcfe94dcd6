"""benchmarks.plot: which result files make a device's section of docs/benchmarks.md."""

import json

import pytest

from benchmarks import plot


def _write(folder, name, kind, date, head, rows=()):
    meta = {"slug": "some-gpu", "device": "Some GPU", "date_utc": date, "git_head": head, "kind": kind}
    (folder / f"{name}.json").write_text(json.dumps({"meta": meta, "rows": list(rows)}))


def _forward_row(ms):
    return {"case": "intra-map B=1", "variant": "fp32", "kind": "forward", "impl": "ref-eager", "status": "ok",
            "ms": ms, "headline": True}


def test_newest_file_of_each_kind_wins_and_older_tables_say_so(tmp_path):
    _write(tmp_path, "some-gpu-env", "env", "2026-01-01T00:00:00Z", "aaa")
    _write(tmp_path, "some-gpu-knn", "knn", "2026-01-01T00:00:00Z", "aaa",
           [{"case": "c", "impl": "triton", "status": "ok", "ms": 1.0, "B": 1, "M": 2, "N": 3, "k": 1}])
    _write(tmp_path, "some-gpu-forward", "forward", "2026-01-01T00:00:00Z", "aaa", [_forward_row(9.0)])
    _write(tmp_path, "some-gpu-s2-env", "env", "2026-02-01T00:00:00Z", "bbb")
    _write(tmp_path, "some-gpu-s2-forward", "forward", "2026-02-01T00:00:00Z", "bbb", [_forward_row(4.0)])
    # files that are not GPU-check phases: a test run's summary and a model benchmark's check
    (tmp_path / "some-gpu-s2-gputests-knn.json").write_text(json.dumps({"rc": 0, "summary": "1 passed"}))
    (tmp_path / "some-gpu-hptr-check.json").write_text(json.dumps({"meta": {"device": "x"}, "rows": []}))

    runs = plot.find_runs([tmp_path])

    assert list(runs) == ["some-gpu"]
    assert runs["some-gpu"]["forward"]["meta"]["git_head"] == "bbb"
    assert runs["some-gpu"]["env"]["meta"]["git_head"] == "bbb"
    assert runs["some-gpu"]["knn"]["meta"]["git_head"] == "aaa"
    text = plot.section("some-gpu", runs["some-gpu"], tmp_path, plots=False)
    knn_part = text.split("### Neighbour selection alone", 1)[1]
    assert knn_part.lstrip().startswith("From an earlier run: 2026-01-01T00:00:00Z, commit aaa")
    assert "From an earlier run" not in text.split("### Neighbour selection alone", 1)[0]


def test_plots_draw_the_graph_replays(tmp_path):
    """The CUDA-graph rows (the kernels' time without the host) are plotted beside the eager ones."""
    pytest.importorskip("matplotlib")
    row = {"case": "intra-map B=1", "variant": "bf16-autocast", "headline": True, "series": "map", "M": 1024, "B": 1,
           "impl": {"triton-graph": {"status": "ok", "ms": 0.1}, "ref-graph": {"status": "ok", "ms": 0.6}}}
    assert {"ref-graph", "triton-graph"} <= set(plot.IMPL_STYLE)
    names = plot.make_plots("some-gpu", [row], tmp_path)
    assert names == ["bench-some-gpu-time.png", "bench-some-gpu-cases.png"]
    assert all((tmp_path / n).stat().st_size > 0 for n in names)
