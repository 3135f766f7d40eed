"""What every ``pcm-lite`` sub-command shares: one-line errors, argument types that say no, defaults in help.

* :class:`CLIError` -- a user-facing failure with what went wrong and what to do;
  :func:`error_line` turns any exception into the one line ``pcm-lite <cmd>: error: <what> -- <what to
  do>`` that :func:`pcm_lite.cli.main.main` prints (exit code 2).
* :class:`Parser` -- an ``ArgumentParser`` whose argument errors are that one line too (exit code 2).
* :class:`HelpFormatter` -- ``--help`` shows every option's default.
* :func:`positive_int`, :func:`nonnegative_int`, :func:`positive_float`, :func:`nonnegative_float`,
  :func:`open_unit_float` -- ``type=`` converters that refuse what makes no sense.
* :func:`check_database` -- "does not exist" / "is not a folder" / "holds no ScenarioNet database" (a
  database, a summary-less folder of ``sd_*.pkl`` and a parent of databases are all accepted).
"""

from __future__ import annotations

import argparse
import errno
import math
import sys
from pathlib import Path
from typing import NoReturn

from pcm_lite.data.canonical import ScenarioFormatError
from pcm_lite.data.scenarionet import MissingScenarioFilesError, NoDatabaseError, resolve_databases
from pcm_lite.data.shards import is_cache


class CLIError(Exception):
    """A user-facing failure: ``what`` went wrong and ``hint``, what to do about it."""

    def __init__(self, what: str, hint: str = ""):
        """Keep the two halves of the error line."""
        super().__init__(what)
        self.what, self.hint = what, hint


def one_line(text: object, limit: int = 1000) -> str:
    """``text`` with every run of whitespace (newlines included) collapsed to one space, at most ``limit``
    characters."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _os_what(exc: OSError) -> str:
    text = exc.strerror or str(exc)
    name = exc.filename
    return f"{text}: {name}" if name is not None and str(name) not in text else text


def describe(exc: BaseException, command: str = "") -> tuple[str, str]:
    """``(what, what to do)`` for an exception that ended a command."""
    cmd = f"pcm-lite {command}".strip()
    if isinstance(exc, CLIError):
        return exc.what, exc.hint
    if isinstance(exc, KeyboardInterrupt):
        if command == "train":
            return "interrupted", "every finished epoch is saved: continue with --resume <out>/last.pt"
        return "interrupted", "run the command again"
    if isinstance(exc, MemoryError):
        return "out of memory", "use a smaller --batch-size or the lite --config"
    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        what = exc.strerror if (exc.strerror or "").startswith("no space left on device") else (
            f"no space left on device while writing {exc.filename or '(unknown file)'}")
        return what, "free space on that disk or write to another --out folder"
    hint = getattr(exc, "hint", None)
    if isinstance(hint, str) and hint:
        return str(exc), hint
    if isinstance(exc, MissingScenarioFilesError):
        return exc.what, "pass --skip-missing to skip and count the missing files"
    if isinstance(exc, FileNotFoundError):
        return _os_what(exc), "check the path"
    if isinstance(exc, PermissionError):
        return _os_what(exc), "check the file's permissions or choose another folder"
    if isinstance(exc, OSError):
        return _os_what(exc), "check the path and the disk"
    if isinstance(exc, ScenarioFormatError):
        return str(exc), "fix or remove that file (pcm-lite inspect DIR lists every unreadable file)"
    if isinstance(exc, ValueError):
        return str(exc), f"check the arguments ({cmd} --help)"
    if isinstance(exc, RuntimeError):
        return str(exc), "rerun with --debug to see where it failed"
    return (f"{type(exc).__name__}: {exc}",
            "this is a bug in pcm-lite: rerun with --debug and report the traceback")


def error_line(command: str, exc: BaseException) -> str:
    """The one line ``pcm-lite <command>: error: <what> -- <what to do>`` for ``exc``."""
    what, hint = describe(exc, command)
    prog = f"pcm-lite {command}".strip()
    line = f"{prog}: error: {one_line(what) or type(exc).__name__}"
    return line + (f" -- {one_line(hint)}" if hint else "")


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr (no usage block), exit code 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``<prog>: error: <message> -- see <prog> --help`` and exit with code 2."""
        print(f"{self.prog}: error: {one_line(message)} -- see {self.prog} --help", file=sys.stderr)
        self.exit(2)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Help that keeps the descriptions' line breaks and appends ``(default: X)`` where the text does not
    already say it (``(default: off)`` for a switch)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default is argparse.SUPPRESS:
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text  # a required positional has no default
        if action.default is False and action.nargs == 0:
            return f"{text} (default: off)"
        if action.default is None:
            return text
        return f"{text} (default: %(default)s)"


# ------------------------------------------------------------------------------------------------------------
# argument types
# ------------------------------------------------------------------------------------------------------------
def _number(text: str, kind: type):
    try:
        value = kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (epochs, steps, batch size, limits, threads, jobs)."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def nonnegative_int(text: str) -> int:
    """An integer >= 0 (a stride, where 0 switches it off)."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (a learning rate)."""
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    """A finite number >= 0 (a loss weight such as lambda)."""
    value = _number(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text}")
    return value


def open_unit_float(text: str) -> float:
    """A number strictly between 0 and 1 (the domain-invariant fraction k)."""
    value = _number(text, float)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be a number strictly between 0 and 1, got {text}")
    return value


# ------------------------------------------------------------------------------------------------------------
# paths
# ------------------------------------------------------------------------------------------------------------
def check_database(flag: str, folder: str | Path, hint: str = "", announce: bool = True) -> Path:
    """``folder`` as a Path if it holds ScenarioNet data, else a :class:`CLIError` that says whether it does
    not exist, is not a folder or holds no database.

    Every command accepts the same folders (:func:`pcm_lite.data.scenarionet.resolve_databases`): a database
    (merged ones too), a folder of ``sd_*.pkl`` files without ``dataset_summary.pkl``, or a parent of several
    databases. For a parent, ``announce`` prints the databases found below it, one line.
    """
    p = Path(folder)
    if not p.exists():
        raise CLIError(f"{flag} {p} does not exist",
                       hint or "check the path (pcm-lite make-data writes a synthetic database)")
    if not p.is_dir():
        raise CLIError(f"{flag} {p} is not a folder",
                       "give a ScenarioNet database folder (dataset_summary.pkl or sd_*.pkl files) or a "
                       "folder of databases")
    try:
        dbs = resolve_databases(p)
    except NoDatabaseError:
        raise CLIError(f"{flag} {p} holds no ScenarioNet database (no dataset_summary.pkl and no sd_*.pkl "
                       "files in it or below it)",
                       "give a folder written by ScenarioNet or by pcm-lite make-data, or a folder of them"
                       ) from None
    if announce and dbs != [p]:
        names = ", ".join(_relative(db, p) for db in dbs)
        plural = "s" if len(dbs) != 1 else ""
        print(f"{flag} {p}: {len(dbs)} ScenarioNet database{plural}: {names}", flush=True)
    return p


def check_data(flag: str, folder: str | Path, hint: str = "") -> Path:
    """A cache folder written by ``pcm-lite preprocess`` as it is, else :func:`check_database`."""
    return Path(folder) if is_cache(folder) else check_database(flag, folder, hint)


def _relative(db: Path, root: Path) -> str:
    """``db`` relative to ``root`` (``.`` for ``root`` itself)."""
    try:
        return str(db.relative_to(root)) or "."
    except ValueError:
        return str(db)


def missing_files_error(exc: MissingScenarioFilesError) -> CLIError:
    """The command-line form of a summary that lists files the disk lacks: names ``--skip-missing``."""
    return CLIError(exc.what, "pass --skip-missing to skip and count the missing files")
