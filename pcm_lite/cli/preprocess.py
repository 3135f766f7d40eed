"""``pcm-lite preprocess``: featurise ScenarioNet folders in parallel into a cache folder of shards.

 Example::

    pcm-lite preprocess /data/nuscenes_train --out /cache/nuscenes_train --workers 8 --config paper
    pcm-lite train --data /cache/nuscenes_train --config paper     # any --data takes the cache folder

Run it again after a crash, a kill or a change to the data or the config: it keeps every shard that is
still right and rebuilds only the others (:mod:`pcm_lite.data.preprocess`). ``--out`` must be new, empty or
a cache folder; ``--force`` writes into another folder, deleting nothing that is not the cache's own.
"""

from __future__ import annotations

import argparse
import os
import time

from pcm_lite.cli.common import check_database, positive_int
from pcm_lite.config import PRESETS, get_config
from pcm_lite.data.preprocess import DEFAULT_SHARD_SIZE, preprocess
from pcm_lite.data.shards import ShardDataset

HELP = "featurise ScenarioNet folders in parallel into memory-mappable shards (a cache folder)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Data, cache folder, workers, shard size, feature preset."""
    parser.add_argument("data", nargs="+", metavar="DATA", help="ScenarioNet folder(s) to preprocess")
    parser.add_argument("--out", required=True, metavar="CACHE",
                        help="cache folder to write (required; created if missing)")
    parser.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1),
                        help="processes that featurise at once (default: 2, or 1 on a 1-core machine)")
    parser.add_argument("--shard-size", type=positive_int, default=DEFAULT_SHARD_SIZE,
                        help="scenario files per shard")
    parser.add_argument("--config", default="lite", choices=sorted(PRESETS),
                        help="feature sizes: the preset whose features to cut (the training --config must "
                             "match)")
    parser.add_argument("--force", action="store_true",
                        help="write into a non-empty --out folder that is not a cache (only the cache's own "
                             "files are replaced)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Preprocess, then print what was built and reused and the dataset's report (samples, skips)."""
    folders = [check_database("DATA", f) for f in args.data]
    cfg = get_config(args.config).features
    t0 = time.perf_counter()
    res = preprocess(folders, args.out, cfg, workers=args.workers, shard_size=args.shard_size,
                     progress=not args.no_progress, force=args.force)
    dt = time.perf_counter() - t0
    ds = ShardDataset(res["out"], cfg, verbose=False)
    print(ds.report())
    print(f"preprocessed {len(folders)} folder(s) into {res['out']}: {res['shards']} shards "
          f"({res['built']} built, {res['reused']} already done) in {dt:.1f} s with {args.workers} "
          f"worker(s); use it as --data {res['out']}")
    return 0
