"""``refu-view`` start-up errors: no bundled demo checkpoint says how to pass one, a missing or wrong
checkpoint and misplaced options exit with a message (status 2) before any server starts."""

from __future__ import annotations

import pytest

from refu_viewer import cli


def test_without_a_bundled_checkpoint_it_says_how_to_pass_one(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(cli, "DEMO_CHECKPOINT", tmp_path / "demo.safetensors")
    assert cli.main([]) == 2
    assert "--ckpt" in capsys.readouterr().err


def test_bad_checkpoints_and_options_are_messages(tmp_path, capsys, viewer_checkpoint):
    assert cli.main(["--ckpt", str(tmp_path / "nope.safetensors")]) == 2
    assert "no such file" in capsys.readouterr().err
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint")
    assert cli.main(["--ckpt", str(junk)]) == 2
    assert "refu-view:" in capsys.readouterr().err
    assert cli.main(["--ckpt", str(viewer_checkpoint), "--mask", str(junk)]) == 2
    assert "--mask and --body go with --image" in capsys.readouterr().err
    assert cli.main(["--ckpt", str(viewer_checkpoint), "--image", str(tmp_path / "missing.png")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    for option in ("--ckpt", "--image", "--mask", "--body", "--data", "--host", "--port"):
        assert option in out


def test_no_arguments_serves_the_bundled_checkpoint_and_starts_on_the_first_bundled_sample(monkeypatch, capsys):
    """``refu-view`` alone: the bundled demo checkpoint, the bundled samples offered, the first one submitted,
    the served URL printed (the app is replaced by a recorder so no server or reconstruction runs)."""
    import refu_viewer.app as app_module

    seen = {}

    class Recorder:
        def __init__(self, reconstructor, *, samples, host, port, config, **access):
            seen.update(reconstructor=reconstructor, samples=samples, host=host, access=access)
            self.port, self.url = port, f"http://{host}:{port}"

        def url_for(self, host):
            return f"http://{host}:{self.port}"

        def submit(self, sample):
            seen["submitted"] = sample

        def close(self):
            seen["closed"] = True

    def interrupt(_seconds):
        raise KeyboardInterrupt

    monkeypatch.setattr(app_module, "ViewerApp", Recorder)
    monkeypatch.setattr(cli.time, "sleep", interrupt)
    assert cli.main([]) == 0
    assert seen["reconstructor"].checkpoint.path.resolve() == cli.DEMO_CHECKPOINT.resolve()
    assert seen["host"] == "127.0.0.1" and seen["closed"]
    names = [s.name for s in seen["samples"]]
    assert len(names) >= 3 and seen["submitted"].name == names[0]
    assert "http://127.0.0.1:8080" in capsys.readouterr().out


def test_every_host_but_loopback_warns():
    for host in ("0.0.0.0", "::", "", "192.168.1.20", "10.0.0.1", "myhost.lan", "[::]"):
        assert "WARNING" in cli.exposure_warning(host), host
    for host in ("127.0.0.1", "127.0.1.1", "localhost", "::1", "[::1]"):
        assert cli.exposure_warning(host) is None, host


def _start_viewer(viewer_checkpoint, tmp_path):
    """``python -m refu_viewer --no-start`` with its temporary files under ``tmp_path``: (the process, its line
    saying where it serves), once it serves."""
    import os
    import subprocess
    import sys
    import time

    from refu_viewer.snapshot import free_port

    env = {**os.environ, "TMPDIR": str(tmp_path), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "refu_viewer", "--ckpt", str(viewer_checkpoint), "--no-start",
                             "--port", str(free_port())], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    deadline = time.monotonic() + 120
    line = ""
    while " at http://" not in line and time.monotonic() < deadline and proc.poll() is None:
        line = proc.stdout.readline()
    if " at http://" not in line:
        proc.kill()
        raise AssertionError("refu-view did not start")
    return proc, line


def test_sigterm_removes_the_uploads_folder(viewer_checkpoint, tmp_path):
    """``refu-view`` stopped with SIGTERM (as service managers and ``kill`` do) removes its uploads folder,
    an uploaded SMPL pickle in it included, and exits 0."""
    import signal
    import subprocess
    import time

    proc, line = _start_viewer(viewer_checkpoint, tmp_path)
    try:
        folders = list(tmp_path.glob("refu-view-uploads-*"))
        assert len(folders) == 1
        (folders[0] / "body-upload.pkl").write_bytes(b"an uploaded fit")
        proc.send_signal(signal.SIGTERM)
        try:  # communicate, not wait: the viewer must never block on a full stdout pipe nobody reads
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # the viewer prints every thread's stack: say where it hangs
            time.sleep(2)
            proc.kill()
            out, _ = proc.communicate()
            raise AssertionError(f"refu-view did not stop within 60 s of SIGTERM; its output:\n{out[-20000:]}")
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not folders[0].exists()


def test_sigusr1_prints_the_threads_and_the_viewer_keeps_serving(viewer_checkpoint, tmp_path):
    """``kill -USR1`` on a viewer that seems stuck prints every thread's stack to stderr; the viewer goes on
    serving and still stops cleanly on SIGTERM afterwards."""
    import signal
    import time
    import urllib.request

    proc, line = _start_viewer(viewer_checkpoint, tmp_path)
    try:
        url = line.split(" at ", 1)[1].split()[0]
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        assert proc.poll() is None, "SIGUSR1 stopped the viewer"
        with urllib.request.urlopen(url, timeout=30) as response:
            assert response.status == 200
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "Thread 0x" in out and "(most recent call first)" in out and "in main" in out


@pytest.mark.parametrize("closed", [True, False])
def test_the_stop_watchdog_ends_a_process_that_a_thread_holds_open(tmp_path, closed):
    """Once stopping begins, a thread that would keep the interpreter from exiting (here a non-daemon thread
    that never ends) cannot keep the viewer alive: after the grace the watchdog prints the threads' stacks,
    removes the uploads folder and ends the process, 0 if the app had closed, else 1."""
    import subprocess
    import sys

    uploads = tmp_path / "refu-view-uploads-x"
    uploads.mkdir()
    (uploads / "body-upload.pkl").write_bytes(b"an uploaded fit")
    script = (
        "import threading, time\n"
        "from refu_viewer import cli\n"
        "closed = threading.Event()\n"
        f"{'closed.set()' if closed else ''}\n"
        f"cli._exit_watchdog(1.0, closed, {str(uploads)!r})\n"
        "threading.Thread(target=lambda: time.sleep(3600), name='stuck-library-thread').start()\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == (0 if closed else 1), proc.stderr
    assert "stopping took over 1 s" in proc.stderr
    assert "(most recent call first)" in proc.stderr and "in <lambda>" in proc.stderr  # the stuck thread's stack
    assert not uploads.exists()
