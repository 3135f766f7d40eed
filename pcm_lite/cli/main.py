"""``pcm-lite`` command line: one sub-command per module in :mod:`pcm_lite.cli`.

Each command module defines ``HELP`` (a one-line description), ``add_arguments(parser)`` and ``run(args)``;
a module is imported only when its command runs, so that ``pcm-lite --help`` stays fast.

Every failure ends in one line on stderr, ``pcm-lite <command>: error: <what> -- <what to do>``, and exit
code 2 (argument errors too); ``--debug`` also prints the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from pcm_lite.cli.common import HelpFormatter, Parser, error_line

#: sub-command name -> module under pcm_lite.cli
COMMANDS: dict[str, tuple[str, str]] = {
    "make-data": ("make_data", "generate synthetic multi-city ScenarioNet databases"),
    "inspect": ("inspect", "print counts of a ScenarioNet folder and optionally draw a scene"),
    "preprocess": ("preprocess", "featurise ScenarioNet folders in parallel into memory-mappable shards"),
    "train": ("train", "train PCM (or an ablation) on ScenarioNet folders"),
    "evaluate": ("evaluate", "evaluate a checkpoint or a baseline on ScenarioNet folders"),
    "reproduce": ("reproduce", "run the paper's experiments at laptop scale (the main job)"),
    "checkpoints": ("checkpoints", "make, verify or list the trained lite models that ship in checkpoints/"),
    "bench": ("bench", "benchmarks that print their numbers (latency, throughput, data speed)"),
    "course": ("course", "instructor tools: build the student version, run every notebook"),
}

DEBUG_HELP = "on an error, also print the full traceback (default: off)"


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Build the argument parser (only importing ``only``'s module when given)."""
    parser = Parser(
        prog="pcm-lite",
        description="pcm-lite: the PCM course at laptop scale (one sub-command per job).",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser.set_defaults(_parsers={})
    for name, (mod_name, help_text) in COMMANDS.items():
        if name != only:
            sub.add_parser(name, help=help_text)
            continue
        mod = importlib.import_module(f"pcm_lite.cli.{mod_name}")
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP, formatter_class=HelpFormatter)
        mod.add_arguments(p)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
        p.set_defaults(_run=mod.run)
        parser.get_default("_parsers")[name] = p
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``pcm-lite`` script: parse, run the command, turn a failure into one line.

    Returns the exit code: 0 on success, 2 for an argument error or a failure (one line on stderr), or
    what the command returns (``inspect``: 1 when some files failed to load).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in COMMANDS else None)
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # reported by the sub-command's parser, so that the line names the command
            args._parsers.get(args.command, parser).error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:  # --help (0) or an argument error (2, its one line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0 if not [a for a in argv if a != "--debug"] else 2
    try:
        return int(args._run(args) or 0)
    except SystemExit:
        raise
    except (Exception, KeyboardInterrupt) as exc:
        if getattr(args, "debug", False):
            traceback.print_exc()
        sys.stdout.flush()
        print(error_line(args.command, exc), file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
