"""The trained models in checkpoints/: small, intact, reproducible, and clear errors when they are not."""

from __future__ import annotations

import json
import shutil

import pytest

from pcm_lite import paths
from pcm_lite.cli.main import main
from pcm_lite.experiments.shipped import (
    REMAKE,
    SHIPPED,
    TOLERANCE,
    load_shipped,
    read_record,
    shipped_path,
    verify_shipped,
)
from pcm_lite.model.checkpoint import CheckpointError


def test_every_variant_ships_small():
    total = 0
    for v in SHIPPED:
        pt = shipped_path(v)
        assert pt.is_file(), f"{pt} is missing: run `{REMAKE}`"
        rec = read_record(v)
        assert rec["bytes"] == pt.stat().st_size and rec["command"] == REMAKE
        assert rec["data"]["train_scenarios"] > 0 and "source" in rec["metrics"]
        total += pt.stat().st_size
    assert shipped_path("pcm").stat().st_size <= 5 * 1024 * 1024
    assert total <= 6 * 1024 * 1024  # four lite models, weights only


@pytest.mark.parametrize("variant", list(SHIPPED))
def test_reload_reproduces_recorded_metrics(variant):
    res = verify_shipped(variant)
    assert res["ok"], (f"{variant}: largest difference {res['max_abs_diff']:.2e} ({res['worst']}; tolerance "
                       f"{TOLERANCE}), jerk/curvature rate {res['max_rel_diff']:.1e} relative")
    assert res["max_abs_diff"] <= TOLERANCE  # minADE6, minFDE6, brier, miss rate, off-road: to 1e-4


def test_trained_pcm_beats_its_untrained_self():
    """A shipped model is trained: in-domain it is far better than the physics rollout it starts from."""
    rec = read_record("pcm")
    assert rec["metrics"]["source"]["minFDE6"] < 8.0
    assert rec["best_epoch"] is not None and rec["best_epoch"] >= 1


def _copy(tmp_path):
    folder = tmp_path / "ckpt"
    shutil.copytree(paths.checkpoints_dir(), folder)
    return folder


def test_missing_file_says_how_to_remake(tmp_path):
    folder = _copy(tmp_path)
    (folder / "pcm.pt").unlink()
    with pytest.raises(FileNotFoundError, match="pcm-lite checkpoints make"):
        load_shipped("pcm", folder)
    with pytest.raises(ValueError, match="shipped: pcm"):
        load_shipped("transformer", folder)


def test_truncated_or_changed_file_is_refused(tmp_path):
    folder = _copy(tmp_path)
    pt = folder / "pcm.pt"
    pt.write_bytes(pt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="SHA-256 does not match.*pcm-lite checkpoints make"):
        load_shipped("pcm", folder)
    rec = json.loads((folder / "pcm.json").read_text())
    rec["sha256"] = __import__("hashlib").sha256(pt.read_bytes()).hexdigest()  # a matching record
    (folder / "pcm.json").write_text(json.dumps(rec))
    with pytest.raises(CheckpointError, match="truncated or corrupt.*pcm-lite checkpoints make"):
        load_shipped("pcm", folder)
    (folder / "pcm.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not a readable JSON record"):
        load_shipped("pcm", folder)


def test_verify_notices_a_changed_record(tmp_path, capsys):
    """A record off by 2e-4 in minFDE6, or by 5 % in jerk, does not verify; the CLI names the mismatch."""
    folder = _copy(tmp_path)
    rec = json.loads((folder / "pcm.json").read_text())
    rec["metrics"] = {"source": rec["metrics"]["source"]}  # one test set keeps it quick
    good = dict(rec["metrics"]["source"])
    for key, value in (("minFDE6", good["minFDE6"] + 2e-4), ("jerk_p95", good["jerk_p95"] * 1.05)):
        rec["metrics"]["source"] = {**good, key: value}
        (folder / "pcm.json").write_text(json.dumps(rec))
        res = verify_shipped("pcm", folder)
        assert not res["ok"], key
        assert res["worst"] == "source/minFDE6" if key == "minFDE6" else res["max_rel_diff"] > 0.04
    assert main(["checkpoints", "verify", "--variants", "pcm", "--out", str(folder)]) == 2
    captured = capsys.readouterr()
    assert "MISMATCH" in captured.out and "did not reproduce" in captured.err
    rec["metrics"]["source"] = good
    (folder / "pcm.json").write_text(json.dumps(rec))
    assert verify_shipped("pcm", folder)["ok"]


def test_verify_refuses_a_record_with_nothing_to_compare(tmp_path):
    """Empty, NaN or text metrics, or a config that disagrees with the .pt, never verify as OK."""
    folder = _copy(tmp_path)
    rec = json.loads((folder / "pcm.json").read_text())
    good = {"source": rec["metrics"]["source"]}
    cases = [{}, {"source": {}}, {"source": {k: float("nan") for k in good["source"]}},
             {"source": {**good["source"], "minFDE6": "3.1"}}]
    for metrics in cases:
        (folder / "pcm.json").write_text(json.dumps({**rec, "metrics": metrics}))
        assert not verify_shipped("pcm", folder)["ok"], metrics
    changed = json.loads(json.dumps(rec))
    changed["config"]["model"]["d"] = 2 * changed["config"]["model"]["d"]
    (folder / "pcm.json").write_text(json.dumps({**changed, "metrics": good}))
    res = verify_shipped("pcm", folder)
    assert not res["ok"] and "config" in res["worst"]


def test_cli_list_and_errors(tmp_path, capsys):
    assert main(["checkpoints", "list"]) == 0
    assert "PCM-lite" in capsys.readouterr().out
    folder = _copy(tmp_path)
    (folder / "wayformer.pt").unlink()
    assert main(["checkpoints", "verify", "--variants", "wayformer", "--out", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pcm-lite checkpoints make" in err[0]
