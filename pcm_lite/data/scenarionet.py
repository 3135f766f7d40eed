"""Safe reading and writing of ScenarioNet databases (summary, mapping and ``sd_*.pkl`` scenario files).

A database is a folder with

* ``dataset_summary.pkl``: scenario file name -> that scenario's metadata dict,
* ``dataset_mapping.pkl``: scenario file name -> folder relative to the database (``''`` = the folder itself;
  a *merged* database points into its sub-databases),
* the scenario files ``sd_<dataset>_<version>_<id>.pkl`` (or ``<digits>.pkl``), each one pickled plain dict.

The readers follow the semantics of MetaDrive's ``read_dataset_summary`` / scenarionet's ``read_scenario``
(a missing summary is rebuilt from the file names, a missing mapping means "same folder"), but every file
goes through :class:`RestrictedUnpickler` (:class:`pcm_lite.data.safe_pickle.SafeUnpickler`): pcm_lite's own
pickle interpreter, which allows numpy arrays and a few builtins, rebuilds arrays from validated parts and
bounds what one file may build, so that a downloaded file can neither run code nor crash or exhaust the
process. Only regular files are opened, and only inside the database folder: every scenario path is
resolved (symbolic links included) and must stay inside the database's real path, so a named pipe, a device,
a symbolic link leading out, a file name in the summary that is not a plain name (``../x/sd_y.pkl``), a
mapping value with ``..`` (``../../outside``) and a mapped sub-folder that is a symbolic link leading out are
all refused (``reason`` ``refused_file``), naming the file and the summary or mapping entry (so a merged
database must hold its sub-databases inside its own folder). :func:`pcm_lite.data.canonical.canonicalize`
turns the raw dict into a :class:`pcm_lite.data.scenario.Scenario`; :func:`find_databases` lists every
database under a folder of them.
"""

from __future__ import annotations

import io
import os
import pickle
import stat
import sys
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from pcm_lite.data.canonical import ScenarioFormatError, canonicalize, short_repr
from pcm_lite.data.limits import DEFAULT_LIMITS, ReadLimits
from pcm_lite.data.safe_globals import SAFE_GLOBALS, UnsafePickleError
from pcm_lite.data.safe_pickle import SafeUnpickler
from pcm_lite.data.scenario import Scenario
from pcm_lite.utils import atomic_write_bytes

__all__ = [
    "ALLOWED_GLOBALS", "MAPPING_FILE", "SUMMARY_FILE", "MissingScenarioFilesError",
    "MissingScenarioFilesWarning", "NoDatabaseError", "RestrictedUnpickler", "ScenarioExistsError",
    "ScenarioFormatError", "UnsafePickleError", "canonicalize", "entry_problem", "export_file_name",
    "find_databases", "is_scenario_file", "iter_scenarios", "load_scenario", "missing_files", "read_bytes",
    "read_dataset_summary", "read_scenario", "resolve_databases", "safe_load", "scenario_path",
    "write_dataset",
]

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"

try:  # numpy >= 2 (numpy.core is a deprecated alias there)
    from numpy._core import multiarray as _multiarray
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _multiarray

# ----------------------------------------------------------------------------------------------------------
# 1. The restricted unpickler and safe opening
# ----------------------------------------------------------------------------------------------------------

#: Every global a ScenarioNet pickle may name -> pcm_lite's stand-in for it (read-only; see
#: :data:`pcm_lite.data.safe_globals.SAFE_GLOBALS`). The numpy functions are listed under their numpy 1.x
#: (``numpy.core``) and 2.x (``numpy._core``) module names.
ALLOWED_GLOBALS = SAFE_GLOBALS


class RestrictedUnpickler(SafeUnpickler):
    """The unpickler of every ScenarioNet file: allows exactly :data:`ALLOWED_GLOBALS`.

    ``find_class`` is the one place where a pickle turns a name into something to call (``os.system``,
    ``builtins.eval``, ``subprocess.Popen``, ...). Here it resolves an allowed name to pcm_lite's stand-in for
    it -- never the real numpy function -- and refuses every other name before anything runs. The opcodes
    themselves run in :class:`pcm_lite.data.safe_pickle.SafeUnpickler`, pcm_lite's memory-safe interpreter,
    which rebuilds arrays from checked parts and bounds what a file may build; ``source`` names the file.
    """

    def find_class(self, module: str, name: str) -> object:
        """The stand-in for ``module.name`` or raise :class:`UnsafePickleError` naming the file and global."""
        module, name = self.python3_name(module, name)  # Python 2 names of protocols 0-2
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            allowed = ", ".join(sorted({f"{m}.{n}" for m, n in ALLOWED_GLOBALS}))
            raise UnsafePickleError(
                f"{self.source}: refused global {module}.{name}: a ScenarioNet pickle may only contain numpy "
                f"arrays and Python builtins (allowed: {allowed})"
            ) from None


_KINDS = ((stat.S_ISFIFO, "a named pipe"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def _refused(path, problem: str) -> ScenarioFormatError:
    return ScenarioFormatError(f"{path}: {problem}: refused", file=str(path), reason="refused_file")


def read_bytes(path: str | os.PathLike, *, root: str | os.PathLike | None = None,
               limits: ReadLimits | None = None) -> bytes:
    """The bytes of ``path``, opened only if it is a regular file (inside ``root`` when given).

    Symbolic links are followed, but with ``root`` the real path must stay inside ``root``'s real path. A
    named pipe, a device, a socket, a file over ``limits.max_file_bytes`` or one leading outside ``root``
    raises :class:`ScenarioFormatError` (``reason`` ``"refused_file"``) without being read; a missing file
    raises ``FileNotFoundError``.
    """
    limits = limits or DEFAULT_LIMITS
    path = Path(path)
    if root is not None:
        real, real_root = os.path.realpath(path), os.path.realpath(root)
        if os.path.commonpath([real, real_root]) != real_root:
            how = "a symbolic link to" if os.path.islink(path) else "resolves (through a symbolic link) to"
            raise _refused(path, f"{how} {real}, outside the database folder {root}")
    st = os.stat(path)  # follows links; opens nothing (opening a FIFO would block, a device may act)
    for test, kind in _KINDS:
        if test(st.st_mode):
            raise _refused(path, f"{kind}, not a regular file")
    if not stat.S_ISREG(st.st_mode):
        raise _refused(path, "not a regular file")
    if st.st_size > limits.max_file_bytes:
        raise _refused(path, f"{st.st_size} bytes, over ReadLimits.max_file_bytes = {limits.max_file_bytes}")
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):  # swapped since the stat above
            raise _refused(path, "not a regular file")
        data = f.read(min(st.st_size, limits.max_file_bytes) + 1)  # +1: a file that grew is noticed
    if len(data) > limits.max_file_bytes:
        raise _refused(path, f"more than ReadLimits.max_file_bytes = {limits.max_file_bytes} bytes")
    return data


def safe_load(path: str | os.PathLike, *, root: str | os.PathLike | None = None,
              limits: ReadLimits | None = None) -> object:
    """Unpickle ``path`` with :class:`RestrictedUnpickler` (a regular file, inside ``root`` when given).

    Empty, truncated or corrupt files, refused globals, files over the budgets of ``limits`` and files that
    are not regular raise :class:`ScenarioFormatError` naming the file.
    """
    path = Path(path)
    data = read_bytes(path, root=root, limits=limits)
    if not data:
        raise ScenarioFormatError(f"{path}: empty file (0 bytes), expected a pickle", file=str(path))
    return RestrictedUnpickler(data, source=str(path), limits=limits).load()


# ----------------------------------------------------------------------------------------------------------
# 2. Reading a database
# ----------------------------------------------------------------------------------------------------------


class MissingScenarioFilesWarning(UserWarning):
    """Files listed in ``dataset_summary.pkl`` that are not on disk were skipped; ``.missing`` lists them."""

    def __init__(self, message: str, missing: list[str]) -> None:
        """Keep the message and the list of missing file names."""
        super().__init__(message)
        self.missing = missing


class MissingScenarioFilesError(FileNotFoundError):
    """Files listed in ``dataset_summary.pkl`` are not on disk (and ``skip_missing`` was off).

    ``folder`` is the database, ``missing`` the absent file names, ``what`` the message without the advice
    (a command-line tool adds its own flag, e.g. ``--skip-missing``; the library's message names the
    ``skip_missing=True`` parameter).
    """

    def __init__(self, folder, missing: list[str], what: str) -> None:
        """Keep the folder, the missing names and the message without the library's advice."""
        super().__init__(f"{what}; pass skip_missing=True to skip and count them")
        self.folder, self.missing, self.what = Path(folder), list(missing), what


class NoDatabaseError(FileNotFoundError):
    """A folder that exists but holds no ScenarioNet database at or below it (:func:`resolve_databases`)."""


def is_scenario_file(name: str) -> bool:
    """``ScenarioDescription.is_scenario_file``: ``sd_*.pkl`` or an all-digit stem such as ``0.pkl``."""
    name = os.path.basename(name)
    return name.endswith(".pkl") and (name.startswith("sd_") or name[: -len(".pkl")].isdigit())


def export_file_name(dataset: str, version: str, scenario_id: str) -> str:
    """``ScenarioDescription.get_export_file_name``: ``sd_{dataset}_{version}_{scenario_id}.pkl``."""
    return f"sd_{dataset}_{version}_{scenario_id}.pkl"


def _name_problem(name: object) -> str:
    """Why a summary key is not a plain file name inside the database ('' when it is one)."""
    if not isinstance(name, str):
        return f"expected a file name (str), got {type(name).__name__} {short_repr(name)}"
    if not name or "\0" in name or name in (".", "..") or os.path.basename(name) != name \
            or "/" in name or (os.altsep and os.altsep in name):
        return f"{short_repr(name)} is not a plain file name: it points outside the database folder"
    return ""


def _folder_problem(sub: object) -> str:
    """Why a mapping value is not a folder inside the database ('' when it is one).

    Only the text is judged here (no ``..`` part, not absolute); :func:`read_scenario` also resolves the
    path, so that a sub-folder that is a symbolic link leading out is refused too."""
    if not isinstance(sub, str):
        return f"expected a folder name (str), got {type(sub).__name__} {short_repr(sub)}"
    if "\0" in sub or os.path.isabs(sub) or (os.altsep and sub.startswith(os.altsep)):
        return f"{short_repr(sub)} is not a folder relative to the database"
    if ".." in Path(sub).parts or (os.altsep and ".." in sub.split(os.altsep)):
        return f"{short_repr(sub)} points outside the database folder"
    return ""


def entry_problem(mapping: dict[str, str], file: object) -> str:
    """Why :func:`read_scenario` refuses a summary entry from its text alone, without touching the disk (''
    when it does not): a file name that is not a plain name, or a mapping value that is no folder inside the
    database. A lister must not stat such a path, only hand the entry to the reader, which counts it."""
    sub = mapping.get(file, "") if isinstance(mapping, dict) and isinstance(file, str) else ""
    return _name_problem(file) or _folder_problem(sub)


def scenario_path(folder: str | os.PathLike, mapping: dict[str, str], file: str) -> Path:
    """``folder / mapping[file] / file`` (a file absent from the mapping lies in ``folder`` itself).

    Never raises: a malformed mapping value or file name gives a path for messages, and
    :func:`read_scenario` refuses the file.
    """
    sub = mapping.get(file) if isinstance(mapping, dict) else None
    sub = sub if isinstance(sub, str) and not _folder_problem(sub) else ""
    return Path(folder) / sub / (file if isinstance(file, str) else str(file))


def _load_dict(path: Path, root=None, limits: ReadLimits | None = None) -> dict:
    obj = safe_load(path, root=root, limits=limits)
    if not isinstance(obj, dict):
        raise ScenarioFormatError(f"{path}: top level: expected a dict, got {type(obj).__name__}",
                                  file=str(path), key="top level")
    return obj


def missing_files(folder: str | os.PathLike, summary: dict, mapping: dict[str, str]) -> list[str]:
    """The files ``summary`` lists that are not on disk under ``folder`` (following ``mapping``).

    Entries with a malformed name or mapping value are not "missing": :func:`read_scenario` refuses them.
    """
    return [name for name in summary if not _name_problem(name) and not _folder_problem(mapping.get(name, ""))
            and not os.path.exists(scenario_path(folder, mapping, name))]
def read_dataset_summary(
    folder: str | os.PathLike, check_file_existence: bool = True, *, skip_missing: bool = False,
    limits: ReadLimits | None = None,
) -> tuple[dict[str, dict], list[str], dict[str, str]]:
    """Read a database's summary and mapping: ``(summary, files, mapping)`` as MetaDrive's reader returns.

    * no ``dataset_summary.pkl``: the summary is rebuilt as ``{file: {}}`` from the ``sd_*.pkl`` /
      ``<digits>.pkl`` entries of ``folder`` that are not folders (sorted numerically for digit names, else
      by name; a pipe or device among them is listed, and refused when read);
    * no (or an empty) ``dataset_mapping.pkl``: every file lies in ``folder`` itself (``''``);
    * ``check_file_existence``: every listed name must be a scenario file name and have a mapping entry, and a
      listed file missing on disk raises ``FileNotFoundError`` naming it, unless ``skip_missing=True``:
      then the missing files are dropped from all three results and reported by a
      :class:`MissingScenarioFilesWarning` that counts and names them.

    Names that are not plain file names (``../x/sd_y.pkl``) and mapping values that are not relative folder
    names stay listed: :func:`read_scenario` refuses them, so that a reader can count them as skipped.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such ScenarioNet database folder")
    summary_path, mapping_path = folder / SUMMARY_FILE, folder / MAPPING_FILE
    if summary_path.is_file():
        summary = _load_dict(summary_path, folder, limits)
    else:
        names = [p.name for p in folder.iterdir() if is_scenario_file(p.name) and not p.is_dir()]
        names.sort(key=lambda n: (0, int(n[:-4]), "") if n[:-4].isdigit() else (1, 0, n))
        summary = {name: {} for name in names}
    mapping = _load_dict(mapping_path, folder, limits) if mapping_path.is_file() else {}
    if not mapping:
        mapping = {name: "" for name in summary}

    if check_file_existence or skip_missing:
        for name in summary:
            if not is_scenario_file(str(name)):
                raise ScenarioFormatError(f"{summary_path}: {short_repr(name)} is not a scenario file name "
                                          "(sd_*.pkl)", file=str(summary_path), key=str(name))
            if name not in mapping:
                raise ScenarioFormatError(f"{mapping_path}: no entry for {name} (listed in {SUMMARY_FILE})",
                                          file=str(mapping_path), key=str(name))
        missing = missing_files(folder, summary, mapping)
        if missing and not skip_missing:
            raise MissingScenarioFilesError(
                folder, missing, f"{folder}: {len(missing)} scenario file(s) listed in {SUMMARY_FILE} are "
                f"not on disk, e.g. {scenario_path(folder, mapping, missing[0])}")
        if missing:
            shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
            warnings.warn(
                MissingScenarioFilesWarning(
                    f"{folder}: skipped {len(missing)} of {len(summary)} scenario file(s) listed in "
                    f"{SUMMARY_FILE} but not on disk: {shown}",
                    missing,
                ),
                stacklevel=2,
            )
            gone = set(missing)
            summary = {k: v for k, v in summary.items() if k not in gone}
            mapping = {k: v for k, v in mapping.items() if k not in gone}
    return summary, list(summary), mapping


def read_scenario(folder: str | os.PathLike, mapping: dict[str, str], file: str, *,
                  limits: ReadLimits | None = None) -> dict:
    """Read one scenario file of a database as its raw dict (``folder / mapping[file] / file``).

    Restricted unpickling of a regular file that stays inside the database ``folder`` after symbolic links
    are resolved (a mapped sub-folder that is a link leading out is refused like a file that is one); a
    malformed file name or mapping value, a refused or broken file and a non-dict top level raise
    :class:`ScenarioFormatError` naming the file (and the summary or mapping entry at fault).
    (Unlike MetaDrive's reader this does not re-centre coordinates: the dict is exactly what the file holds.)
    """
    folder = Path(folder)
    problem = _name_problem(file)
    if problem:
        raise ScenarioFormatError(f"{folder / SUMMARY_FILE}: {problem}", file=str(folder / str(file)),
                                  key=str(file), reason="refused_file")
    sub = mapping.get(file, "") if isinstance(mapping, dict) else ""
    problem = _folder_problem(sub)
    if problem:
        reason = "refused_file" if isinstance(sub, str) else ""  # a path leading out / not a folder name
        end = ": refused" if reason else ""
        raise ScenarioFormatError(f"{folder / MAPPING_FILE}: {file}: {problem}{end}", file=str(folder / file),
                                  key=file, reason=reason)
    try:
        return _load_dict(folder / sub / file, folder, limits)  # resolved inside the database itself
    except ScenarioFormatError as e:
        if e.reason == "refused_file" and sub and "outside the database" in str(e):
            raise ScenarioFormatError(f"{folder / MAPPING_FILE}: {file}: mapped to {sub!r}: {e}", file=e.file,
                                      key=file, reason=e.reason) from None
        raise


def load_scenario(path: str | os.PathLike, *, limits: ReadLimits | None = None) -> Scenario:
    """Read and canonicalise one ``sd_*.pkl`` file (a regular file; see :func:`read_bytes`)."""
    return canonicalize(_load_dict(Path(path), None, limits), source=str(path), limits=limits)


def iter_scenarios(folder: str | os.PathLike, skip_missing: bool = False, *,
                   limits: ReadLimits | None = None) -> Iterator[Scenario]:
    """Yield every scenario of a database (merged ones too) as a canonical :class:`Scenario`, in file order.

    ``skip_missing`` skips listed-but-absent files with a :class:`MissingScenarioFilesWarning` that counts
    them; any other bad file raises :class:`ScenarioFormatError` naming it (to skip and count those, build a
    :class:`pcm_lite.data.dataset.ScenarioDataset` or run ``pcm-lite inspect``).
    """
    _, files, mapping = read_dataset_summary(folder, check_file_existence=True, skip_missing=skip_missing,
                                             limits=limits)
    for name in files:
        raw = read_scenario(folder, mapping, name, limits=limits)
        yield canonicalize(raw, source=str(scenario_path(folder, mapping, name)), limits=limits)


def find_databases(root: str | os.PathLike) -> list[Path]:
    """Every ScenarioNet database at or below ``root`` (``root`` itself included), sorted.

    The rule: a folder holding ``dataset_summary.pkl`` is a database and is **not** searched further (a
    merged database lists its sub-databases itself: counting them again would read every scenario twice); a
    folder without a summary is a database if it holds scenario files (:func:`is_scenario_file`: ``sd_*.pkl``
    or ``<digits>.pkl``), and its sub-folders are still searched. Hidden folders (``.cache``, ...) are
    skipped; a folder reached twice through symbolic links is searched once. A missing ``root`` raises
    ``FileNotFoundError`` naming it (a file: ``NotADirectoryError``).
    """
    root = Path(root)
    expected = "expected a ScenarioNet database or a folder of them"
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such folder ({expected})")
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder ({expected})")
    found, todo, seen = [], [root], set()
    while todo:  # depth first, in name order
        folder = todo.pop()
        if folder.resolve() in seen:  # a symbolic link back into the tree
            continue
        seen.add(folder.resolve())
        if (folder / SUMMARY_FILE).is_file():
            found.append(folder)  # a database; a merged one reaches its sub-databases through its mapping
            continue
        entries = sorted(folder.iterdir())
        if any(p.is_file() and is_scenario_file(p.name) for p in entries):
            found.append(folder)  # scenario files without a summary (it is rebuilt from their names)
        todo += reversed([p for p in entries if p.is_dir() and not p.name.startswith(".")])
    return sorted(found)


def resolve_databases(folders: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """The ScenarioNet databases that one folder or a list of folders stands for, in order, each once.

    The one reader of every command and notebook: each folder may be a database (``dataset_summary.pkl``,
    merged ones too), a folder of ``sd_*.pkl`` files without a summary, or a parent of several databases
    (``nuscenes/nuscenes_0 ... nuscenes_4``); :func:`find_databases` lists what is at or below it. A folder
    given twice, or reached from two given folders, is listed once. A path that does not exist raises
    ``FileNotFoundError``, a file ``NotADirectoryError``, and a folder without any database
    :class:`NoDatabaseError` naming it.
    """
    if isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    out: list[Path] = []
    seen: set[Path] = set()
    for folder in folders:
        found = find_databases(folder)
        if not found:
            raise NoDatabaseError(f"{folder}: no ScenarioNet database at or below this folder (no "
                                  f"{SUMMARY_FILE} and no sd_*.pkl scenario files)")
        for db in found:
            if db.resolve() not in seen:
                seen.add(db.resolve())
                out.append(db)
    return out


# ----------------------------------------------------------------------------------------------------------
# 3. Writing a database
# ----------------------------------------------------------------------------------------------------------

#: id(numpy function) -> the numpy 1.x global name it is written under (numpy < 1.26 has no ``numpy._core``).
_NUMPY1_NAMES: dict[int, tuple[str, str]] = {
    id(_multiarray._reconstruct): ("numpy.core.multiarray", "_reconstruct"),
    id(_multiarray.scalar): ("numpy.core.multiarray", "scalar"),
}


class _ScenarioPickler(pickle._Pickler):
    """Protocol-4 pickler whose output loads under numpy 1.x and 2.x and is byte-for-byte deterministic.

    * numpy 2 pickles arrays as ``numpy._core.multiarray._reconstruct``, which numpy < 1.26 cannot import;
      this pickler writes the numpy 1.x name ``numpy.core.multiarray._reconstruct`` (numpy 2 still
      resolves it). It subclasses the pure-Python pickler: only there can ``save_global`` be overridden.
    * sets (``number_summary["object_types"]``) are written in sorted order, so that the bytes do not depend
      on the interpreter's string hash seed.
    """

    dispatch = pickle._Pickler.dispatch.copy()

    def save_global(self, obj, name=None):
        """Write numpy's reconstructors under their numpy 1.x names, every other global as usual."""
        legacy = _NUMPY1_NAMES.get(id(obj))
        if legacy is None:
            return super().save_global(obj, name)
        self.save(legacy[0])  # protocol >= 4: module and name on the stack, then STACK_GLOBAL
        self.save(legacy[1])
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)

    def save_set(self, obj):
        """Write a set's items in sorted order (``pickle._Pickler.save_set`` writes them unsorted)."""
        self.write(pickle.EMPTY_SET)
        self.memoize(obj)
        items = sorted(obj, key=lambda x: (type(x).__name__, repr(x)))
        for start in range(0, len(items), self._BATCHSIZE):
            self.write(pickle.MARK)
            for item in items[start : start + self._BATCHSIZE]:
                self.save(item)
            self.write(pickle.ADDITEMS)

    dispatch[set] = save_set


def _dump(obj: object, path: Path) -> None:
    """Pickle ``obj`` to ``path`` atomically: a unique temporary file in the same folder, fsynced, renamed."""
    buf = io.BytesIO()
    _ScenarioPickler(buf, protocol=4).dump(obj)
    atomic_write_bytes(path, buf.getbuffer())


def _plain(obj: object) -> object:
    """Arrays -> lists, numpy scalars -> Python ones, sets -> sorted tuples (as ScenarioNet's summaries).

    Strings are interned, so that the pickler's memo (keyed by object identity) shares exactly the equal
    strings: the summary's bytes then depend on its values only, not on which process built each entry.
    """
    if isinstance(obj, str):
        return sys.intern(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset)):
        return tuple(sorted((_plain(v) for v in obj), key=lambda x: (type(x).__name__, repr(x))))
    if isinstance(obj, dict):
        return {_plain(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    return obj


class ScenarioExistsError(FileExistsError):
    """:func:`write_dataset` with ``add=True`` met a scenario file name the database already holds."""

    hint = ("choose another --seed (the file names come from the city, the seed and the index) or another "
            "--out folder, or pass --force to overwrite those files")


def _existing(folder: Path) -> tuple[dict, dict]:
    """The summary and mapping of the database ``folder`` as they are (for :func:`write_dataset`'s ``add``):
    read with the restricted reader; without a summary, its scenario files on disk (as the readers list
    them); nothing for a folder without either."""
    summary, _, mapping = read_dataset_summary(folder, check_file_existence=False)
    return dict(summary), dict(mapping)


def write_dataset(folder: str | os.PathLike, scenarios: Iterable[dict], *, add: bool = False,
                  overwrite: bool = False) -> list[str]:
    """Write scenario dicts as a ScenarioNet database; return the file names written.

    Each scenario is a plain dict (``id``, ``version``, ``length``, ``tracks``, ``dynamic_map_states``,
    ``map_features``, ``metadata``) of numpy arrays and builtins, as ``ScenarioDescription.to_dict()`` gives.
    Writes ``sd_<dataset>_<version>_<id>.pkl`` per scenario (pickle protocol 4, numpy 1.x global names, so
    that
    numpy 1.x and 2.x, MetaDrive's reader and :func:`read_scenario` all load it), ``dataset_summary.pkl``
    (file name -> metadata, with arrays as lists and sets as tuples, so it needs no numpy to load) and
    ``dataset_mapping.pkl`` (file name -> ``''``), each atomically. The same input gives the same bytes.

    ``add=True`` adds to the database already in ``folder``: its summary and mapping (read with the
    restricted reader; a folder of ``sd_*.pkl`` without a summary counts its files) are kept and the new
    files appended. A new file name that the database already lists, or that is on disk, raises
    :class:`ScenarioExistsError` before that file is written -- the summary then lists everything added so
    far -- unless ``overwrite``, which replaces that file.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    old_summary, old_mapping = _existing(folder) if add else ({}, {})
    summary: dict[str, dict] = {}

    def finish() -> None:
        merged = {**old_summary, **summary}
        _dump(merged, folder / SUMMARY_FILE)
        _dump({**{n: old_mapping.get(n, "") for n in old_summary}, **{n: "" for n in summary}},
              folder / MAPPING_FILE)

    try:
        for sc in scenarios:
            md = sc["metadata"]
            name = export_file_name(md["dataset"], sc["version"], sc["id"])
            if add and not overwrite and (name in old_summary or name in summary
                                          or os.path.lexists(folder / name)):
                raise ScenarioExistsError(f"{folder} already holds the scenario file {name}: not overwritten "
                                          f"({len(summary)} new scenario(s) added before it)")
            _dump(sc, folder / name)
            summary[name] = _plain(md)
    except BaseException:
        if add and summary:  # the database lists every file on disk, the new ones written so far included
            finish()
        raise
    finish()
    return list(summary)
