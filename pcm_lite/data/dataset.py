"""A torch ``Dataset`` of agent-centric samples over ScenarioNet folders, with a safe preprocessing cache.

* :class:`ScenarioDataset` reads every scenario of one or more ScenarioNet databases
  (:mod:`pcm_lite.data.scenarionet`), featurises every target
  (:func:`pcm_lite.data.features.featurize_scenario`) and
  keeps the samples in memory as numpy arrays (picklable: no open files, so ``DataLoader`` workers work).
* **Cache.** Each folder is cut into shards of ``shard_size`` scenario files; a shard is stored under
  ``pcm_lite.paths.cache_dir() / "features"`` as one compressed ``.npz`` (arrays + the meta list as JSON
  text), named by the folder, the feature-config hash ``cfg.key()`` and the shard number. Inside it records
  its identity: the resolved folder, every file's name, size, mtime and :func:`file_stamp` (inode, ctime and
  a hash of its first and last 64 KB: a rewrite of the same size with its mtime set back is no longer served
  stale), the config, the reader's :class:`pcm_lite.data.limits.ReadLimits` and :data:`CACHE_VERSION`, plus
  what it skipped and why.
  Loading uses ``np.load(allow_pickle=False)`` (no pickle ever); a shard whose identity differs (a file
  changed, added or removed) or that cannot be read (corrupt, truncated) is rebuilt. A shard is written to a
  unique temporary file in the cache folder, fsynced and renamed, so a crash or a second process never
  leaves a half shard; when the cache cannot be written (disk full, read-only folder) a
  :class:`CacheWriteWarning` says so and the dataset is built without it.
* **One bad file, one counted skip, never silent:** any error while reading, canonicalising or featurising
  one scenario skips that file; :data:`FILE_SKIP_REASONS` are the reasons, counted next to every target
  reason of :data:`pcm_lite.data.features.SKIP_REASONS` in :attr:`ScenarioDataset.skipped`, and
  :attr:`ScenarioDataset.skipped_files` names each skipped file with the key path and the problem.
  :meth:`report` says it all (the same from a warm cache), printed once when the dataset is built, and the
  skipped files are also logged as a warning even when ``verbose=False``. Running out of memory while
  reading a file (``out_of_memory``, :data:`TRANSIENT_REASONS`) says nothing about the file: it is counted for
  this run, but a shard holding such a skip is never cached, so the next run reads that file again.
* :func:`collate` stacks samples into a :class:`pcm_lite.data.batch.Batch`; :func:`make_loader` wraps a
  ``DataLoader`` (seeded shuffling, workers, a ``DistributedSampler`` under ``torchrun``).
"""

from __future__ import annotations

import bisect
import hashlib
import io
import json
import logging
import os
import re
import stat
import warnings
import zipfile
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from pcm_lite import paths
from pcm_lite.config import FeatureConfig
from pcm_lite.data import features
from pcm_lite.data.batch import F_A, F_M, Batch
from pcm_lite.data.canonical import ScenarioFormatError, canonicalize
from pcm_lite.data.limits import DEFAULT_LIMITS, ReadLimits
from pcm_lite.data.scenarionet import (
    entry_problem,
    read_dataset_summary,
    read_scenario,
    resolve_databases,
    scenario_path,
)
from pcm_lite.data.testing import random_batch
from pcm_lite.utils import atomic_write_bytes

log = logging.getLogger(__name__)

#: Bump when the meaning of the features or of the cache's contents changes, so that old caches are rebuilt.
CACHE_VERSION = 4
#: Why a whole scenario file gave no sample (keys of :attr:`ScenarioDataset.skipped`, one count per file).
FILE_SKIP_REASONS: dict[str, str] = {
    "missing_file": "listed in the database's summary but not on disk",
    "refused_file": "not a regular file (a named pipe, a device), a path that resolves outside the database "
                    "folder (a symbolic link, a sub-folder that is one, a summary name or mapping value with "
                    "'..'), or over ReadLimits.max_file_bytes",
    "unreadable_scenario": "not a valid ScenarioNet pickle or scenario: truncated, corrupt, a refused "
                           "global, over the reader's budgets, or a field of the wrong type or shape",
    "too_many_agents": "more tracks than ReadLimits.max_agents",
    "too_many_map_features": "more map features than ReadLimits.max_map_features",
    "too_many_samples": "its targets would give more samples than ReadLimits.max_samples_per_file (counted "
                        "before any sample is built)",
    "too_long_string": "an id or name that every sample's meta copies (scenario id, track id, dataset, "
                       "city) is longer than ReadLimits.max_string_chars",
    "implausible_value": "a track holds a physically implausible value at a valid step: a position far from "
                         "the scene (ReadLimits.max_position_offset), a speed over ReadLimits.max_speed or a "
                         "length or width outside (0, ReadLimits.max_size]",
    "out_of_memory": "the machine ran out of memory while reading the file (counted for this run only, never "
                     "cached: the next run reads the file again)",
    "featurise_error": "the scenario read fine but cutting samples out of it failed",
    "duplicate_scenario_id": "a scenario id already read from another file (the later file is skipped)",
}
#: Skip reasons that are no property of the file (a shard holding one is never cached).
TRANSIENT_REASONS: frozenset[str] = frozenset({"out_of_memory"})
_SHOWN_FILES = 10  # skipped files the report names one by one
#: what bad data can raise (a failed assertion is a bug, not data: it is raised); MemoryError is transient
_DATA_ERRORS = (OSError, ValueError, TypeError, IndexError, KeyError, ArithmeticError, RecursionError)


class CacheWriteWarning(UserWarning):
    """The feature cache could not be written (disk full, read-only folder): the dataset goes on without."""


def field_shapes(cfg: FeatureConfig) -> dict[str, tuple[tuple[int, ...], type]]:
    """Per-sample shape and dtype of every field in :data:`FIELDS` for ``cfg``."""
    A, H, T = cfg.max_agents, cfg.history_steps, cfg.future_steps
    P, L = cfg.max_polylines, cfg.polyline_points
    return {
        "agents": ((A, H, F_A), np.float32), "agents_mask": ((A, H), np.bool_),
        "map": ((P, L, F_M), np.float32), "map_mask": ((P, L), np.bool_),
        "state0": ((4,), np.float32), "target": ((T, 2), np.float32), "target_mask": ((T,), np.bool_),
        "map_half_width": ((P,), np.float32),
    }


#: The array fields of a sample (= the tensor fields of :class:`pcm_lite.data.batch.Batch`); the one list of
#: them is :func:`field_shapes`.
FIELDS: tuple[str, ...] = tuple(field_shapes(FeatureConfig()))


# ----------------------------------------------------------------------------------------------------------
# folder listing and shard identity


#: bytes of each end of a scenario file that :func:`file_stamp` hashes (a file up to twice this: all of it)
STAMP_BYTES = 64 << 10


def file_stamp(path: Path, st: os.stat_result, folder: Path, limits: ReadLimits) -> str:
    """What ties a cached shard to a file beyond its size and mtime: ``<inode>:<ctime_ns>:<hash>``.

    A rewrite of the same size whose mtime is set back (``os.utime``) keeps both, so the feature cache
    would serve the old samples; the ctime changes with every write and no ``utime`` sets it back, the
    inode with every replacement, and the BLAKE2b hash of the first and last :data:`STAMP_BYTES` (all of a
    file up to 128 KB) checks the content itself where a file system keeps neither stable. Measured with the
    page cache warm: 150-270 us a file (a full hash: 2 ms for a 1.2 MB real file). A file the reader refuses
    without opening it (not a regular file, leading out of ``folder``, over ``limits.max_file_bytes``) is
    not opened here either: ``""``.
    """
    if not stat.S_ISREG(st.st_mode) or st.st_size > limits.max_file_bytes:
        return ""
    real, root = os.path.realpath(path), os.path.realpath(folder)
    if os.path.commonpath([real, root]) != root:
        return ""
    h = hashlib.blake2b(digest_size=16)
    fd = os.open(real, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    try:
        now = os.fstat(fd)
        if not stat.S_ISREG(now.st_mode):  # swapped since the stat
            return ""
        h.update(os.pread(fd, STAMP_BYTES, 0))
        if now.st_size > STAMP_BYTES:
            h.update(os.pread(fd, STAMP_BYTES, max(STAMP_BYTES, now.st_size - STAMP_BYTES)))
    finally:
        os.close(fd)
    return f"{now.st_ino}:{now.st_ctime_ns}:{h.hexdigest()}"


def _folder_listing(folder: Path, limits: ReadLimits) -> tuple[list[tuple], dict]:
    """Every scenario file of a database as ``(name, path, size, mtime_ns, stamp)`` (size -1: missing; stamp:
    :func:`file_stamp`), and the mapping."""

    _, files, mapping = read_dataset_summary(folder, check_file_existence=False, limits=limits)
    out = []
    for name in files:
        p = scenario_path(folder, mapping, name)
        if entry_problem(mapping, name):  # a name or mapping value leading out: refused when read, no stat
            out.append((name, p, 0, 0, ""))
            continue
        try:
            st = p.stat()  # follows links; a pipe or a device is refused when read, never opened here
        except (OSError, ValueError):
            out.append((name, p, -1, -1, ""))
            continue
        try:
            stamp = file_stamp(p, st, folder, limits)
        except OSError as e:  # unreadable (permissions): the reader counts it; a later fix changes the stamp
            stamp = f"unreadable:{e.errno}"
        out.append((name, p, int(st.st_size), int(st.st_mtime_ns), stamp))
    return out, mapping


def _shard_identity(folder: Path, files: list[tuple], cfg: FeatureConfig, limits: ReadLimits) -> str:
    """The JSON text a cached shard must match exactly to be used."""
    return json.dumps({
        "version": CACHE_VERSION, "folder": str(folder),
        "files": [[str(name), os.path.relpath(p, folder), size, mtime, stamp]
                  for name, p, size, mtime, stamp in files],
        "config": asdict(cfg), "limits": limits.to_dict(),
    }, sort_keys=True, default=str)


def _shard_path(folder: Path, cfg: FeatureConfig, index: int) -> Path:
    """``<cache>/features/<folder-name>-<hash of the path>-<cfg.key()>-<index>.npz``."""
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", folder.name)[:40] or "root"
    where = hashlib.sha256(str(folder).encode()).hexdigest()[:8]
    return paths.cache_dir() / "features" / f"{slug}-{where}-{cfg.key()}-{index:04d}.npz"


# ----------------------------------------------------------------------------------------------------------
# building and loading one shard


def _stack(samples: list[dict], cfg: FeatureConfig) -> dict[str, np.ndarray]:
    """Stack sample dicts into arrays with a leading sample axis (empty arrays for no samples)."""
    out = {}
    for k, (shape, dtype) in field_shapes(cfg).items():
        out[k] = np.stack([s[k] for s in samples]).astype(dtype, copy=False) if samples \
            else np.zeros((0,) + shape, dtype=dtype)
    return out


def _skip(path, reason: str, message: str, key: str = "") -> dict:
    """One entry of :attr:`ScenarioDataset.skipped_files`."""
    return {"file": str(path), "key": key, "reason": reason, "message": message}


def _read_one(folder: Path, mapping: dict, name, p: Path, cfg: FeatureConfig, limits: ReadLimits):
    """``(scenario, samples, target skips)`` of one file, or a skip entry: whatever fails, it is one skip."""
    try:
        scenario = canonicalize(read_scenario(folder, mapping, name, limits=limits), source=str(p),
                                limits=limits)
    except ScenarioFormatError as e:
        return _skip(p, e.reason if e.reason in FILE_SKIP_REASONS else "unreadable_scenario", str(e), e.key)
    except FileNotFoundError as e:
        return _skip(p, "missing_file", f"{p}: {e.strerror or e}")
    except MemoryError:
        return _skip(p, "out_of_memory", f"{p}: out of memory while reading it (not cached: read again next "
                                         "time)")
    except _DATA_ERRORS as e:  # OSError (permissions, I/O), ...: still only this file
        return _skip(p, "unreadable_scenario", f"{p}: {type(e).__name__}: {e}")
    try:
        got, sk = features.featurize_scenario(scenario, cfg, max_samples=limits.max_samples_per_file)
    except features.TooManyTargetsError as e:  # counted before any sample was built
        return _skip(p, e.reason, str(e))
    except MemoryError:
        return _skip(p, "out_of_memory", f"{p}: out of memory while featurising it (not cached: read again "
                                         "next time)")
    except _DATA_ERRORS as e:
        return _skip(p, "featurise_error", f"{p}: featurising failed: {type(e).__name__}: {e}")
    return scenario, got, sk


def transient_skips(shard: dict) -> list[dict]:
    """The skips of a built shard that must not be cached (:data:`TRANSIENT_REASONS`)."""
    return [d for d in shard["skipped_files"] if d["reason"] in TRANSIENT_REASONS]


def _build_shard(files, mapping, folder: Path, cfg: FeatureConfig, limits: ReadLimits, bar=None) -> dict:
    """Read, canonicalise and featurise the scenario files of one shard (each bad file one counted skip)."""

    samples: list[dict] = []
    skipped: Counter = Counter()
    skipped_files: list[dict] = []
    scenarios: list[list[str]] = []  # [file, scenario id] of every scenario read
    for name, p, size, *_ in files:
        if bar is not None:
            bar.update(1)
        if size < 0:
            got = _skip(p, "missing_file", f"{p}: listed in the summary but not on disk")
        else:
            got = _read_one(folder, mapping, name, p, cfg, limits)
        if isinstance(got, dict):
            skipped[got["reason"]] += 1
            skipped_files.append(got)
            continue
        scenario, new, sk = got
        scenarios.append([str(p), scenario.id])
        samples.extend(new)
        skipped.update(sk)
    return {"arrays": _stack(samples, cfg), "meta": [s["meta"] for s in samples], "skipped": skipped,
            "skipped_files": skipped_files, "scenarios": scenarios}


def _save_shard(path: Path, shard: dict, identity: str) -> None:
    """Write a shard atomically as a compressed ``.npz`` (JSON text for meta and info, no pickle).

    A unique temporary file in the cache folder, fsynced, then renamed over ``path``; on any error the
    temporary file is removed and the error raised (the caller warns and goes on without the cache).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    info = {"identity": identity, "skipped": dict(shard["skipped"]), "skipped_files": shard["skipped_files"],
            "scenarios": shard["scenarios"]}
    arrays = {**shard["arrays"], "meta": np.array(json.dumps(shard["meta"])),
              "info": np.array(json.dumps(info, sort_keys=True))}
    raw = io.BytesIO()
    # what np.savez_compressed writes, at zlib level 1: zero padding compresses ~as well, 3-5x faster
    with zipfile.ZipFile(raw, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    atomic_write_bytes(path, raw.getbuffer())


def _load_shard(path: Path, identity: str, cfg: FeatureConfig) -> dict | None:
    """The cached shard at ``path`` if it exists, is readable and matches ``identity``; else ``None``."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            info = json.loads(str(z["info"]))
            if info.get("identity") != identity:
                log.info("%s: stale cache (the folder or the config changed): rebuilding", path)
                return None
            arrays = {k: z[k] for k in FIELDS}
            meta = json.loads(str(z["meta"]))
        n = len(meta)
        for k, (shape, dtype) in field_shapes(cfg).items():
            if arrays[k].shape != (n,) + shape or arrays[k].dtype != dtype:
                raise ValueError(f"{k}: shape {arrays[k].shape} dtype {arrays[k].dtype}")
        return {"arrays": arrays, "meta": meta, "skipped": Counter(info["skipped"]),
                "skipped_files": list(info["skipped_files"]), "scenarios": list(info["scenarios"])}
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
        log.warning("%s: unreadable cache (%s): rebuilding", path, e)
        return None


def _drop_duplicates(shard: dict, seen: dict[str, str]) -> list[dict]:
    """Remove from ``shard`` the scenarios whose id is in ``seen`` (id -> first file); return their skips."""
    dups, out = {}, []
    for file, sid in shard["scenarios"]:
        if sid in seen:
            dups[file] = sid
            message = f"{file}: id: scenario id {sid!r} was already read from {seen[sid]}: skipped"
            out.append(_skip(file, "duplicate_scenario_id", message, "id"))
        else:
            seen[sid] = file
    if dups:
        keep = np.array([not (m.get("source") in dups and m.get("scenario_id") == dups[m["source"]])
                         for m in shard["meta"]], dtype=bool)
        shard["arrays"] = {k: v[keep] for k, v in shard["arrays"].items()}
        shard["meta"] = [m for m, k in zip(shard["meta"], keep) if k]
    return out


# ----------------------------------------------------------------------------------------------------------
# the dataset


class ScenarioDataset(Dataset):
    """Agent-centric samples (dicts, keys :data:`FIELDS` + ``"meta"``) of every target in ScenarioNet folders.

    ``folders``: a path or a list of paths, each a ScenarioNet database (merged ones too), a folder of
    ``sd_*.pkl`` files without a summary, or a parent of several databases
    (:func:`pcm_lite.data.scenarionet.resolve_databases`; :attr:`folders` lists the databases). ``cfg``: the
    :class:`pcm_lite.config.FeatureConfig` (default lite sizes). ``cache``: load/store preprocessed shards
    (see the module docstring); ``False`` featurises in memory without touching the disk. ``shard_size``:
    scenario files per cache shard. ``verbose``: a tqdm bar while featurising and the :meth:`report` printed
    once. ``limits``: the reader's :class:`pcm_lite.data.limits.ReadLimits` (budgets, agent and map caps).

    Attributes: ``skipped`` (Counter of reasons: :data:`FILE_SKIP_REASONS` per file, the target reasons of
    :data:`pcm_lite.data.features.SKIP_REASONS` per target), ``skipped_files`` (one dict per skipped file:
    ``file``, ``key`` path, ``reason``, ``message``), ``num_scenarios`` (read), ``meta`` (list of per-sample
    dicts), ``shards_built`` / ``shards_loaded`` (how many shards were featurised vs read from the cache).
    """

    def __init__(self, folders, cfg: FeatureConfig | None = None, cache: bool = True, *,
                 shard_size: int = 1000, verbose: bool = True, limits: ReadLimits | None = None) -> None:
        """Build (or load from the cache) every sample of ``folders``; see the class docstring."""
        from tqdm import tqdm

        if isinstance(folders, (str, os.PathLike)):
            folders = [folders]
        # the databases each folder stands for: itself, a summary-less sd_*.pkl folder, a parent of several
        self.folders = [db.resolve() for db in resolve_databases([Path(f).expanduser() for f in folders])]
        self.cfg = cfg if cfg is not None else FeatureConfig()
        self.limits = limits if limits is not None else DEFAULT_LIMITS
        self.skipped: Counter = Counter()
        self.skipped_files: list[dict] = []
        self.num_scenarios = 0
        self.shards_built = self.shards_loaded = 0
        self._shards: list[dict[str, np.ndarray]] = []
        self.meta: list[dict] = []

        # one entry per shard, in folder order: a loaded shard, or what is needed to build it
        slots: list = []
        for folder in self.folders:
            files, mapping = _folder_listing(folder, self.limits)
            for j in range(0, max(len(files), 1), shard_size):
                chunk = files[j : j + shard_size]
                ident = _shard_identity(folder, chunk, self.cfg, self.limits)
                path = self._cache_path(folder, j // shard_size) if cache else None
                cache = cache and path is not None
                shard = _load_shard(path, ident, self.cfg) if cache else None
                slots.append(shard if shard is not None else (folder, mapping, chunk, ident, path))
        self.shards_loaded = sum(isinstance(x, dict) for x in slots)
        todo = [k for k, x in enumerate(slots) if not isinstance(x, dict)]
        if todo:
            total = sum(len(slots[k][2]) for k in todo)
            with tqdm(total=total, desc="featurising scenarios", unit="scn", disable=not verbose) as bar:
                for k in todo:
                    folder, mapping, chunk, ident, path = slots[k]
                    slots[k] = _build_shard(chunk, mapping, folder, self.cfg, self.limits, bar)
                    transient = transient_skips(slots[k])
                    if cache and path is not None and transient:  # counted now, read again next time
                        log.warning("%s: not cached: %d file(s) ran out of memory, e.g. %s", path,
                                    len(transient), transient[0]["file"])
                    elif cache and path is not None:
                        cache = self._try_save(path, slots[k], ident)
                    self.shards_built += 1
        starts, n, seen = [], 0, {}
        for shard in slots:
            dups = _drop_duplicates(shard, seen)
            starts.append(n)
            n += len(shard["meta"])
            self._shards.append(shard["arrays"])
            self.meta.extend(shard["meta"])
            self.skipped.update(shard["skipped"])
            self.skipped.update(d["reason"] for d in dups)
            self.skipped_files += shard["skipped_files"] + dups
            self.num_scenarios += len(shard["scenarios"]) - len(dups)
        self._starts = starts
        self._len = n
        if verbose:
            print(self.report())
        elif self.skipped_files:  # never silent: from a warm cache as from a cold one, quiet or not
            log.warning("%s", self.report())
        else:
            log.info(self.report())

    def _cache_path(self, folder: Path, index: int) -> Path | None:
        """The shard's cache path, or ``None`` (with a :class:`CacheWriteWarning`) if no cache folder."""
        try:
            return _shard_path(folder, self.cfg, index)
        except OSError as e:
            warnings.warn(CacheWriteWarning(f"cannot create the feature cache folder ({e}): going on "
                                            "without it"), stacklevel=3)
            return None

    def _try_save(self, path: Path, shard: dict, ident: str) -> bool:
        """Save a shard; on failure warn once, remove the partial file and return ``False`` (cache off)."""
        try:
            _save_shard(path, shard, ident)
            return True
        except OSError as e:
            why = os.strerror(e.errno) if e.errno else e
            warnings.warn(CacheWriteWarning(
                f"cannot write the feature cache in {path.parent} ({why}): going on without it"),
                stacklevel=3)
            return False

    def __len__(self) -> int:
        """Number of samples."""
        return self._len

    def __getitem__(self, i: int) -> dict:
        """Sample ``i``: a dict of numpy arrays (keys :data:`FIELDS`) plus ``"meta"``."""
        if not -self._len <= i < self._len:
            raise IndexError(f"sample {i} out of range for a dataset of {self._len}")
        i = i % self._len
        s = bisect.bisect_right(self._starts, i) - 1
        j = i - self._starts[s]
        out = {k: self._shards[s][k][j] for k in FIELDS}
        out["meta"] = self.meta[i]
        return out

    def groups(self, key: str = "city") -> list[str]:
        """Each sample's ``meta[key]`` (``"city"``, ``"dataset"``, ``"scenario_id"``, ...) in sample order."""
        return [str(m.get(key, "")) for m in self.meta]

    def report(self) -> str:
        """``N samples from M scenarios in K folders; skipped: <count> <reason>, ...``, then one line per
        skipped file (at most 10, then how many more): the file, the key path and the problem."""
        ranked = sorted(self.skipped.items(), key=lambda x: (-x[1], x[0]))  # the same order from a warm cache
        sk = ", ".join(f"{n} {reason}" for reason, n in ranked)
        cached = f" ({self.shards_loaded} of {self.shards_loaded + self.shards_built} shards from the cache)"
        lines = [f"{self._len} samples from {self.num_scenarios} scenarios in {len(self.folders)} folders; "
                 f"skipped: {sk or 'none'}{cached}"]
        for d in self.skipped_files[:_SHOWN_FILES]:
            lines.append(f"  skipped file ({d['reason']}): {d['message']}")
        if len(self.skipped_files) > _SHOWN_FILES:
            lines.append(f"  ... and {len(self.skipped_files) - _SHOWN_FILES} more skipped files "
                         "(ScenarioDataset.skipped_files lists them all)")
        return "\n".join(lines)

    def __repr__(self) -> str:
        """The report's first line."""
        return f"ScenarioDataset({self.report().splitlines()[0]})"


# ----------------------------------------------------------------------------------------------------------
# splits by recording: windows of one scene never land on both sides

#: a nuScenes prediction window's id, ``scene-0103_<instance token>_<sample token>``: the recording is the
#: ``scene-0103`` before the first underscore
_WINDOW_ID = re.compile(r"^(scene-\d+)_.+$")


def recording_id(scenario_id: str) -> str:
    """The recording a scenario id was cut from: ``scene-0103`` for a nuScenes prediction window
    ``scene-0103_<instance>_<sample>``, else the id itself (a Waymo or nuScenes file is one recording)."""
    m = _WINDOW_ID.match(str(scenario_id))
    return m.group(1) if m else str(scenario_id)


def scene_key(meta: dict) -> str:
    """The key that keeps a recording's samples together in a split: ``dataset/city/recording``.

    Every window (anchor) of one file shares it, and so do the separate files of one nuScenes scene's
    prediction windows (:func:`recording_id`). Splits of real data go by this key, never by sample.
    """
    return f"{meta.get('dataset', '')}/{meta.get('city', '')}/{recording_id(meta.get('scenario_id', ''))}"


def shared_scenes(a: list[dict], b: list[dict]) -> set[str]:
    """The :func:`scene_key` of every recording with samples in both meta lists (empty: no leakage)."""
    return {scene_key(m) for m in a} & {scene_key(m) for m in b}


def collate(samples: list[dict]) -> Batch:
    """Stack sample dicts into a :class:`~pcm_lite.data.batch.Batch` of tensors (bool masks); meta a list."""
    if not samples:
        raise ValueError("collate: empty list of samples")
    kw = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in FIELDS}
    return Batch(**kw, meta=[s.get("meta", {}) for s in samples])


def make_loader(dataset, batch_size: int, shuffle: bool = False, num_workers: int = 0, seed: int = 0,
                drop_last: bool = False) -> DataLoader:
    """A ``DataLoader`` yielding :class:`pcm_lite.data.batch.Batch`; shuffling is seeded by ``seed``
    (repeatable,
    and identical for any ``num_workers``). Under an initialised ``torch.distributed`` process group
    (``torchrun``) each rank gets its share through a ``DistributedSampler`` (call
    ``loader.sampler.set_epoch`` each epoch)."""
    sampler, generator = None, None
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        sampler = DistributedSampler(dataset, shuffle=shuffle, seed=seed, drop_last=drop_last)
        shuffle = False
    elif shuffle:
        generator = torch.Generator().manual_seed(seed)
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, sampler=sampler,
                      num_workers=num_workers, collate_fn=collate, generator=generator, drop_last=drop_last)


def sample_batch(n: int, feature_cfg: FeatureConfig, generator: torch.Generator, city: str = "",
                 data_dir: str = "") -> tuple[Batch, str]:
    """A Batch of ``n`` random samples and where they came from, for the notebooks' demonstrations.

    From ``data_dir`` when given (any ScenarioNet folder), else the training split of the bundled ``city``
    (``""`` = the first one found); without bundled data a :func:`~pcm_lite.data.testing.random_batch`.
    The subset is drawn with ``generator``, so a seed repeats it.
    """
    if data_dir:
        folder = Path(data_dir).expanduser()
        if not folder.is_dir():
            raise FileNotFoundError(f"DATA_DIR = {data_dir!r} is not a folder")
    else:
        root = paths.sample_dir()
        cities = sorted(p.name for p in root.glob("*") if (p / "train").is_dir()) if root.is_dir() else []
        if city and city not in cities:
            raise FileNotFoundError(f"CITY = {city!r} has no train/ folder in {root} (found: {cities})")
        folder = root / (city or cities[0]) / "train" if cities else None
    if folder is None:
        print(f"no bundled city in {paths.sample_dir()}: using pcm_lite.data.testing.random_batch instead")
        return random_batch(feature_cfg, B=n, generator=generator), "pcm_lite.data.testing.random_batch"
    ds = ScenarioDataset(folder, feature_cfg, verbose=False)
    print(ds.report())
    if len(ds) == 0:
        raise RuntimeError(f"{folder}: no usable sample ({ds.report()})")
    idx = torch.randperm(len(ds), generator=generator)[:n]  # a random subset, repeatable with the seed
    return collate([ds[int(i)] for i in idx]), str(folder)
