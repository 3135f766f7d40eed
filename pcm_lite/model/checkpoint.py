"""Checkpoints and the other files of a run folder, written crash- and race-safe, loaded with weights_only.

Every checkpoint stores the resolved :class:`~pcm_lite.config.Config` (variant switches included), so
:func:`load_checkpoint` rebuilds any model variant without knowing its name.

A checkpoint comes from outside as much as a data file does, so reading one checks it before any work that
grows with what it claims: :func:`read_checkpoint` refuses a tensor whose view is larger than its storage
(``torch.zeros(1).expand(31623, 31623)``: 4 bytes on disk, 4 GB for ``isfinite``), more tensor bytes than
:data:`VIEW_BYTES_PER_FILE_BYTE` times the file's size, and a config size outside :data:`CONFIG_BOUNDS`;
:func:`load_checkpoint` then compares every tensor's name, shape and dtype with the state dict that the
stored config gives (built on the ``meta`` device, which allocates nothing, and at most
:data:`MAX_PARAMETERS`) before the finiteness check and before the real model is built. Every refusal is a
:class:`CheckpointError` naming the file and the field or tensor.

Writes (:func:`save_checkpoint`, and :func:`pcm_lite.utils.atomic_write_bytes` for the rest) go to a temporary
file with a unique name in the target's folder, are fsynced and then renamed over the target: a reader sees
the old file or the new one, never a mix, whatever other writers do at the same time, and a crash or a full
disk leaves the old file intact and no partial file behind. :class:`RunLock` keeps a second trainer out of
a run folder.
"""

from __future__ import annotations

import contextlib
import errno
import io
import math
import os
import pickle
import socket
import time
import zipfile
from pathlib import Path

import torch
from torch import nn

from pcm_lite.config import Config
from pcm_lite.model.pcm import build
from pcm_lite.utils import atomic_write_bytes

#: the entries every pcm-lite checkpoint has; a resumable one (``last.pt``) has :data:`RESUME_KEYS` too
REQUIRED_KEYS: tuple[str, ...] = ("state_dict", "config")
RESUME_KEYS: tuple[str, ...] = ("optimizer", "scheduler", "epoch", "global_step", "total_steps", "best",
                                "metrics", "rng")
#: the name of the lock file :class:`RunLock` keeps in a run folder
LOCK_FILE = ".pcm-lite-train.lock"
#: ``section.field -> (low, high)``: the sane range of each size of a stored config, checked before a model is
#: built from it. Generous above the ``paper`` preset (d 240, 192 latents, 8 decoder layers, 6 modes, 384
#: polylines x 20 points, 32 agents, hidden 200): 8-20x its widths, 8-16x its depths and counts, so any model
#: one might train passes, while a 2.5 KB file asking for d = 16384 is refused in one line instead of
#: exhausting memory while the model is built. The ODE's step and tolerances bound the work of one forward.
CONFIG_BOUNDS: dict[str, tuple[float, float]] = {
    "model.d": (1, 4096), "model.num_heads": (1, 64), "model.ff_mult": (1, 16),
    "model.num_latents": (1, 4096), "model.num_modes": (1, 64), "model.enc_cross_layers": (0, 64),
    "model.enc_self_layers": (0, 64), "model.dec_layers": (0, 64), "model.ode_hidden": (1, 4096),
    "model.ode_layers": (1, 64), "model.residual_basis_size": (2, 256), "model.ode_step": (1e-3, 60.0),
    "model.ode_rtol": (1e-12, 1.0), "model.ode_atol": (1e-12, 1.0), "model.dropout": (0.0, 1.0),
    "features.history_steps": (1, 1000), "features.future_steps": (1, 1000), "features.max_agents": (1, 1024),
    "features.max_polylines": (1, 8192), "features.polyline_points": (1, 256),
}
#: the most parameters + buffers a stored config may describe (~50x the paper preset's 10.1 M; 2 GB float32)
MAX_PARAMETERS = 500_000_000
#: tensor bytes a checkpoint may hold per byte of its file, plus :data:`VIEW_SLACK_BYTES`: a storage is in the
#: file once, but tied weights list it twice; more than this means many views of one storage (an amplifier)
VIEW_BYTES_PER_FILE_BYTE = 4
VIEW_SLACK_BYTES = 64 << 20


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: truncated, corrupt, not a pcm-lite checkpoint, non-finite weights.

    ``hint`` says what to do about it (the command line prints it after the message).
    """

    hint = "use the run's other checkpoint (best.pt or last.pt) or train again"


class RunLockedError(RuntimeError):
    """Another live process holds the lock of a run folder (see :class:`RunLock`)."""

    hint = "wait for it to finish, stop it, or write to another --out folder"


# ------------------------------------------------------------------------------------------------------------
# atomic writes
# ------------------------------------------------------------------------------------------------------------


# ------------------------------------------------------------------------------------------------------------
# checkpoints
# ------------------------------------------------------------------------------------------------------------
def save_checkpoint(path: str | Path, **content) -> Path:
    """``torch.save(content)`` to ``path`` atomically (see :func:`atomic_write_bytes`)."""
    buf = io.BytesIO()
    torch.save(content, buf)
    return atomic_write_bytes(path, buf.getbuffer())


def _missing_file_message(path: Path) -> str:
    folder = path.parent
    if not folder.is_dir():
        return f"checkpoint {path} does not exist (nor does its folder {folder})"
    near = sorted(p.name for p in folder.glob("*.pt"))
    return (f"checkpoint {path} does not exist"
            + (f" ({folder} holds: {', '.join(near[:8])})" if near else f" ({folder} holds no .pt file)"))


def _tensors(obj: object):
    """Every ``(key path, tensor)`` in a loaded checkpoint (dicts, lists, tuples; each container once)."""
    todo, seen = [("", obj)], set()
    while todo:
        where, x = todo.pop()
        if torch.is_tensor(x):
            yield where, x
        elif isinstance(x, (dict, list, tuple)) and id(x) not in seen:
            seen.add(id(x))
            items = x.items() if isinstance(x, dict) else enumerate(x)
            todo += [(f"{where}/{k}" if where else str(k), v) for k, v in items]


def tensor_problem(t: torch.Tensor) -> str:
    """Why a loaded tensor is refused ('' when it is fine): not dense, or a view beyond its storage -- more
    elements than the storage holds (an expanded view, stride 0) or reaching past its end. Reads only the
    tensor's metadata, never its elements."""
    if t.layout != torch.strided:
        return f"layout {t.layout}, expected a dense tensor"
    n = t.numel()
    if n == 0:
        return ""
    held = t.untyped_storage().nbytes() // max(t.element_size(), 1)
    if n > held or any(st == 0 and size > 1 for size, st in zip(t.shape, t.stride())):
        return (f"shape {tuple(t.shape)} ({n} elements) over a storage of {held} element(s): an expanded "
                "view, refused")
    end = t.storage_offset() + sum((size - 1) * st for size, st in zip(t.shape, t.stride())) + 1
    if end > held:
        return f"a view reaching element {end} of a storage of {held}: refused"
    return ""


def config_problem(config: object) -> str:
    """Why a stored config (the raw dict) is refused before a model is built ('' when it is fine): a size of
    :data:`CONFIG_BOUNDS` that is not a number or outside its range (a missing field takes its default)."""
    if not isinstance(config, dict):
        return f"config: expected a dict, got {type(config).__name__}"
    for name, (low, high) in CONFIG_BOUNDS.items():
        section, field = name.split(".")
        part = config.get(section, {})
        if not isinstance(part, dict):
            return f"config/{section}: expected a dict, got {type(part).__name__}"
        if field not in part:
            continue
        v = part[field]
        integral = isinstance(low, int) and isinstance(high, int)
        ok_type = isinstance(v, int) if integral else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type:
            return f"config/{section}/{field}: expected {'an int' if integral else 'a number'}, got {v!r:.40}"
        if not (math.isfinite(v) and low <= v <= high):
            return f"config/{section}/{field}: {v!r} is outside the sane range [{low:g}, {high:g}]"
    return ""


def read_checkpoint(path: str | os.PathLike, map_location="cpu", resumable: bool = False) -> dict:
    """The dict stored in checkpoint ``path``, loaded with ``weights_only=True``, its tensors and config
    checked.

    A missing file raises ``FileNotFoundError`` (naming the ``.pt`` files next to it); a truncated, corrupt
    or foreign file, one without the :data:`REQUIRED_KEYS` (and :data:`RESUME_KEYS` when ``resumable``), a
    ``state_dict`` that is not a dict of tensors, a tensor of :func:`tensor_problem`, more tensor bytes than
    the file can hold (:data:`VIEW_BYTES_PER_FILE_BYTE`) and a config of :func:`config_problem` raise
    :class:`CheckpointError` naming the file and the field or tensor. Only metadata is read for the checks.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, _missing_file_message(path), str(path))
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is not a regular file")
    try:
        with open(path, "rb") as f:  # one open file: its size is that of the bytes loaded (if it is replaced)
            file_bytes = os.fstat(f.fileno()).st_size
            ckpt = torch.load(f, map_location=map_location, weights_only=True)
    except (PermissionError, FileNotFoundError):
        raise
    except (RuntimeError, pickle.UnpicklingError, EOFError, ValueError, KeyError, IndexError, TypeError,
            AttributeError, zipfile.BadZipFile, OSError) as exc:  # torch's reader: OSError(EINVAL) too
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({first})") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"checkpoint {path}: not a pcm-lite checkpoint (a {type(ckpt).__name__})")
    for key in REQUIRED_KEYS + (RESUME_KEYS if resumable else ()):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path}: not a{' resumable' if resumable else ''} pcm-lite "
                                  f"checkpoint (no {key!r} entry)")
    sd = ckpt["state_dict"]
    if not isinstance(sd, dict):
        raise CheckpointError(f"checkpoint {path}: state_dict: expected a dict of tensors, got "
                              f"{type(sd).__name__}")
    for name, v in sd.items():
        if not isinstance(name, str) or not torch.is_tensor(v):
            raise CheckpointError(f"checkpoint {path}: state_dict/{str(name)[:80]}: expected a tensor, got "
                                  f"{type(v).__name__}")
    total, budget = 0, VIEW_BYTES_PER_FILE_BYTE * file_bytes + VIEW_SLACK_BYTES
    for where, t in _tensors(ckpt):
        problem = tensor_problem(t)
        if problem:
            raise CheckpointError(f"checkpoint {path}: {where[:120]}: {problem}")
        total += t.numel() * t.element_size()
        if total > budget:
            raise CheckpointError(f"checkpoint {path}: {where[:120]}: its tensors add up to more than "
                                  f"{budget} bytes, far beyond what the file holds (views of one storage): "
                                  "refused")
    problem = config_problem(ckpt["config"])
    if problem:
        raise CheckpointError(f"checkpoint {path}: {problem}: refused before building the model")
    return ckpt


def nonfinite_tensors(state_dict: dict) -> list[str]:
    """Names of the floating-point tensors of ``state_dict`` that hold a NaN or an infinity."""
    return [k for k, v in state_dict.items()
            if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]


def _expected_state(path: Path, cfg: Config, model: nn.Module | None) -> dict[str, tuple]:
    """``name -> (shape, dtype)`` of the state dict the checkpoint must hold: ``model``'s, or that of the
    model ``cfg`` describes, built on the ``meta`` device (no memory) and at most :data:`MAX_PARAMETERS`."""
    if model is None:
        with torch.device("meta"):
            model = build(cfg)
    want = {k: (tuple(v.shape), v.dtype) for k, v in model.state_dict().items()}
    n = sum(math.prod(shape) for shape, _ in want.values())
    if n > MAX_PARAMETERS:
        raise CheckpointError(f"checkpoint {path}: config: describes a model of {n} parameters, over "
                              f"MAX_PARAMETERS = {MAX_PARAMETERS}: refused before building it")
    return want


def _check_state_dict(path: Path, sd: dict, want: dict[str, tuple]) -> None:
    """Every tensor of ``sd`` has the name, shape and dtype of ``want`` (no more, no fewer), or raise."""
    missing, extra = [k for k in want if k not in sd], [k for k in sd if k not in want]
    if missing or extra:
        parts = ([f"missing {', '.join(missing[:3])}" + (", ..." if len(missing) > 3 else "")] if missing
                 else []) + ([f"unexpected {', '.join(extra[:3])}" + (", ..." if len(extra) > 3 else "")]
                             if extra else [])
        raise CheckpointError(f"checkpoint {path}: its config or weights do not fit (state_dict: "
                              + "; ".join(parts) + ")")
    for k, (shape, dtype) in want.items():
        t = sd[k]
        if tuple(t.shape) != shape or t.dtype != dtype:
            raise CheckpointError(f"checkpoint {path}: its config or weights do not fit (state_dict/{k}: "
                                  f"{tuple(t.shape)} {t.dtype}, its config gives {shape} {dtype})")


def load_checkpoint(path: str | Path, model: nn.Module | None = None, map_location="cpu",
                    check_finite: bool = True):
    """Load a checkpoint with ``weights_only=True``; return ``(model, cfg, ckpt)``.

    The model is rebuilt from the stored config (``PCM(cfg.model)``) unless ``model`` is given, and put in
    eval mode. Errors as :func:`read_checkpoint`; then every tensor's name, shape and dtype must match the
    state dict of ``model`` or of the stored config (built on the ``meta`` device first), else
    :class:`CheckpointError` naming the tensor; ``check_finite``: weights with a NaN or an infinity raise
    :class:`CheckpointError` naming the tensors. The real model is built only after all of these checks.
    """
    path = Path(path)
    ckpt = read_checkpoint(path, map_location=map_location)
    try:
        cfg = Config.from_dict(ckpt["config"])
        want = _expected_state(path, cfg, model)
    except (TypeError, ValueError, KeyError, RuntimeError, NotImplementedError) as exc:
        if isinstance(exc, CheckpointError):
            raise
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise CheckpointError(f"checkpoint {path}: its config does not fit ({first})") from exc
    _check_state_dict(path, ckpt["state_dict"], want)
    if check_finite:
        bad = nonfinite_tensors(ckpt["state_dict"])
        if bad:
            raise CheckpointError(f"checkpoint {path} has non-finite weights in {len(bad)} tensor(s): "
                                  + ", ".join(bad[:5]) + (", ..." if len(bad) > 5 else ""))
    try:
        model = model if model is not None else build(cfg)
        model.load_state_dict(ckpt["state_dict"])
    except (TypeError, ValueError, KeyError, RuntimeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise CheckpointError(f"checkpoint {path}: its config or weights do not fit ({first})") from exc
    model.eval()
    return model, cfg, ckpt


# ------------------------------------------------------------------------------------------------------------
# the run-folder lock
# ------------------------------------------------------------------------------------------------------------
def _pid_in(text: str) -> int | None:
    try:
        return int(text.split()[0])
    except (ValueError, IndexError):
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # it exists (owned by someone else), or we cannot tell: treat as alive
    return True


class RunLock:
    """An exclusive lock on a run folder: ``folder/.pcm-lite-train.lock`` holding ``pid host``.

    Created with ``O_CREAT | O_EXCL``, so only one process gets it. A lock left by a process that is dead
    (same host, its pid gone: a kill -9, a crash) is taken over; a live holder raises
    :class:`RunLockedError` naming it. Use as a context manager, or :meth:`acquire` / :meth:`release`.
    """

    def __init__(self, folder: str | os.PathLike):
        """Prepare the lock of ``folder`` (nothing is created before :meth:`acquire`)."""
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.held = False

    def _holder(self) -> tuple[int | None, str, float]:
        """(pid, host, age in s) of the current lock file; pid None when unreadable."""
        try:
            text = self.path.read_text()
            age = time.time() - self.path.stat().st_mtime
        except OSError:
            return None, "", 0.0
        parts = text.split()
        return _pid_in(text), (parts[1] if len(parts) > 1 else ""), age

    def _take_over_stale(self, pid: int | None, host: str, age: float) -> bool:
        """Remove a lock whose holder is dead; True when it was removed (then try again)."""
        here = socket.gethostname()
        if pid is None:
            stale = age > 30.0  # a holder dies between creating and writing it, or garbage
        else:
            stale = host == here and not _pid_alive(pid)
        if not stale:
            return False
        aside = self.folder / f"{LOCK_FILE}.stale-{os.getpid()}"
        try:
            os.replace(self.path, aside)
        except FileNotFoundError:
            return True  # someone else removed it first
        # did we move the stale lock, or a fresh one that a rival wrote in the meantime?
        try:
            moved = _pid_in(aside.read_text())
        except OSError:
            moved = pid
        if moved != pid:
            with contextlib.suppress(OSError):
                os.link(aside, self.path)  # put the rival's lock back
        with contextlib.suppress(OSError):
            aside.unlink()
        return True

    def acquire(self) -> RunLock:
        """Take the lock or raise :class:`RunLockedError`; returns ``self``."""
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                pid, host, age = self._holder()
                if self._take_over_stale(pid, host, age):
                    continue
                who = f"process {pid} on {host or 'this host'}" if pid is not None else "another process"
                raise RunLockedError(f"{self.folder} is in use by {who} (lock file {self.path}); "
                                     f"if no trainer runs there any more, delete the lock file") from None
            try:
                with os.fdopen(fd, "w") as f:
                    f.write(f"{os.getpid()} {socket.gethostname()}\n")
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as exc:  # a full disk, most likely: leave no half-made lock behind
                with contextlib.suppress(OSError):
                    self.path.unlink()
                raise OSError(exc.errno, f"{exc.strerror or exc} while writing {self.path}"
                              if exc.errno != errno.ENOSPC else
                              f"no space left on device while writing {self.path}", str(self.path)) from exc
            self.held = True
            return self
        raise RunLockedError(f"{self.folder}: could not take the lock file {self.path} (it keeps changing)")

    def release(self) -> None:
        """Remove the lock file if this object holds it."""
        if self.held:
            pid, _, _ = self._holder()
            if pid == os.getpid():
                with contextlib.suppress(OSError):
                    self.path.unlink()
            self.held = False

    def __enter__(self) -> RunLock:
        """:meth:`acquire`."""
        return self.acquire()

    def __exit__(self, *exc) -> None:
        """:meth:`release`."""
        self.release()
