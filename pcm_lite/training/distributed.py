"""Data-parallel training under ``torchrun``: joining the process group, rank and world size, agreeing ranks.

:func:`distributed` joins the group that ``torchrun`` describes in the environment (gloo on CPUs, NCCL on
GPUs); :func:`pcm_lite.training.loop.train` then wraps the model in ``DistributedDataParallel``, gives every
rank an equal share of each epoch's batches and lets rank 0 write. Every tensor made here lives on the
device of the tensor it is about, so the same code runs on gloo (CPU) and NCCL (GPU).
"""

from __future__ import annotations

import contextlib
import os

import torch


@contextlib.contextmanager
def distributed(backend: str | None = None):
    """Join the process group that ``torchrun`` describes in the environment, for the ``with`` block.

    With ``WORLD_SIZE`` > 1 (set by ``torchrun --nproc_per_node=N``) and no group yet: initialise the default
    process group from ``MASTER_ADDR`` / ``MASTER_PORT`` / ``RANK`` (``backend``: NCCL when CUDA is
    available, each rank on ``cuda:$LOCAL_RANK``, else gloo on the CPU) and destroy it at the end. Otherwise
    a no-op, so that one process runs as before. Yields ``(rank, world size)``.
    """
    d = torch.distributed
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1 or not d.is_available() or d.is_initialized():
        yield dist_info()
        return
    backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    d.init_process_group(backend)
    try:
        yield dist_info()
    finally:
        d.destroy_process_group()


def dist_info() -> tuple[int, int]:
    """``(rank, world size)`` of an initialised ``torch.distributed`` process group, else ``(0, 1)``."""
    d = torch.distributed
    if d.is_available() and d.is_initialized():
        return d.get_rank(), d.get_world_size()
    return 0, 1


def resolve_device(device) -> torch.device:
    """``device`` as a ``torch.device``; ``None``: ``cuda:$LOCAL_RANK`` when CUDA is available, else CPU."""
    if device is not None:
        return torch.device(device)
    if torch.cuda.is_available():
        return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    return torch.device("cpu")


def all_ranks(value: torch.Tensor, world: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(value if finite on every rank else NaN on every rank, mean of value over the ranks)``: one
    all-reduce on ``value``'s device, so that all ranks stop together and log the global batch's loss."""
    if world == 1:
        return value, value
    v = value.detach().float().reshape(-1)  # (n,)
    ok = torch.isfinite(v)
    buf = torch.stack([torch.where(ok, v, torch.zeros_like(v)).sum(), (~ok).float().sum()])  # (2,)
    torch.distributed.all_reduce(buf)
    if float(buf[1]) > 0:
        return torch.full_like(value, float("nan")), torch.full_like(value, float("nan"))
    return value, (buf[0] / world).to(value.dtype)
