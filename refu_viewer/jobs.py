"""Reconstructions off the GUI thread: one worker, the newest request wins, a new request cancels the
running one at its next stage boundary (``Reconstructor.reconstruct``'s ``cancel`` hook).

Callbacks report to the app: ``on_progress(job, stage, fraction)`` with the pipeline's stage names and an
overall fraction across :data:`refu.pipeline.STAGES`, ``on_done(job, reconstruction)``,
``on_error(job, error)`` (``ReconstructionError``/``InputError``/anything else: the worker keeps serving)
and ``on_cancelled(job)``. A job is a frozen record of what was asked, numbered in submission order.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

from refu.pipeline import STAGES, Cancelled, Reconstruction, ReconstructOptions
from refu_viewer.render_loop import LatestSlot
from refu_viewer.samples import Sample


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
    """One background thread running ``reconstruct`` for the newest :class:`Job`."""

    def __init__(self, reconstruct: Callable[..., Reconstruction], *,
                 on_progress: Callable[[Job, str, float], None] | None = None,
                 on_done: Callable[[Job, Reconstruction], None] | None = None,
                 on_error: Callable[[Job, BaseException], None] | None = None,
                 on_cancelled: Callable[[Job], None] | None = None) -> None:
        """``reconstruct(image, mask, body, *, options, progress, cancel)``: ``Reconstructor.reconstruct``."""
        self._reconstruct = reconstruct
        self._on_progress, self._on_done = on_progress, on_done
        self._on_error, self._on_cancelled = on_error, on_cancelled
        self._slot: LatestSlot[Job] = LatestSlot()
        self._lock = threading.Lock()
        self._count = 0
        self._running: Job | None = None
        self._finished = threading.Condition(self._lock)
        self._last_finished = 0
        self._thread = threading.Thread(target=self._run, name="reconstruct", daemon=True)
        self._thread.start()

    def submit(self, sample: Sample, options: ReconstructOptions) -> Job:
        """Queue ``sample`` (replacing a queued one, cancelling the running one)."""
        with self._lock:
            self._count += 1
            job = Job(number=self._count, sample=sample, options=options)
        self._slot.put(job)
        return job

    @property
    def running(self) -> Job | None:
        """The job in progress, if any."""
        with self._lock:
            return self._running

    def wait(self, job: Job, timeout: float) -> bool:
        """Block until ``job`` (or a later one) has finished, failed or been cancelled."""
        deadline = time.monotonic() + timeout
        with self._finished:
            while self._last_finished < job.number:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._finished.wait(remaining)
            return True

    def close(self, timeout: float = 5.0) -> None:
        """Cancel the running job and stop the thread."""
        self._slot.close()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            taken = self._slot.take(timeout=None)
            if taken is None:
                return
            _, job = taken
            with self._lock:
                self._running = job
            try:
                self._one(job)
            finally:
                with self._finished:
                    self._running = None
                    self._last_finished = max(self._last_finished, job.number)
                    self._finished.notify_all()

    def _one(self, job: Job) -> None:
        def cancel() -> bool:
            with self._lock:
                newer = self._count > job.number
            return newer or self._slot.closed

        def progress(stage: str, fraction: float) -> None:
            if self._on_progress is not None:
                self._on_progress(job, stage, overall_fraction(stage, fraction))

        s = job.sample
        try:
            rec = self._reconstruct(s.image, s.mask, s.body, options=job.options, progress=progress, cancel=cancel)
        except Cancelled:
            if self._on_cancelled is not None:
                self._on_cancelled(job)
            return
        except Exception as err:  # noqa: BLE001 - every failure becomes a notification; the viewer keeps working
            if self._on_error is not None:
                self._on_error(job, err)
            return
        if cancel():
            if self._on_cancelled is not None:
                self._on_cancelled(job)
            return
        if self._on_done is not None:
            try:
                self._on_done(job, rec)
            except Exception as err:  # noqa: BLE001 - showing a result failed: say so, keep the worker alive
                traceback.print_exc(file=sys.stderr)
                if self._on_error is not None:
                    self._on_error(job, err)


def describe_error(err: BaseException, aliases: tuple[tuple[str, str], ...] = ()) -> str:
    """A one-line message for a notification (the exception's own message for the user's errors), with
    each ``(text, shown as)`` of ``aliases`` replaced (the pipeline's ``<bytes>`` -> the uploaded file's name)."""
    name = type(err).__name__
    text = " ".join(str(err).split()) or name
    for raw, shown in aliases:
        text = text.replace(raw, shown)
    user_errors = ("ReconstructionError", "InputError", "ValueError", "FileNotFoundError", "CheckpointError")
    return text if name in user_errors else f"{name}: {text}"
