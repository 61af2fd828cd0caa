"""Reconstructions off the GUI thread: one :class:`refu_viewer.worker.LatestWorker`, the newest request wins, a
new request cancels the running one at its next stage boundary (``Reconstructor.reconstruct``'s ``cancel``
hook is the worker's ``should_stop``).

Callbacks report to the app: ``on_progress(job, stage, fraction)`` with the pipeline's stage names and an
overall fraction across :data:`refu.pipeline.STAGES`, ``on_done(job, reconstruction)``,
``on_error(job, error)`` (``ReconstructionError``/``InputError``/anything else: the worker keeps serving)
and ``on_cancelled(job)``. A job is a frozen record of what was asked, numbered in submission order.
"""

from __future__ import annotations

import sys
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass

from refu.pipeline import STAGES, Cancelled, Reconstruction, ReconstructOptions
from refu_viewer.samples import Sample
from refu_viewer.worker import LatestWorker, StopSignal


@dataclass(frozen=True, eq=False)
class Job:
    """One reconstruction request."""

    number: int
    """Submission order, from 1."""
    sample: Sample
    """What to reconstruct."""
    options: ReconstructOptions
    """Grid resolution, threshold..."""


def overall_fraction(stage: str, fraction: float) -> float:
    """Progress through the whole pipeline in [0, 1] from a stage name of ``STAGES`` and its fraction."""
    if stage not in STAGES:
        return 0.0
    return (STAGES.index(stage) + min(max(float(fraction), 0.0), 1.0)) / len(STAGES)


class ReconstructionJobs:
    """One background thread (a :class:`refu_viewer.worker.LatestWorker`) running ``reconstruct`` for the
    newest :class:`Job`."""

    def __init__(self, reconstruct: Callable[..., Reconstruction], *,
                 on_progress: Callable[[Job, str, float], None] | None = None,
                 on_done: Callable[[Job, Reconstruction], None] | None = None,
                 on_error: Callable[[Job, BaseException], None] | None = None,
                 on_cancelled: Callable[[Job], None] | None = None) -> None:
        """``reconstruct(image, mask, body, *, options, progress, cancel)``: ``Reconstructor.reconstruct``."""
        self._reconstruct = reconstruct
        self._on_progress, self._on_done = on_progress, on_done
        self._on_cancelled = on_cancelled
        self._submitting = threading.Lock()  # numbers jobs in the worker's order (a job's number is its generation)
        self._worker: LatestWorker[Job] = LatestWorker(self._one, on_error=on_error, name="reconstruct")

    def submit(self, sample: Sample, options: ReconstructOptions) -> Job:
        """Queue ``sample`` (replacing a queued one, cancelling the running one)."""
        with self._submitting:
            job = Job(number=self._worker.generation + 1, sample=sample, options=options)
            generation = self._worker.submit(job)
        assert generation == job.number, "jobs are submitted only here"
        return job

    @property
    def running(self) -> Job | None:
        """The job in progress, if any."""
        return self._worker.running

    def wait(self, job: Job, timeout: float) -> bool:
        """Block until ``job`` (or a later one) has finished, failed or been cancelled."""
        return self._worker.wait(job.number, timeout)

    def close(self, timeout: float = 5.0) -> None:
        """Cancel the running job and stop the thread."""
        self._worker.close(timeout)

    def _one(self, job: Job, cancel: StopSignal) -> None:
        """The worker's job: reconstruct, then report done or cancelled (failures reach ``on_error``)."""
        def progress(stage: str, fraction: float) -> None:
            if self._on_progress is not None:
                self._on_progress(job, stage, overall_fraction(stage, fraction))

        s = job.sample
        try:
            rec = self._reconstruct(s.image, s.mask, s.body, options=job.options, progress=progress, cancel=cancel)
        except Cancelled:
            cancelled = True
        else:
            cancelled = cancel()  # finished, but a newer request came meanwhile: it replaces this one
        if cancelled:
            if self._on_cancelled is not None:
                self._on_cancelled(job)
            return
        if self._on_done is not None:
            try:
                self._on_done(job, rec)
            except Exception:  # showing a result failed: the traceback helps, on_error tells the user
                traceback.print_exc(file=sys.stderr)
                raise


def describe_error(err: BaseException, aliases: tuple[tuple[str, str], ...] = ()) -> str:
    """A one-line message for a notification (the exception's own message for the user's errors), with
    each ``(text, shown as)`` of ``aliases`` replaced (the pipeline's ``<bytes>`` -> the uploaded file's name)."""
    name = type(err).__name__
    text = " ".join(str(err).split()) or name
    for raw, shown in aliases:
        text = text.replace(raw, shown)
    user_errors = ("ReconstructionError", "InputError", "ValueError", "FileNotFoundError", "CheckpointError")
    return text if name in user_errors else f"{name}: {text}"
