"""``pcm-lite train``: train PCM (or an ablation, or Wayformer-lite) on ScenarioNet folders.

 Example::

    pcm-lite train --city <city> --epochs 4 --out runs/pcm_city     # bundled data/sample/<city>/train
    pcm-lite train --data /path/to/scenarionet_db --model wayformer --out runs/wf
    pcm-lite train --city <city> --resume runs/pcm_city/last.pt     # continue it: the same data again
    pcm-lite train --city <city> --epochs 8 --out runs/pcm_city --force   # replace that run with a new one
    pcm-lite train --data /cache/nuscenes_train --config paper         # a pcm-lite preprocess folder
    torchrun --nproc_per_node=2 -m pcm_lite train --data /cache/db --out runs/ddp   # data parallel

Under ``torchrun`` every process joins the process group (:func:`pcm_lite.training.loop.distributed`:
gloo on CPUs, NCCL on GPUs), ``--batch-size`` is per process (the global batch is N times it) and rank 0
writes the checkpoints and prints.

A new run goes into a new or empty folder, or one that ``train`` made and that holds no run yet: a folder
with a run in it (``best.pt``, ``last.pt``, ``history.json``, ``train_log.csv``) is refused unless the run is
continued with ``--resume`` or replaced with ``--force`` (which deletes those four files first, and nothing
else).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from pcm_lite import paths
from pcm_lite.cli.common import (
    CLIError,
    check_data,
    check_database,
    nonnegative_float,
    open_unit_float,
    positive_float,
    positive_int,
)
from pcm_lite.config import PRESETS, Config, get_config
from pcm_lite.data.synthetic import CITIES
from pcm_lite.model.checkpoint import LOCK_FILE, read_checkpoint
from pcm_lite.model.pcm import MODEL_ALIASES, MODEL_VARIANTS, variant_name
from pcm_lite.outputs import OutputFolderError, check_output, claim_output
from pcm_lite.training.distributed import distributed
from pcm_lite.training.loop import RUN_FILES, _default_out_dir, train

HELP = "train PCM (or an ablation) on ScenarioNet folders"
COMMAND = "train"

#: Cost of the ``paper`` preset on a CPU, measured on the 2-core course machine (AMD EPYC VM, one torch
#: thread): ``pcm-lite bench train`` gives 1.6 s per training step (forward + backward + AdamW) of the
#: paper-size PCM at batch 4, i.e. about 0.4 s per sample; the peak resident memory of such a step was
#: 0.99 GB at batch 4 and 2.28 GB at batch 16, i.e. about 0.56 GB + 0.107 GB per sample. (The lite preset:
#: 0.17 s per step at its batch of 32.) Linear in the batch size, so only an estimate at other sizes.
PAPER_S_PER_SAMPLE = 0.4
PAPER_GB_BASE, PAPER_GB_PER_SAMPLE = 0.56, 0.107


def paper_cost(batch_size: int) -> tuple[float, float]:
    """Estimated ``(seconds, GB)`` of one paper-preset training step on one CPU core at ``batch_size``."""
    return PAPER_S_PER_SAMPLE * batch_size, PAPER_GB_BASE + PAPER_GB_PER_SAMPLE * batch_size


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Data, model, optimisation and output options."""
    lite, paper = get_config("lite"), get_config("paper")
    s, gb = paper_cost(paper.train.batch_size)

    def preset(field: str) -> str:
        return (f"(default: the preset's: lite {getattr(lite.train, field)}, "
                f"paper {getattr(paper.train, field)})")

    parser.add_argument("--data", nargs="+", default=None, metavar="DIR",
                        help="training ScenarioNet folder(s) or pcm-lite preprocess cache folder(s) "
                             "(default: none; give --data or --city)")
    parser.add_argument("--city", default=None, choices=list(CITIES),
                        help="train on the bundled data/sample/<city>/train instead of --data "
                             "(default: none)")
    parser.add_argument("--val", nargs="+", default=None, metavar="DIR",
                        help="validation folder(s), ScenarioNet or cache (default: hold out "
                             "train.val_fraction of the scenarios)")
    parser.add_argument(
        "--config", default=None, choices=sorted(PRESETS),
        help=f"config preset (default: lite). paper is the paper's full size and slow on a CPU: about "
             f"{s:.0f} s and {gb:.0f} GB per step at its batch of {paper.train.batch_size} on one core "
             f"(measured with pcm-lite bench train), {paper.train.epochs} epochs")
    parser.add_argument(
        "--model", default=None, choices=[*MODEL_VARIANTS, *MODEL_ALIASES], metavar="NAME",
        help=f"model variant: {', '.join(MODEL_VARIANTS)} (alias: wayformer_lite) (default: pcm)")
    parser.add_argument("--out", default=None,
                        help="output folder (default: runs/<model>_<preset>_seed<seed>, or the folder of "
                             "the --resume checkpoint)")
    parser.add_argument("--epochs", type=positive_int, default=None, help=f"epochs {preset('epochs')}")
    parser.add_argument("--batch-size", type=positive_int, default=None, help=f"samples per step "
                        f"{preset('batch_size')}")
    parser.add_argument("--lr", type=positive_float, default=None,
                        help=f"OneCycleLR max learning rate {preset('lr')}")
    parser.add_argument("--seed", type=int, default=None, help=f"training seed {preset('seed')}")
    parser.add_argument("--k", type=open_unit_float, default=None,
                        help=f"domain-invariant fraction k, in (0, 1) (default: {lite.model.k})")
    parser.add_argument("--lambda", dest="lambda_do", type=nonnegative_float, default=None,
                        help=f"weight of L_do, >= 0 (default: {lite.model.lambda_do})")
    parser.add_argument("--max-steps", type=positive_int, default=None,
                        help="cap the optimiser steps of the whole run (default: no cap)")
    parser.add_argument("--resume", default=None, metavar="LAST_PT",
                        help="continue the run of this last.pt with its stored config; flags that "
                             "contradict it are refused (default: start a new run)")
    parser.add_argument("--force", action="store_true",
                        help="start a new run in an --out folder that holds a run (its best.pt, last.pt, "
                             "history.json and train_log.csv are deleted first) or that train did not make")
    parser.add_argument("--allow-data-change", action="store_true",
                        help="with --resume: go on although the data differ from the checkpoint's")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch threads (default: $PCM_LITE_THREADS or 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def resume_conflicts(args: argparse.Namespace, ckpt: dict) -> list[str]:
    """The flags of ``args`` that contradict the stored run of ``ckpt`` (``'--epochs 5 (stored: 3)'``)."""
    stored = Config.from_dict(ckpt["config"])
    stored_model = str(ckpt.get("model_name", "pcm"))
    given = [
        ("--config", args.config, stored.name),
        ("--model", args.model and variant_name(args.model), MODEL_ALIASES.get(stored_model, stored_model)),
        ("--epochs", args.epochs, stored.train.epochs),
        ("--batch-size", args.batch_size, stored.train.batch_size),
        ("--lr", args.lr, stored.train.lr),
        ("--seed", args.seed, stored.train.seed),
        ("--k", args.k, stored.model.k),
        ("--lambda", args.lambda_do, stored.model.lambda_do),
    ]
    return [f"{flag} {value} (stored: {want})" for flag, value, want in given
            if value is not None and value != want]


def config_from_args(args: argparse.Namespace) -> tuple[Config, str]:
    """``(config, model name)``: the preset with the command-line overrides applied, or, when resuming, the
    checkpoint's (a :class:`~pcm_lite.cli.common.CLIError` when a flag contradicts it)."""
    if args.resume:
        ckpt = read_checkpoint(args.resume, resumable=True)
        try:
            conflicts = resume_conflicts(args, ckpt)
            cfg = Config.from_dict(ckpt["config"])
        except (TypeError, ValueError) as exc:
            raise CLIError(f"checkpoint {args.resume}: its config does not fit this pcm-lite ({exc})",
                           "resume it with the pcm-lite version that wrote it, or train again") from None
        if conflicts:
            raise CLIError(f"--resume {args.resume} continues the stored run, but "
                           + ", ".join(conflicts) + (" contradicts" if len(conflicts) == 1 else " contradict")
                           + " it",
                           "drop these flags to continue the run as it was, or start a new run in another "
                           "--out folder")
        return cfg, str(ckpt.get("model_name", "pcm"))
    cfg = get_config(args.config or "lite")
    tr = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr),
                            ("seed", args.seed)) if v is not None}
    mo = {k: v for k, v in (("k", args.k), ("lambda_do", args.lambda_do)) if v is not None}
    cfg = dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, **tr), model=dataclasses.replace(cfg.model, **mo)
    )
    return cfg, args.model or "pcm"


def _folders(args: argparse.Namespace) -> list[Path]:
    if bool(args.data) == bool(args.city):
        raise CLIError("give exactly one of --data DIR... or --city CITY",
                       f"--city takes the bundled data/sample/<city>/train; cities: {', '.join(CITIES)}")
    if args.data:
        return [check_data("--data", f) for f in args.data]
    return [check_database(f"--city {args.city}:", paths.sample_dir() / args.city / "train",
                           hint="regenerate the bundled data with pcm-lite make-data --sample")]


def _not_content(name: str) -> bool:
    """Entries that do not make a run folder non-empty: the run lock, temp files of the run files."""
    return name.startswith(LOCK_FILE) or (name.endswith(".tmp") and any(
        name.startswith(f".{f}.") for f in RUN_FILES))


def claim_run_folder(args: argparse.Namespace, out: Path) -> None:
    """Refuse, or take, the run folder ``out`` before training (:mod:`pcm_lite.outputs`).

    Continuing a run in its own folder (``--resume DIR/last.pt``) is always allowed. Otherwise a folder that
    holds any of :data:`~pcm_lite.training.loop.RUN_FILES` is refused (naming ``--resume`` and ``--force``)
    and so is a non-empty folder that ``train`` did not make; ``--force`` deletes the run files first, so
    that no file of the old run survives next to the new one. Only rank 0 (``$RANK``) writes or deletes.
    """
    flag = "--out" if args.out else "the run folder"
    writer = int(os.environ.get("RANK", "0") or 0) == 0
    if args.resume and Path(args.resume).resolve().parent == out.resolve():
        if writer:
            claim_output(out, COMMAND, True, ignore=_not_content, flag=flag)  # a run from before markers too
        return
    present = [f for f in RUN_FILES if os.path.lexists(out / f)]
    if present and not args.force:
        last = out / "last.pt"
        cont = f"continue it with --resume {last}, " if not args.resume and last.is_file() else ""
        raise OutputFolderError(
            f"{flag} {out} already holds a training run ({', '.join(present)}): a new run would replace it",
            f"{cont}choose a new --out folder, or pass --force to delete its {', '.join(RUN_FILES)} and "
            "train a new run there (nothing else in it is deleted)")
    if not writer:
        check_output(out, COMMAND, args.force, ignore=_not_content, flag=flag)
        return
    claim_output(out, COMMAND, args.force, ignore=_not_content, flag=flag)
    for f in present:  # only with --force
        path = out / f
        if path.is_symlink() or path.is_file():
            path.unlink()


def run(args: argparse.Namespace) -> int:
    """Train and print where the checkpoints and logs are (and what was skipped)."""
    folders = _folders(args)
    val = [check_data("--val", f) for f in args.val] if args.val else None
    cfg, model_name = config_from_args(args)
    if cfg.name == "paper":
        s, gb = paper_cost(cfg.train.batch_size)
        print(f"pcm-lite train: warning: the paper preset is slow on a CPU: about {s:.0f} s and {gb:.1f} GB "
              f"per step at batch {cfg.train.batch_size} on one core (measured with pcm-lite bench train); "
              f"the lite preset takes about 0.2 s per step", file=sys.stderr, flush=True)
    out = Path(args.out) if args.out else (
        Path(args.resume).parent if args.resume else _default_out_dir(cfg, model_name))
    claim_run_folder(args, out)
    with distributed() as (rank, _):
        res = train(
            cfg,
            folders,
            val_folders=val,
            out_dir=out,
            resume=args.resume,
            model_name=model_name,
            max_steps=args.max_steps,
            threads=args.threads,
            progress=not args.no_progress,
            allow_data_change=args.allow_data_change,
        )
    if rank != 0:
        return 0
    b = res["best_metrics"]
    print(
        f"trained {res['steps']} of {res['total_steps']} steps (this run: {res['wall_s']:.0f} s) on "
        f"{res['n_train']} samples ({res['n_val']} validation)"
    )
    if res.get("skipped"):
        print("skipped: " + ", ".join(f"{v} {k}" for k, v in sorted(res["skipped"].items())))
    if "val_minFDE6" in b:
        print(
            f"best epoch {b['epoch']}: val minADE6 {b['val_minADE6']:.3f}  minFDE6 {b['val_minFDE6']:.3f}  "
            f"brier-minFDE {b['val_brier_minFDE']:.3f}  miss rate {b['val_miss_rate']:.3f}"
        )
    print(f"checkpoints: {res['best'] or '(no best.pt yet)'} {res['last']}\n"
          f"logs: {res['out_dir']}/train_log.csv, history.json")
    return 0
