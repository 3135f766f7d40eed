"""What resuming a run needs: RNG states as tensors, the config diff, the data fingerprint, a sound best.pt.

A checkpoint stores everything as tensors and plain values, so that it loads with ``weights_only=True``.
:func:`data_fingerprint` records which data a run was trained on (the scenario files' names, sizes and
modification times, and the samples cut from them), so that a resumed run can refuse data that changed
(:func:`data_changes`). :func:`repair_best` makes sure ``best.pt`` exists and is the epoch the history says
is best before a resumed run goes on.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from pcm_lite.data.canonical import ScenarioFormatError
from pcm_lite.data.scenarionet import read_dataset_summary, scenario_path
from pcm_lite.model.checkpoint import CheckpointError, read_checkpoint
from pcm_lite.utils import atomic_write_bytes


# ------------------------------------------------------------------------------------------------------------
# RNG states as tensors (so that checkpoints load with weights_only=True)
# ------------------------------------------------------------------------------------------------------------
def rng_state() -> dict:
    """torch / numpy / python RNG states, every one stored as a tensor."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
        "numpy_pos": torch.tensor([int(np_state[2])]),
        "python": torch.tensor(list(py_state[1]), dtype=torch.int64),
    }


def set_rng_state(state: dict) -> None:
    """Inverse of :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    keys = state["numpy_keys"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, int(state["numpy_pos"][0]), 0, 0.0))
    random.setstate((3, tuple(int(x) for x in state["python"].tolist()), None))


def config_diff(given: dict, stored: dict, prefix: str = "") -> list[str]:
    """``'<section>.<field>: checkpoint <stored> vs given <given>'`` for every field that differs."""
    out = []
    for k in sorted(set(given) | set(stored)):
        va, vb = given.get(k), stored.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif (list(va) if isinstance(va, tuple) else va) != (list(vb) if isinstance(vb, tuple) else vb):
            out.append(f"{prefix}{k}: checkpoint {vb!r} vs given {va!r}")
    return out


# ------------------------------------------------------------------------------------------------------------
# the data fingerprint
# ------------------------------------------------------------------------------------------------------------
def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _file_listing(folders: Sequence[Path]) -> list[list] | None:
    """``[folder name, file, size, mtime_ns]`` of every listed scenario file (-1: unreadable), or None."""
    rows: list[list] = []
    for folder in folders:
        try:
            _, files, mapping = read_dataset_summary(folder, check_file_existence=False)
        except (OSError, ScenarioFormatError):
            return None
        for name in files:
            try:
                st = scenario_path(folder, mapping, name).stat()
                rows.append([Path(folder).name, str(name), int(st.st_size), int(st.st_mtime_ns)])
            except (OSError, ScenarioFormatError, ValueError):
                rows.append([Path(folder).name, str(name), -1, -1])
    return rows


def data_fingerprint(metas: Sequence[dict], folders: Sequence[str | Path] | None = None,
                     listing: list[list] | None = None) -> dict:
    """What a resumed run must find again: the samples (count and a hash of their scenario/track ids) and,
    when the data come from ScenarioNet ``folders``, their scenario files (count and a hash of the names,
    sizes and modification times). ``listing``: those files' ``[folder name, file, size, mtime_ns]`` when
    already known (a cache records them as they were when it was built), instead of reading ``folders``.
    Plain values only, stored in every checkpoint as ``data``.
    """
    ids = sorted(f"{m.get('dataset', '')}/{m.get('city', '')}/{m.get('scenario_id', '')}:"
                 f"{m.get('track_id', '')}" for m in metas)
    fp: dict = {"samples": len(ids), "samples_sha": _sha("\n".join(ids)), "files": None, "files_sha": None}
    if listing is None:
        listing = _file_listing([Path(f) for f in folders]) if folders else None
    if listing is not None:
        fp["files"], fp["files_sha"] = len(listing), _sha(json.dumps(listing))
    return fp


def data_changes(stored: dict | None, now: dict | None, what: str) -> list[str]:
    """How fingerprint ``now`` differs from ``stored`` (a list of phrases; empty when they agree or when the
    checkpoint recorded none)."""
    if not stored:
        return []
    if not now:
        return [f"{what}: the checkpoint's run had {stored.get('samples')} samples, this one has none"]
    out = []
    if stored.get("files_sha") and now.get("files_sha") and stored["files_sha"] != now["files_sha"]:
        out.append(f"{what} scenario files: {stored['files']} then, {now['files']} now (names, sizes or "
                   "modification times differ)")
    if stored.get("samples_sha") != now.get("samples_sha"):
        out.append(f"{what} samples: {stored.get('samples')} then, {now.get('samples')} now")
    return out


# ------------------------------------------------------------------------------------------------------------
# best.pt on resume
# ------------------------------------------------------------------------------------------------------------
def best_epoch(history: Sequence[dict]) -> int | None:
    """The epoch ``best.pt`` must hold: lowest finite ``val_brier_minFDE`` (first of ties), else the last."""
    scored = [h for h in history if math.isfinite(h.get("val_brier_minFDE", math.nan))]
    if not scored:
        return int(history[-1]["epoch"]) if history else None
    return int(min(scored, key=lambda h: h["val_brier_minFDE"])["epoch"])


def _epoch_of(path: Path) -> int | None:
    try:
        return int(read_checkpoint(path).get("epoch", -1))
    except (OSError, CheckpointError):
        return None


def repair_best(best_path: Path, resume_path: Path, history: Sequence[dict], resume_epoch: int) -> str | None:
    """Make ``best_path`` hold the epoch that ``history`` (the resumed checkpoint's) says is best.

    Nothing to do when it already does. Otherwise the resumed checkpoint is copied when it *is* the best
    epoch, or the ``best.pt`` next to ``resume_path`` when that one holds it. Returns a warning text when
    neither works (``best.pt`` will then be written by the next improving epoch), else None.
    """
    best_path, resume_path = Path(best_path), Path(resume_path)
    want = best_epoch(history)
    if want is None or _epoch_of(best_path) == want:
        return None
    beside = resume_path.parent / "best.pt"
    for source, epoch in ((resume_path, resume_epoch), (beside, None)):
        if source.resolve() == best_path.resolve():
            continue
        if (epoch if epoch is not None else _epoch_of(source)) == want:
            atomic_write_bytes(best_path, source.read_bytes())
            return None
    return (f"{best_path} does not hold epoch {want}, the best epoch of {resume_path}; it will be written "
            "again when a later epoch improves on the best validation score")


def run_finished(ckpt: dict) -> bool:
    """Whether the run of a ``last.pt`` (its dict) is over: every step of its schedule ran, or early stopping
    (its config's ``train.patience``) ended it."""
    if int(ckpt["global_step"]) >= int(ckpt["total_steps"]):
        return True
    patience = int(((ckpt.get("config") or {}).get("train") or {}).get("patience", 0) or 0)
    history = list(ckpt.get("metrics") or [])
    return bool(patience) and epochs_since_best(history) >= patience


def epochs_since_best(history: list[dict]) -> int:
    """Epochs run after the one with the lowest validation brier-minFDE (0 when the last is the best or
    nothing was validated): what early stopping (``TrainConfig.patience``) counts."""
    scores = [h.get("val_brier_minFDE", math.nan) for h in history]
    finite = [i for i, v in enumerate(scores) if math.isfinite(v)]
    if not finite:
        return 0
    best = min(finite, key=lambda i: scores[i])
    return len(history) - 1 - best
