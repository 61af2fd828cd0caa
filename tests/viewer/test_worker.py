"""The viewer's one latest-wins loop (``refu_viewer.worker``): the slot keeps only the newest item, quick
submissions coalesce (the first and the last run, nothing between), a job learns that it was superseded,
an exception in a job is reported and the loop survives, ``close`` joins the thread and nothing runs after."""

from __future__ import annotations

import threading
import time

from refu_viewer.worker import LatestSlot, LatestWorker


def test_latest_slot_keeps_only_the_newest_item():
    slot = LatestSlot()
    for i in range(5):
        slot.put(i)
    assert slot.take(timeout=0.1) == (5, 4)
    assert slot.take(timeout=0.05) is None
    assert slot.wait_newer(5, 0.05) is False
    slot.put("x")
    assert slot.wait_newer(5, 0.05) is True
    slot.close()
    assert slot.take(timeout=0.05) is None and slot.closed


class Held:
    """A job that records what it ran and blocks on ``release`` (so submissions pile up behind it)."""

    def __init__(self):
        self.release, self.started = threading.Event(), threading.Event()
        self.ran, self.stopped = [], []

    def __call__(self, value, should_stop):
        self.started.set()
        self.release.wait(5.0)
        self.ran.append(value)
        self.stopped.append(should_stop())


def test_quick_submissions_run_the_first_and_the_last_only():
    job = Held()
    worker = LatestWorker(job)
    try:
        first = worker.submit("first")
        assert job.started.wait(2.0) and worker.running == "first"
        worker.submit("second")
        last = worker.submit("third")
        assert (first, last) == (1, 3) and worker.generation == 3
        job.release.set()
        assert worker.wait(last, 5.0)
        assert job.ran == ["first", "third"]
        # The first job saw it was superseded; the last one was not.
        assert job.stopped == [True, False] and worker.superseded(first) and not worker.superseded(last)
        assert worker.wait(2, 0.0) and worker.running is None  # the coalesced one counts as done
    finally:
        worker.close()


def test_a_job_that_polls_should_stop_gives_up_when_superseded():
    started, gave_up = threading.Event(), []

    def job(value, should_stop):
        if value == "long":
            started.set()
            gave_up.append(should_stop.wait(5.0))  # woken by the next submission, well before 5 s

    worker = LatestWorker(job)
    try:
        worker.submit("long")
        assert started.wait(2.0)
        t0 = time.monotonic()
        assert worker.wait(worker.submit("short"), 5.0)
        assert gave_up == [True] and time.monotonic() - t0 < 2.0
    finally:
        worker.close()


def test_an_exception_in_a_job_is_reported_and_the_loop_survives():
    errors, ran = [], []

    def job(value, should_stop):
        if value == "bad":
            raise ValueError("no grid")
        ran.append(value)

    worker = LatestWorker(job, on_error=lambda value, err: errors.append((value, str(err))))
    try:
        assert worker.wait(worker.submit("bad"), 2.0)
        assert worker.wait(worker.submit("good"), 2.0)
        assert errors == [("bad", "no grid")] and ran == ["good"] and worker.alive
    finally:
        worker.close()


def test_a_failing_error_report_does_not_end_the_loop_either(capsys):
    def report(value, err):
        raise RuntimeError("the browser went away")

    ran = []
    worker = LatestWorker(lambda v, stop: ran.append(v) if v != "bad" else 1 / 0, on_error=report)
    try:
        assert worker.wait(worker.submit("bad"), 2.0)
        assert worker.wait(worker.submit("good"), 2.0)
        assert ran == ["good"] and worker.alive
    finally:
        worker.close()
    err = capsys.readouterr().err
    assert "ZeroDivisionError" in err and "the browser went away" in err


def test_close_stops_the_job_in_flight_joins_and_runs_nothing_after():
    job = Held()
    worker = LatestWorker(job, name="closing")
    first = worker.submit("running")
    assert job.started.wait(2.0)
    pending = worker.submit("pending")  # waiting behind the running job when close comes
    closer = threading.Thread(target=worker.close)
    closer.start()
    time.sleep(0.1)
    job.release.set()  # the job in flight finishes...
    closer.join(5.0)
    assert not closer.is_alive() and not worker.alive  # ...and close joined the thread
    assert job.ran == ["running"] and job.stopped == [True]  # it saw the close; "pending" never ran
    late = worker.submit("late")
    time.sleep(0.1)
    assert job.ran == ["running"]
    assert worker.wait(first, 0.1) and not worker.wait(pending, 1.0) and not worker.wait(late, 1.0)
