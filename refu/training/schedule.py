"""Learning-rate schedules of the trainers: one pure function of the step, so a resumed run takes the same
rates as an uninterrupted one (the schedule keeps no state)."""

from __future__ import annotations

import math


def cosine_lr(lr: float, lr_final: float, step: int, total: int) -> float:
    """Learning rate of step ``step`` (0-based) of ``total``: a cosine from ``lr`` at the first step to
    ``lr * lr_final`` at the last (``lr_final`` a fraction of ``lr``)."""
    t = min(max(step / max(total - 1, 1), 0.0), 1.0)
    return lr * (lr_final + (1.0 - lr_final) * 0.5 * (1.0 + math.cos(math.pi * t)))
