"""Small helpers shared by the package and the notebooks: seeding, threads, self-check assertions."""

from __future__ import annotations

import contextlib
import errno
import inspect
import math
import os
import random
import tempfile
import textwrap
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

#: torch threads when nothing else is asked for. One, not the laptop's two cores: PCM-lite's steps are many
#: small ops (60 RK4 steps of 6 small MLPs) and two intra-op threads cost more in synchronisation than they
#: gain (``pcm-lite bench train``, lite preset, batch 32, 2-core machine: PCM 129 samples/s on one thread vs
#: 36 on two). Use the second core with a second process (``pcm-lite reproduce --jobs 2``) instead.
DEFAULT_THREADS = 1


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch so that a run on the CPU is repeatable."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    os.environ.setdefault("PYTHONHASHSEED", str(seed))


def set_threads(n: int | None = None) -> int:
    """Set torch's intra-op threads (``n``, else ``$PCM_LITE_THREADS``, else :data:`DEFAULT_THREADS`)."""
    n = int(n or os.environ.get("PCM_LITE_THREADS", DEFAULT_THREADS))
    torch.set_num_threads(n)
    return n


def check_close(name: str, got, want, rtol: float = 1e-5, atol: float = 1e-6) -> None:
    """Raise ``AssertionError`` with a helpful message unless ``got`` and ``want`` agree within tolerance.

    In the spirit of nn-zero-to-hero's ``cmp``: reports shapes, the largest absolute difference and
    where it is.
    """
    g = torch.as_tensor(np.asarray(got) if not torch.is_tensor(got) else got).detach().double()
    w = torch.as_tensor(np.asarray(want) if not torch.is_tensor(want) else want).detach().double()
    if g.shape != w.shape:
        raise AssertionError(f"{name}: shape {tuple(g.shape)} but expected {tuple(w.shape)}")
    if not torch.allclose(g, w, rtol=rtol, atol=atol, equal_nan=False):
        diff = (g - w).abs()
        flat = int(diff.argmax())
        idx = tuple(int(i) for i in np.unravel_index(flat, tuple(diff.shape))) if diff.ndim else ()
        raise AssertionError(
            f"{name}: max |got - want| = {float(diff.max()):.3g} at index {idx} "
            f"(got {float(g[idx]):.6g}, want {float(w[idx]):.6g}; rtol={rtol}, atol={atol})"
        )


def show_source(obj) -> None:
    """Display the live source of a package object (function, class or method) in a notebook.

    The course shows reference code this way instead of pasting it into cells: what is shown is what
    runs, so it cannot drift from the package, and nothing is re-executed. Highlighted in JupyterLab,
    plain text elsewhere.
    """
    target = inspect.unwrap(obj.fget if isinstance(obj, property) else obj)
    try:
        src = textwrap.dedent(inspect.getsource(target))
    except (OSError, TypeError) as err:
        raise TypeError(f"show_source: no source for {obj!r} ({err})") from None
    where = f"{target.__module__}.{target.__qualname__}"
    try:
        from IPython.display import Code, display
    except ImportError:  # outside IPython: print it
        print(f"# {where}\n{src}")
        return
    display(Code(f"# {where}\n{src}", language="python"))


class PackageCallError(AssertionError):
    """Raised by a package function that :func:`forbid` switched off: the exercise is to write it."""


def _forbidden_targets(obj) -> list:
    """The plain functions behind ``obj``: a function or method itself, or every method a class defines."""
    if isinstance(obj, type):
        return [inspect.unwrap(v) for k, v in vars(obj).items()
                if inspect.isfunction(v) and k not in ("__init__", "extra_repr")]
    target = inspect.unwrap(obj.fget if isinstance(obj, property) else obj)
    target = getattr(target, "__func__", target)  # a bound method -> its function
    if not inspect.isfunction(target):
        raise TypeError(f"forbid: {obj!r} is not a Python function, method or class")
    return [target]


def _refuse(*args, **kwargs):  # its code replaces a forbidden function's while forbid() is active
    code = __import__("sys")._getframe().f_code  # co_filename / co_qualname: the forbidden function's
    raise __import__("pcm_lite.utils").utils.PackageCallError(
        f"your code calls {code.co_filename}.{code.co_qualname}, which this exercise asks you to write "
        "yourself (the check switches it off while it runs your code)"
    )


@contextlib.contextmanager
def forbid(*objs):
    """Inside the ``with`` block, calling any of ``objs`` raises :class:`PackageCallError`.

    ``objs`` are package functions, methods or classes (a class: every method it defines except
    ``__init__``). An exercise's check runs the learner's code inside ``forbid(reference)``, so a "solution"
    that only calls the package's reference fails, however it reaches it (an import, a subclass, a stored
    reference): the functions' code objects are swapped, not a module attribute.
    """
    swapped = []
    try:
        for obj in objs:
            for fn in _forbidden_targets(obj):
                if fn.__code__.co_freevars:  # a closure: its code cannot be swapped for _refuse's
                    raise TypeError(f"forbid: cannot switch off {fn.__qualname__} (it is a closure)")
                swapped.append((fn, fn.__code__))
                fn.__code__ = _refuse.__code__.replace(
                    co_name=fn.__name__, co_qualname=fn.__qualname__, co_filename=fn.__module__
                )
        yield
    finally:
        for fn, code in reversed(swapped):
            fn.__code__ = code


def _outputs(out, name: str) -> dict:
    """``{label: tensor}`` of a module output: a tensor, a tuple/list of them, or a dict (None is skipped)."""
    if torch.is_tensor(out):
        return {name: out}
    if isinstance(out, dict):
        items = out.items()
    elif isinstance(out, (tuple, list)):
        items = ((f"[{i}]", v) for i, v in enumerate(out))
    else:
        raise AssertionError(f"{name}: expected a tensor, tuple or dict of tensors, got {type(out).__name__}")
    found = {}
    for k, v in items:
        if v is not None:
            found.update(_outputs(v, f"{name}{k}" if str(k).startswith("[") else f"{name}[{k!r}]"))
    return found


def check_module(name: str, mine, reference, *inputs, rtol: float = 1e-5, atol: float = 1e-5,
                 grads: bool = True, forbidden=()) -> None:
    """Check a learner's ``nn.Module`` against the package's: same weights in, same outputs and gradients out.

    The ``reference`` module's weights are loaded into ``mine`` (``load_state_dict``, strict), both run on
    ``inputs`` in eval mode and every output tensor is compared (:func:`check_close`); with ``grads`` the
    gradient of a random weighting of the outputs is compared parameter by parameter. ``mine`` runs inside
    :func:`forbid` of the reference class's ``forward`` and of ``forbidden``. Raises ``AssertionError`` naming
    the missing parameter, the output or the parameter whose gradient differs.
    """
    want_keys, have = reference.state_dict(), mine.state_dict()
    missing = [k for k in want_keys if k not in have]
    extra = [k for k in have if k not in want_keys]
    if missing or extra:
        raise AssertionError(
            f"{name}: your module's parameters differ from the reference's: missing {missing[:6]}, "
            f"unexpected {extra[:6]} (name the sub-modules as the exercise says)"
        )
    shapes = [(k, tuple(have[k].shape), tuple(v.shape)) for k, v in want_keys.items()
              if tuple(have[k].shape) != tuple(v.shape)]
    if shapes:
        k, got, want = shapes[0]
        raise AssertionError(f"{name}: parameter {k} has shape {got}, the reference's is {want}")
    mine.load_state_dict(want_keys)
    mine.eval()
    reference.eval()
    ref_out = _outputs(reference(*inputs), name)
    with forbid(type(reference).forward, *forbidden):
        got_out = _outputs(mine(*inputs), name)
    if len(got_out) == len(ref_out) == 1:  # one tensor each: ``q`` and ``(q, None, None)`` agree
        got_out = {next(iter(ref_out)): next(iter(got_out.values()))}
    if set(got_out) != set(ref_out):
        raise AssertionError(f"{name}: your module returns {sorted(got_out)}, reference {sorted(ref_out)}")
    for k in ref_out:
        check_close(f"{k} (output of your module vs the reference)", got_out[k], ref_out[k], rtol, atol)
    if not grads:
        return
    gen = torch.Generator().manual_seed(0)
    w = {k: torch.randn(v.shape, generator=gen, dtype=v.dtype) for k, v in ref_out.items()
         if v.is_floating_point()}
    ref_params = dict(reference.named_parameters())
    for module, out in ((reference, ref_out), (mine, got_out)):
        module.zero_grad(set_to_none=True)
        terms = [(torch.nan_to_num(v) * w[k]).sum() for k, v in out.items() if k in w and v.requires_grad]
        if terms:
            sum(terms).backward()
    for k, p in mine.named_parameters():
        ref_g = ref_params[k].grad
        got_g = p.grad if p.grad is not None else torch.zeros_like(p)
        check_close(f"gradient of {k} (does your forward use this weight as the reference does?)",
                    got_g, torch.zeros_like(p) if ref_g is None else ref_g, rtol, atol)


# ------------------------------------------------------------------------------------------------------------
# atomic writes: one implementation for checkpoints, logs, the feature cache, databases and course files
# ------------------------------------------------------------------------------------------------------------
#: file permissions of what the atomic writers create: what ``open(path, "w")`` would give (umask applied)
_UMASK = os.umask(0o022)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the platform allows opening a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temp_prefix(path: Path) -> str:
    return f".{path.name}."


def atomic_write_bytes(path: str | os.PathLike, data: bytes | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically: unique temp file in the same folder, fsync, rename.

    Concurrent writers never corrupt ``path`` (the last rename wins, each file is whole). On any error the
    temp file is removed and ``path`` keeps its old content; a full disk raises ``OSError(ENOSPC)`` whose
    message says "no space left on device" and whose ``filename`` is ``path``.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_temp_prefix(path), suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            if hasattr(os, "fchmod"):
                os.fchmod(f.fileno(), _FILE_MODE)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            raise OSError(errno.ENOSPC, f"no space left on device while writing {path} "
                          f"({len(data) / 1e6:.1f} MB)", str(path)) from exc
        raise
    _fsync_dir(path.parent)
    return path


def json_safe(obj):
    """``obj`` with every non-finite float replaced by None (dicts, lists and tuples walked), so that
    ``json.dumps(..., allow_nan=False)`` writes valid JSON instead of a bare ``NaN``."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def remove_stale_temps(folder: str | os.PathLike, names: Iterable[str]) -> list[Path]:
    """Delete the temp files that a killed writer of ``folder/<name>`` left (only call it holding the lock).

    Returns the paths removed.
    """
    folder, gone = Path(folder), []
    for name in names:
        for p in folder.glob(f"{_temp_prefix(Path(name))}*.tmp"):
            with contextlib.suppress(OSError):
                p.unlink()
                gone.append(p)
    return gone
