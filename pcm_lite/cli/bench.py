"""``pcm-lite bench {data,latency,train,all}``: run benchmarks that print their numbers."""

from __future__ import annotations

import argparse
import importlib
import json

import torch

from pcm_lite.bench import BENCHMARKS
from pcm_lite.cli.common import positive_int
from pcm_lite.utils import atomic_write_text

HELP = "benchmarks that print their numbers (latency, throughput, data speed)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark name and the options every benchmark understands."""
    parser.add_argument("which", choices=[*BENCHMARKS, "all"], help="which benchmark to run")
    parser.add_argument("--threads", type=positive_int, default=2,
                        help="torch CPU threads (default: 2, the laptop)")
    parser.add_argument("--repeats", type=positive_int, default=None,
                        help="timed repetitions (default: the benchmark's own)")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions, for a smoke run")
    parser.add_argument("--no-cache", action="store_true",
                        help="data: leave out the cache rows (preprocess, streaming, peak memory; the full "
                             "run writes ~8.5 GB to a temporary folder for a few minutes)")
    parser.add_argument("--json", default=None, help="also write the numbers to this JSON file "
                        "(default: print only)")


def run(args: argparse.Namespace) -> int:
    """Run the chosen benchmark(s); each prints a table and returns a dict of numbers."""
    torch.set_num_threads(args.threads)
    names = list(BENCHMARKS) if args.which == "all" else [args.which]
    results = {}
    for name in names:
        mod = importlib.import_module(BENCHMARKS[name][0])
        results[name] = mod.run(args)
    if args.json:
        atomic_write_text(args.json, json.dumps(results, indent=2, default=float))
    return 0
