"""The viewer driven from Python (no browser): a reconstruction lands in the scene and the panel, toggles
flip visibility without resending, the threshold slider re-extracts, colour modes resend, errors and
cancellations leave the viewer working, uploads go through the same path."""

from __future__ import annotations

import socket

import pytest
import torch

from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.samples import Sample


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def app(viewer_checkpoint, sample_factory):
    reconstructor = Reconstructor.from_checkpoint(viewer_checkpoint)
    config = ViewerConfig(preview_height=16, full_height=24, cache_resolution=32, grid_resolutions=("32",),
                          grid_resolution="32")
    viewer = ViewerApp(reconstructor, samples=[sample_factory()], port=free_port(), config=config)
    yield viewer
    viewer.close()


@pytest.fixture(scope="module")
def landed(app):
    job = app.submit(app.samples["blob"])
    assert app.jobs.wait(job, 120)
    assert app.current is not None and app.current.number == job.number
    return app


def test_a_reconstruction_fills_the_scene_and_the_panel(landed):
    app, p = landed, landed.panels
    names = app.scene.names()
    for node in ("/meshes/initial", "/meshes/refined", "/meshes/fused", "/meshes/fused_wire", "/body/optimised",
                 "/source_camera"):
        assert node in names
    assert p.progress.value == pytest.approx(100.0) and "reconstructed" in p.status.content
    assert not p.show_mesh["fused"].disabled and p.show_mesh["fused"].value
    assert p.show_body_estimated.disabled  # the body was given: no estimate to show
    assert not p.target_views.visible  # a 2-view checkpoint: no side views to show
    assert "preset test" in p.checkpoint_info.content and "initial: 0 steps" in p.checkpoint_info.content
    assert app.scene.handles["/meshes/fused"].visible and not app.scene.handles["/meshes/initial"].visible


def test_toggles_flip_visibility_without_resending(landed):
    app, p = landed, landed.panels
    before = app.scene.handles["/meshes/initial"]
    p.show_mesh["initial"].value = True
    p.show_wire["fused"].value = True
    p.show_source_camera.value = False
    assert app.scene.handles["/meshes/initial"] is before and before.visible
    assert app.scene.handles["/meshes/fused_wire"].visible and not app.scene.handles["/source_camera"].visible
    p.show_mesh["initial"].value = False
    p.show_wire["fused"].value = False
    p.show_source_camera.value = True
    assert not before.visible


def test_the_threshold_slider_re_extracts_the_shown_meshes(landed):
    app, p = landed, landed.panels
    before = app.current
    old_node = app.scene.handles["/meshes/fused"]
    p.threshold.value = 0.45
    assert app.thresholds.wait(app.thresholds.submit(0.45), 60)
    cur = app.current  # a new record of the same reconstruction; the one read before is untouched
    assert cur is not before and cur.number == before.number and cur.rec is before.rec
    assert before.meshes["fused"].threshold == pytest.approx(0.5)
    assert cur.meshes["fused"].threshold == pytest.approx(0.45)
    assert cur.meshes["initial"].threshold == pytest.approx(0.5)  # hidden: not re-extracted
    assert app.scene.handles["/meshes/fused"] is not old_node
    assert "tau = 0.45" in p.threshold_status.content
    p.show_mesh["initial"].value = True  # shown later: extracted then
    assert app.thresholds.wait(app.thresholds.submit(0.45), 60)
    assert cur.meshes["initial"].threshold == pytest.approx(0.5)
    assert app.current.meshes["initial"].threshold == pytest.approx(0.45)
    p.show_mesh["initial"].value = False


def test_the_record_on_screen_is_read_only_and_stale_updates_are_dropped(landed):
    import dataclasses

    cur = landed.current
    with pytest.raises(dataclasses.FrozenInstanceError):
        cur.meshes = {}
    with pytest.raises(TypeError):
        cur.meshes["fused"] = None
    with pytest.raises(TypeError):
        cur.exact["initial"] = None
    assert cur.histogram is None or not cur.histogram.flags.writeable
    # A change made from a record that is no longer on screen is not swapped in.
    newer = cur.with_meshes({})
    assert landed.state.swap(cur, newer) and landed.current is newer
    assert not landed.state.swap(cur, cur.with_meshes({"fused": cur.meshes["fused"]}))
    assert landed.current is newer
    with pytest.raises(ValueError, match="one reconstruction"):
        landed.state.swap(newer, dataclasses.replace(newer, number=newer.number + 1))
    assert not landed.state.publish(dataclasses.replace(newer, number=newer.number - 1))  # older: not shown
    assert landed.current is newer


def test_colour_modes_resend_the_meshes(landed):
    app, p = landed, landed.panels
    old = app.scene.handles["/meshes/fused"]
    p.colour_mode.value = "gamma"
    assert app.scene.handles["/meshes/fused"] is not old
    p.colour_mode.value = "colour"


def test_errors_and_cancellations_leave_the_viewer_working(landed, sample_factory):
    app = landed
    good = app.current
    bad = Sample(name="empty", image=torch.rand(3, 64, 64), mask=torch.zeros(1, 64, 64), body=sample_factory().body)
    job = app.submit(bad)
    assert app.jobs.wait(job, 60)
    assert "failed" in app.panels.status.content and "mask is empty" in app.panels.status.content
    assert app.current is good
    first = app.submit(sample_factory(name="first"))
    second = app.submit(sample_factory(name="second"))
    assert app.jobs.wait(second, 120)
    assert app.current.name == "second" and app.current.number == second.number > first.number


def test_uploads_reject_bad_body_files_and_reconstruct_images(landed):
    app = landed
    app._stash_upload("body", type("Upload", (), {"content": b"{not json"})())
    assert app.upload("photo.png", b"\x89PNG") is None
    assert "body" not in app._uploads  # consumed by the rejected upload
    job = app.upload("photo.png", b"\x89PNG not really")
    assert job is not None and app.jobs.wait(job, 60)
    assert "photo.png" in app.panels.status.content  # failed to decode: reported, viewer alive
    assert app.jobs.running is None


def _png_bytes() -> bytes:
    """A 64^2 RGBA image whose alpha holds a person-sized box (decodes and frames)."""
    import cv2
    import numpy as np

    img = np.full((64, 64, 4), 255, np.uint8)
    img[..., 3] = 0
    img[8:60, 24:40, 3] = 255
    return cv2.imencode(".png", img)[1].tobytes()


def test_an_smpl_upload_without_model_files_is_reported(landed, tmp_path, monkeypatch):
    import io

    import numpy as np

    monkeypatch.setenv("REFU_SMPL_DIR", str(tmp_path / "no-models"))
    buf = io.BytesIO()
    np.savez(buf, betas=np.zeros(10), global_orient=np.zeros(3), body_pose=np.zeros(63))
    landed._stash_upload("body", type("Upload", (), {"content": buf.getvalue(), "name": "fit.npz"})())
    before = landed.current
    job = landed.upload("photo.png", _png_bytes())
    assert job is not None and landed.jobs.wait(job, 60)
    assert "SMPL" in landed.panels.status.content, landed.panels.status.content
    assert landed.current is before  # the reconstruction on screen stays
    assert landed.jobs.running is None


def test_exports_hold_the_shown_meshes(landed):
    import io
    import zipfile

    import trimesh

    from refu_viewer.scene import meshes_glb, meshes_ply_zip

    meshes = {n: m for n, m in landed.current.meshes.items() if not m.is_empty}
    scene = trimesh.load(io.BytesIO(meshes_glb(meshes, "gamma")), file_type="glb")
    assert len(scene.geometry) == len(meshes)
    names = zipfile.ZipFile(io.BytesIO(meshes_ply_zip(meshes))).namelist()
    assert sorted(names) == sorted(f"{n}.ply" for n in meshes)


class _FakeClient:
    """Records a browser's notifications (what a connected ``ClientHandle`` would show)."""

    client_id = 9001

    def __init__(self):
        self.shown = []

    def add_notification(self, title, body, **kwargs):
        note = type("Note", (), {"title": title, "body": body, "kwargs": kwargs, "removed": False})()
        note.remove = lambda: setattr(note, "removed", True)
        self.shown.append(note)
        return note


def test_error_notifications_replace_each_other_and_close_themselves(landed, monkeypatch):
    client = _FakeClient()
    monkeypatch.setattr(landed.server, "get_clients", lambda: {client.client_id: client})
    for i in range(3):
        landed.notify_error("Upload rejected", f"problem {i}")
    assert [n.removed for n in client.shown] == [True, True, False]  # one on screen: the newest
    assert all(n.kwargs["auto_close_seconds"] == landed.config.error_seconds > 0 for n in client.shown)
    landed._disconnect(client)
    assert client.client_id not in landed._errors


def test_messages_name_the_uploaded_files(landed, tmp_path, monkeypatch):
    client = _FakeClient()
    monkeypatch.setattr(landed.server, "get_clients", lambda: {client.client_id: client})
    job = landed.upload("holiday.png", b"garbage")
    assert landed.jobs.wait(job, 60)
    status, note = landed.panels.status.content, client.shown[-1].body
    assert "holiday.png" in note and "<bytes>" not in note and "<bytes>" not in status, (status, note)
    assert "\n" not in note

    import io

    import numpy as np

    monkeypatch.setenv("REFU_SMPL_DIR", str(tmp_path / "no-models"))
    buf = io.BytesIO()
    np.savez(buf, betas=np.zeros(10), global_orient=np.zeros(3), body_pose=np.zeros(63))
    landed._stash_upload("body", type("Upload", (), {"content": buf.getvalue(), "name": "my_fit.npz"})())
    job = landed.upload("photo.png", _png_bytes())
    assert landed.jobs.wait(job, 60)
    note = client.shown[-1].body
    assert landed._upload_dir not in note and landed._upload_dir not in landed.panels.status.content, note
    assert "SMPL" in note, note
    landed._stash_upload("body", type("Upload", (), {"content": b"garbage", "name": "broken.pkl"})())
    job = landed.upload("photo.png", _png_bytes())
    assert landed.jobs.wait(job, 60)
    note = client.shown[-1].body
    assert "broken.pkl" in note and landed._upload_dir not in note, note


def test_uploading_the_same_file_again_starts_again(landed):
    before = landed.panels.upload_state.content
    first = landed.upload("same.png", _png_bytes())
    first_state = landed.panels.upload_state.content
    second = landed.upload("same.png", _png_bytes())
    assert first is not None and second is not None and second.number > first.number
    assert before != first_state != landed.panels.upload_state.content  # the panel shows a new upload
    assert landed.jobs.wait(second, 120)


def test_new_reconstructions_land_cleanly_while_the_slider_is_dragged(landed, sample_factory, monkeypatch):
    """Threshold swaps race with reconstructions landing: the record on screen ends as the last
    reconstruction with its shown meshes at the last threshold, and nothing failed on the way."""
    import threading
    import time

    app = landed
    errors = []
    monkeypatch.setattr(app, "notify_error", lambda title, body: errors.append((title, body)))
    stop = threading.Event()

    def drag():
        taus = (0.3, 0.35, 0.4, 0.45, 0.55, 0.6, 0.65, 0.7)
        for i in range(100_000):
            if stop.is_set():
                return
            app.panels.threshold.value = taus[i % len(taus)]
            time.sleep(0.01)

    dragging = threading.Thread(target=drag)
    dragging.start()
    try:
        jobs = []
        for k in range(3):
            jobs.append(app.submit(sample_factory(name=f"dragged {k}")))
            time.sleep(0.4 * k)
        assert app.jobs.wait(jobs[-1], 120)
        time.sleep(0.5)  # more threshold swaps onto the last reconstruction
    finally:
        stop.set()
        dragging.join()
    app.panels.threshold.value = 0.42
    assert app.thresholds.wait(app.thresholds.submit(0.42), 60)
    cur = app.current
    assert cur.number == jobs[-1].number and cur.name == "dragged 2"
    shown = [n for n in cur.meshes if app.panels.show_mesh[n].value]
    assert shown and all(cur.meshes[n].threshold == pytest.approx(0.42) for n in shown)
    assert not errors, errors
