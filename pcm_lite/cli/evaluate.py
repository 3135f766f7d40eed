"""``pcm-lite evaluate``: the four metrics of a checkpoint or a baseline on ScenarioNet folders.

 Example::

    pcm-lite evaluate --checkpoint runs/pcm/best.pt --data data/sample/*/test --out results/eval
    pcm-lite evaluate --baseline ctrv --data /path/to/scenarionet_db --out results/eval

``--data`` takes what every command takes: databases, summary-less folders of ``sd_*.pkl``, or folders of
databases. Writes ``<out>/<name>.json`` and ``<out>/<name>.md`` (rows: cities / datasets, then ``all``; then
the motion split: stationary / slow / moving, straight / turning, with sample counts) and prints both
tables.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from pcm_lite import paths
from pcm_lite.cli.common import CLIError, check_data, nonnegative_int, positive_int
from pcm_lite.config import PRESETS
from pcm_lite.data.targets import TARGET_RULES
from pcm_lite.evaluation.evaluate import (
    BASELINES,
    evaluate,
    load_predictor,
    metrics_table,
    write_evaluation,
)
from pcm_lite.evaluation.motion import motion_markdown
from pcm_lite.training.loop import training_threads

HELP = "evaluate a checkpoint or a baseline on ScenarioNet folders"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Predictor, data and output options."""
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", default=None,
                     help="a best.pt / last.pt written by pcm-lite train (default: none; give this or "
                          "--baseline)")
    who.add_argument("--baseline", choices=list(BASELINES), default=None,
                     help="cv (constant velocity) or ctrv (default: none; give this or --checkpoint)")
    parser.add_argument("--data", nargs="+", required=True, metavar="DIR",
                        help="ScenarioNet folder(s) or pcm-lite preprocess cache folder(s) to evaluate on "
                             "(required, no default)")
    parser.add_argument("--out", default=None, help="output folder (default: results/eval)")
    parser.add_argument("--name", default=None, help="file stem (default: the model or baseline name)")
    parser.add_argument("--config", default=None, choices=sorted(PRESETS),
                        help="feature preset for a baseline (default: lite; a checkpoint brings its own)")
    parser.add_argument("--targets", choices=list(TARGET_RULES), default=None,
                        help="target rule in files without tracks_to_predict: benchmark (vehicles valid over "
                             "the window that move >= 2 m) or all (every vehicle valid at t_H) (default: the "
                             "config's, benchmark)")
    parser.add_argument("--stride", type=nonnegative_int, default=None, metavar="STEPS",
                        help="steps between windows in long files without tracks_to_predict (10 = 1 s; 0 = "
                             "one window per file) (default: the config's, 10)")
    parser.add_argument("--batch-size", type=positive_int, default=64, help="samples per batch")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="torch threads (default: $PCM_LITE_THREADS or 1)")


def run(args: argparse.Namespace) -> int:
    """Evaluate, write JSON + markdown, print the table."""
    training_threads(args.threads)
    folders = [check_data("--data", f) for f in args.data]
    if args.checkpoint and args.config:
        raise CLIError("--config applies to --baseline only",
                       "drop --config: a checkpoint brings its own config")
    predictor, cfg, name = load_predictor(args.checkpoint, args.baseline, preset=args.config or "lite")
    chosen = {k: v for k, v in (("target_rule", args.targets), ("anchor_stride", args.stride))
              if v is not None}
    if chosen:  # which samples are cut, not how: a checkpoint's sizes stay as trained
        cfg = dataclasses.replace(cfg, features=dataclasses.replace(cfg.features, **chosen))
    res = evaluate(predictor, folders, cfg, batch_size=args.batch_size, verbose=True)
    out = Path(args.out) if args.out else paths.results_dir() / "eval"
    files = write_evaluation(res, out, args.name or name)
    print(metrics_table(res["groups"], args.name or name))
    f = cfg.features
    print(f"targets: rule {f.target_rule!r} in files without tracks_to_predict, a window every "
          f"{f.anchor_stride} steps in long ones (--targets, --stride)\n")
    print(motion_markdown(res["motion"], args.name or name))
    if res["skipped"]:
        print("skipped samples: " + ", ".join(f"{k}: {v}" for k, v in sorted(res["skipped"].items())))
    print(f"wrote {files['json']} and {files['markdown']}")
    return 0
