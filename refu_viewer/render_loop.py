"""Per-client render workers, with no Viser in them (so they test without a browser).

A browser sends its camera up to every 20 ms; rendering a frame takes longer than that on two cores, so
nothing renders inside a callback. Callbacks only put their newest request into a
:class:`refu_viewer.worker.LatestSlot`, which keeps one item and a generation counter. A :class:`RenderWorker` (one
thread per browser) takes the newest request, renders a quick ``"preview"`` frame, delivers it, and, once
no newer request has arrived for ``still_after`` seconds, renders the ``"full"`` frame. Both renders get a
``should_stop`` callable that turns True as soon as a newer request is put, so a frame in flight is
abandoned between ray chunks and the newest camera is rendered next. Jobs without quality levels (the
threshold slider, reconstructions) run on :class:`refu_viewer.worker.LatestWorker`, the same latest-wins
loop in one step.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from refu_viewer.worker import LatestWorker, StopSignal

Quality = Literal["preview", "full"]


class Interrupted(Exception):
    """A render stopped between chunks because a newer request superseded it."""


@dataclass(frozen=True)
class WorkerStats:
    """What a worker did (for tests, benchmarks and the panel's frame-time readout)."""

    delivered: dict[str, int]
    """Quality -> frames delivered."""
    interrupted: int
    """Renders abandoned because a newer request came."""
    last_seconds: dict[str, float]
    """Quality -> wall time of the last delivered frame."""


RenderFn = Callable[[Any, Quality, Callable[[], bool]], Any]
"""``render(request, quality, should_stop)`` -> a frame (None: nothing to show, delivered as such); may raise
:class:`Interrupted` (or any exception named in ``interrupted``) when ``should_stop()``."""


class RenderWorker:
    """One thread rendering one browser's newest request: a preview at once, the full frame once still."""

    def __init__(self, render: RenderFn, deliver: Callable[[Any, Any, Quality], None], *,
                 still_after: float = 0.25, on_error: Callable[[BaseException], None] | None = None,
                 interrupted: tuple[type[BaseException], ...] = (), name: str = "render") -> None:
        """``on_error(error)``: a render or delivery failed (the worker keeps serving)."""
        self._render, self._deliver = render, deliver
        self._interrupted = (Interrupted, *interrupted)
        self.still_after = float(still_after)
        self._lock = threading.Lock()
        self._delivered = {"preview": 0, "full": 0}
        self._last_seconds = {"preview": 0.0, "full": 0.0}
        self._n_interrupted = 0
        report = None if on_error is None else (lambda _request, err: on_error(err))
        self._worker: LatestWorker[Any] = LatestWorker(self._frames, on_error=report, name=name)

    def submit(self, request: Any) -> int:
        """Ask for ``request`` to be rendered (an older one not yet rendered is dropped)."""
        return self._worker.submit(request)

    @property
    def stats(self) -> WorkerStats:
        """Counts so far."""
        with self._lock:
            return WorkerStats(delivered=dict(self._delivered), interrupted=self._n_interrupted,
                               last_seconds=dict(self._last_seconds))

    def wait_idle(self, timeout: float) -> bool:
        """Block until every submitted request has been rendered at full quality (or abandoned)."""
        return self._worker.wait(self._worker.generation, timeout)

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread (a frame in flight stops at its next chunk)."""
        self._worker.close(timeout)

    @property
    def alive(self) -> bool:
        """Whether the thread still runs."""
        return self._worker.alive

    def _frames(self, request: Any, should_stop: StopSignal) -> None:
        """The job for one request: the preview, then, still for ``still_after`` seconds, the full frame."""
        if self._attempt(request, "preview", should_stop) and not should_stop.wait(self.still_after):
            self._attempt(request, "full", should_stop)

    def _attempt(self, request: Any, quality: Quality, should_stop: StopSignal) -> bool:
        """Render and deliver; False when interrupted by a newer request or closed."""
        t0 = time.perf_counter()
        try:
            frame = self._render(request, quality, should_stop)
            stopped = should_stop()  # finished, but a newer camera came meanwhile: not worth sending
        except self._interrupted:
            stopped = True
        if stopped:
            with self._lock:
                self._n_interrupted += 1
            return False
        self._deliver(frame, request, quality)
        with self._lock:
            self._delivered[quality] += 1
            self._last_seconds[quality] = time.perf_counter() - t0
        return True
