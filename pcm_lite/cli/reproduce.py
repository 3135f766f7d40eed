"""``pcm-lite reproduce``: the paper's experiments at laptop scale, in one command (the main job).

Trains every model the tables need (shared where the configuration is identical), runs the zero-shot tables
(one source dataset, one target dataset per factor, and the one-city extrapolation test), the ablation, the
k and lambda sensitivities, the latency table and the qualitative figure, and writes markdown + CSV tables,
figures and ``SUMMARY.md`` to ``--out``::

    pcm-lite reproduce --quick          # ~1 min on 2 cores: small generated datasets, 1 seed, a smoke run
    pcm-lite reproduce                  # ~1 h 45 min on 2 cores: 400 source scenarios, 3 seeds
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from pcm_lite import paths
from pcm_lite.cli.common import CLIError, check_database, positive_int
from pcm_lite.data.synthetic import CITIES
from pcm_lite.experiments.plans import full_plan, quick_plan, tiny_plan
from pcm_lite.experiments.reproduce import latency_table, reproduce
from pcm_lite.training.loop import training_threads

HELP = "run the paper's experiments at laptop scale (the main job)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Scale, seeds, source city and output options."""
    scale = parser.add_mutually_exclusive_group()
    scale.add_argument("--quick", action="store_true",
                       help="a smoke run of every experiment (1 seed, small generated datasets; "
                            "about 1 min on 2 cores)")
    scale.add_argument(
        "--tiny", action="store_true", help="a seconds-long smoke run for tests (meaningless numbers)"
    )
    parser.add_argument("--out", default=None,
                        help="output folder (default: results/, or results/quick, results/tiny)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="seeds of the zero-shot table (default: the plan's)")
    parser.add_argument(
        "--data-root",
        default=None,
        help="use ROOT/<name>/{train,test} ScenarioNet databases (e.g. real converted data) "
        "instead of the bundled cities (default: the bundled or generated cities)",
    )
    parser.add_argument("--real", nargs="+", default=None, metavar="DIR",
                        help="real ScenarioNet folders (databases or folders of them) added as "
                             "unseen domains: sim-to-real and real-to-real tables, counted (default: none)")
    parser.add_argument("--source", default=None,
                        help="training city, or with --data-root a <name> under ROOT (default: the first)")
    parser.add_argument("--epochs", type=positive_int, default=None,
                        help="override the plan's epochs (default: the plan's)")
    parser.add_argument(
        "--jobs",
        type=positive_int,
        default=None,
        help="training runs at once, one torch thread each (default: 2 on a machine with >= 2 cores, "
        "which is also robust on a busy laptop; 1 = one run at a time with --threads threads)",
    )
    parser.add_argument(
        "--threads", type=positive_int, default=None, help="torch threads (default: $PCM_LITE_THREADS or 1)"
    )
    parser.add_argument(
        "--skip",
        nargs="*",
        default=[],
        choices=["ablation", "k", "lambda", "manoeuvre", "latency", "figures", "probes", "extrapolation"],
        help="experiments to leave out (probes: the spurious-feature test and the latent probes) "
             "(default: none)",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        choices=["zero_shot", "ablation", "k", "lambda", "manoeuvre", "latency"],
        help="run only these experiments (the zero-shot table always comes with a training experiment; "
        "--only latency trains nothing) (default: all)",
    )
    parser.add_argument("--figures", default=None, help="figure folder (default: <out>/figures)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Build the plan from the options and run :func:`pcm_lite.experiments.plans.reproduce`."""
    plan = tiny_plan() if args.tiny else quick_plan() if args.quick else full_plan()
    if args.seeds:
        plan.seeds = list(args.seeds)
        plan.ablation_seeds = [s for s in plan.ablation_seeds if s in plan.seeds] or plan.seeds[:1]
        plan.sweep_seeds = [s for s in plan.sweep_seeds if s in plan.seeds] or plan.seeds[:1]
    if args.source:
        plan.source = args.source
    if args.data_root:
        root = Path(args.data_root)
        if not root.is_dir():
            what = "is not a folder" if root.exists() else "does not exist"
            raise CLIError(f"--data-root {root} {what}",
                           "give a folder holding <name>/train and <name>/test ScenarioNet databases")
        names = sorted(p.name for p in root.iterdir() if (p / "train").is_dir() and (p / "test").is_dir())
        if not names:
            raise CLIError(f"--data-root {root}: no <name>/train and <name>/test folders in it",
                           "give a folder holding <name>/train and <name>/test ScenarioNet databases")
        if args.source and args.source not in names:
            raise CLIError(f"--source {args.source!r} is not one of the databases under {root}",
                           f"choose one of: {', '.join(names)}")
        plan.data, plan.folders = (
            "folders",
            {n: {"train": root / n / "train", "test": root / n / "test"} for n in names},
        )
    elif args.source and args.source not in CITIES:
        raise CLIError(f"--source {args.source!r} is not a city", f"choose one of: {', '.join(CITIES)}")
    if args.epochs:
        plan.epochs = args.epochs
    plan.threads = args.threads
    out = Path(args.out) if args.out else paths.results_dir() / ("" if plan.name == "full" else plan.name)
    jobs = args.jobs if args.jobs is not None else (2 if (os.cpu_count() or 1) >= 2 else 1)
    skip = list(args.skip)
    if args.only:
        skip += [x for x in ("ablation", "k", "lambda", "manoeuvre", "latency") if x not in args.only]
        if args.only == ["latency"]:
            training_threads(args.threads)
            fig = Path(args.figures) if args.figures else out / "figures"
            res = latency_table(plan, out, fig)
            print(res["text"])
            print(f"wrote {res['markdown']} and {res['csv']}")
            return 0
    real = [check_database("--real", d) for d in args.real] if args.real else ()
    res = reproduce(plan, out, jobs=jobs, progress=not args.no_progress, figures_dir=args.figures, skip=skip,
                    real=real)
    print("\n" + res["closing"])
    print(f"wall time {res['walls']['total']:.0f} s; summary: {res['summary']}")
    return 0
