"""Sizing of the trainers' data loading (``refu.training.loader``): workers from the cores, the subject cache
from the memory."""

from refu.training.loader import cache_subjects, default_workers


def test_workers_follow_the_cores_and_the_ranks():
    assert default_workers("cuda", cores=16) == 15
    assert default_workers("cuda:1", cores=16, world=8) == 1
    assert default_workers("cuda", cores=2, world=4) == 1  # never none on a GPU
    assert default_workers("cpu", cores=2) == 0 and default_workers("cpu", cores=16) == 2


class _Subjects:
    subjects = tuple(range(40))


def test_the_cache_takes_half_the_memory_shared_by_the_data_processes():
    gib = 2**30
    assert cache_subjects(_Subjects(), workers=4, memory=100 * gib, per_subject=gib) == 10
    assert cache_subjects(_Subjects(), workers=0, memory=1000 * gib, per_subject=gib) == 40  # all of them
    assert cache_subjects(_Subjects(), workers=15, memory=gib, per_subject=gib) == 1  # at least one
