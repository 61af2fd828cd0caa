"""Latest-wins rendering without a browser: a busy worker skips the cameras that arrived while it rendered,
a newer camera interrupts a frame in flight, the full frame waits for the camera to stay still, errors (in
rendering or in delivering) do not kill the worker. The loop itself is tested in ``test_worker.py``."""

from __future__ import annotations

import threading
import time

from refu_viewer.render_loop import Interrupted, RenderWorker


class Recorder:
    """A render function that records (request, quality) and can be held on an event."""

    def __init__(self, hold: threading.Event | None = None, seconds: float = 0.0):
        self.calls, self.delivered = [], []
        self.hold, self.seconds = hold, seconds
        self.lock = threading.Lock()

    def render(self, request, quality, should_stop):
        with self.lock:
            self.calls.append((request, quality))
        if self.hold is not None:
            self.hold.wait(5.0)
        time.sleep(self.seconds)
        return f"frame {request} {quality}"

    def deliver(self, frame, request, quality):
        with self.lock:
            self.delivered.append((request, quality))


def test_a_busy_worker_renders_the_newest_camera_next_and_the_full_frame_once_still():
    hold = threading.Event()
    rec = Recorder(hold)
    worker = RenderWorker(rec.render, rec.deliver, still_after=0.1)
    try:
        worker.submit(0)
        time.sleep(0.05)  # the worker is now inside render(0)
        for i in range(1, 11):
            worker.submit(i)
        hold.set()
        assert worker.wait_idle(5.0)
        previews = [r for r, q in rec.calls if q == "preview"]
        fulls = [r for r, q in rec.calls if q == "full"]
        # Request 0 was superseded before its full frame; 1..9 were never rendered.
        assert previews == [0, 10] and fulls == [10]
        assert rec.delivered[-1] == (10, "full")
        assert worker.stats.delivered == {"preview": 1, "full": 1} and worker.stats.interrupted == 1
    finally:
        worker.close()
    assert not worker.alive


def test_a_newer_camera_interrupts_a_frame_between_chunks():
    started = threading.Event()
    seen = []

    def render(request, quality, should_stop):
        seen.append((request, quality))
        if request == "slow":
            started.set()
            for _ in range(500):  # "chunks"
                if should_stop():
                    raise Interrupted("superseded")
                time.sleep(0.01)
        return request

    delivered = []
    worker = RenderWorker(render, lambda f, r, q: delivered.append((r, q)), still_after=0.05)
    try:
        worker.submit("slow")
        assert started.wait(2.0)
        t0 = time.monotonic()
        worker.submit("fast")
        assert worker.wait_idle(5.0)
        assert time.monotonic() - t0 < 1.0  # well before the slow frame's 5 s
        assert ("slow", "preview") not in delivered and delivered[-1] == ("fast", "full")
        assert worker.stats.interrupted >= 1
    finally:
        worker.close()


def test_no_full_frame_while_the_camera_keeps_moving():
    rec = Recorder()
    worker = RenderWorker(rec.render, rec.deliver, still_after=0.3)
    try:
        for i in range(8):
            worker.submit(i)
            time.sleep(0.05)
        assert not [c for c in rec.calls if c[1] == "full"]
        assert worker.wait_idle(5.0)
        assert [c for c in rec.calls if c[1] == "full"] == [(7, "full")]
    finally:
        worker.close()


def test_render_errors_are_reported_and_the_worker_keeps_serving():
    errors = []

    def render(request, quality, should_stop):
        if request == "bad":
            raise ValueError("no field")
        return request

    delivered = []
    worker = RenderWorker(render, lambda f, r, q: delivered.append(r), still_after=0.02, on_error=errors.append)
    try:
        worker.submit("bad")
        assert worker.wait_idle(2.0)
        worker.submit("good")
        assert worker.wait_idle(2.0)
        assert [str(e) for e in errors] == ["no field"] and delivered[-1] == "good" and worker.alive
    finally:
        worker.close()


def test_a_failed_delivery_is_reported_and_the_worker_keeps_serving():
    errors, delivered = [], []

    def deliver(frame, request, quality):
        if request == "closed browser":
            raise ConnectionError("socket closed")
        delivered.append((request, quality))

    worker = RenderWorker(lambda r, q, stop: r, deliver, still_after=0.02, on_error=errors.append)
    try:
        worker.submit("closed browser")
        assert worker.wait_idle(2.0)
        worker.submit("open browser")
        assert worker.wait_idle(2.0)
        assert [str(e) for e in errors] == ["socket closed"] and worker.alive
        assert delivered == [("open browser", "preview"), ("open browser", "full")]
    finally:
        worker.close()
