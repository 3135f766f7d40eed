"""``pcm-lite make-data``: generate synthetic multi-city ScenarioNet databases (or regenerate data/sample).

Examples::

    pcm-lite make-data --city gridtown --n 200 --seed 0 --out /tmp/grid_train
    pcm-lite make-data --city all --n 50 --seed 7 --split test --out /tmp/cities   # /tmp/cities/<city>
    pcm-lite make-data --dataset recording --n 40 --seed 1001 --split test --out /tmp/rec   # a target dataset
    pcm-lite make-data --city gridtown --n 100 --seed 1 --out /tmp/grid_train   # adds 100 more scenes
    pcm-lite make-data --sample                                                     # data/sample, exactly

An --out folder that exists must be empty or a database that make-data wrote (it then adds the new scenarios
to it, and refuses a scenario file it already holds); --force writes into any folder, adding to the database
there and overwriting only scenario files of the same name.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pcm_lite.cli.common import CLIError, positive_int
from pcm_lite.data.scenarionet import write_dataset
from pcm_lite.data.synthetic import CITIES, DATASETS, generate_many, make_styled_dataset
from pcm_lite.data.synthetic.sample import make_sample
from pcm_lite.outputs import check_output, claim_output
from pcm_lite.paths import sample_dir

HELP = "generate synthetic multi-city ScenarioNet databases (or regenerate data/sample with --sample)"
COMMAND = "make-data"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pcm-lite make-data``."""
    parser.add_argument(
        "--city",
        default=None,
        choices=[*CITIES, "all"],
        help="city preset, or 'all' (one database per city in OUT/<city>) (default: none, required "
        "without --sample)",
    )
    parser.add_argument(
        "--dataset",
        default=None,
        choices=list(DATASETS),
        help="a dataset of the zero-shot protocol instead of one city: the four cities in turn, with that "
        "dataset's map conventions, recording and driving culture (default: none; give --city or --dataset)",
    )
    parser.add_argument("--n", type=positive_int, default=None,
                        help="scenarios per city (default: none, required without --sample)")
    parser.add_argument("--seed", type=int, default=0, help="generator seed (use disjoint seeds for splits)")
    parser.add_argument("--out", default=None,
                        help="output database folder (default: none, required without --sample)")
    parser.add_argument(
        "--split", default="train", choices=["train", "test"], help="split name recorded in the metadata"
    )
    parser.add_argument(
        "--sample",
        action="store_true",
        help="regenerate data/sample (every city, train and test, checksums, README)",
    )
    parser.add_argument("--force", action="store_true",
                        help="write into an --out folder that make-data did not make, and overwrite scenario "
                             "files of the same name (nothing else is replaced)")
    parser.add_argument("--jobs", type=positive_int, default=1,
                        help="worker processes, at most one per scenario (same output for any value)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def write_city(out: Path, city: str, n: int, seed: int, split: str, jobs: int, progress: bool,
               force: bool = False) -> list[str]:
    """Generate ``n`` scenarios of ``city`` into the database ``out``; the progress bar is labelled with
    ``out``'s name (what the user named), the city and split in brackets. ``out`` is claimed first
    (:func:`pcm_lite.outputs.claim_output`); a database already there is added to."""
    claim = claim_output(out, COMMAND, force)
    tasks = [(city, int(seed), i, split) for i in range(n)]
    scenarios = generate_many(tasks, jobs=jobs)
    if progress:
        from tqdm.auto import tqdm

        scenarios = tqdm(scenarios, total=n, desc=f"{out.name or out} ({city}, {split})", unit="scn",
                         leave=False)
    return write_dataset(out, scenarios, add=not claim.fresh, overwrite=force)


def run(args: argparse.Namespace) -> int:
    """Generate the requested databases and print what was written."""
    progress = not args.no_progress
    t0 = time.perf_counter()
    if args.sample:
        counts = make_sample(progress=progress, jobs=args.jobs)
        for key, c in counts.items():
            print(
                f"{key:20s} {c['scenarios']:4d} scenarios {c['tracks_to_predict']:5d} tracks_to_predict "
                f"{c['bytes'] / 1e6:6.2f} MB"
            )
        print(f"wrote {sample_dir()} in {time.perf_counter() - t0:.1f} s")
        return 0
    if args.dataset is not None:
        if args.city is not None:
            raise CLIError("--city and --dataset exclude each other", "give one of them")
        missing = [f"--{k}" for k in ("n", "out") if getattr(args, k) is None]
        if missing:
            raise CLIError(f"{', '.join(missing)} required with --dataset",
                           f"e.g. pcm-lite make-data --dataset {args.dataset} --n 40 --out DIR")
        claim = claim_output(args.out, COMMAND, args.force)
        files = make_styled_dataset(args.out, args.dataset, args.n, args.seed, split=args.split,
                                    progress=progress, jobs=args.jobs, add=not claim.fresh,
                                    overwrite=args.force)
        dt = time.perf_counter() - t0
        print(f"{args.dataset}: {len(files)} scenarios -> {args.out} in {dt:.1f} s")
        return 0
    missing = [f"--{k}" for k in ("city", "n", "out") if getattr(args, k) is None]
    if missing:
        raise CLIError(f"{', '.join(missing)} required (or use --sample)",
                       f"e.g. pcm-lite make-data --city {next(iter(CITIES))} --n 50 --out DIR; "
                       f"cities: {', '.join(CITIES)}, all")
    cities = list(CITIES) if args.city == "all" else [args.city]
    outs = {city: Path(args.out) / city if args.city == "all" else Path(args.out) for city in cities}
    if args.city == "all" and Path(args.out).exists() and not Path(args.out).is_dir():
        check_output(args.out, COMMAND)  # a file: refused
    for out in outs.values():  # every folder is checked before anything is written
        check_output(out, COMMAND, args.force)
    total = 0
    for city, out in outs.items():
        files = write_city(out, city, args.n, args.seed, args.split, args.jobs, progress, args.force)
        total += len(files)
        print(f"{city}: {len(files)} scenarios -> {out}")
    dt = time.perf_counter() - t0
    print(f"{total} scenarios in {dt:.1f} s ({total / max(dt, 1e-9):.1f} scenarios/s)")
    return 0
