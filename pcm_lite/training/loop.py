"""The trainer: AdamW + OneCycleLR + gradient clipping, validation every epoch, checkpoints, exact resume.

The trainer does not know the model's internals: it takes any ``nn.Module`` whose ``forward(batch)`` returns
the output dict of the contract (``traj`` (B, m, 60, 5), ``logits`` (B, m), and whatever the loss needs) and a
loss function ``loss_fn(out, batch) -> (scalar, dict[str, float])`` (default:
:func:`pcm_lite.model.losses.pcm_loss`
with ``cfg.model.lambda_do``, Eq. (7) of the paper).

Decisions where the paper is silent (the paper only says "100 epochs, AdamW, OneCycleLR"):

* **Validation split.** ``cfg.train.val_fraction`` of the *scenarios* (never of the samples, so that no scene
  is seen on both sides) is held out. Which scenarios: those with the smallest ``sha256(scenario_id)`` --
  deterministic, independent of file order and of the training seed, so all methods and seeds of an experiment
  share the split.
* **Data order** of epoch ``e`` is a permutation drawn from a generator seeded with ``(seed, e)``; torch's
  global RNG (dropout, the intervention's Gaussian samples) is re-seeded from ``(seed, e)`` at the start of
  every epoch. A run resumed from ``last.pt`` therefore replays exactly the epochs an uninterrupted run would
  have run.
* **Schedule.** One OneCycleLR cycle over the whole run: ``total = epochs * steps_per_epoch`` (or
  ``max_steps`` when smaller), stepped once per optimiser step.
* **Best checkpoint** = lowest validation brier-minFDE (the UniTraj model-selection metric); ``last.pt`` after
  every epoch. Without a validation set, ``best.pt`` is the last epoch.
* **Non-finite loss or gradient** stops the run *before* the optimiser step with :class:`NonFiniteLossError`,
  whose message names the epoch, the step and the batch's scenario/track ids; no NaN weights are ever written.
* **Crashes and races.** Settings that make no sense are refused before anything runs
  (:func:`check_train_config`); one trainer per output folder (a lock file); every checkpoint and log is
  written to a unique temp file, fsynced and renamed; ``best.pt`` is written before ``last.pt`` records it;
  a resumed run rewrites the logs from ``last.pt`` and refuses changed data (:class:`DataChangedError`)
  unless told otherwise. A kill at any point, then a resume, ends in the folder an uninterrupted run writes.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import numbers
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from pcm_lite.config import Config
from pcm_lite.data.dataset import collate, scene_key
from pcm_lite.data.shards import open_dataset
from pcm_lite.evaluation.evaluate import score_loader
from pcm_lite.model.checkpoint import RunLock, read_checkpoint, save_checkpoint
from pcm_lite.model.losses import gmm_loss, pcm_loss
from pcm_lite.model.pcm import build, resolve_config
from pcm_lite.paths import repo_root
from pcm_lite.training.distributed import all_ranks, dist_info, resolve_device
from pcm_lite.training.resume import (
    config_diff,
    data_changes,
    data_fingerprint,
    epochs_since_best,
    repair_best,
    rng_state,
    set_rng_state,
)
from pcm_lite.utils import atomic_write_text, json_safe, remove_stale_temps, seed_everything, set_threads


def training_threads(threads: int | None = None) -> int:
    """Set and return torch's threads for training (:func:`pcm_lite.utils.set_threads`: ``threads``, else
    ``$PCM_LITE_THREADS``, else :data:`pcm_lite.utils.DEFAULT_THREADS` = 1, the measured fastest)."""
    return set_threads(threads)


class NonFiniteLossError(RuntimeError):
    """Raised when the loss (or the gradient norm) of a training step is NaN or infinite."""

    hint = "lower --lr, check the data of the named scenarios, or resume from the last good checkpoint"


class DataChangedError(ValueError):
    """Raised when a run is resumed on data that differ from the data its checkpoint was trained on."""

    hint = ("give the run's original data, pass --allow-data-change (allow_data_change=True) to go on with "
            "these data, or start a new run in another --out folder")


#: the files a run writes into its folder (their stale temp files are removed when a run starts)
RUN_FILES: tuple[str, ...] = ("best.pt", "last.pt", "history.json", "train_log.csv")


def check_train_config(cfg: Config, max_steps: int | None = None) -> None:
    """Raise ``ValueError`` naming the field when a training setting makes no sense.

    Positive epochs, batch size, learning rate, gradient clip and ``max_steps``; ``k`` in (0, 1);
    ``lambda_do``, weight decay and workers >= 0; ``val_fraction`` in [0, 1).
    """

    def integer(v):
        return isinstance(v, numbers.Integral) and not isinstance(v, bool)

    def real(v):
        return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))

    t, m = cfg.train, cfg.model
    rules = [
        ("train.epochs", t.epochs, integer(t.epochs) and t.epochs >= 1, "an integer >= 1"),
        ("train.batch_size", t.batch_size, integer(t.batch_size) and t.batch_size >= 1, "an integer >= 1"),
        ("train.lr", t.lr, real(t.lr) and t.lr > 0, "a number > 0"),
        ("train.weight_decay", t.weight_decay, real(t.weight_decay) and t.weight_decay >= 0, "a number >= 0"),
        ("train.grad_clip", t.grad_clip, real(t.grad_clip) and t.grad_clip > 0, "a number > 0"),
        ("train.val_fraction", t.val_fraction, real(t.val_fraction) and 0 <= t.val_fraction < 1,
         "a number in [0, 1)"),
        ("train.num_workers", t.num_workers, integer(t.num_workers) and t.num_workers >= 0,
         "an integer >= 0"),
        ("train.seed", t.seed, integer(t.seed), "an integer"),
        ("train.patience", t.patience, integer(t.patience) and t.patience >= 0, "an integer >= 0"),
        ("model.do_reduction", m.do_reduction, m.do_reduction in ("sum", "mean"), "'sum' or 'mean'"),
        ("model.k", m.k, real(m.k) and 0 < m.k < 1, "a number in (0, 1)"),
        ("model.lambda_do", m.lambda_do, real(m.lambda_do) and m.lambda_do >= 0, "a number >= 0"),
        ("max_steps", max_steps, max_steps is None or (integer(max_steps) and max_steps >= 1),
         "an integer >= 1 (or None)"),
    ]
    bad = [f"{name} must be {want}, got {value!r}" for name, value, ok, want in rules if not ok]
    if bad:
        raise ValueError("invalid training config: " + "; ".join(bad))


def default_loss_fn(cfg: Config) -> Callable:
    """``loss_fn(out, batch)`` = Eq. (7) with ``lambda = cfg.model.lambda_do``
    (:func:`pcm_lite.model.losses.pcm_loss`)."""

    lam, red = float(cfg.model.lambda_do), str(cfg.model.do_reduction)

    def loss_fn(out, batch):
        return pcm_loss(out, batch, lam, red)

    return loss_fn


# ------------------------------------------------------------------------------------------------------------
# data: split by scenario, order as a function of (seed, epoch)
# ------------------------------------------------------------------------------------------------------------
def _collate_default():
    return collate


def as_dataset(data, cfg: Config, verbose: bool = True):
    """A ScenarioNet folder, a cache folder (``pcm-lite preprocess``: streamed from its shards), a list of
    either, or an already built ``Dataset`` -> a ``Dataset`` of sample dicts
    (:func:`pcm_lite.data.shards.open_dataset`)."""
    if data is None:
        return None
    if isinstance(data, (str, Path)):
        data = [data]
    if isinstance(data, (list, tuple)) and all(isinstance(x, (str, Path)) for x in data):
        return open_dataset([Path(x) for x in data], cfg.features, verbose=verbose)
    return data


def sample_meta(dataset, collate_fn: Callable | None = None) -> list[dict]:
    """The meta dict (scenario_id, track_id, city, ...) of every sample of ``dataset``.

    Uses the dataset's ``meta`` (a list, or a lazy sequence such as a
    :class:`~pcm_lite.data.shards.ShardDataset`'s, returned as it is so that nothing is held in memory), else
    a sample's ``'meta'`` entry when it has one, else collates the single sample.
    """
    known = getattr(dataset, "meta", None)
    if isinstance(known, list) and len(known) == len(dataset):
        return [dict(m) for m in known]
    if isinstance(known, Sequence) and not isinstance(known, (str, bytes)) and len(known) == len(dataset):
        return known
    collate_fn = collate_fn or _collate_default()
    metas = []
    for i in range(len(dataset)):
        s = dataset[i]
        m = s.get("meta") if isinstance(s, dict) else None
        if not isinstance(m, dict):
            m = collate_fn([s]).meta[0]
        metas.append(dict(m))
    return metas


def _scenario_key(m: dict) -> str:
    return scene_key(m)  # dataset/city/recording: every window of one recording on the same side


def split_by_scenario(metas: Sequence[dict], val_fraction: float,
                      keys: Sequence[str] | None = None) -> tuple[list[int], list[int]]:
    """Sample indices ``(train, val)``; ``val`` holds the ``val_fraction`` of scenarios with the smallest
    hash.

    Deterministic and independent of the seed and of the order of the files. At least one scenario stays on
    each side when there are two or more. ``keys``: each sample's scenario key when already known
    (:func:`scenario_keys`), else computed from ``metas``.
    """
    per = list(keys) if keys is not None else [_scenario_key(m) for m in metas]
    ranked = sorted(set(per), key=lambda k: hashlib.sha256(k.encode()).hexdigest())
    n_val = int(round(val_fraction * len(ranked))) if val_fraction > 0 else 0
    if val_fraction > 0 and len(ranked) >= 2:
        n_val = min(max(n_val, 1), len(ranked) - 1)
    val_keys = set(ranked[:n_val])
    train_idx = [i for i, k in enumerate(per) if k not in val_keys]
    val_idx = [i for i, k in enumerate(per) if k in val_keys]
    return train_idx, val_idx


def scenario_keys(dataset, metas: Sequence[dict]) -> list[str]:
    """Each sample's ``dataset/city/scenario_id``: from a cache's scenario table when the dataset has one
    (no meta decoded), else from ``metas``."""
    table = getattr(dataset, "scenarios", None)
    rows = getattr(dataset, "sample_scenarios", None)
    if isinstance(table, list) and callable(rows):
        keys = [_scenario_key(t) for t in table]
        return [keys[j] for j in rows()]
    return [_scenario_key(m) for m in metas]


def _derived_seed(seed: int, epoch: int, stream: int) -> int:
    """A 63-bit seed that is a pure function of (seed, epoch, stream)."""
    h = hashlib.sha256(f"{seed}:{epoch}:{stream}".encode()).hexdigest()
    return int(h[:15], 16)


def epoch_batches(indices: Sequence[int], batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The batches of epoch ``epoch``: a permutation of ``indices`` that depends only on ``(seed, epoch)``."""
    g = torch.Generator().manual_seed(_derived_seed(seed, epoch, 0))
    perm = torch.randperm(len(indices), generator=g).tolist()
    order = [indices[p] for p in perm]
    return [order[i : i + batch_size] for i in range(0, len(order), batch_size)]


def _loader(dataset, batches, collate_fn, num_workers: int):
    return torch.utils.data.DataLoader(
        dataset, batch_sampler=batches, collate_fn=collate_fn, num_workers=num_workers
    )


# ------------------------------------------------------------------------------------------------------------
# the loop
# ------------------------------------------------------------------------------------------------------------
def _batch_ids(batch, limit: int = 8) -> str:
    meta = getattr(batch, "meta", None) or []
    ids = [f"{m.get('scenario_id', '?')}:{m.get('track_id', '?')}" for m in meta[:limit]]
    more = f" (+{len(meta) - limit} more)" if len(meta) > limit else ""
    return ", ".join(ids) + more if ids else "(no meta)"


def _finite_or_raise(value: torch.Tensor, what: str, where: str, batch, last: Path) -> None:
    if torch.isfinite(value).all():
        return
    kept = f"the last good checkpoint is {last}" if last.is_file() else "no checkpoint was written"
    raise NonFiniteLossError(
        f"non-finite {what} ({float(value)}) at {where}; batch scenario:track ids: {_batch_ids(batch)}. "
        f"Training stopped before the optimiser step, so no NaN weights were written; {kept}."
    )


def train_step(model: nn.Module, batch, optimizer, scheduler, loss_fn: Callable, grad_clip: float,
               where: str = "", checkpoint: Path | None = None, world: int = 1) -> dict:
    """One optimisation step: forward, loss, backward, clip the gradient norm, AdamW step, scheduler step.

    Raises :class:`NonFiniteLossError` (naming ``where`` and the batch's scenario:track ids) *before* the
    optimiser step when the loss or the gradient norm is NaN/inf, so no NaN ever reaches the weights.
    ``world > 1``: the check is agreed on by all ranks (all stop together) and ``loss`` is the mean over the
    ranks (the loss of the global batch). Returns floats ``loss``, ``grad_norm``, ``lr`` (the rate used by
    this step) and ``parts`` (the loss terms, of this rank's batch).
    """
    last = Path(checkpoint) if checkpoint is not None else Path("<none>")
    out = model(batch)
    loss, parts = loss_fn(out, batch)
    checked, mean_loss = all_ranks(loss.detach(), world)
    _finite_or_raise(checked, "loss", where or "this step", batch, last)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for g in optimizer.param_groups for p in g["params"]]
    gnorm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    _finite_or_raise(all_ranks(gnorm.detach(), world)[0], "gradient norm", where or "this step", batch, last)
    lr = float(scheduler.get_last_lr()[0] if scheduler is not None else optimizer.param_groups[0]["lr"])
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    return {"loss": float(mean_loss), "grad_norm": float(gnorm), "lr": lr,
            "parts": {k: float(v) for k, v in (parts or {}).items()}}


def validate(model: nn.Module, loader, loss_of: Callable | None = None) -> dict[str, float]:
    """The four metrics (sample-weighted means) of ``model`` in eval mode over ``loader``, plus
    ``val_nll``."""

    per, _ = score_loader(model, loader, loss_of=loss_of)
    n = len(per["minFDE6"])
    # partial metrics (off-road, jerk, ...) are NaN for samples that lack them: mean over those that have one
    out = {k: float(np.nanmean(v)) if n and np.isfinite(v).any() else float("nan") for k, v in per.items()}
    out["n"] = n
    return out


def _val_nll_fn():
    def nll(out, batch):
        return gmm_loss(out["traj"], out["logits"], batch.target, batch.target_mask)[0]

    return nll


def train(
    cfg: Config,
    train_folders,
    val_folders=None,
    out_dir: str | Path | None = None,
    resume: str | Path | None = None,
    model_name: str = "pcm",
    max_steps: int | None = None,
    *,
    model: nn.Module | None = None,
    loss_fn: Callable | None = None,
    collate_fn: Callable | None = None,
    threads: int | None = None,
    progress: bool = True,
    stop_after_epoch: int | None = None,
    log_every: int = 1,
    device: str | torch.device | None = None,
    allow_data_change: bool = False,
) -> dict:
    """Train ``model_name`` (``'pcm'`` or ``'wayformer_lite'``) and write ``best.pt``, ``last.pt`` and logs.

    ``model_name``: ``pcm``, ``wayformer`` (or ``wayformer_lite``), ``pcm_no_ode``, ``pcm_no_dis``, ...
    ``train_folders`` / ``val_folders``: ScenarioNet folders (or ready ``Dataset`` objects). Without
    ``val_folders``, ``cfg.train.val_fraction`` of the training scenarios are held out. ``resume``: a
    ``last.pt`` to continue from (same config, same schedule, same data: a :class:`DataChangedError` unless
    ``allow_data_change``). ``max_steps`` caps the optimiser steps of the whole run (the schedule is laid
    over the capped length). ``stop_after_epoch`` stops early as if the run had been interrupted (the
    schedule keeps its full length) -- used to test resuming. Returns a dict with the checkpoint paths, the
    history, the best validation metrics and the skipped data. Writes ``train_log.csv`` (per step) and
    ``history.json`` (per epoch). ``threads``: see :func:`training_threads` (default 1). ``device``: default
    CUDA when available (``cuda:$LOCAL_RANK`` under ``torchrun``), else CPU. Under an initialised
    ``torch.distributed`` process group (``torchrun``) the model is wrapped in ``DistributedDataParallel``,
    every rank takes an equal share of each epoch's batches and rank 0 writes the checkpoints and logs.

    Safety: the settings are checked first (:func:`check_train_config`); ``out_dir`` is locked against a
    second trainer (:class:`pcm_lite.model.checkpoint.RunLock`); every file is written atomically, and
    ``best.pt`` before the ``last.pt`` that records it, so a crash at any point leaves a consistent folder.
    """
    check_train_config(cfg, max_steps)
    rank, _ = dist_info()
    out_dir = Path(out_dir) if out_dir is not None else _default_out_dir(cfg, model_name)
    out_dir.mkdir(parents=True, exist_ok=True)
    with RunLock(out_dir) if rank == 0 else contextlib.nullcontext():
        if rank == 0:
            remove_stale_temps(out_dir, RUN_FILES)
        return _fit(cfg, train_folders, val_folders, out_dir, resume, model_name, max_steps, model=model,
                    loss_fn=loss_fn, collate_fn=collate_fn, threads=threads, progress=progress,
                    stop_after_epoch=stop_after_epoch, log_every=log_every, device=device,
                    allow_data_change=allow_data_change)


def _fingerprint(ds, metas) -> dict:
    listing = ds.file_listing() if callable(getattr(ds, "file_listing", None)) else None
    return data_fingerprint(metas, getattr(ds, "folders", None), listing=listing)


def _fingerprints(train_ds, val_ds, val_folders, collate_fn, train_metas) -> dict:
    fp = {"train": _fingerprint(train_ds, train_metas), "val": None}
    if val_folders is not None:
        fp["val"] = _fingerprint(val_ds, sample_meta(val_ds, collate_fn))
    return fp


def _fit(cfg, train_folders, val_folders, out_dir: Path, resume, model_name, max_steps, *, model, loss_fn,
         collate_fn, threads, progress, stop_after_epoch, log_every, device, allow_data_change) -> dict:
    """The body of :func:`train`, run while holding the lock of ``out_dir``."""
    t_start = time.perf_counter()
    training_threads(threads)
    rank, world = dist_info()
    device = resolve_device(device)
    cfg = resolve_config(cfg, model_name)
    collate_fn = collate_fn or _collate_default()
    ckpt = None
    if resume is not None:
        ckpt = read_checkpoint(resume, resumable=True)
        diff = config_diff(cfg.to_dict(), ckpt["config"])
        if diff:
            raise ValueError(f"cannot resume from {resume}: the config differs: " + "; ".join(diff))

    # ---- data ----------------------------------------------------------------------------------------------
    train_ds = as_dataset(train_folders, cfg, verbose=progress and rank == 0)
    if len(train_ds) == 0:
        raise ValueError(f"no training samples in {train_folders}")
    train_metas = sample_meta(train_ds, collate_fn)
    if val_folders is not None:
        val_ds = as_dataset(val_folders, cfg, verbose=progress and rank == 0)
        train_idx, val_idx = list(range(len(train_ds))), list(range(len(val_ds)))
    else:
        val_ds = train_ds
        train_idx, val_idx = split_by_scenario(train_metas, cfg.train.val_fraction,
                                               scenario_keys(train_ds, train_metas))
    data_fp = _fingerprints(train_ds, val_ds, val_folders, collate_fn, train_metas)
    if ckpt is not None and "data" in ckpt and not allow_data_change:
        changed = [c for part in ("train", "val")
                   for c in data_changes((ckpt["data"] or {}).get(part), data_fp[part], part)]
        if changed:
            raise DataChangedError(f"cannot resume from {resume}: the data differ from the checkpoint's: "
                                   + "; ".join(changed))
    bs, seed = cfg.train.batch_size, cfg.train.seed
    if math.ceil(len(train_idx) / bs) < world:
        raise ValueError(f"{len(train_idx)} training samples make fewer batches of {bs} than the "
                         f"{world} ranks")
    steps_per_epoch = math.ceil(len(train_idx) / bs) // world  # per rank
    total_steps = cfg.train.epochs * steps_per_epoch
    if max_steps is not None:
        total_steps = max(1, min(total_steps, int(max_steps)))
    if ckpt is not None:  # resuming continues the stored schedule (the step cap of the original run included)
        if max_steps is not None and total_steps != int(ckpt["total_steps"]):
            raise ValueError(f"cannot resume from {resume}: max_steps={max_steps} gives a schedule of "
                             f"{total_steps} steps, the checkpoint's has {int(ckpt['total_steps'])}")
        total_steps = int(ckpt["total_steps"])
    n_epochs = math.ceil(total_steps / steps_per_epoch)
    val_batches = [val_idx[i : i + bs] for i in range(0, len(val_idx), bs)]

    # ---- model, optimiser, schedule ------------------------------------------------------------------------
    seed_everything(seed)
    model = (model if model is not None else build(cfg)).to(device)
    net = model
    if world > 1:
        net = DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None)
    loss_fn = loss_fn or default_loss_fn(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.train.lr, total_steps=total_steps)
    history: list[dict] = []
    step_log: list[dict] = []
    start_epoch, gstep, best = 0, 0, math.inf
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    if ckpt is not None:
        model.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        history, step_log = list(ckpt["metrics"]), list(ckpt.get("step_log", []))
        start_epoch, gstep, best = int(ckpt["epoch"]), int(ckpt["global_step"]), float(ckpt["best"])
        set_rng_state(ckpt["rng"])
        if rank == 0:  # a crash may have left them an epoch behind (or ahead of) the checkpoint
            _write_logs(out_dir, history, step_log)
            problem = repair_best(best_path, Path(resume), history, start_epoch)
            if problem:
                warnings.warn(problem, stacklevel=2)
    val_nll = _val_nll_fn()

    stop_epoch = n_epochs if stop_after_epoch is None else min(n_epochs, int(stop_after_epoch))
    patience = int(cfg.train.patience)
    for epoch in range(start_epoch, stop_epoch):
        if gstep >= total_steps:  # the schedule is done: no empty epochs
            break
        if patience and val_batches and epochs_since_best(history) >= patience:  # a resumed, stopped run
            break
        torch.manual_seed(_derived_seed(seed, epoch, 1))
        batches = epoch_batches(train_idx, bs, seed, epoch)
        if world > 1:  # an equal share per rank, so that the gradient all-reduces stay in step
            batches = batches[rank::world][:steps_per_epoch]
        batches = batches[: max(0, total_steps - gstep)]
        model.train()
        bar = _progress(len(batches), f"{model_name} epoch {epoch + 1}/{n_epochs}", progress and rank == 0)
        t_ep, seen, losses, parts = time.perf_counter(), 0, [], []
        for step, batch in enumerate(_loader(train_ds, batches, collate_fn, cfg.train.num_workers)):
            t0 = time.perf_counter()
            batch = batch.to(device) if device.type != "cpu" else batch
            where = (f"epoch {epoch + 1} of {n_epochs}, step {step + 1} of {len(batches)} in the epoch "
                     f"(global step {gstep + 1} of {total_steps})" + (f", rank {rank}" if world > 1 else ""))
            st = train_step(net, batch, opt, sched, loss_fn, cfg.train.grad_clip, where=where,
                            checkpoint=last_path, world=world)
            gstep += 1
            seen += len(batch)
            losses.append(st["loss"])
            parts.append(st["parts"])
            sps = len(batch) / max(time.perf_counter() - t0, 1e-9)
            if gstep % log_every == 0:
                row = {"epoch": epoch + 1, "step": gstep, "loss": st["loss"], "lr": st["lr"],
                       "grad_norm": st["grad_norm"], "samples_per_s": sps}
                row.update({f"loss_{k}": v for k, v in st["parts"].items()})
                step_log.append(row)
            lr = st["lr"]
            if bar is not None:
                bar.set_postfix(loss=f"{losses[-1]:.3f}", lr=f"{lr:.2e}", sps=f"{sps:.0f}")
                bar.update(1)
        if bar is not None:
            bar.close()
        train_time = time.perf_counter() - t_ep
        rec = {"epoch": epoch + 1, "step": gstep,
               "train_loss": float(np.mean(losses)) if losses else float("nan"),
               "lr": float(sched.get_last_lr()[0]), "train_samples_per_s": seen / max(train_time, 1e-9)}
        rec.update(_loss_terms(parts))
        if val_batches:
            vloader = _loader(val_ds, val_batches, collate_fn, cfg.train.num_workers)
            rec.update({f"val_{k}": v for k, v in validate(model, vloader, val_nll).items()})
        history.append(rec)
        score = rec.get("val_brier_minFDE", math.nan)
        is_best = (not val_batches) or (math.isfinite(score) and score < best)
        if is_best and val_batches:
            best = score
        if rank == 0:
            content = dict(
                state_dict=_cpu(model.state_dict()), config=cfg.to_dict(), model_name=model_name,
                metrics=history, step_log=step_log, epoch=epoch + 1, global_step=gstep,
                total_steps=total_steps, best=best, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                rng=rng_state(), data=data_fp,
            )
            if is_best:  # best.pt first: it is never older than what last.pt says is best
                save_checkpoint(best_path, **content)
            save_checkpoint(last_path, **content)
            _write_logs(out_dir, history, step_log)
            if progress:
                _print_epoch(rec)
        if world > 1:
            torch.distributed.barrier()
        if patience and val_batches and epochs_since_best(history) >= patience:
            if progress and rank == 0:
                print(f"early stop: no better validation brier-minFDE for {patience} epochs", flush=True)
            break
    best_rec = _best_record(history)
    patience_over = bool(patience) and bool(val_batches) and epochs_since_best(history) >= patience
    skipped = dict(getattr(train_ds, "skipped", {}) or {})
    if val_ds is not train_ds:
        for k, v in (getattr(val_ds, "skipped", {}) or {}).items():
            skipped[f"val {k}"] = v
    return {
        "out_dir": str(out_dir), "best": str(best_path) if best_path.is_file() else None,
        "last": str(last_path), "history": history,
        "best_metrics": best_rec, "steps": gstep, "total_steps": total_steps, "epochs": n_epochs,
        "n_train": len(train_idx), "n_val": len(val_idx), "wall_s": time.perf_counter() - t_start,
        "completed": gstep >= total_steps or patience_over,
        "stopped_early": gstep < total_steps and patience_over, "skipped": skipped,
    }


def _loss_terms(parts: list[dict]) -> dict:
    """The epoch's mean GMM and L_do terms and their ratio ``L_do / |GMM|`` (Eq. 7's two scales side by side;
    the NLL turns negative once sigma is small, hence the magnitude; logged when the loss reports them)."""
    gmm = [p["gmm"] for p in parts if "gmm" in p]
    l_do = [p["l_do"] for p in parts if "l_do" in p]
    if not gmm or not l_do:
        return {}
    g, d = float(np.mean(gmm)), float(np.mean(l_do))
    return {"train_gmm": g, "train_l_do": d,
            "l_do_over_gmm": d / abs(g) if g != 0 and math.isfinite(g) else None}


def _cpu(state: dict) -> dict:
    return {k: v.detach().cpu() for k, v in state.items()}


def _best_record(history: list[dict]) -> dict:
    scored = [h for h in history if math.isfinite(h.get("val_brier_minFDE", math.nan))]
    if not scored:
        return dict(history[-1]) if history else {}
    return dict(min(scored, key=lambda h: h["val_brier_minFDE"]))


def _default_out_dir(cfg: Config, model_name: str) -> Path:
    return repo_root() / "runs" / f"{model_name}_{cfg.name}_seed{cfg.train.seed}"


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)


def _print_epoch(rec: dict) -> None:
    keys = ["train_loss", "val_minADE6", "val_minFDE6", "val_brier_minFDE", "val_miss_rate"]
    txt = "  ".join(f"{k}={rec[k]:.3f}" for k in keys if k in rec)
    print(f"epoch {rec['epoch']}: {txt}  ({rec['train_samples_per_s']:.0f} samples/s)", flush=True)


def _write_logs(out_dir: Path, history: list[dict], step_log: list[dict]) -> None:
    """``history.json`` and ``train_log.csv``, each written atomically."""
    atomic_write_text(out_dir / "history.json", json.dumps(json_safe(history), indent=1, allow_nan=False))
    if step_log:
        cols = list(dict.fromkeys(k for row in step_log for k in row))
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=cols)
        w.writeheader()
        w.writerows(step_log)
        atomic_write_text(out_dir / "train_log.csv", buf.getvalue())
