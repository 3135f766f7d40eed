"""``pcm-lite train``: train PCM (or an ablation, or Wayformer-lite) on ScenarioNet folders.

 Example::

    pcm-lite train --city <city> --epochs 4 --out runs/pcm_city     # bundled data/sample/<city>/train
    pcm-lite train --data /path/to/scenarionet_db --model wayformer --out runs/wf
    pcm-lite train --resume runs/pcm_city/last.pt --out runs/pcm_city
    pcm-lite train --data /cache/nuscenes_train --config paper         # a pcm-lite preprocess folder
    torchrun --nproc_per_node=2 -m pcm_lite train --data /cache/db --out runs/ddp   # data parallel

Under ``torchrun`` every process joins the process group (:func:`pcm_lite.training.loop.distributed`:
gloo on CPUs, NCCL on GPUs), ``--batch-size`` is per process (the global batch is N times it) and rank 0
writes the checkpoints and prints.
"""

from __future__ import annotations

import argparse
import dataclasses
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
from pcm_lite.model.checkpoint import read_checkpoint
from pcm_lite.model.pcm import MODEL_ALIASES, MODEL_VARIANTS, variant_name
from pcm_lite.training.distributed import distributed
from pcm_lite.training.loop import train

HELP = "train PCM (or an ablation) on ScenarioNet folders"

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
    out = Path(args.out) if args.out else (Path(args.resume).parent if args.resume else None)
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
