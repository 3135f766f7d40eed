"""Preprocessed samples on disk: memory-mappable shards, an index, and a dataset that streams from them.

A *cache folder* (written by :func:`pcm_lite.data.preprocess.preprocess`, ``pcm-lite preprocess``)::

    CACHE/index.json             what the cache holds, written last: the format, the feature config, the
                                 reader's limits, the source folders, every shard (name, sha256 of its
                                 identity, sample count), the skips, the scenario table, the sample table
    CACHE/index-<sha>.npy        the sample table (:data:`INDEX_DTYPE`), one row per sample in dataset
                                 order: shard, offset in the shard, scenario (a row of the scenario table:
                                 scene id, file, dataset, city), motion category (:data:`MOTION_CATEGORIES`)
    CACHE/shards/<name>/<f>.npy  one uncompressed ``.npy`` per field ``f`` of
                                 :data:`pcm_lite.data.dataset.FIELDS` (leading axis: the shard's samples),
                                 plus ``category.npy``, ``scenario.npy`` (row of the shard's scenarios),
                                 ``meta.bin`` (each sample's meta dict as UTF-8 JSON, back to back) with
                                 ``meta_offsets.npy`` (its byte ranges), and ``info.json`` (identity,
                                 counts, skips, scenarios)

**One identity with the in-memory cache.** A shard is the featurised samples of a run of ``shard_size``
scenario files of one folder: the same files, the same builder
(:func:`pcm_lite.data.dataset._build_shard`) and the same identity text
(:func:`pcm_lite.data.dataset._shard_identity`: the folder, every file's name, size, mtime and
:func:`~pcm_lite.data.dataset.file_stamp`, the feature config, the reader's limits, the cache version) as
:class:`pcm_lite.data.dataset.ScenarioDataset`'s shards; only the storage differs (uncompressed, one file
per field, so that a sample is read without decompressing its neighbours). A changed file or config changes
the identity of exactly the shards it touches.

**Atomic shards.** A shard is written into a temporary folder (``shards/.<name>.*.tmp``), every file
fsynced, ``info.json`` last, and the folder renamed into place; a crash leaves a temporary folder (removed by
the next run), never a shard that reads as valid. ``index.json`` is replaced atomically after every shard is
in place and names the sample table by its hash, so an old index never points at a new table.

**Why .npy per field and not HDF5.** Measured on the 2-core course machine (load average 3.5-3.6, other
work running) with 400 paper-size samples (384 polylines x 20 points, 32 agents: 424,780 bytes a sample),
page cache warm, in random order: one ``os.preadv`` per field into fresh arrays read 8,400-12,900 samples/s,
copies out of ``np.load(mmap_mode="r")`` 10,000-13,400/s, and h5py 3.16 (one file per shard, one contiguous
uncompressed dataset per field) 930-1,440/s, about 9x slower; writing ran at 865 (``.npy``) vs 620 (HDF5)
samples/s, fsynced. ``.npy`` also needs no dependency, is read by any numpy (``np.load(f, mmap_mode="r")``),
and its reads are plain ``pread`` calls that are safe after ``fork`` and in any number of ``DataLoader``
workers (HDF5 handles must not cross a fork). So no h5py.

**Containment.** Every path a cache's files name (the index's shard names and ``samples_file``) and every
file of a shard must resolve, symbolic links included, inside the cache folder (a shard's files inside their
shard folder), and be a regular file; anything else is a :class:`CacheError` naming the file and the field.

**Reading.** :class:`ShardDataset` reads a sample with one ``preadv`` per field into fresh arrays (no
mapping: the pages go to the page cache, not to the process's resident memory, so memory stays flat however
large the cache), opens its files lazily in each process (a ``DataLoader`` worker opens its own, never
inherits the parent's) and keeps at most ``open_shards`` shards' files open. The sample table and the
scenario table stay in memory (~13 bytes a sample plus one row per scene); the meta dicts are decoded on
demand (:attr:`ShardDataset.meta` is a lazy sequence).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from pcm_lite.config import FeatureConfig
from pcm_lite.data.dataset import FIELDS, ScenarioDataset, field_shapes
from pcm_lite.data.motion import motion_labels

#: The ``format`` written into ``index.json``; bump when the layout changes.
FORMAT = "pcm-lite-shards-1"
#: One row per sample of the cache's sample table.
INDEX_DTYPE = np.dtype([("shard", "<i4"), ("offset", "<i4"), ("scenario", "<i4"), ("category", "i1")])
#: Motion categories of a sample's ground-truth future (the index's ``category``; :func:`motion_category`).
MOTION_CATEGORIES: tuple[str, ...] = ("unknown", "stationary", "slow_straight", "slow_turning",
                                      "moving_straight", "moving_turning")
_EXTRA = ("category", "scenario")  # per-sample arrays of a shard besides FIELDS


class CacheError(ValueError):
    """A cache folder that cannot be used (missing, incomplete, stale, other config); the message names the
    file and the field."""

    hint = "run pcm-lite preprocess again with the same data and --out (it rebuilds only what is missing)"

    def __init__(self, message: str, hint: str | None = None):
        """``message`` names the file and field; ``hint`` (what to do) replaces the default one."""
        super().__init__(message)
        if hint is not None:
            self.hint = hint


def motion_category(target: np.ndarray, target_mask: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Index into :data:`MOTION_CATEGORIES` of each future ``target`` (N, T, 2) with ``target_mask`` (N, T).

    The speed and path classes of :func:`pcm_lite.data.motion.motion_labels` (the evaluation's motion split,
    its thresholds) joined: ``stationary`` and ``unknown`` alone, else ``<slow|moving>_<straight|turning>``.
    """
    speed, path = motion_labels(target, target_mask, dt)  # (N,) each
    names = [s if s in ("unknown", "stationary") else f"{s}_{p}" for s, p in zip(speed, path)]
    return np.array([MOTION_CATEGORIES.index(n) for n in names], dtype=np.int8)


# ----------------------------------------------------------------------------------------------------------
# writing and checking one shard


class _Chunks:
    """A file as numpy's ``write_array`` sees it: only ``write``, so it writes in chunks through Python's own
    file (whose short write on a full disk raises ``OSError(ENOSPC)``), never with ``ndarray.tofile``
    (whose short write raises a bare "N requested and M written" that says neither why nor where)."""

    def __init__(self, f) -> None:
        self.write = f.write


def _write_file(path: Path, data) -> None:
    """Write bytes or an ``.npy`` array to ``path`` and fsync it (inside a shard's temporary folder).

    A failed write names ``path``: a full disk raises ``OSError(ENOSPC)`` whose message says "no space left on
    device while writing <path>", any other ``OSError`` (a file size limit, an I/O error) gets ``path`` as its
    ``filename``.
    """
    try:
        with open(path, "wb") as f:
            if isinstance(data, np.ndarray):
                np.lib.format.write_array(_Chunks(f), np.ascontiguousarray(data), allow_pickle=False)
            else:
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        if e.errno == errno.ENOSPC:
            raise OSError(errno.ENOSPC, f"no space left on device while writing {path}", str(path)) from e
        if e.filename is None:
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_shard(shards_dir: Path, name: str, arrays: dict[str, np.ndarray], metas: list[dict],
                extra: dict[str, np.ndarray], info: dict) -> Path:
    """Write one shard folder ``shards_dir/name`` atomically; return its path.

    ``arrays``: every field of :data:`~pcm_lite.data.dataset.FIELDS` with a leading sample axis; ``metas``:
    one dict per sample; ``extra``: ``category`` and ``scenario`` (int arrays, one per sample); ``info``:
    plain values (identity, skips, scenarios), saved as ``info.json`` with ``n`` and the field layout. Files
    go to a temporary folder (``info.json`` last, all fsynced), which is then renamed to ``name``; an
    existing shard of that name is moved aside first and removed after.
    """
    shards_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=shards_dir, prefix=f".{name}.", suffix=".tmp"))
    trash = None
    try:
        for k in FIELDS:
            _write_file(tmp / f"{k}.npy", arrays[k])
        for k in _EXTRA:
            _write_file(tmp / f"{k}.npy", extra[k])
        blobs = [json.dumps(m, sort_keys=True, separators=(",", ":"), default=str).encode() for m in metas]
        _write_file(tmp / "meta.bin", b"".join(blobs))
        _write_file(tmp / "meta_offsets.npy", np.cumsum([0] + [len(b) for b in blobs], dtype=np.int64))
        full = {**info, "n": len(metas),
                "fields": {k: [list(v.shape[1:]), v.dtype.str] for k, v in arrays.items()}}
        _write_file(tmp / "info.json", json.dumps(full, sort_keys=True).encode())
        _fsync_dir(tmp)
        final = shards_dir / name
        if final.exists():
            trash = Path(tempfile.mkdtemp(dir=shards_dir, prefix=f".{name}.", suffix=".tmp"))
            os.replace(final, trash / "old")
        os.rename(tmp, final)
        _fsync_dir(shards_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
    return final


def inside(root: Path, path: Path, where: str, field: str) -> Path:
    """``path`` resolved (symbolic links included), which must lie inside ``root`` resolved; else a
    :class:`CacheError` naming ``where`` (the file that named the path) and ``field``."""
    real, real_root = Path(path).resolve(), Path(root).resolve()
    if real != real_root and real_root not in real.parents:
        what = "" if where == str(path) else f"{path} "
        raise CacheError(f"{where}: {field}: {what}resolves to {real}, outside {real_root}: refused",
                         "rebuild the cache with pcm-lite preprocess (a cache never points out of itself)")
    return real


def _regular(path: Path, root: Path, field: str) -> Path:
    """``path`` inside ``root`` and a regular file (a pipe or a device would block or act when opened)."""
    real = inside(root, path, str(path), field)
    if real.exists() and not real.is_file():
        raise CacheError(f"{path}: {field}: not a regular file: refused")
    return real


def read_info(shard: Path) -> dict | None:
    """The ``info.json`` of a shard folder, or ``None`` when it is missing, unreadable, not a regular file
    or leading out of the shard folder."""
    try:
        path = _regular(shard / "info.json", shard, "info")
        return json.loads(path.read_text()) if path.is_file() else None
    except (OSError, ValueError):
        return None


def _npy_header(f) -> tuple[tuple[int, ...], np.dtype, int]:
    """``(shape, dtype, data offset)`` of the ``.npy`` file open as ``f`` (refuses Fortran order, objects)."""
    version = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read(f)
    if fortran or dtype.hasobject:
        raise ValueError("Fortran-ordered or object array")
    return tuple(shape), dtype, f.tell()


def check_shard(shard: Path, cfg: FeatureConfig, identity_sha: str | None = None) -> dict:
    """The shard's info when every file is there with the shape, dtype and length of ``cfg``'s fields and
    (when given) its identity hashes to ``identity_sha``; else a :class:`CacheError` naming file and field."""
    info = read_info(shard)
    if info is None:
        raise CacheError(f"{shard / 'info.json'}: missing or unreadable")
    if identity_sha is not None and _sha(info.get("identity", "")) != identity_sha:
        raise CacheError(f"{shard / 'info.json'}: identity: not the shard the index lists (rebuilt since)")
    n = int(info.get("n", -1))
    want = {**field_shapes(cfg), "category": ((), np.int8), "scenario": ((), np.int32)}
    for k, (shape, dtype) in want.items():
        path = shard / f"{k}.npy"
        try:
            _regular(path, shard, k)
            with open(path, "rb") as f:
                got_shape, got_dtype, off = _npy_header(f)
                size = os.fstat(f.fileno()).st_size
        except (OSError, ValueError) as e:
            raise CacheError(f"{path}: {k}: unreadable ({e})") from None
        if got_shape != (n,) + tuple(shape) or got_dtype != np.dtype(dtype):
            raise CacheError(f"{path}: {k}: shape {got_shape} {got_dtype}, expected {(n,) + tuple(shape)} "
                             f"{np.dtype(dtype)}")
        if size != off + n * int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize:
            raise CacheError(f"{path}: {k}: {size} bytes, not the length its header gives (truncated)")
    return info


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


# ----------------------------------------------------------------------------------------------------------
# reading


def is_cache(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` holds an ``index.json`` written by ``pcm-lite preprocess``."""
    p = Path(folder) / "index.json"
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as f:
            return f.read(64).startswith(b'{"format": ' + json.dumps(FORMAT).encode())
    except OSError:
        return False


def read_index(cache: Path) -> dict:
    """The parsed ``index.json`` of ``cache`` (a :class:`CacheError` naming the file when unusable)."""
    path = cache / "index.json"
    try:
        index = json.loads(path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{path}: missing (not a cache folder written by pcm-lite preprocess, or it did "
                         "not finish)") from None
    except (OSError, ValueError) as e:
        raise CacheError(f"{path}: unreadable ({e})") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        raise CacheError(f"{path}: format: {index.get('format') if isinstance(index, dict) else None!r}, "
                         f"expected {FORMAT!r}")
    shards = index.get("shards")
    if not isinstance(shards, list) or not all(isinstance(s, dict) for s in shards):
        raise CacheError(f"{path}: shards: expected a list of shard entries")
    for i, s in enumerate(shards):
        name = s.get("name")
        if not isinstance(name, str) or name in ("", ".", "..") or "/" in name or "\0" in name \
                or (os.altsep and os.altsep in name):
            raise CacheError(f"{path}: shards/{i}/name: {name!r} is not a shard folder name: refused")
        inside(cache, cache / "shards" / name, str(path), f"shards/{i}/name")
    if not isinstance(index.get("samples_file"), str):
        raise CacheError(f"{path}: samples_file: expected a file name, got {index.get('samples_file')!r}")
    inside(cache, cache / index["samples_file"], str(path), "samples_file")
    return index


class _Shard:
    """Open files of one shard in one process: a file descriptor and data offset per field."""

    def __init__(self, path: Path, fields: dict[str, tuple[tuple[int, ...], np.dtype]]):
        self.fds: dict[str, tuple[int, int]] = {}
        self.meta_fd = None
        try:
            self.meta_offsets = np.load(_regular(path / "meta_offsets.npy", path, "meta_offsets"),
                                        allow_pickle=False)  # (n + 1,)
            self.meta_fd = os.open(_regular(path / "meta.bin", path, "meta"), os.O_RDONLY)
            n = len(self.meta_offsets) - 1
            for k, (shape, dtype) in fields.items():
                fd = os.open(_regular(path / f"{k}.npy", path, k), os.O_RDONLY)
                self.fds[k] = (fd, 0)
                with os.fdopen(os.dup(fd), "rb") as f:
                    got, got_dtype, off = _npy_header(f)
                    size = os.fstat(fd).st_size
                self.fds[k] = (fd, off)
                want = (n,) + tuple(shape)
                if got != want or got_dtype != dtype or size != off + int(np.prod(want)) * dtype.itemsize:
                    raise CacheError(f"{path / f'{k}.npy'}: {k}: shape {got} {got_dtype}, {size} bytes; "
                                     f"expected {want} {dtype} (truncated or rewritten: run pcm-lite "
                                     "preprocess again)")
        except (OSError, ValueError) as e:
            self.close()
            if isinstance(e, CacheError):
                raise
            raise CacheError(f"{path}: cannot open the shard ({e})") from None

    def close(self) -> None:
        for fd, _ in self.fds.values():
            with contextlib.suppress(OSError):
                os.close(fd)
        self.fds = {}
        if getattr(self, "meta_fd", None) is not None:
            with contextlib.suppress(OSError):
                os.close(self.meta_fd)
            self.meta_fd = None

    def meta(self, j: int) -> dict:
        a, b = int(self.meta_offsets[j]), int(self.meta_offsets[j + 1])
        return json.loads(os.pread(self.meta_fd, b - a, a))


def _read_into(fd: int, arr: np.ndarray, offset: int) -> None:
    """Fill ``arr`` from ``fd`` at ``offset`` (``preadv`` straight into the array where available)."""
    view = memoryview(arr).cast("B")
    done = 0
    while done < len(view):
        if hasattr(os, "preadv"):
            got = os.preadv(fd, [view[done:]], offset + done)
        else:
            chunk = os.pread(fd, len(view) - done, offset + done)
            view[done : done + len(chunk)] = chunk
            got = len(chunk)
        if got <= 0:
            raise OSError(f"short read at byte {offset + done}")
        done += got


class _MetaView(Sequence):
    """Each sample's meta dict, decoded from the shards when asked for (nothing held in memory)."""

    def __init__(self, ds: ShardDataset):
        self._ds = ds

    def __len__(self) -> int:
        return len(self._ds)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return self._ds.meta_of(i)


class ShardDataset(Dataset):
    """The samples of one or more cache folders (``pcm-lite preprocess``), read from disk when asked for.

    The same samples in the same order as :class:`~pcm_lite.data.dataset.ScenarioDataset` over the source
    folders, and the same interface: ``ds[i]`` is a dict of numpy arrays (:data:`FIELDS`) plus ``"meta"``;
    attributes ``folders`` (the source folders), ``skipped``, ``skipped_files``, ``num_scenarios``, ``meta``
    (a lazy sequence), ``shards_loaded`` / ``shards_built``; :meth:`report`, :meth:`groups`. ``cfg``: when
    given, the feature config the cache must have been built with (a :class:`CacheError` otherwise).
    ``open_shards``: shards whose files one process keeps open. Picklable (no open file travels), so safe
    with ``DataLoader`` workers.
    """

    def __init__(self, caches, cfg: FeatureConfig | None = None, *, verbose: bool = True,
                 open_shards: int = 32) -> None:
        """Read the index of every cache folder and check each shard's identity; see the class docstring."""
        if isinstance(caches, (str, os.PathLike)):
            caches = [caches]
        self.caches = [Path(c).expanduser().resolve() for c in caches]
        if not self.caches:
            raise CacheError("no cache folder given")
        self.folders: list[Path] = []
        self.skipped: Counter = Counter()
        self.skipped_files: list[dict] = []
        self.num_scenarios = 0
        self.scenarios: list[dict] = []  # the scenario table: file, scenario_id, dataset, city
        self._paths: list[Path] = []  # every shard folder, in order
        self._listing: list[list] = []
        tables, cfg_dict = [], None
        for cache in self.caches:
            index = read_index(cache)
            if cfg_dict is None:
                cfg_dict = index["config"]
            elif index["config"] != cfg_dict:
                raise CacheError(f"{cache / 'index.json'}: config: differs from that of {self.caches[0]}")
            table = self._read_table(cache, index)
            table["shard"] += len(self._paths)
            table["scenario"] += len(self.scenarios)
            tables.append(table)
            for s in index["shards"]:
                path = cache / "shards" / s["name"]
                info = read_info(path)
                if info is None or _sha(info.get("identity", "")) != s["identity_sha"] \
                        or info.get("n") != s["n"]:
                    raise CacheError(f"{path / 'info.json'}: identity: missing or not the shard "
                                     f"{cache / 'index.json'} lists (an interrupted rebuild)")
                self._paths.append(path)
            self.folders += [Path(f) for f in index["folders"]]
            self.scenarios += index["scenarios"]
            self.skipped.update(index["skipped"])
            self.skipped_files += index["skipped_files"]
            self.num_scenarios += int(index["num_scenarios"])
            self._listing += index.get("listing", [])
        self.cfg = self._check_config(cfg, cfg_dict)
        self._fields = {k: (tuple(s), np.dtype(d)) for k, (s, d) in field_shapes(self.cfg).items()}
        self.table = np.concatenate(tables) if tables else np.zeros(0, INDEX_DTYPE)  # (N,) INDEX_DTYPE
        self.shards_loaded, self.shards_built = len(self._paths), 0
        self.open_shards = max(1, int(open_shards))
        self._open: OrderedDict[int, _Shard] = OrderedDict()
        self._pid = os.getpid()
        self.meta = _MetaView(self)
        if verbose:
            print(self.report())

    def _read_table(self, cache: Path, index: dict) -> np.ndarray:
        path = cache / str(index.get("samples_file", ""))
        try:
            table = np.load(_regular(path, cache, "samples_file"), allow_pickle=False)
        except CacheError:
            raise
        except (OSError, ValueError) as e:
            raise CacheError(f"{path}: samples_file: unreadable ({e})") from None
        if table.dtype != INDEX_DTYPE or table.shape != (int(index["samples"]),):
            raise CacheError(f"{path}: samples_file: {table.shape} {table.dtype}, expected "
                             f"({index['samples']},) {INDEX_DTYPE}")
        return table

    def _check_config(self, cfg: FeatureConfig | None, stored: dict) -> FeatureConfig:
        built = FeatureConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in stored.items()})
        if cfg is not None and asdict(cfg) != asdict(built):
            diff = [f"{k}={v!r} (asked for {asdict(cfg)[k]!r})" for k, v in asdict(built).items()
                    if asdict(cfg)[k] != v]
            raise CacheError(f"{self.caches[0] / 'index.json'}: config: built with " + ", ".join(diff),
                             "use the --config the cache was built with, or preprocess again with this one "
                             "(pcm-lite preprocess --config)")
        return built

    # ---- per-process files -------------------------------------------------------------------------------
    def _shard(self, s: int) -> _Shard:
        if os.getpid() != self._pid:  # a forked DataLoader worker: never use the parent's descriptors
            self._open, self._pid = OrderedDict(), os.getpid()
        sh = self._open.get(s)
        if sh is None:
            sh = self._open[s] = _Shard(self._paths[s], self._fields)
            while len(self._open) > self.open_shards:
                self._open.popitem(last=False)[1].close()
        else:
            self._open.move_to_end(s)
        return sh

    def close(self) -> None:
        """Close every file this process opened (they reopen when a sample is read again)."""
        if os.getpid() == self._pid:
            for sh in self._open.values():
                sh.close()
        self._open = OrderedDict()

    def __getstate__(self) -> dict:
        """Everything but the open files (a worker opens its own)."""
        state = dict(self.__dict__)
        state["_open"] = OrderedDict()
        return state

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    # ---- samples -----------------------------------------------------------------------------------------
    def __len__(self) -> int:
        """Number of samples."""
        return len(self.table)

    def _row(self, i: int):
        n = len(self.table)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for a dataset of {n}")
        return self.table[i % n]

    def __getitem__(self, i: int) -> dict:
        """Sample ``i``: a dict of fresh numpy arrays (keys :data:`FIELDS`) plus ``"meta"``."""
        row = self._row(int(i))
        s, j = int(row["shard"]), int(row["offset"])
        sh = self._shard(s)
        out = {}
        for k, (shape, dtype) in self._fields.items():
            arr = np.empty(shape, dtype=dtype)
            fd, off = sh.fds[k]
            _read_into(fd, arr, off + j * arr.nbytes)
            out[k] = arr
        out["meta"] = sh.meta(j)
        return out

    def meta_of(self, i: int) -> dict:
        """The meta dict of sample ``i`` (read from its shard; the arrays are not read)."""
        row = self._row(int(i))
        return self._shard(int(row["shard"])).meta(int(row["offset"]))

    def categories(self) -> np.ndarray:
        """Each sample's motion category, an index into :data:`MOTION_CATEGORIES` (N,) int8."""
        return self.table["category"].copy()

    def sample_scenarios(self) -> np.ndarray:
        """Each sample's row of :attr:`scenarios` (N,) int32 (which scene it was cut from)."""
        return self.table["scenario"].copy()

    def file_listing(self) -> list[list]:
        """``[folder name, file, size, mtime_ns]`` of every source scenario file when it was preprocessed."""
        return [list(r) for r in self._listing]

    def groups(self, key: str = "city") -> list[str]:
        """Each sample's ``meta[key]`` in sample order (``city`` and ``dataset`` from the scenario table)."""
        if key in ("city", "dataset", "scenario_id"):
            col = [str(s.get(key, "")) for s in self.scenarios]
            return [col[j] for j in self.table["scenario"]]
        return [str(m.get(key, "")) for m in self.meta]

    def report(self) -> str:
        """The same report as :meth:`ScenarioDataset.report`, for the skips recorded at preprocessing."""
        return ScenarioDataset.report(self)  # type: ignore[arg-type]

    @property
    def _len(self) -> int:
        return len(self.table)

    def __repr__(self) -> str:
        """The report's first line."""
        return f"ShardDataset({self.report().splitlines()[0]})"



def open_dataset(folders, cfg: FeatureConfig | None = None, *, verbose: bool = True):
    """A :class:`ShardDataset` when every folder is a cache (``pcm-lite preprocess``), else a
    :class:`~pcm_lite.data.dataset.ScenarioDataset` over ScenarioNet folders; a mix is refused."""
    if isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    folders = [Path(f) for f in folders]
    caches = [is_cache(f) for f in folders]
    if all(caches) and folders:
        return ShardDataset(folders, cfg, verbose=verbose)
    if any(caches):
        mixed = ", ".join(str(f) for f, c in zip(folders, caches) if c)
        raise CacheError(f"{mixed}: cache folder(s) mixed with ScenarioNet folders; give caches only or "
                         "ScenarioNet folders only")
    return ScenarioDataset(folders, cfg, verbose=verbose)
