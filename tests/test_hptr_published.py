"""hptr.published: the name table, loading published state dicts, export, and the convert CLI.

Run from the repository root: ``python -m pytest tests/test_hptr_published.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import hptr
from helpers import fresh_seed
from hptr import published
from hptr.model import count_parameters
from test_hptr_model import SMALL, random_published_state_dict, reference_shapes

WOMD_PARAMETERS = 15141841
UNUSED_ANCHOR_RPE = 2 * (512 * 256 + 512)  # two anchor layers' never-used attn_src.mlp_rpe


def test_full_size_published_state_dict_is_consumed_entirely():
    seed = fresh_seed()
    sd = random_published_state_dict(seed)
    assert len(sd) == 280
    model = hptr.HPTR()
    assert count_parameters(model) == WOMD_PARAMETERS
    assert sum(p.numel() for p in model.parameters() if p.requires_grad) == WOMD_PARAMETERS - UNUSED_ANCHOR_RPE
    report = hptr.load_published_state_dict(model, sd)
    assert report.ok and not report.unexpected and not report.missing and not report.mismatched
    table = dict(published.name_table(model.config))
    consumed = set(table) | set(report.ignored)
    assert consumed == set(sd), sorted(set(sd) ^ consumed)
    assert sorted(report.loaded) == sorted(model.state_dict())
    assert set(report.ignored) == set(published.FREQ_BUFFERS)
    ours = model.state_dict()
    for pub, mine in table.items():
        assert torch.equal(ours[mine], sd[pub]), pub


def test_name_table_is_a_bijection_onto_our_state_dict():
    for cfg in (hptr.HPTR().config, {**hptr.HPTR().config, "keep_unused_published_params": False},
                hptr.HPTR(**{**SMALL, "n_intra_map_layers": 2, "n_anchor_layers": 3}).config):
        model = hptr.HPTR(**cfg)
        rows = published.name_table(model.config)
        pubs, ours = [p for p, _ in rows], [o for _, o in rows]
        assert len(set(pubs)) == len(pubs) and len(set(ours)) == len(ours)
        assert set(ours) == set(model.state_dict())


def test_published_names_and_shapes_are_the_reference_list():
    model = hptr.HPTR()
    exported = published.to_published_state_dict(model)
    shapes = reference_shapes()
    assert list(exported) != [] and set(exported) == set(shapes)
    for name, t in exported.items():
        assert tuple(t.shape) == shapes[name], name


def test_round_trip_ours_published_ours():
    torch.manual_seed(fresh_seed() % 2**31)
    a = hptr.HPTR(**SMALL)
    with torch.no_grad():
        for p in a.parameters():
            p.add_(torch.randn_like(p))  # nothing left at its initial value (e.g. zero biases)
    b = hptr.HPTR(**SMALL)
    report = hptr.load_published_state_dict(b, published.to_published_state_dict(a))
    assert report.ok
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # and published -> ours -> published gives back the same tensors
    sd = random_published_state_dict(fresh_seed(), 32, 4)
    hptr.load_published_state_dict(b, sd)
    back = published.to_published_state_dict(b)
    assert back.keys() == sd.keys()
    assert all(torch.equal(back[k], sd[k]) for k in sd)


def test_missing_unexpected_and_mismatched_keys_are_named():
    model = hptr.HPTR(**SMALL)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    sd = random_published_state_dict(fresh_seed(), 32, 4)
    gone = "decoder._decoders.0.tf_reinforce_agent.1.layers.0.norm_src.bias"
    del sd[gone]
    sd["decoder._decoders.0.tf_reinforce_all.0.layers.0.norm1.weight"] = torch.ones(32)
    sd["intra_class_encoder.tf_map.0.layers.0.linear1.weight"] = torch.zeros(7, 32)
    sd["pose_rpe.pe_yaw.freqs"] = sd["pose_rpe.pe_yaw.freqs"] * 2
    with pytest.raises(published.PublishedStateDictError) as info:
        hptr.load_published_state_dict(model, sd)
    msg = str(info.value)
    for name in (gone, "tf_reinforce_all.0.layers.0.norm1.weight", "tf_map.0.layers.0.linear1.weight",
                 "pose_rpe.pe_yaw.freqs"):
        assert name in msg, name
    report = info.value.report
    assert report.missing == [gone]
    assert report.unexpected == ["decoder._decoders.0.tf_reinforce_all.0.layers.0.norm1.weight"]
    assert set(report.mismatched) == {"intra_class_encoder.tf_map.0.layers.0.linear1.weight", "pose_rpe.pe_yaw.freqs"}
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "a strict failure must copy nothing"
    # non-strict: copies what fits, reports the rest
    report = hptr.load_published_state_dict(model, sd, strict=False)
    assert report.missing == [gone] and not report.ok
    assert "enhance_agent.1.self_norm.bias" not in report.loaded
    assert "intra_map.0.ff.linear1.weight" not in report.loaded
    assert len(report.loaded) == len(after) - 2


def test_unused_anchor_rpe_can_be_dropped_with_a_reason():
    model = hptr.HPTR(**SMALL, keep_unused_published_params=False)
    sd = random_published_state_dict(fresh_seed(), 32, 4)
    report = hptr.load_published_state_dict(model, sd)
    dropped = {k for k, why in report.ignored.items() if "never used" in why}
    assert dropped == {f"decoder._decoders.0.tf_reinforce_anchor.layers.{i}.attn_src.mlp_rpe.{p}"
                       for i in range(2) for p in ("weight", "bias")}
    assert hptr.HPTR(keep_unused_published_params=False).config["keep_unused_published_params"] is False
    assert count_parameters(hptr.HPTR(keep_unused_published_params=False)) == WOMD_PARAMETERS - UNUSED_ANCHOR_RPE
    # the published forward never reads them: both models compute the same function
    full = hptr.HPTR(**SMALL).eval()
    hptr.load_published_state_dict(full, sd)
    from test_hptr_model import make_inputs

    inputs = make_inputs(0)
    with torch.no_grad():
        assert torch.equal(full(**inputs)[2], model.eval()(**inputs)[2])


def test_infer_config_reads_sizes_off_the_shapes():
    cfg = published.infer_config(random_published_state_dict(0))
    womd = hptr.HPTR().config
    for key, value in cfg.items():
        assert womd[key] == value, key
    small = published.infer_config(random_published_state_dict(0, 32, 4), n_head=2)
    assert small["hidden_dim"] == 32 and small["n_future_steps"] == 4 and small["n_head"] == 2


class NotATensor:
    """A pickled object other than tensors and containers: weights_only=True refuses it."""


def _lightning_checkpoint(sd):
    state = {f"model.{k}": v for k, v in sd.items()}
    state["pre_processing.1.history_step_ohe"] = torch.eye(11)  # WaymoMotion's other buffers
    return {"state_dict": state, "epoch": 3, "global_step": 100}


def test_convert_cli(tmp_path: Path, capsys):
    sd = random_published_state_dict(fresh_seed(), 32, 4)
    src, dst = tmp_path / "in.ckpt", tmp_path / "out.pt"
    torch.save(_lightning_checkpoint(sd), src)
    assert published.main(["convert", str(src), str(dst), "--n-head", "2"]) == 0
    out = capsys.readouterr().out
    assert "pre_processing.1.history_step_ohe" in out and "set aside" in out
    model = published.load_converted(str(dst), backend="reference")
    reference = hptr.HPTR(**{**SMALL, "n_head": 2})
    hptr.load_published_state_dict(reference, sd)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in reference.state_dict().items())
    assert model.config["n_head"] == 2 and model.config["hidden_dim"] == 32

    # a missing key: reported by name, nothing written
    broken = dict(sd)
    del broken["intra_class_encoder.fc_tl.fc_layers.2.bias"]
    torch.save(broken, src)
    dst2 = tmp_path / "out2.pt"
    assert published.main(["convert", str(src), str(dst2), "--n-head", "2"]) == 1
    assert "intra_class_encoder.fc_tl.fc_layers.2.bias" in capsys.readouterr().err
    assert not dst2.exists()
    assert published.main(["convert", str(src), str(dst2), "--n-head", "2", "--non-strict"]) == 0
    assert dst2.exists()


def test_convert_cli_as_module(tmp_path: Path):
    """``python -m hptr.published convert`` and an unreadable (non-weights-only) input."""
    src, dst = tmp_path / "in.pt", tmp_path / "out.pt"
    torch.save(random_published_state_dict(0, 32, 4), src)
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    run = subprocess.run([sys.executable, "-m", "hptr.published", "convert", str(src), str(dst), "--n-head", "2"],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "RuntimeWarning" not in run.stderr
    assert dst.exists()

    torch.save({"state_dict": {}, "hyper_parameters": NotATensor()}, src)
    assert published.main(["convert", str(src), str(dst)]) == 2
