"""``pcm-lite inspect DIR [--plot [PATH]]``: counts of ScenarioNet databases, and optionally one drawn scene.

``DIR`` is what every command accepts: a database, a folder of ``sd_*.pkl`` files without a summary, or a
folder of databases (each is reported, then a total line).

Prints the number of scenarios, agents by type, scenario lengths (min / median / max steps), map features by
type, the agents the files mark as predictable (``tracks_to_predict``), datasets and cities, plus what was
skipped: files listed but missing (with ``--skip-missing``), files that failed to load (named with the error)
and map features the canonicalisation skipped.
"""

from __future__ import annotations

import argparse
import warnings
from collections import Counter
from pathlib import Path

import numpy as np

from pcm_lite import paths
from pcm_lite.cli.common import CLIError, check_database, missing_files_error, positive_int
from pcm_lite.data.canonical import ScenarioFormatError, canonicalize
from pcm_lite.data.scenarionet import (
    MissingScenarioFilesError,
    MissingScenarioFilesWarning,
    read_dataset_summary,
    read_scenario,
    resolve_databases,
    scenario_path,
)
from pcm_lite.data.viz import plot_scenario

HELP = "print counts of a ScenarioNet folder (agents, steps, map, targets, cities); optionally draw a scene"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``DIR``, ``--plot [PATH]``, ``--scene``, ``--skip-missing``, ``--limit``, ``--no-progress``."""
    parser.add_argument("folder", metavar="DIR",
                        help="a ScenarioNet database (merged ones too), a folder of sd_*.pkl files without a "
                             "summary, or a folder of databases (each is reported, then the total)")
    parser.add_argument("--plot", nargs="?", const="", default=None, metavar="PATH",
                        help="draw one scene to PATH (default: no drawing; --plot alone: "
                             "figures/generated/inspect_<scenario id>.png)")
    parser.add_argument("--scene", default="0",
                        help="scene to draw: index in the database or scenario id (default: 0, the first)")
    parser.add_argument("--skip-missing", action="store_true",
                        help="skip (and count) files that the summary lists but the disk lacks")
    parser.add_argument("--limit", type=positive_int, default=None,
                        help="read only the first N scenario files of each database (default: all)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def collect_stats(folder: str | Path, skip_missing: bool = False, limit: int | None = None,
                  keep: str | None = None, progress: bool = True) -> dict:
    """Read a database and count what is in it; ``keep`` (index or id) also returns that one scenario.

    Returns a dict of Counters and lists (see :func:`format_stats`). Files that fail to load are counted with
    their error, not raised. ``limit``: at most that many files (an integer >= 1), or all.
    """
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"collect_stats: limit must be an integer >= 1 or None, got {limit!r}")
    from tqdm.auto import tqdm

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MissingScenarioFilesWarning)
        _, files, mapping = read_dataset_summary(folder, check_file_existence=True, skip_missing=skip_missing)
    missing = [name for w in caught if isinstance(w.message, MissingScenarioFilesWarning)
               for name in w.message.missing]
    listed = len(files) + len(missing)
    files = files[:limit] if limit is not None else files
    stats = dict(folder=str(folder), listed=listed, missing=missing, read=0, errors=[], lengths=[],
                 datasets=Counter(), cities=Counter(), agents=Counter(), raw_types=Counter(), map=Counter(),
                 targets=Counter(), scenes_with_targets=0, sdc=0, counts=Counter(), scenario=None)
    for i, name in enumerate(tqdm(files, desc="reading", unit="file", leave=False, disable=not progress)):
        path = scenario_path(folder, mapping, name)
        try:
            sc = canonicalize(read_scenario(folder, mapping, name), source=str(path))
        except (ScenarioFormatError, OSError) as exc:
            stats["errors"].append(str(exc))
            continue
        except (ArithmeticError, AttributeError, IndexError, KeyError, LookupError, RecursionError,
                TypeError, ValueError) as exc:  # whatever else one bad file raises: one counted failure
            stats["errors"].append(f"{path}: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}")
            continue
        stats["read"] += 1
        stats["lengths"].append(sc.length)
        stats["datasets"][sc.dataset or "(none)"] += 1
        stats["cities"][sc.city or "(none)"] += 1
        stats["agents"].update(tr.type for tr in sc.tracks.values())
        stats["raw_types"].update(tr.raw_type for tr in sc.tracks.values())
        stats["map"].update(mf.type for mf in sc.map_features.values())
        stats["targets"].update(sc.tracks[tid].type for tid in sc.tracks_to_predict)
        stats["scenes_with_targets"] += bool(sc.tracks_to_predict)
        stats["sdc"] += sc.sdc_id is not None
        stats["counts"].update(sc.metadata.get("pcm_lite_counts", {}))
        if keep is not None and stats["scenario"] is None and keep in (str(i), sc.id, name):
            stats["scenario"] = sc
    return stats


def _counter(c: Counter) -> str:
    return ", ".join(f"{k} {v}" for k, v in c.most_common()) if c else "(none)"


def format_stats(stats: dict) -> str:
    """The human-readable report of :func:`collect_stats`."""
    n, lengths = stats["read"], stats["lengths"]
    lines = [f"ScenarioNet database {stats['folder']}",
             f"  scenarios      {n} read of {stats['listed']} listed"]
    if stats["missing"]:
        shown = ", ".join(stats["missing"][:3]) + (", ..." if len(stats["missing"]) > 3 else "")
        lines.append(f"  missing files  {len(stats['missing'])} listed but not on disk, skipped: {shown}")
    if stats["errors"]:
        lines.append(f"  failed files   {len(stats['errors'])}:")
        lines += [f"    {e}" for e in stats["errors"][:5]] + (["    ..."] if len(stats["errors"]) > 5 else [])
    if lengths:
        lines.append(f"  steps          min {min(lengths)} / median {int(np.median(lengths))} / "
                     f"max {max(lengths)} (length T per scenario)")
    lines.append(f"  datasets       {_counter(stats['datasets'])}")
    lines.append(f"  cities         {_counter(stats['cities'])}")
    lines.append(f"  agents         {sum(stats['agents'].values())}: {_counter(stats['agents'])}")
    if set(stats["raw_types"]) - set(stats["agents"]):
        lines.append(f"  raw types      {_counter(stats['raw_types'])}")
    lines.append(f"  sdc            {stats['sdc']} of {n} scenarios name one")
    n_map = sum(stats["map"].values())
    lines.append(f"  map features   {n_map}: {_counter(stats['map'])}")
    if stats["targets"]:
        lines.append(f"  predictable    {sum(stats['targets'].values())} agents in tracks_to_predict "
                     f"({stats['scenes_with_targets']} of {n} scenarios): {_counter(stats['targets'])}")
    else:
        lines.append("  predictable    none: tracks_to_predict is empty in every scenario "
                     "(targets must be chosen, e.g. by pcm_lite.data.features.candidate_targets)")
    for what, k in sorted(stats["counts"].items()):
        lines.append(f"  note           {what}: {k}")
    return "\n".join(lines)


def save_scene_plot(scenario, path: str | Path | None = None) -> Path:
    """Draw ``scenario`` with :func:`pcm_lite.data.viz.plot_scenario` into a PNG (no display needed).

    ``path`` defaults to ``figures/generated/inspect_<scenario id>.png``; returns the path written.
    """
    from matplotlib.figure import Figure  # a bare Figure renders with Agg: no backend, no display

    safe_id = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in scenario.id)
    path = Path(path) if path else paths.generated_figures_dir() / f"inspect_{safe_id}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(7, 7))
    plot_scenario(scenario, ax=fig.subplots())
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def run(args: argparse.Namespace) -> int:
    """Print the counts (per database, then a total when DIR holds several); with ``--plot`` also draw the
    chosen scene. Returns 1 if any file failed to load."""
    folder = Path(args.folder)
    check_database("DIR", folder, hint="check the path (pcm-lite make-data writes a database)",
                   announce=False)
    databases = resolve_databases(folder)
    keep = args.scene if args.plot is not None else None
    everything = []
    for db in databases:
        try:
            stats = collect_stats(db, skip_missing=args.skip_missing, limit=args.limit, keep=keep,
                                  progress=not args.no_progress)
        except MissingScenarioFilesError as exc:  # files listed in the summary but not on disk
            raise missing_files_error(exc) from None
        everything.append(stats)
        print(format_stats(stats) + ("\n" if len(databases) > 1 else ""))
    if len(databases) > 1:
        print(format_total(folder, everything))
    if args.plot is not None:
        scene = next((s["scenario"] for s in everything if s["scenario"] is not None), None)
        if scene is None:
            raise CLIError(f"no readable scene {args.scene!r} to plot in {folder}",
                           "give --scene an index below the number of scenarios read, or a scenario id")
        print(f"figure: {save_scene_plot(scene, args.plot or None)}")
    return 1 if any(s["errors"] for s in everything) else 0


def format_total(folder: str | Path, stats: list[dict]) -> str:
    """One line for a folder of several databases: how many, and the scenarios read of those listed."""
    read, listed = sum(s["read"] for s in stats), sum(s["listed"] for s in stats)
    failed, missing = sum(len(s["errors"]) for s in stats), sum(len(s["missing"]) for s in stats)
    return (f"{folder}: {len(stats)} ScenarioNet databases, {read} scenarios read of {listed} listed"
            f" ({failed} failed, {missing} missing)")
