"""torch.distributed set-up for training under ``torchrun`` (NCCL on GPUs, gloo on CPU); a no-op otherwise."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


def launched() -> bool:
    """True when started by torchrun (or anything that sets WORLD_SIZE > 1)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def init_if_launched() -> None:
    """Join the process group torchrun describes, once."""
    if launched() and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and os.environ.get("REFU_DIST_BACKEND") != "gloo" else "gloo"
        dist.init_process_group(backend=backend)


def rank_and_world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def device_for_rank(requested: str) -> torch.device:
    """The device this rank trains on: its local GPU under torchrun when CUDA is asked for."""
    if requested.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda was asked for but this torch has no CUDA device; use --device cpu")
        if launched():
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            return torch.device("cuda", local)
    return torch.device(requested)


def average_gradients(module: torch.nn.Module) -> None:
    """All-reduce and average every parameter's gradient across ranks (a no-op outside a process group).

    Used instead of DistributedDataParallel because a step calls the field through ``encode`` and
    ``query``, not one ``forward``; averaging after backward gives the same synchronous update."""
    if not (dist.is_available() and dist.is_initialized()):
        return
    world = dist.get_world_size()
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in module.parameters() if p.requires_grad]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    i = 0
    for p in (p for p in module.parameters() if p.requires_grad):
        n = p.numel()
        p.grad = flat[i:i + n].view_as(p).clone()
        i += n


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def assert_in_sync(module: torch.nn.Module) -> None:
    """Raise if the ranks' parameters differ (checked at every checkpoint; cheap: one all-reduce)."""
    if not (dist.is_available() and dist.is_initialized()):
        return
    flat = torch.cat([p.detach().reshape(-1).double() for p in module.parameters()])
    lo, hi = flat.clone(), flat.clone()
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    gap = float((hi - lo).abs().max())
    if gap > 0:
        raise RuntimeError(f"ranks out of sync: parameters differ by up to {gap:g}")
