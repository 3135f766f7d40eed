"""Output folders: which pcm-lite command made a folder, so that no command deletes or overwrites files it did
not write.

A command that writes into an output folder (``course site``, ``make-data``, ``train``, ``preprocess``)
first calls :func:`claim_output`:

* a missing or empty folder is created and marked: the marker file :data:`MARKER` records the command
  (and, for a command that replaces its own earlier output, :func:`record_output` later adds the relative
  paths of the files and folders it wrote);
* a non-empty folder marked by the same command is accepted (the command may replace what it wrote there);
* any other non-empty folder -- not made by pcm-lite, made by another command, or with a marker that cannot
  be trusted -- is refused with an :class:`OutputFolderError` that names the folder, says who made it and
  names ``--force``; with ``force`` the command writes into it anyway, replacing only files of its own
  names and deleting nothing else (its marker then lists only what it wrote);
* a path that is a file is refused, with or without ``force``.

A marker is only data: every path read back from it must be a plain relative path that resolves inside the
folder (no ``..``, no absolute path, no symbolic link leading out); a marker that breaks this rule is not
trusted at all, so a tampered marker can never make a command delete anything, let alone outside the folder.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath

from pcm_lite.utils import atomic_write_text

#: the marker file of a folder made by a pcm-lite command
MARKER = ".pcm-lite-output.json"
#: the ``format`` field of a marker
MARKER_FORMAT = "pcm-lite-output/1"
#: a marker larger than this is not read (it is not one of ours)
MAX_MARKER_BYTES = 64 << 20

__all__ = [
    "MARKER", "Claim", "Marker", "MarkerError", "OutputFolderError", "check_output", "claim_output",
    "copy_into", "inside", "list_tree", "read_marker", "record_output", "remove_recorded",
]


class OutputFolderError(ValueError):
    """An output folder that a command refuses to write into; ``hint`` says what to do (one CLI line)."""

    def __init__(self, message: str, hint: str = "") -> None:
        """Keep the message and the advice."""
        super().__init__(message)
        self.hint = hint


class MarkerError(ValueError):
    """A marker file that cannot be trusted: unreadable, not a regular file, or listing a path outside."""


@dataclass(frozen=True)
class Marker:
    """What a marker records: the ``command`` that made the folder, the ``files`` and ``dirs`` it wrote
    (relative POSIX paths, each checked to lie inside the folder)."""

    command: str
    files: tuple[str, ...] = ()
    dirs: tuple[str, ...] = ()


@dataclass(frozen=True)
class Claim:
    """The outcome of :func:`claim_output`.

    ``state``: ``"new"`` (the folder was missing or empty), ``"ours"`` (marked by the same command, or
    recognised as its output) or ``"forced"`` (someone else's, taken with ``force``). ``previous``: the
    trusted marker of the same command found there (what its earlier run recorded), else ``None``.
    """

    folder: Path
    command: str
    state: str
    previous: Marker | None = None

    @property
    def fresh(self) -> bool:
        """Whether the folder held nothing before."""
        return self.state == "new"


# ------------------------------------------------------------------------------------------------------------
# paths inside a folder
# ------------------------------------------------------------------------------------------------------------
def _within(path: str, root: str) -> bool:
    return path == root or os.path.commonpath([path, root]) == root


def inside(folder: str | os.PathLike, rel: object) -> Path:
    """``folder / rel`` for a plain relative POSIX path ``rel`` that resolves inside ``folder``.

    Refused with :class:`MarkerError`: anything but a non-empty string, an absolute path (POSIX or
    Windows), a ``..`` or ``.`` component, a backslash, a NUL, a non-canonical spelling (``a//b``), and a
    path whose real location (symbolic links followed) is outside ``folder``'s real location.
    """
    if not isinstance(rel, str) or not rel or "\0" in rel or "\\" in rel:
        raise MarkerError(f"{rel!r} is not a relative path")
    pp = PurePosixPath(rel)
    if pp.is_absolute() or PureWindowsPath(rel).drive or rel.startswith("~") or str(pp) != rel \
            or any(part in ("..", ".") for part in pp.parts):
        raise MarkerError(f"{rel!r} is not a plain path inside the folder")
    folder = Path(folder)
    path = folder.joinpath(*pp.parts)
    root = os.path.realpath(folder)
    if not _within(os.path.realpath(path.parent), root) or not _within(os.path.realpath(path), root):
        raise MarkerError(f"{rel!r} leads outside the folder (through a symbolic link)")
    return path


# ------------------------------------------------------------------------------------------------------------
# the marker
# ------------------------------------------------------------------------------------------------------------
def read_marker(folder: str | os.PathLike) -> Marker | None:
    """The marker of ``folder`` (``None`` when it has none); a :class:`MarkerError` when it is not to be
    trusted (a symbolic link or not a regular file, unreadable, not a marker, a path outside the folder)."""
    path = Path(folder) / MARKER
    if not os.path.lexists(path):
        return None
    if path.is_symlink() or not path.is_file():
        raise MarkerError(f"{MARKER} is not a regular file")
    try:
        if path.stat().st_size > MAX_MARKER_BYTES:
            raise MarkerError(f"{MARKER} is too large to be a marker")
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise MarkerError(f"{MARKER} is unreadable ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != MARKER_FORMAT:
        raise MarkerError(f"{MARKER} is not a pcm-lite marker")
    command, files, dirs = data.get("command"), data.get("files", []), data.get("dirs", [])
    if not (isinstance(command, str) and command and isinstance(files, list) and isinstance(dirs, list)):
        raise MarkerError(f"{MARKER}: malformed")
    for rel in [*files, *dirs]:
        try:
            inside(folder, rel)
        except MarkerError as exc:
            raise MarkerError(f"{MARKER} lists {exc}") from None
    return Marker(command, tuple(files), tuple(dirs))


def record_output(folder: str | os.PathLike, command: str, files: Iterable[str] = (),
                  dirs: Iterable[str] = ()) -> Path:
    """Write ``folder``'s marker atomically: made by ``command``, which wrote ``files`` and ``dirs``
    (relative POSIX paths; each must lie inside ``folder``). No time stamp: the same call, the same bytes."""
    files, dirs = sorted(set(files)), sorted(set(dirs))
    for rel in [*files, *dirs]:
        inside(folder, rel)
    text = json.dumps({"format": MARKER_FORMAT, "made_by": f"pcm-lite {command}", "command": command,
                       "files": files, "dirs": dirs}, indent=1)
    return atomic_write_text(Path(folder) / MARKER, text + "\n")


# ------------------------------------------------------------------------------------------------------------
# claiming a folder
# ------------------------------------------------------------------------------------------------------------
def _entries(folder: Path, ignore: Callable[[str], bool] | None) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n != MARKER and not (ignore and ignore(n)))


def _shown(names: list[str]) -> str:
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def check_output(folder: str | os.PathLike, command: str, force: bool = False, *,
                 recognise: Callable[[Path], bool] | None = None,
                 ignore: Callable[[str], bool] | None = None, flag: str = "--out") -> Claim:
    """What :func:`claim_output` would decide, without writing anything (an :class:`OutputFolderError` for a
    refusal). ``recognise(folder)``: whether a folder without a marker is this command's output all the same
    (a cache of ``preprocess`` made before markers existed); ``ignore(name)``: entries that do not count
    (the command's own lock file); ``flag``: the option that named the folder, for the message."""
    folder = Path(folder)
    if os.path.lexists(folder) and not folder.is_dir():
        raise OutputFolderError(f"{flag} {folder} is a file, not a folder",
                                "give the path of a new or empty folder")
    if not folder.exists():
        return Claim(folder, command, "new")
    try:
        marker, broken = read_marker(folder), ""
    except MarkerError as exc:
        marker, broken = None, str(exc)
    if marker is not None and marker.command == command:
        return Claim(folder, command, "ours", marker)
    names = _entries(folder, ignore)
    if not names:  # nothing but a marker (another command's, or a broken one) and ignored entries
        return Claim(folder, command, "new")
    if not broken and marker is None and recognise is not None and recognise(folder):
        return Claim(folder, command, "ours")
    if force:
        return Claim(folder, command, "forced")
    if broken:
        who = f"its pcm-lite marker cannot be trusted ({broken})"
    elif marker is not None:
        who = f"was made by pcm-lite {marker.command}, not by pcm-lite {command}"
    else:
        who = "was not made by pcm-lite"
    raise OutputFolderError(
        f"{flag} {folder} is not empty (it holds {_shown(names)}) and {who}",
        f"choose a new or empty folder, or pass --force to write into it anyway (pcm-lite {command} then "
        "replaces only the files it writes; nothing else is deleted)")


def claim_output(folder: str | os.PathLike, command: str, force: bool = False, *,
                 recognise: Callable[[Path], bool] | None = None,
                 ignore: Callable[[str], bool] | None = None, flag: str = "--out") -> Claim:
    """Take ``folder`` as the output of ``command`` (see the module docstring); return the :class:`Claim`.

    A missing or empty folder is created and marked; a folder marked by ``command`` is accepted as it is; a
    folder that :func:`check_output` recognises, or takes with ``force``, is marked as ``command``'s (its
    marker lists nothing yet: only what the command then records is ever replaced by a later run). Anything
    else raises :class:`OutputFolderError`.
    """
    claim = check_output(folder, command, force, recognise=recognise, ignore=ignore, flag=flag)
    if claim.state != "ours" or claim.previous is None:
        claim.folder.mkdir(parents=True, exist_ok=True)
        record_output(claim.folder, command)
    return claim


# ------------------------------------------------------------------------------------------------------------
# replacing what a command wrote
# ------------------------------------------------------------------------------------------------------------
def remove_recorded(folder: str | os.PathLike, files: Iterable[str], dirs: Iterable[str] = ()) -> int:
    """Delete the regular ``files`` (relative paths, as a marker lists them) of ``folder``, then those of
    ``dirs`` that are left empty, deepest first; return the number of files deleted.

    Each path is checked again just before it is touched (:func:`inside`); a path that no longer resolves
    inside ``folder``, a symbolic link (pcm-lite writes none) or a folder where a file was is left alone.
    """
    folder, n = Path(folder), 0
    for rel in files:
        try:
            path = inside(folder, rel)
        except MarkerError:
            continue
        if path.is_symlink() or not path.is_file():
            continue
        path.unlink()
        n += 1
    for rel in sorted(dirs, key=lambda r: (-r.count("/"), r)):
        try:
            path = inside(folder, rel)
        except MarkerError:
            continue
        if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
            path.rmdir()
    return n


def list_tree(src: str | os.PathLike) -> tuple[list[str], list[str]]:
    """``(files, dirs)`` under ``src``, relative POSIX paths, sorted (symbolic links not followed)."""
    src, files, dirs = Path(src), [], []
    for root, subdirs, names in os.walk(src):
        rel = Path(root).relative_to(src)
        dirs += [(rel / d).as_posix() for d in subdirs]
        files += [(rel / f).as_posix() for f in names]
    return sorted(files), sorted(dirs)


def copy_into(src: str | os.PathLike, folder: str | os.PathLike) -> tuple[list[str], list[str], list[str]]:
    """Copy the tree ``src`` into ``folder`` (which exists); return ``(files, dirs, new_dirs)`` written.

    Files of the same name are replaced (a symbolic link in their place is replaced, never written through);
    nothing else in ``folder`` is touched. A folder of the tree that is a symbolic link or a file in
    ``folder`` is refused (:class:`OutputFolderError`) before anything is copied.
    """
    src, folder = Path(src), Path(folder)
    files, dirs = list_tree(src)
    new_dirs = []
    for rel in dirs:
        dst = folder / rel
        if dst.is_symlink() or (os.path.lexists(dst) and not dst.is_dir()):
            what = "a symbolic link" if dst.is_symlink() else "a file"
            raise OutputFolderError(f"{dst} is in the way: it is {what} where the output needs a folder",
                                    "move it away, or choose a new or empty folder")
        if not dst.exists():
            new_dirs.append(rel)
    for rel in files:
        dst = folder / rel
        if dst.is_dir() and not dst.is_symlink():
            raise OutputFolderError(f"{dst} is in the way: it is a folder where the output writes a file",
                                    "move it away, or choose a new or empty folder")
    root = os.path.realpath(folder)

    def copy(s: str, d: str) -> str:
        if not _within(os.path.realpath(os.path.dirname(d)), root):
            raise OutputFolderError(f"{d} leads outside {folder}", "choose a new or empty folder")
        if os.path.islink(d):
            os.unlink(d)
        return shutil.copy2(s, d)

    shutil.copytree(src, folder, copy_function=copy, dirs_exist_ok=True)
    return files, dirs, new_dirs
