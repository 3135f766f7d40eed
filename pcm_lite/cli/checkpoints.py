"""``pcm-lite checkpoints {make,verify,list}``: the trained lite models that ship in ``checkpoints/``.

``make`` trains them from generated data by the recorded recipe (a few minutes per model on 2 cores) and
writes each ``.pt`` with its ``.json`` record; ``verify`` reloads each one (``weights_only=True``, SHA-256
checked) and re-evaluates it on the course's test sets against the recorded metrics; ``list`` prints them.
"""

from __future__ import annotations

import argparse

from pcm_lite.cli.common import CLIError, positive_int
from pcm_lite.experiments.shipped import (
    DIFFERENCE_RTOL,
    RECIPE,
    SHIPPED,
    TOLERANCE,
    make_shipped,
    read_record,
    verify_shipped,
)

HELP = "make, verify or list the trained lite models that ship in checkpoints/"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The action, the variants and the folder."""
    parser.add_argument("action", choices=["make", "verify", "list"], help="what to do")
    parser.add_argument("--variants", nargs="+", default=list(SHIPPED), choices=list(SHIPPED),
                        help="which models (default: all four of the ablation)")
    parser.add_argument("--out", default=None, help="folder of the checkpoints (default: checkpoints/)")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch threads for make (default: $PCM_LITE_THREADS or 1)")
    parser.add_argument("--from-runs", default=None, metavar="RUNS",
                        help="take finished seed-0 runs of a full `pcm-lite reproduce` (its runs/ folder: "
                        "the same recipe) instead of training again (default: train)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (default: off)")


def run(args: argparse.Namespace) -> int:
    """Run the action; ``verify`` fails (one error line, exit 2) when a model misses its record."""
    if args.action == "make":
        print(f"training {len(args.variants)} model(s) by the recipe {RECIPE}", flush=True)
        make_shipped(args.out, args.variants, progress=not args.no_progress, threads=args.threads,
                     from_runs=args.from_runs)
        return 0
    failed = []
    for v in args.variants:
        if args.action == "list":
            rec = read_record(v, args.out)
            print(f"{SHIPPED[v]:<22} {v}.pt  {rec['bytes'] / 1e6:.2f} MB  seed {rec['seed']}, "
                  f"{rec['epochs']} epochs, {rec['data']['train_scenarios']} {rec['data']['dataset']} "
                  f"scenarios, made {rec['made']['date']}")
            continue
        res = verify_shipped(v, args.out)
        status = "OK" if res["ok"] else "MISMATCH"
        print(f"{SHIPPED[v]:<22} {status}: largest metric difference {res['max_abs_diff']:.2e} "
              f"({res['worst']}; tolerance {TOLERANCE:.0e}), jerk and curvature rate "
              f"{res['max_rel_diff']:.1e} relative (tolerance {DIFFERENCE_RTOL:.0e}) on "
              f"{len(res['metrics'])} test sets")
        if not res["ok"]:
            failed.append(v)
    if failed:
        raise CLIError(f"{', '.join(failed)} did not reproduce the recorded metrics",
                       "remake them with `pcm-lite checkpoints make`")
    return 0
