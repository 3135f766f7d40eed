"""Crash- and race-safe run folders: atomic checkpoint / log writes, the trainer lock, a full disk, kill -9.

* two processes saving checkpoints into one folder while a third loads them: no corrupt or mixed load;
* a process killed at points of a save (``os._exit`` between the steps), then resumed: ``best.pt``,
  ``last.pt``, ``history.json`` and ``train_log.csv`` are valid and agree, and equal an uninterrupted run;
* a second trainer in the same folder is refused; a dead trainer's lock is taken over;
* a full disk (a write raising ENOSPC) says so with the path and leaves no partial file.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from test_train import TinyModel, run_tiny

from pcm_lite.model.checkpoint import (
    LOCK_FILE,
    CheckpointError,
    RunLock,
    RunLockedError,
    read_checkpoint,
    save_checkpoint,
)
from pcm_lite.training.resume import best_epoch
from pcm_lite.utils import atomic_write_text, json_safe

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
ENV = {**os.environ, "PCM_LITE_THREADS": "1", "PYTHONPATH": f"{ROOT}{os.pathsep}{TESTS}"}


def temps(folder: Path) -> list[Path]:
    """Temp files of the atomic writers left in ``folder``."""
    return sorted(folder.glob(".*.tmp"))


# ------------------------------------------------------------------------------------------------------------
# atomic writes
# ------------------------------------------------------------------------------------------------------------
#: one process (torch imported once) forks two writers and a reader; prints the reader's counts
RACE = textwrap.dedent("""
    import json, os, sys, time
    import torch
    from pcm_lite.model.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
    path = sys.argv[1]

    def writer(wid):
        for i in range(100):
            save_checkpoint(path, state_dict={"w": torch.full((50_000,), float(wid))}, config={},
                            writer=wid, i=i)

    def reader(flags):
        loads = corrupt = mixed = 0
        seen = set()
        t_end = time.time() + 240
        while time.time() < t_end and not all(os.path.exists(f) for f in flags):
            if not os.path.exists(path):
                continue
            try:
                ck = read_checkpoint(path)
            except CheckpointError:
                corrupt += 1
                continue
            loads += 1
            mixed += int(not bool((ck["state_dict"]["w"] == float(ck["writer"])).all()))
            seen.add(ck["writer"])
        return {"loads": loads, "corrupt": corrupt, "mixed": mixed, "writers": sorted(seen)}

    flags = [path + f".done{w}" for w in (1, 2)]
    pids = []
    for job in ("reader", 1, 2):
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                if job == "reader":
                    print(json.dumps(reader(flags)), flush=True)
                else:
                    writer(job)
            except Exception as exc:  # a writer that fails fails the test
                print(f"{job}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
                code = 1
            finally:
                if job != "reader":
                    open(flags[job - 1], "w").close()
            os._exit(code)
        pids.append(pid)
    codes = [os.waitstatus_to_exitcode(os.waitpid(p, 0)[1]) for p in pids]
    for f in flags:
        os.unlink(f)
    sys.exit(max(codes))
""")

needs_fork = pytest.mark.skipif(not hasattr(os, "fork"), reason="forks its worker processes")


@needs_fork
def test_two_writers_and_a_reader_never_see_a_corrupt_checkpoint(tmp_path):
    path = tmp_path / "last.pt"
    p = subprocess.run([sys.executable, "-c", RACE, str(path)], env=ENV, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["corrupt"] == 0 and res["mixed"] == 0, res
    assert res["loads"] > 0
    final = read_checkpoint(path)
    assert final["i"] == 99 and final["writer"] in (1, 2)
    assert temps(tmp_path) == []


class _FullDisk:
    """A binary file whose ``write`` puts half the bytes on disk, then raises ENOSPC."""

    def __init__(self, f):
        self._f = f

    def write(self, data):
        self._f.write(bytes(data)[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def full_disk(monkeypatch):
    """Make every binary ``os.fdopen`` of the atomic writers fail as a full disk does."""
    import pcm_lite.model.checkpoint as ck

    real = os.fdopen

    def fdopen(fd, mode="r", *a, **kw):
        f = real(fd, mode, *a, **kw)
        return _FullDisk(f) if "b" in mode else f

    monkeypatch.setattr(ck.os, "fdopen", fdopen)


def test_a_full_disk_says_so_with_the_path_and_leaves_no_partial_file(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "last.pt", state_dict={"w": torch.ones(3)}, config={}, epoch=1)
    atomic_write_text(tmp_path / "history.json", "[1]")
    full_disk(monkeypatch)
    with pytest.raises(OSError) as e:
        save_checkpoint(path, state_dict={"w": torch.zeros(100_000)}, config={}, epoch=2)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(path)
    assert "no space left on device" in str(e.value) and str(path) in str(e.value)
    with pytest.raises(OSError, match="no space left on device"):
        atomic_write_text(tmp_path / "history.json", "[1, 2]")
    assert read_checkpoint(path)["epoch"] == 1  # the old file is intact
    assert (tmp_path / "history.json").read_text() == "[1]"
    assert temps(tmp_path) == []


def test_a_full_disk_during_training_is_one_line_and_leaves_no_partial_file(tmp_path, monkeypatch, capsys,
                                                                           tiny_db):
    from pcm_lite.cli.main import main

    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))
    full_disk(monkeypatch)
    out = tmp_path / "run"
    code = main(["train", "--data", str(tiny_db), "--out", str(out), "--max-steps", "1", "--no-progress",
                 "--threads", "1"])
    err = [ln for ln in capsys.readouterr().err.split("\n") if ln.strip()]
    assert code == 2 and len(err) == 1 and "Traceback" not in err[0], err
    assert err[0].startswith("pcm-lite train: error: no space left on device while writing ")
    assert str(out) in err[0] and "free space" in err[0]
    assert temps(out) == [] and not (out / "last.pt").exists() and not (out / LOCK_FILE).exists()


def test_read_checkpoint_names_what_is_wrong(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", state_dict={"w": torch.ones(2)}, config={})
    with pytest.raises(CheckpointError, match="not a resumable pcm-lite checkpoint .no 'optimizer'"):
        read_checkpoint(path, resumable=True)
    (tmp_path / "b.pt").write_bytes(path.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="b.pt is truncated or corrupt"):
        read_checkpoint(tmp_path / "b.pt")
    torch.save([1, 2], tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="not a pcm-lite checkpoint"):
        read_checkpoint(tmp_path / "c.pt")
    with pytest.raises(FileNotFoundError, match=r"d.pt does not exist \(.* holds: a.pt, b.pt, c.pt\)"):
        read_checkpoint(tmp_path / "d.pt")


# ------------------------------------------------------------------------------------------------------------
# the lock
# ------------------------------------------------------------------------------------------------------------
def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_the_lock_refuses_a_second_trainer_and_takes_over_a_dead_ones(tmp_path, capsys, tiny_db,
                                                                        monkeypatch):
    from pcm_lite.cli.main import main

    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    with RunLock(out):
        with pytest.raises(RunLockedError, match=f"in use by process {os.getpid()}"):
            RunLock(out).acquire()
        with pytest.raises(RunLockedError):
            run_tiny(tmp_path, "run")
        code = main(["train", "--data", str(tiny_db), "--out", str(out), "--no-progress"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1
        assert f"is in use by process {os.getpid()}" in err and "-- wait for it to finish" in err
    assert not (out / LOCK_FILE).exists() and not (out / "last.pt").exists()
    # a lock left by a dead process (kill -9) is taken over
    (out / LOCK_FILE).write_text(f"{dead_pid()} {socket.gethostname()}\n")
    res = run_tiny(tmp_path, "run", max_steps=2)
    assert res["completed"] and not (out / LOCK_FILE).exists()
    # a lock of another host cannot be checked: refused, naming the host
    (out / LOCK_FILE).write_text("1234 some-other-host\n")
    with pytest.raises(RunLockedError, match="process 1234 on some-other-host"):
        run_tiny(tmp_path, "run", max_steps=2)
    (out / LOCK_FILE).unlink()
    # the lock goes away when training fails, too
    with pytest.raises(RuntimeError, match="non-finite loss"):
        run_tiny(tmp_path, "run", model=TinyModel(nan_at_call=1))
    assert not (out / LOCK_FILE).exists()


# ------------------------------------------------------------------------------------------------------------
# kill -9 during a save, then resume
# ------------------------------------------------------------------------------------------------------------
#: one process (torch imported once) forks one child per crash point, in turn; prints their exit codes
CRASHER = textwrap.dedent("""
    import json, os, sys
    import torch
    from test_train import TinyModel, fake_collate, fake_samples, tiny_cfg, tiny_loss
    from pcm_lite.training.loop import train

    def run(out, where, n):
        calls = [0]
        real = getattr(os, where)

        def crash(*a):
            calls[0] += 1
            if calls[0] == n:
                os._exit(9)  # as abrupt as kill -9: no cleanup, no finally
            return real(*a)

        setattr(os, where, crash)
        cfg = tiny_cfg()
        torch.manual_seed(cfg.train.seed)
        train(cfg, fake_samples(), out_dir=out, model=TinyModel(), loss_fn=tiny_loss,
              collate_fn=fake_collate, threads=1, progress=False)

    codes = {}
    for spec in sys.argv[1:]:
        out, where, n = spec.split(",")
        pid = os.fork()
        if pid == 0:
            run(out, where, int(n))
            os._exit(3)  # not reached when the crash point is hit
        codes[spec] = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
    print(json.dumps(codes))
""")
#: (function to die in, at its n-th call). os.replace renames a finished temp file over its target, per
#: epoch: best.pt (when best), last.pt, history.json, train_log.csv. os.fsync is called for the lock, then
#: twice per file (the temp file, then the folder): its 4th call is last.pt's temp file of epoch 1, on disk
#: but not renamed yet
CRASH_POINTS = [("replace", 1), ("replace", 2), ("replace", 4), ("replace", 6), ("fsync", 4)]


def check_consistent(out: Path) -> dict:
    """The run folder's files are readable and agree; returns last.pt's content."""
    last = read_checkpoint(out / "last.pt", resumable=True)
    best = read_checkpoint(out / "best.pt", resumable=True)
    history = json.loads((out / "history.json").read_text())
    with open(out / "train_log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert history == json_safe(last["metrics"])  # history.json writes a NaN as null (valid JSON)
    assert len(rows) == len(last["step_log"]) == last["global_step"]
    assert [int(r["step"]) for r in rows] == list(range(1, last["global_step"] + 1))
    assert best["epoch"] == best_epoch(last["metrics"])
    assert temps(out) == [] and not (out / LOCK_FILE).exists()
    return last


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """last.pt of an uninterrupted run."""
    base = tmp_path_factory.mktemp("reference")
    run_tiny(base, "full")
    return read_checkpoint(base / "full" / "last.pt", resumable=True)


@needs_fork
def test_kill_at_any_point_of_a_save_then_resume_is_consistent(tmp_path, reference):
    specs = [f"{tmp_path / f'{where}{n}'},{where},{n}" for where, n in CRASH_POINTS]
    p = subprocess.run([sys.executable, "-c", CRASHER, *specs], cwd=TESTS, env=ENV, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert set(json.loads(p.stdout).values()) == {9}, p.stdout  # every child died at its crash point
    for where, n in CRASH_POINTS:
        out = tmp_path / f"{where}{n}"
        if (out / "last.pt").exists() and (out / "best.pt").exists():  # best.pt never older than last.pt says
            last = read_checkpoint(out / "last.pt", resumable=True)
            assert read_checkpoint(out / "best.pt")["epoch"] >= best_epoch(last["metrics"])
        if where == "fsync":
            assert temps(out), "the kill should have left a temp file behind"
        resume = out / "last.pt" if (out / "last.pt").exists() else None
        res = run_tiny(tmp_path, out.name, resume=resume)
        assert res["completed"], (where, n)
        last = check_consistent(out)
        assert last["epoch"] == reference["epoch"] and last["global_step"] == reference["global_step"]
        for k, v in reference["state_dict"].items():
            torch.testing.assert_close(last["state_dict"][k], v, rtol=1e-4, atol=1e-5)
