"""``preprocess``: featurise ScenarioNet folders in parallel into a cache folder of shards (resumable).

:func:`preprocess` lists every folder, cuts it into shards of ``shard_size`` scenario files (the shards and
identities of :class:`pcm_lite.data.dataset.ScenarioDataset`'s cache), keeps every shard already on disk
whose identity still matches (a killed run keeps its finished shards; a changed file or feature config
rebuilds only the shards it touches), builds the others in ``workers`` processes (one shard per task, each
worker writes its shard atomically with :func:`pcm_lite.data.shards.write_shard`), then writes the index
(:mod:`pcm_lite.data.shards` describes the layout). Bad files are skipped and counted exactly as the
in-memory dataset counts them, duplicates of a scenario id included (the first file wins).

Every file the run writes is a pure function of the data, the config and the limits (no time stamps, no
worker count): a run killed at any point and run again gives the same index and shards, byte for byte, as an
uninterrupted one. One run at a time per cache folder: an OS file lock (:mod:`filelock`, ``flock`` on the
lock file), which the kernel releases when its holder dies however it dies, so there is no stale lock to take
over and no race in taking one over. A shard in which a file ran out of memory is not written (the run stops
with a :class:`pcm_lite.data.shards.CacheError` naming the file; running again reads it again): a transient
failure is never cached as a skip.

The cache folder must be new, empty, a cache (``index.json``) or a folder an earlier ``preprocess`` made (its
marker, :mod:`pcm_lite.outputs`); any other folder is refused unless ``force``. A run deletes only what a
run writes: shards (sub-folders of ``shards/`` with an ``info.json``) that are no longer in the data, the
temp folders of a killed run, and its own earlier sample tables.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import multiprocessing as mp
import os
import re
import shutil
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np
from filelock import FileLock, Timeout

from pcm_lite.config import FeatureConfig
from pcm_lite.data.dataset import (
    _build_shard,
    _drop_duplicates,
    _folder_listing,
    _shard_identity,
    transient_skips,
)
from pcm_lite.data.limits import DEFAULT_LIMITS, ReadLimits
from pcm_lite.data.scenarionet import resolve_databases
from pcm_lite.data.shards import (
    FORMAT,
    INDEX_DTYPE,
    CacheError,
    check_shard,
    inside,
    is_cache,
    motion_category,
    write_shard,
)
from pcm_lite.outputs import claim_output
from pcm_lite.utils import atomic_write_bytes, atomic_write_text

#: Scenario files per shard. Small enough that a worker holds one shard comfortably at the paper's sizes
#: (100 files x ~5 samples x ~420 KB, about 200 MB, twice while stacking), large enough that a cache of
#: WOMD's ~500k scenes stays at ~5k shards.
DEFAULT_SHARD_SIZE = 100
LOCK_FILE = ".pcm-lite-preprocess.lock"
#: the command that claims the cache folder (its marker names it)
COMMAND = "preprocess"
#: the names of the sample tables that :func:`_write_index` writes (``index-<16 hex digits>.npy``)
SAMPLES_FILE = re.compile(r"index-[0-9a-f]{16}\.npy")


class CacheLockedError(RuntimeError):
    """Another live ``preprocess`` is writing the same cache folder."""

    hint = "wait for it to finish, stop it, or give another --out folder"


def _shard_name(folder: Path, index: int) -> str:
    """``<folder name>-<hash of its path>-<index>``: the same folder always gives the same names."""
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", folder.name)[:40] or "root"
    return f"{slug}-{hashlib.sha256(str(folder).encode()).hexdigest()[:8]}-{index:05d}"


def plan(folders, cfg: FeatureConfig, limits: ReadLimits, shard_size: int) -> list[dict]:
    """One entry per shard, in dataset order: ``name``, ``folder``, ``files`` (listing rows), ``mapping``
    (of those files), ``identity`` (the in-memory cache's identity text)."""
    out = []
    for folder in folders:
        files, mapping = _folder_listing(folder, limits)
        for j in range(0, max(len(files), 1), shard_size):
            chunk = files[j : j + shard_size]
            sub = {n: mapping[n] for n, *_ in chunk if isinstance(mapping, dict) and n in mapping}
            out.append({"name": _shard_name(folder, j // shard_size), "folder": folder, "files": chunk,
                        "mapping": sub, "identity": _shard_identity(folder, chunk, cfg, limits)})
    return out


def _build_task(task: tuple) -> dict:
    """Worker: featurise one shard's files and write the shard; return its name, sample and file counts."""
    entry, shards_dir, cfg, limits = task
    shard = _build_shard(entry["files"], entry["mapping"], entry["folder"], cfg, limits)
    transient = transient_skips(shard)
    if transient:  # never cache a skip that says nothing about the file
        raise CacheError(f"{transient[0]['message']}: shard {entry['name']} was not written",
                         "free memory (fewer --workers) and run pcm-lite preprocess again: finished shards "
                         "are kept, the others rebuilt")
    metas = shard["meta"]
    first: dict[tuple, dict] = {}
    for m in metas:
        first.setdefault((m.get("source"), m.get("scenario_id")), m)
    rows = []
    for file, sid in shard["scenarios"]:
        m = first.get((file, sid), {})
        rows.append({"file": file, "scenario_id": sid, "dataset": m.get("dataset", ""),
                     "city": m.get("city", "")})
    row_of = {(r["file"], r["scenario_id"]): k for k, r in enumerate(rows)}
    scenario = np.array([row_of[(m.get("source"), m.get("scenario_id"))] for m in metas], dtype=np.int32)
    category = motion_category(shard["arrays"]["target"], shard["arrays"]["target_mask"])  # (n,)
    info = {"identity": entry["identity"], "skipped": dict(sorted(shard["skipped"].items())),
            "skipped_files": shard["skipped_files"], "scenarios": rows}
    write_shard(shards_dir, entry["name"], shard["arrays"], metas,
                {"category": category, "scenario": scenario}, info)
    return {"name": entry["name"], "n": len(metas), "files": len(entry["files"])}


# ----------------------------------------------------------------------------------------------------------
# the lock


@contextlib.contextmanager
def _locked(out: Path):
    """Hold an exclusive OS lock on ``out/LOCK_FILE`` (:class:`filelock.FileLock`) for the run, or raise
    :class:`CacheLockedError` at once if another process holds it. The kernel drops the lock when its holder
    exits, crashes or is killed, so a dead run never blocks the next one; the (empty) lock file stays."""
    lock = FileLock(out / LOCK_FILE, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise CacheLockedError(f"{out}: another pcm-lite preprocess is writing this cache (it holds the lock "
                               f"{out / LOCK_FILE})") from None
    try:
        yield
    finally:
        lock.release()


# ----------------------------------------------------------------------------------------------------------
# the run


def _pool(workers: int):
    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"  # spawn re-imports __main__
    return mp.get_context(method).Pool(workers)


def preprocess(folders, out: str | os.PathLike, cfg: FeatureConfig | None = None, *, workers: int = 1,
               shard_size: int = DEFAULT_SHARD_SIZE, limits: ReadLimits | None = None,
               progress: bool = True, force: bool = False) -> dict:
    """Featurise ``folders`` (ScenarioNet databases) into the cache folder ``out``; return a summary.

    ``workers``: processes that featurise shards at once. ``shard_size``: scenario files per shard.
    ``force``: write into a non-empty ``out`` that is not a cache (else
    :class:`pcm_lite.outputs.OutputFolderError`); only the cache's own files are ever replaced or deleted.
    Returns ``{"out", "shards", "built", "reused", "samples", "scenarios", "skipped", "index"}``; the cache
    then opens with :class:`pcm_lite.data.shards.ShardDataset` (or any command's ``--data``).
    """
    from tqdm import tqdm

    cfg = cfg if cfg is not None else FeatureConfig()
    limits = limits if limits is not None else DEFAULT_LIMITS
    if isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    # the databases each folder stands for, as ScenarioDataset resolves them (a parent of several, ...)
    folders = [db.resolve() for db in resolve_databases([Path(f).expanduser() for f in folders])]
    if not folders:
        raise ValueError("preprocess: no folder given")
    if int(workers) < 1 or int(shard_size) < 1:
        raise ValueError(f"preprocess: workers and shard_size must be >= 1, got {workers}, {shard_size}")
    out = Path(out).expanduser().resolve()
    if any(out == f or f in out.parents for f in folders):
        raise ValueError(f"preprocess: the cache folder {out} must not lie inside a source folder")
    claim_output(out, COMMAND, force, recognise=is_cache,
                 ignore=lambda name: name == LOCK_FILE)  # a new, empty or cache folder (or force)
    shards_dir = out / "shards"
    shards_dir.mkdir(exist_ok=True)
    inside(out, shards_dir, str(out), "shards")  # a shards/ link leading out is refused, never written into
    with _locked(out):
        for p in shards_dir.glob(".*.tmp"):  # left by a killed run (write_shard's temp folders)
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
        entries = plan(folders, cfg, limits, int(shard_size))
        todo = []
        for e in entries:
            path = shards_dir / e["name"]
            try:  # a shard folder that is a link (leading anywhere) is rebuilt, never trusted
                ok = path.is_dir() and not path.is_symlink() \
                    and check_shard(path, cfg)["identity"] == e["identity"]
            except CacheError:
                ok = False
            if not ok:
                todo.append(e)
        total = sum(len(e["files"]) for e in todo)
        tasks = [(e, shards_dir, cfg, limits) for e in todo]
        with tqdm(total=total, desc="preprocessing scenarios", unit="scn", disable=not progress) as bar:
            if int(workers) > 1 and len(tasks) > 1:
                with _pool(min(int(workers), len(tasks))) as pool:
                    for done in pool.imap_unordered(_build_task, tasks, chunksize=1):
                        bar.update(done["files"])
            else:
                for t in tasks:
                    bar.update(_build_task(t)["files"])
        index = _write_index(out, entries, cfg, limits, folders)
        keep = {e["name"] for e in entries}
        for p in shards_dir.iterdir():  # shards of folders or files no longer in the data (nothing else)
            if p.name not in keep and not p.name.startswith(".") and _is_shard(p):
                shutil.rmtree(p, ignore_errors=True)
    return {"out": str(out), "shards": len(entries), "built": len(todo), "reused": len(entries) - len(todo),
            "samples": index["samples"], "scenarios": index["num_scenarios"],
            "skipped": dict(index["skipped"]), "index": str(out / "index.json")}


def _is_shard(path: Path) -> bool:
    """Whether ``path`` is a shard folder (:func:`pcm_lite.data.shards.write_shard` writes its ``info.json``
    last), not a symbolic link or anything else that a run did not write."""
    return path.is_dir() and not path.is_symlink() and (path / "info.json").is_file()


def _write_index(out: Path, entries: list[dict], cfg: FeatureConfig, limits: ReadLimits,
                 folders: list[Path]) -> dict:
    """Check every shard, drop duplicate scenario ids (first file wins), write the sample table and then
    ``index.json``; return the index."""
    seen: dict[str, str] = {}
    parts, scenarios, shards, listing = [], [], [], []
    skipped: Counter = Counter()
    skipped_files: list[dict] = []
    num_scenarios = 0
    for k, e in enumerate(entries):
        path = out / "shards" / e["name"]
        info = check_shard(path, cfg)
        if info["identity"] != e["identity"]:
            raise CacheError(f"{path / 'info.json'}: identity: changed while preprocessing (another writer?)")
        rows = info["scenarios"]
        dups = _drop_duplicates({"scenarios": [[r["file"], r["scenario_id"]] for r in rows], "meta": [],
                                 "arrays": {}}, seen)
        gone = {d["file"] for d in dups}
        new_row, kept = {}, 0
        for r, row in enumerate(rows):
            if row["file"] not in gone:
                new_row[r] = len(scenarios) + kept
                kept += 1
        scenarios += [row for row in rows if row["file"] not in gone]
        scen = np.load(path / "scenario.npy", allow_pickle=False)  # (n,) row of the shard's scenarios
        cat = np.load(path / "category.npy", allow_pickle=False)  # (n,)
        keep = np.array([int(r) in new_row for r in scen], dtype=bool)
        t = np.zeros(int(keep.sum()), INDEX_DTYPE)
        t["shard"], t["offset"] = k, np.nonzero(keep)[0]
        t["scenario"] = [new_row[int(r)] for r in scen[keep]]
        t["category"] = cat[keep]
        parts.append(t)
        skipped.update(info["skipped"])
        skipped.update(d["reason"] for d in dups)
        skipped_files += info["skipped_files"] + dups
        num_scenarios += len(rows) - len(dups)
        shards.append({"name": e["name"], "identity_sha": hashlib.sha256(e["identity"].encode()).hexdigest(),
                       "n": int(info["n"]), "folder": str(e["folder"]), "files": len(e["files"])})
        listing += [[e["folder"].name, str(name), size, mtime] for name, _, size, mtime, *_ in e["files"]]
    table = np.concatenate(parts) if parts else np.zeros(0, INDEX_DTYPE)
    buf = io.BytesIO()
    np.lib.format.write_array(buf, table, allow_pickle=False)
    sha = hashlib.sha256(buf.getvalue()).hexdigest()[:16]
    samples_file = f"index-{sha}.npy"
    atomic_write_bytes(out / samples_file, buf.getvalue())
    index = {"format": FORMAT, "config": asdict(cfg), "limits": limits.to_dict(),
             "folders": [str(f) for f in folders], "shards": shards, "samples": int(len(table)),
             "samples_file": samples_file, "num_scenarios": num_scenarios, "scenarios": scenarios,
             "skipped": dict(sorted(skipped.items())), "skipped_files": skipped_files, "listing": listing}
    # "format" first, so that pcm_lite.data.shards.is_cache recognises the file from its first bytes
    ordered = {"format": FORMAT, **{k: index[k] for k in sorted(index) if k != "format"}}
    atomic_write_text(out / "index.json", json.dumps(ordered, default=str))
    for p in out.glob("index-*.npy"):  # sample tables of earlier runs
        if p.name != samples_file and SAMPLES_FILE.fullmatch(p.name) and not p.is_symlink():
            with contextlib.suppress(OSError):
                p.unlink()
    return index
