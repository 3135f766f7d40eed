"""The command line says no in one line: every failure and every argument error ends in
``pcm-lite <cmd>: error: <what> -- <what to do>`` on stderr with exit code 2 and no traceback (``--debug``
shows it); ``--help`` gives every option's default; ``--resume`` refuses flags that contradict the stored run.
"""

from __future__ import annotations

import argparse
import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pcm_lite.cli import main as cli
from pcm_lite.cli.common import HelpFormatter
from pcm_lite.config import Config, FeatureConfig, ModelConfig, TrainConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Feature caches of these tests go to a temporary folder, not the repo's .cache."""
    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))


def tiny_cfg(epochs: int = 2) -> Config:
    """Small sizes, for speed."""
    return Config(
        features=FeatureConfig(max_agents=4, max_polylines=8, polyline_points=4),
        model=ModelConfig(d=16, num_heads=2, num_latents=4, enc_self_layers=1, dec_layers=1, ode_hidden=16,
                          ode_layers=2),
        train=TrainConfig(epochs=epochs, batch_size=4, val_fraction=0.34),
        name="tiny",
    )


def one_error_line(err: str, command: str) -> str:
    """The single line of ``err`` (asserted single, traceback-free, in the standard form)."""
    lines = [ln for ln in err.split("\n") if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith(f"pcm-lite {command}: error: ") and " -- " in lines[0], lines[0]
    return lines[0]


def run_main(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


# ------------------------------------------------------------------------------------------------------------
# the three mistakes, in a real process
# ------------------------------------------------------------------------------------------------------------
def test_three_cli_mistakes_end_in_one_line_exit_2(tmp_path, tiny_db):
    from pcm_lite.model.checkpoint import save_checkpoint
    from pcm_lite.model.pcm import build

    cfg = tiny_cfg()
    (tmp_path / "run").mkdir()
    good = save_checkpoint(tmp_path / "run" / "best.pt", state_dict=build(cfg).state_dict(),
                           config=cfg.to_dict(), model_name="pcm")
    broken = tmp_path / "run" / "last.pt"
    broken.write_bytes(good.read_bytes()[: good.stat().st_size // 2])  # truncated
    out = tmp_path / "out"
    cases = {
        "model": ("train", ["--data", tiny_db, "--model", "pcmm", "--out", out]),
        "truncated": ("evaluate", ["--checkpoint", broken, "--data", tiny_db, "--out", out]),
        "mistyped": ("evaluate", ["--checkpoint", tmp_path / "run" / "bset.pt", "--data", tiny_db,
                                  "--out", out]),
    }
    env = {**os.environ, "PCM_LITE_THREADS": "1", "PYTHONPATH": str(ROOT)}
    procs = {k: subprocess.Popen([sys.executable, "-m", "pcm_lite", cmd, *map(str, args)], cwd=ROOT, env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, (cmd, args) in cases.items()}
    got = {k: (p.communicate(timeout=300), p.returncode) for k, p in procs.items()}
    for k, ((_, err), code) in got.items():
        assert code == 2, (k, err)
        line = one_error_line(err, cases[k][0])
        if k == "model":
            assert "--model" in line and "pcmm" in line and "pcm_no_ode" in line and "wayformer" in line
        elif k == "truncated":
            assert str(broken) in line and "truncated or corrupt" in line
        else:
            assert "bset.pt does not exist" in line and "best.pt" in line and "last.pt" in line
    assert not out.exists()  # nothing was written by any of them


def test_debug_shows_the_traceback_and_still_ends_in_the_line(capsys, tmp_path, tiny_db):
    code, _, err = run_main(capsys, "--debug", "evaluate", "--checkpoint", tmp_path / "nope.pt",
                            "--data", tiny_db)
    assert code == 2 and "Traceback" in err and "FileNotFoundError" in err
    assert err.strip().splitlines()[-1].startswith("pcm-lite evaluate: error: checkpoint ")
    code, _, err = run_main(capsys, "evaluate", "--checkpoint", tmp_path / "nope.pt", "--data", tiny_db,
                            "--debug")  # after the command too
    assert code == 2 and "Traceback" in err


# ------------------------------------------------------------------------------------------------------------
# argument errors
# ------------------------------------------------------------------------------------------------------------
BAD_ARGS = [
    (["train", "--city", "gridtown", "--epochs", "0"], "--epochs"),
    (["train", "--city", "gridtown", "--epochs", "-1"], "--epochs"),
    (["train", "--city", "gridtown", "--epochs", "two"], "--epochs"),
    (["train", "--city", "gridtown", "--max-steps", "-5"], "--max-steps"),
    (["train", "--city", "gridtown", "--batch-size", "0"], "--batch-size"),
    (["train", "--city", "gridtown", "--lr", "0"], "--lr"),
    (["train", "--city", "gridtown", "--lr", "nan"], "--lr"),
    (["train", "--city", "gridtown", "--k", "0"], "--k"),
    (["train", "--city", "gridtown", "--k", "1"], "--k"),
    (["train", "--city", "gridtown", "--lambda", "-1"], "--lambda"),
    (["train", "--city", "gridtown", "--threads", "0"], "--threads"),
    (["train", "--city", "gridtown", "--config", "papr"], "lite"),
    (["train", "--city", "nowhere"], "gridtown"),
    (["train", "--city", "gridtown", "--no-such-flag"], "--no-such-flag"),
    (["evaluate", "--baseline", "kalman", "--data", "x"], "ctrv"),
    (["evaluate", "--baseline", "cv", "--data", "x", "--batch-size", "0"], "--batch-size"),
    (["evaluate", "--data", "x"], "--checkpoint"),
    (["inspect", "x", "--limit", "-1"], "--limit"),
    (["make-data", "--city", "gridtown", "--n", "0", "--out", "x"], "--n"),
    (["make-data", "--city", "atlantis", "--n", "1", "--out", "x"], "oldtown"),
    (["make-data", "--jobs", "0", "--sample"], "--jobs"),
    (["reproduce", "--tiny", "--epochs", "0"], "--epochs"),
    (["reproduce", "--tiny", "--jobs", "-2"], "--jobs"),
    (["bench", "train", "--threads", "0"], "--threads"),
    (["bench", "nothing"], "latency"),
]


@pytest.mark.parametrize("argv, named", BAD_ARGS, ids=[" ".join(a) for a, _ in BAD_ARGS])
def test_argument_errors_are_one_line_exit_2(capsys, argv, named):
    code, out, err = run_main(capsys, *argv)
    assert code == 2 and out == ""
    line = one_error_line(err, argv[0])
    assert named in line, line


def test_usage_errors_after_parsing_are_one_line_too(capsys, tmp_path, tiny_db):
    (tmp_path / "empty").mkdir()
    cases = [
        (["train", "--data", tmp_path / "nope"], "nope does not exist"),
        (["train", "--data", tmp_path / "empty"], "holds no ScenarioNet database (no dataset_summary.pkl"),
        (["train", "--data", tiny_db, "--val", tmp_path / "nope"], "--val"),
        (["train"], "give exactly one of --data"),
        (["train", "--data", tiny_db, "--resume", tmp_path / "last.pt"], "does not exist"),
        (["evaluate", "--checkpoint", tmp_path / "x.pt", "--config", "lite", "--data", tiny_db],
         "--config applies to --baseline only"),
        (["make-data", "--city", "oldtown"], "--n, --out required"),
        (["reproduce", "--tiny", "--data-root", tmp_path / "nope"], "does not exist"),
        (["reproduce", "--tiny", "--source", "atlantis"], "gridtown"),
        (["inspect", tiny_db, "--plot", tmp_path / "a.png", "--scene", "99", "--no-progress"],
         "no readable scene"),
    ]
    for argv, want in cases:
        code, _, err = run_main(capsys, *argv)
        assert code == 2, (argv, err)
        assert want in one_error_line(err, argv[0]), (argv, err)
    code, _, err = run_main(capsys, "train", "--data", tmp_path / "nope")
    assert "ScenarioNet database" not in err  # a missing folder is "does not exist", nothing else


@pytest.mark.parametrize("exc, want", [
    (KeyboardInterrupt(), "interrupted -- every finished epoch is saved: continue with --resume"),
    (OSError(errno.ENOSPC, "No space left on device", "/disk/run/last.pt"),
     "no space left on device while writing /disk/run/last.pt -- free space"),
    (MemoryError(), "out of memory -- use a smaller --batch-size"),
    (RuntimeError("odeint: step size\nunderflow"), "odeint: step size underflow -- rerun with --debug"),
    (ValueError("no training samples in [x]"), "no training samples in [x] -- check the arguments"),
    (ZeroDivisionError("division by zero"), "ZeroDivisionError: division by zero -- this is a bug"),
])
def test_failures_inside_a_command_are_one_line(capsys, monkeypatch, tiny_db, tmp_path, exc, want):
    import pcm_lite.cli.train as cli_train

    def boom(*a, **kw):
        raise exc

    monkeypatch.setattr(cli_train, "train", boom)
    code, _, err = run_main(capsys, "train", "--data", tiny_db, "--out", tmp_path / "o")
    assert code == 2 and want in one_error_line(err, "train"), err


def test_non_finite_loss_is_one_line_with_its_location(capsys, monkeypatch, tiny_db, tmp_path):
    import pcm_lite.cli.train as cli_train
    from pcm_lite.training.loop import NonFiniteLossError

    def nan(*a, **kw):
        raise NonFiniteLossError("non-finite loss (nan) at epoch 2 of 3, step 1 of 2")

    monkeypatch.setattr(cli_train, "train", nan)
    code, _, err = run_main(capsys, "train", "--data", tiny_db, "--out", tmp_path / "o")
    line = one_error_line(err, "train")
    assert code == 2 and "epoch 2 of 3" in line and "lower --lr" in line


# ------------------------------------------------------------------------------------------------------------
# help
# ------------------------------------------------------------------------------------------------------------
def _parsers(parser, name):
    """``(name, parser)`` of ``parser`` and of every sub-command below it (``course site`` ...)."""
    yield name, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sub_name, sub in a.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


@pytest.mark.parametrize("command", list(cli.COMMANDS))
def test_every_option_documents_its_default(command):
    parser = cli.build_parser(command)
    top = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    fmt = HelpFormatter(prog="pcm-lite")
    missing = [f"{name}: {a.option_strings[0]}" for name, sub in _parsers(top, command) for a in sub._actions
               if a.option_strings and not isinstance(a, argparse._HelpAction)
               and "default" not in (fmt._get_help_string(a) or "") and "required" not in (a.help or "")]
    assert not missing, f"pcm-lite {command}: options whose help gives no default: {missing}"


def test_help_says_the_paper_preset_is_expensive(capsys):
    assert cli.main(["train", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "paper is the paper's full size and slow on a CPU" in text and "GB per step" in text
    assert "(default: lite)" in text and "(default: pcm)" in text


def test_paper_preset_warns_with_the_estimated_cost(capsys, monkeypatch, tiny_db, tmp_path):
    import pcm_lite.cli.train as cli_train

    seen = {}

    def fake_train(cfg, folders, **kw):
        seen["cfg"] = cfg
        return {"best_metrics": {}, "steps": 0, "total_steps": 0, "wall_s": 0.0, "n_train": 0, "n_val": 0,
                "best": None, "last": "x", "out_dir": str(tmp_path), "skipped": {"unreadable_scenario": 1}}

    monkeypatch.setattr(cli_train, "train", fake_train)
    code, out, err = run_main(capsys, "train", "--data", tiny_db, "--config", "paper", "--batch-size", "8",
                              "--out", tmp_path / "o")
    assert code == 0 and seen["cfg"].name == "paper" and seen["cfg"].train.batch_size == 8
    s, gb = cli_train.paper_cost(8)
    assert f"about {s:.0f} s and {gb:.1f} GB per step at batch 8" in err and "warning" in err
    assert "skipped: 1 unreadable_scenario" in out  # skips are printed even without progress output
    code, _, err = run_main(capsys, "train", "--data", tiny_db, "--out", tmp_path / "o")
    assert code == 0 and "warning" not in err  # lite: no warning
    s128, _ = cli_train.paper_cost(128)
    assert s128 > 20 * cli_train.paper_cost(4)[0]  # grows with the batch


def test_make_data_labels_its_progress_bar_with_the_output_folder(capsys, tmp_path):
    code, out, err = run_main(capsys, "make-data", "--city", "gridtown", "--n", "1", "--out",
                              tmp_path / "my_database")
    assert code == 0 and "my_database" in err and "gridtown/train" not in err
    assert (tmp_path / "my_database" / "dataset_summary.pkl").is_file()


# ------------------------------------------------------------------------------------------------------------
# --resume
# ------------------------------------------------------------------------------------------------------------
def test_resume_refuses_contradicting_flags_and_changed_data(capsys, tmp_path, tiny_db, tiny_raw_scenario):
    from pcm_lite.data.scenarionet import write_dataset
    from pcm_lite.training.loop import train

    run = tmp_path / "run"
    train(tiny_cfg(epochs=2), [tiny_db], out_dir=run, threads=1, progress=False, stop_after_epoch=1)
    last = run / "last.pt"
    code, _, err = run_main(capsys, "train", "--data", tiny_db, "--resume", last, "--epochs", "7",
                            "--lr", "0.5", "--model", "wayformer", "--no-progress")
    line = one_error_line(err, "train")
    assert code == 2 and "--epochs 7 (stored: 2)" in line and "--lr 0.5 (stored: 0.001)" in line
    assert "--model wayformer (stored: pcm)" in line and "drop these flags" in line
    assert "--batch-size" not in line
    other = tmp_path / "other"
    write_dataset(other, [tiny_raw_scenario(i) for i in range(5)])
    code, _, err = run_main(capsys, "train", "--data", other, "--resume", last, "--no-progress")
    line = one_error_line(err, "train")
    assert code == 2 and "the data differ" in line and "--allow-data-change" in line
    # flags that agree with the stored run are fine, and so is the original data
    code, out, err = run_main(capsys, "train", "--data", tiny_db, "--resume", last, "--config", "lite",
                              "--no-progress")
    assert code == 2 and "--config lite (stored: tiny)" in err
    code, out, err = run_main(capsys, "train", "--data", tiny_db, "--resume", last, "--epochs", "2",
                              "--batch-size", "4", "--no-progress")
    assert code == 0, err
    assert "checkpoints:" in out and str(run / "best.pt") in out
