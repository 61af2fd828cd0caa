"""The outer training loop every stage's trainer shares: progress bar, ``log.csv`` rows, previews and
checkpoints on their step intervals (rank 0 logs and previews; every rank takes part in ``save``, which
checks that the ranks agree), then a barrier. On resume ``log.csv`` is cut back to the resumed step; a
non-finite loss stops the run before it is saved; orphaned temporary files of killed runs are removed
(``refu.training.state``)."""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from refu.training import distributed as dist_utils
from refu.training.state import remove_orphan_temporaries, require_finite_terms, start_log


class Trainer(Protocol):
    """What :func:`run_training` drives."""

    rank: int
    step_index: int
    total_steps: int
    checkpoint_path: Path

    def step(self) -> dict[str, float]: ...

    def preview(self, path: Path) -> None: ...

    def save(self, metrics: dict[str, float] | None = None) -> None: ...


@dataclass(frozen=True)
class Intervals:
    """Steps between the loop's outputs."""

    log_every: int
    """Steps between rows of log.csv."""
    checkpoint_every: int
    """Steps between checkpoints (and at the end)."""
    preview_every: int = 0
    """Steps between preview images (0: never)."""


def run_training(trainer: Trainer, *, out: Path, resume: bool, progress: bool, desc: str,
                 log_fields: Sequence[str], postfix: Sequence[str], every: Intervals,
                 metrics: Callable[[dict[str, float]], dict[str, float]] | None = None) -> Path:
    """Step ``trainer`` to its ``total_steps``; ``log_fields`` are the CSV columns (``step``, ``seconds``: wall
    seconds of training, summed over a resumed run's sessions, then loss terms), ``postfix`` the terms shown on the bar, ``every`` the log, preview and checkpoint
    intervals; ``metrics`` turns the last step's terms into the metrics a checkpoint records (default:
    those terms, rounded). Returns the checkpoint path."""
    from tqdm import tqdm

    log_path = out / "log.csv"
    earlier = 0.0  # training seconds of the run's earlier sessions (a resumed log's last row)
    if trainer.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        remove_orphan_temporaries(out, out / "cache")
        earlier = start_log(log_path, log_fields, resume=resume, step=trainer.step_index)
    bar = tqdm(total=trainer.total_steps, initial=trainer.step_index, desc=desc, unit="step",
               disable=not progress or trainer.rank != 0)
    start = time.perf_counter() - earlier
    terms: dict[str, float] = {}
    while trainer.step_index < trainer.total_steps:
        terms = trainer.step()
        s = trainer.step_index
        require_finite_terms(terms, s)  # on any rank: torchrun then ends the others
        if trainer.rank == 0:
            bar.update(1)
            bar.set_postfix({k: f"{v:.4f}" for k, v in terms.items() if k in postfix})
            if s % every.log_every == 0 or s == trainer.total_steps:
                with open(log_path, "a", newline="") as f:
                    csv.writer(f).writerow([s, f"{time.perf_counter() - start:.2f}"]
                                           + [f"{terms.get(k, float('nan')):.6f}" for k in log_fields[2:]])
            if every.preview_every and s % every.preview_every == 0:
                trainer.preview(out / "previews" / f"step_{s:07d}.png")
        if s % every.checkpoint_every == 0 or s == trainer.total_steps:
            trainer.save(metrics(terms) if metrics is not None else {k: round(v, 6) for k, v in terms.items()})
    bar.close()
    dist_utils.barrier()
    return trainer.checkpoint_path
