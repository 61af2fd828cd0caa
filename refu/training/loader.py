"""Data loading that keeps an accelerator fed: worker processes sized to the cores, a subject cache sized
to the memory, and the DataLoader the field trainers iterate.

Why workers. A paper-preset sample (three 512^2 renders, 10,000 inside tests and a 128^3 voxelisation,
``benchmarks/bench_loader.py``) costs about a quarter to half a second of one core, a GPU step of batch 3
is likely 0.2-0.5 s (not measured here), so one process assembling its own batches leaves the GPU idle
most of the time. :func:`default_workers` gives every rank ``cores // ranks - 1`` workers on CUDA (the
main process keeps a core to drive the GPU) and few on the CPU, where workers take cores from the
training maths.

Why a memory-sized cache. Each data process keeps the subjects it met (mesh, texture, Embree scene, posed
body): a subject reloaded costs seconds (OBJ parse, texture decode, BVH build), while a sample costs a
fraction of one. :func:`cache_subjects` fits as many subjects per process as half the available memory
allows, from the measured size of one loaded subject.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

from refu.data.dataset import RefuDataset, collate

EMBREE_BYTES_PER_FACE = 96
"""Estimated bytes of Embree's BVH per triangle (BVH4 + triangle4 leaves, build overhead excluded)."""
MEMORY_SHARE = 0.5
"""Share of the available memory the subject caches of all data processes of a rank may take."""


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the platform tells, else ``os.cpu_count``)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def default_workers(device: torch.device | str, *, world: int = 1, cores: int | None = None) -> int:
    """DataLoader workers per rank: on CUDA ``cores // world - 1`` (at least 1, at most 16); on the CPU
    ``cores // world // 4`` (at most 2), since there the workers share the cores with the training maths."""
    cores = available_cores() if cores is None else int(cores)
    per_rank = max(1, cores // max(1, int(world)))
    if torch.device(device).type == "cuda":
        return int(min(16, max(1, per_rank - 1)))
    return int(min(2, per_rank // 4))


def memory_available() -> int | None:
    """Bytes of memory available to new allocations (Linux ``MemAvailable``), None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def subject_bytes(dataset: RefuDataset, index: int = 0) -> int:
    """Bytes one cached subject of ``dataset`` takes (mesh arrays, texture, Embree estimate, posed body),
    measured by loading subject ``index`` in this process."""
    from refu.data.scans import load_scan

    scan = load_scan(dataset.subjects[index], with_body=False)
    mesh = scan.mesh
    arrays = [mesh.vertices, mesh.faces, mesh.vertex_colors, mesh.face_uvs, mesh.texture]
    size = sum(a.nbytes for a in arrays if a is not None) + EMBREE_BYTES_PER_FACE * len(mesh.faces)
    return int(size + 10_475 * 3 * 8 * 2)  # + a posed SMPL-X-sized body (vertices and faces)


def cache_subjects(dataset: RefuDataset, *, workers: int, memory: int | None = None,
                   per_subject: int | None = None) -> int:
    """Subjects each of the ``workers + 1`` data processes may cache: ``MEMORY_SHARE`` of the available
    memory over their number and the size of one subject, between 1 and the number of subjects (64 when
    the memory is unknown)."""
    n = len(dataset.subjects)
    memory = memory_available() if memory is None else memory
    if memory is None:
        return min(64, n)
    per_subject = subject_bytes(dataset) if per_subject is None else per_subject
    fits = int(MEMORY_SHARE * memory / (max(0, workers) + 1) / max(1, per_subject))
    return int(max(1, min(n, fits)))


def make_loader(dataset: RefuDataset, batches: Sequence[Sequence[int]], *, workers: int,
                device: torch.device | str) -> torch.utils.data.DataLoader:
    """A DataLoader over ``batches`` (lists of dataset indices) with ``workers`` processes; batches are
    pinned for an asynchronous copy to a CUDA device, and each worker prefetches 4 of them."""
    pin = torch.device(device).type == "cuda" and torch.cuda.is_available()
    extra = {"prefetch_factor": 4} if workers > 0 else {}
    return torch.utils.data.DataLoader(dataset, batch_sampler=[list(b) for b in batches], collate_fn=collate,
                                       num_workers=int(workers), pin_memory=pin, worker_init_fn=_worker_init,
                                       **extra)


def _worker_init(worker_id: int) -> None:
    """One torch thread per worker: a sample's work is NumPy and Embree, and N workers x N threads
    oversubscribe the cores."""
    torch.set_num_threads(1)
