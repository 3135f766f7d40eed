"""Tests of pcm_lite.evaluation.evaluate and ``pcm-lite evaluate``: baselines and checkpoints on folders."""

from __future__ import annotations

import json
import math

import pytest

from pcm_lite.config import Config, FeatureConfig, ModelConfig, TrainConfig
from pcm_lite.evaluation.evaluate import (
    csv_table,
    evaluate,
    fmt,
    make_baseline,
    markdown_table,
    metrics_table,
)
from pcm_lite.evaluation.metrics import METRICS


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Feature caches of these tests go to a temporary folder, not the repo's .cache."""
    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))


def tiny_cfg() -> Config:
    """Small sizes, for speed."""
    return Config(
        features=FeatureConfig(max_agents=4, max_polylines=8, polyline_points=4),
        model=ModelConfig(d=16, num_heads=2, num_latents=4, enc_self_layers=1, dec_layers=1, ode_hidden=16,
                          ode_layers=2),
        train=TrainConfig(epochs=1, batch_size=4, val_fraction=0.34),
        name="tiny",
    )


def test_constant_velocity_is_exact_on_constant_velocity_tracks(tiny_db):
    """The tiny scenarios' vehicles drive at constant velocity: CV must hit them (and CTRV nearly)."""
    cfg = tiny_cfg()
    res = evaluate(make_baseline("cv"), [tiny_db], cfg)
    assert res["n"] > 0 and set(res["groups"]) == {"all", "testville"}
    row = res["groups"]["all"]
    assert set(METRICS) <= set(row) and row["n"] == res["n"]
    assert row["minADE6"] < 0.05 and row["minFDE6"] < 0.1 and row["miss_rate"] == 0.0
    assert row["brier_minFDE"] >= row["minFDE6"]  # + (1 - p)^2
    assert len(res["per_sample"]["minFDE6"]) == res["n"] == len(res["meta"])
    ctrv = evaluate(make_baseline("ctrv"), [tiny_db], cfg)["groups"]["all"]
    assert ctrv["minFDE6"] < 0.5


def test_markdown_and_csv_tables():
    rows = [{"method": "A", "minFDE6": (1.23456, 0.1), "miss_rate": 0.5}, {"method": "B", "minFDE6": 2.0}]
    cols = [("method", "Method"), ("minFDE6", "minFDE6"), ("miss_rate", "Miss Rate")]
    md = markdown_table(rows, cols)
    lines = md.strip().splitlines()
    assert lines[0] == "| Method | minFDE6 | Miss Rate |" and len(lines) == 4
    assert "1.235 ± 0.100" in lines[2] and "| – |" in lines[3]
    csv = csv_table(rows, cols).splitlines()
    assert csv[0] == "method,minFDE6,minFDE6_std,miss_rate" and csv[1].startswith("A,1.23456,0.1,0.5")
    assert fmt(float("nan")) == "–" and fmt(3) == "3"
    table = metrics_table({"all": {k: 1.0 for k in METRICS} | {"n": 3}, "x": {k: 2.0 for k in METRICS}})
    assert table.index("| x |") < table.index("| all |")


def test_evaluate_checkpoint_uses_eval_mode_and_cli_writes_files(tiny_db, tmp_path, capsys):
    from pcm_lite.cli.main import main
    from pcm_lite.model.checkpoint import load_checkpoint
    from pcm_lite.training.loop import train

    res = train(tiny_cfg(), [tiny_db], out_dir=tmp_path / "run", max_steps=2, threads=1, progress=False)
    model, cfg, _ = load_checkpoint(res["best"])
    model.train()
    calls = []
    orig = model.forward

    def spy(batch, *a, **kw):
        calls.append(model.training)
        return orig(batch, *a, **kw)

    model.forward = spy
    out = evaluate(model, [tiny_db], cfg)
    assert calls and not any(calls) and model.training  # evaluated in eval mode, mode restored
    assert all(math.isfinite(out["groups"]["all"][k]) for k in METRICS)

    ev = str(tmp_path / "ev")
    assert main(["evaluate", "--checkpoint", res["best"], "--data", str(tiny_db), "--out", ev,
                 "--name", "pcm_tiny"]) == 0
    js = json.loads((tmp_path / "ev" / "pcm_tiny.json").read_text())
    assert js["n"] > 0 and set(METRICS) <= set(js["groups"]["all"])
    md = (tmp_path / "ev" / "pcm_tiny.md").read_text()
    assert "brier-minFDE" in md and "| testville |" in md
    assert main(["evaluate", "--baseline", "ctrv", "--data", str(tiny_db), "--out", ev]) == 0
    assert (tmp_path / "ev" / "ctrv.md").is_file() and "minFDE6" in capsys.readouterr().out


def test_evaluate_rejects_a_folder_that_is_not_a_database(tmp_path, capsys):
    from pcm_lite.cli.main import main

    (tmp_path / "empty").mkdir()
    empty = str(tmp_path / "empty")
    code = main(["evaluate", "--baseline", "cv", "--data", empty, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "holds no ScenarioNet database (no dataset_summary.pkl and no sd_*.pkl" in err
    code = main(["evaluate", "--baseline", "cv", "--data", str(tmp_path / "nope"), "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.endswith("-- check the path (pcm-lite make-data writes a synthetic database)")
    assert "nope does not exist" in err and "ScenarioNet database" not in err and len(err.splitlines()) == 1


def test_evaluate_refuses_non_finite_weights_naming_the_tensor(tiny_db, tmp_path, capsys):
    import torch

    from pcm_lite.cli.main import main
    from pcm_lite.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from pcm_lite.model.pcm import build

    cfg = tiny_cfg()
    sd = build(cfg).state_dict()
    name = next(k for k, v in sd.items() if v.is_floating_point() and v.numel() > 1)
    sd[name] = sd[name].clone()
    sd[name].view(-1)[1] = float("nan")
    path = save_checkpoint(tmp_path / "nan.pt", state_dict=sd, config=cfg.to_dict(), model_name="pcm")
    with pytest.raises(CheckpointError, match=name.replace(".", r"\.")):
        load_checkpoint(path)
    load_checkpoint(path, check_finite=False)  # readable when asked to skip the check
    code = main(["evaluate", "--checkpoint", str(path), "--data", str(tiny_db), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "non-finite weights" in err and name in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()  # refused before anything was evaluated or written
    sd[name] = torch.zeros_like(sd[name])  # the same checkpoint with finite weights is accepted
    save_checkpoint(path, state_dict=sd, config=cfg.to_dict(), model_name="pcm")
    assert load_checkpoint(path)[1] == cfg


@pytest.mark.real
def test_baselines_on_real_waymo_data(real_dir):
    folders = sorted(p for p in real_dir.rglob("dataset_summary.pkl"))
    if not folders:
        pytest.skip(f"no ScenarioNet database under {real_dir}")
    res = evaluate(make_baseline("ctrv"), [folders[0].parent], Config())
    if res["n"] == 0:
        pytest.skip("no predictable targets in the real sample")
    row = res["groups"]["all"]
    assert all(math.isfinite(row[k]) for k in METRICS) and 0.0 <= row["miss_rate"] <= 1.0
    assert row["minADE6"] < row["minFDE6"] < 100.0  # physics errors grow with the horizon; sane magnitudes
    assert row["brier_minFDE"] >= row["minFDE6"] and row["n"] == res["n"]
