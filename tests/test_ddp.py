"""Data-parallel training, run for real: ``torchrun --nproc_per_node=2`` on the CPU (gloo).

One launch of two processes runs ``pcm-lite train`` (the command line, as users launch it), the same run
interrupted after its first epoch and resumed, and a run whose loss turns NaN on rank 1 only; the test then
compares with one process at the same global batch (a few seconds of training in all).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from conftest import make_tiny_raw_scenario

from pcm_lite.cli.main import main
from pcm_lite.data.scenarionet import write_dataset
from pcm_lite.outputs import MARKER

REPO = Path(__file__).resolve().parents[1]
#: Wayformer-lite for the comparison with one process: PCM's intervened branch scores a Gaussian draw whose
#: numbers depend on how the batch is split (each rank draws for its half), so PCM runs agree with one
#: process only in distribution; Wayformer-lite has no random draw and must agree to rounding
ARGS = ["--model", "wayformer", "--epochs", "2", "--lr", "0.003", "--no-progress", "--threads", "1"]

SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    from pathlib import Path
    import torch
    from pcm_lite.cli.main import main
    from pcm_lite.config import get_config
    from pcm_lite.model.losses import pcm_loss
    from pcm_lite.training.distributed import distributed
    from pcm_lite.training.loop import NonFiniteLossError, train

    db, out, args = sys.argv[1], Path(sys.argv[2]), sys.argv[3:]
    with distributed() as (rank, world):
        res = {"rank": rank, "world": world}
        res["rc"] = main(["train", "--data", db, "--batch-size", "2", "--out", str(out / "cli"), *args])
        base = get_config("lite")
        tr = dataclasses.replace(base.train, epochs=2, batch_size=2, lr=0.003)
        cfg = dataclasses.replace(base, train=tr)
        kw = {"model_name": "wayformer", "progress": False}  # the run of the command line above
        train(cfg, [db], out_dir=out / "resumed", stop_after_epoch=1, **kw)
        r = train(cfg, [db], out_dir=out / "resumed", resume=out / "resumed" / "last.pt", **kw)
        res["resumed"] = r["history"]
        calls = [0]

        def nan_on_rank_1(o, batch):
            loss, parts = pcm_loss(o, batch, cfg.model.lambda_do)
            calls[0] += 1
            return (loss * float("nan") if rank == 1 and calls[0] == 2 else loss), parts

        try:
            train(cfg, [db], out_dir=out / "nan", loss_fn=nan_on_rank_1, **kw)
        except NonFiniteLossError as e:
            res["nan"] = str(e)
        (out / f"rank{rank}.json").write_text(json.dumps(res))
""")


def losses(run: Path) -> list[float]:
    with open(run / "train_log.csv") as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def test_two_processes_train_like_one_at_the_same_global_batch(tmp_path):
    db = tmp_path / "db"
    write_dataset(db, [make_tiny_raw_scenario(i) for i in range(11)])  # 10 train scenes, 20 samples
    script = tmp_path / "ddp_script.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                        str(script), str(db), str(tmp_path / "ddp"), *ARGS],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=280)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    ranks = [json.loads((tmp_path / "ddp" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [(r["rank"], r["world"], r["rc"]) for r in ranks] == [(0, 2, 0), (1, 2, 0)]

    # one process, batch 4 = the two ranks' 2 + 2
    assert main(["train", "--data", str(db), "--batch-size", "4", "--out", str(tmp_path / "one"), *ARGS]) == 0
    one, two = losses(tmp_path / "one"), losses(tmp_path / "ddp" / "cli")
    assert len(one) == len(two) >= 4
    worst = max(abs(a - b) / abs(a) for a, b in zip(one, two))
    print(f"2 processes vs 1: {len(one)} steps, largest relative loss difference {worst:.2e}")
    assert worst < 1e-3, (one, two)
    h1 = json.loads((tmp_path / "one" / "history.json").read_text())
    h2 = json.loads((tmp_path / "ddp" / "cli" / "history.json").read_text())
    assert abs(h1[-1]["val_minADE6"] - h2[-1]["val_minADE6"]) / h1[-1]["val_minADE6"] < 1e-3

    # rank 0 alone wrote the run folder, and printed
    names = sorted(x.name for x in (tmp_path / "ddp" / "cli").iterdir())
    assert names == [MARKER, "best.pt", "history.json", "last.pt", "train_log.csv"]  # the marker: train's
    assert p.stdout.count("checkpoints:") == 1

    # resumed under DDP == uninterrupted under DDP
    for r in ranks:
        assert [round(h["train_loss"], 6) for h in r["resumed"]] == [round(h["train_loss"], 6) for h in h2]
        assert [round(h["val_minADE6"], 6) for h in r["resumed"]] == [round(h["val_minADE6"], 6) for h in h2]

    # a NaN on rank 1 stops both ranks at the same step, before any NaN weight is written
    assert all("non-finite loss" in r.get("nan", "") for r in ranks)
    assert {r["nan"].split(" in the epoch")[0] for r in ranks} == {r["nan"].split(" in the epoch")[0]
                                                                    for r in ranks[:1]}
    assert "global step 2 " in ranks[0]["nan"]
    assert not (tmp_path / "ddp" / "nan" / "last.pt").exists()
