"""The viewer's one background loop: the newest request wins, one thread works, stop is clean.

A callback (Viser's thread pool, a slider dragged every 50 ms) never works itself: it puts its request into
a :class:`LatestSlot`, a one-item mailbox that keeps only the newest item and numbers every item put (its
*generation*). :class:`LatestWorker` is one thread taking from such a slot: requests put while a job runs
replace each other, so the job after the running one sees only the last (three quick submissions run at
most the first and the last). A job is told, through its :class:`StopSignal`, once a newer request was put or
the worker was closed, so a long job (a reconstruction, a frame) can give up at its next boundary. An exception in a job
is reported to ``on_error`` (or printed) and the loop goes on with the next request. :meth:`LatestWorker.close`
stops taking work (nothing put before or after it runs any more, beyond the job in flight) and joins the thread.

The threshold slider, the reconstructions (:class:`refu_viewer.jobs.ReconstructionJobs`) and each
browser's live view (:class:`refu_viewer.render_loop.RenderWorker`: a preview at once, the full frame once
the camera has been still for a while, ``StopSignal.wait``) each run on one :class:`LatestWorker`.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """A one-item mailbox: ``put`` replaces whatever was waiting; ``take`` waits for an item."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has_item = False
        self._generation = 0
        self._closed = False

    @property
    def generation(self) -> int:
        """How many items were ever put (the newest item's number)."""
        with self._cond:
            return self._generation

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        with self._cond:
            return self._closed

    def put(self, item: T) -> int:
        """Offer ``item`` (dropping any older one still waiting); returns its generation."""
        with self._cond:
            self._item, self._has_item = item, True
            self._generation += 1
            self._cond.notify_all()
            return self._generation

    def take(self, timeout: float | None = None) -> tuple[int, T] | None:
        """The newest waiting item and its generation, removed from the slot; None on timeout or close."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._has_item and not self._closed:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            if self._closed:
                return None
            item, self._item, self._has_item = self._item, None, False
            return self._generation, item

    def wait_newer(self, generation: int, timeout: float) -> bool:
        """Wait up to ``timeout`` s for an item newer than ``generation``; True if one came (or closed)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._generation == generation and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def close(self) -> None:
        """Wake every waiter; later ``take`` calls return None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class StopSignal:
    """What a job is handed for its request: call it to ask whether the request is superseded (a newer one
    was submitted, or the worker closed); :meth:`wait` waits for that."""

    def __init__(self, slot: LatestSlot, generation: int) -> None:
        self._slot, self.generation = slot, generation

    def __call__(self) -> bool:
        """True once a newer request was submitted or the worker closed."""
        return self._slot.generation != self.generation or self._slot.closed

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the request to be superseded; True if it was."""
        return self._slot.wait_newer(self.generation, timeout)


JobFn = Callable[[T, StopSignal], None]
"""``job(request, should_stop)``: does the work for ``request``; it may poll ``should_stop()`` and return early."""


class LatestWorker(Generic[T]):
    """One thread running ``job(request, should_stop)`` for the newest submitted request only
    (``should_stop``: a :class:`StopSignal`)."""

    def __init__(self, job: JobFn[T], *, on_error: Callable[[T, BaseException], None] | None = None,
                 name: str = "worker") -> None:
        """``on_error(request, error)``: called on the worker thread when ``job`` raises (None: the traceback
        is printed to stderr); the worker then goes on with the next request."""
        self._job, self._on_error = job, on_error
        self._slot: LatestSlot[T] = LatestSlot()
        self._done = threading.Condition()
        self._finished = 0  # the newest generation done (run, failed or coalesced away)
        self._running: T | None = None
        self._stopped = False  # the loop has ended: nothing more will run
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, request: T) -> int:
        """Ask for ``job(request)`` (replacing a request still waiting); returns the request's generation, 1, 2...
        After :meth:`close` the request is never run."""
        return self._slot.put(request)

    @property
    def generation(self) -> int:
        """The newest request's generation (0 before the first)."""
        return self._slot.generation

    def superseded(self, generation: int) -> bool:
        """Whether a request newer than ``generation`` was submitted or the worker was closed."""
        return StopSignal(self._slot, generation)()

    @property
    def running(self) -> T | None:
        """The request whose job runs now, if any."""
        with self._done:
            return self._running

    @property
    def alive(self) -> bool:
        """Whether the thread still runs."""
        return self._thread.is_alive()

    def wait(self, generation: int, timeout: float) -> bool:
        """Block until the request ``generation`` (or a newer one, which replaces it) is done; False on timeout
        or when the worker was closed before it ran."""
        deadline = time.monotonic() + timeout
        with self._done:
            while self._finished < generation:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stopped:
                    return False
                self._done.wait(remaining)
            return True

    def close(self, timeout: float = 5.0) -> None:
        """Stop: no further job starts; a job in flight sees ``should_stop()`` and is waited for up to
        ``timeout`` s."""
        self._slot.close()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            taken = self._slot.take(timeout=None)
            if taken is None:  # closed
                with self._done:
                    self._stopped = True
                    self._done.notify_all()
                return
            generation, request = taken
            with self._done:
                self._running = request
            try:
                self._job(request, StopSignal(self._slot, generation))
            except Exception as err:  # noqa: BLE001 - report it and keep serving later requests
                self._report(request, err)
            finally:
                with self._done:
                    self._running = None
                    self._finished = max(self._finished, generation)
                    self._done.notify_all()

    def _report(self, request: T, err: BaseException) -> None:
        if self._on_error is not None:
            try:
                self._on_error(request, err)
                return
            except Exception:  # noqa: BLE001 - a failing report must not end the loop either
                traceback.print_exc(file=sys.stderr)
        traceback.print_exception(err, file=sys.stderr)
