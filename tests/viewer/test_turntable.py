"""Turntable export: the orbit's cameras, the fast mesh orbit against its slow twin
(``render_vertex_colours``), videos with the asked frame count and size (MP4 and GIF), new files only, and an
export from the app (mesh and live view) with progress and a download for the browser that asked."""

from __future__ import annotations

import socket

import numpy as np
import pytest
import trimesh

from refu.configs import preset
from refu.extraction.views import render_vertex_colours
from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.turntable import (TurntableOptions, mesh_orbit, new_file, orbit_cameras, video_info,
                                   write_video)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_orbit_turns_the_camera_through_360_degrees():
    cams = orbit_cameras(preset("test").camera, frames=8, size=48)
    assert [round(c.yaw, 6) for c in cams] == [0, 45, 90, 135, 180, 225, 270, 315]
    assert {c.resolution for c in cams} == {48}


def test_the_mesh_orbit_matches_render_vertex_colours():
    mesh = trimesh.creation.box(extents=(0.8, 1.4, 0.4))
    colours = (np.asarray(mesh.vertices) - mesh.vertices.min(0)) / np.ptp(mesh.vertices, axis=0)
    camera = preset("test").camera
    frames = list(mesh_orbit(mesh.vertices, mesh.faces, colours, camera, frames=6, size=40))
    assert len(frames) == 6 and frames[0].shape == (40, 40, 3) and frames[0].dtype == np.uint8
    for k, frame in enumerate(frames):
        slow = render_vertex_colours(mesh.vertices, mesh.faces, colours.astype(np.float32),
                                     camera.with_resolution(40).with_yaw(60.0 * k))
        assert np.abs(frame.astype(int) - (slow * 255 + 0.5).astype(int)).max() <= 1, k
    assert not np.array_equal(frames[0], frames[1])  # it turns


@pytest.mark.parametrize("fmt", ["mp4", "gif"])
def test_videos_hold_every_frame_at_the_size(tmp_path, fmt):
    frames = [np.full((32, 32, 3), 8 * k, np.uint8) for k in range(12)]
    path = write_video(frames, tmp_path / f"t.{fmt}", fps=12, format=fmt)
    assert video_info(path) == (12, 32, 32)


def test_new_files_never_replace_existing_ones(tmp_path):
    mine = tmp_path / "subject_fused_001.mp4"
    mine.write_bytes(b"the user's own")
    a = new_file(tmp_path, "subject/fused", ".mp4")
    b = new_file(tmp_path, "subject/fused", ".mp4")
    assert a.name == "subject_fused_002.mp4" and b.name == "subject_fused_003.mp4"
    assert mine.read_bytes() == b"the user's own"
    with pytest.raises(ValueError):
        TurntableOptions(frames=0)


class _Client:
    """Stands in for a Viser client: records notifications and downloads."""

    def __init__(self):
        self.downloads, self.notes = [], []

    def add_notification(self, title, body, **kwargs):
        note = _Note(title, body)
        self.notes.append(note)
        return note

    def send_file_download(self, name, content, *args, **kwargs):
        self.downloads.append((name, content))


class _Note:
    def __init__(self, title, body):
        self.title, self.body, self.removed, self.bodies = title, body, False, [body]

    def __setattr__(self, key, value):
        super().__setattr__(key, value)
        if key == "body" and hasattr(self, "bodies"):
            self.bodies.append(value)

    def remove(self):
        self.removed = True


def test_the_app_exports_a_turntable_of_a_mesh_and_of_the_live_view(viewer_checkpoint, sample_factory, tmp_path):
    config = ViewerConfig(preview_height=16, full_height=24, cache_resolution=32, grid_resolutions=("32",),
                          grid_resolution="32")
    app = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint), samples=[sample_factory()], port=free_port(),
                    config=config)
    app.turntable.out_dir = tmp_path
    try:
        job = app.submit(app.samples["blob"])
        assert app.jobs.wait(job, 120)
        t = app.turntable.panel
        t.size.value, t.frames.value, t.format.value, t.mesh.value = "256", 12, "gif", "fused"
        client = _Client()
        generation = app.export_turntable(client)
        assert app.turntable.wait(generation, 120)
        path = app.turntable.last_path
        assert path is not None and path.parent == tmp_path and path.suffix == ".gif"
        assert video_info(path) == (12, 256, 256)
        assert client.downloads == [(path.name, path.read_bytes())]
        note = client.notes[0]
        assert note.removed and note.bodies[-1] == "rendering 12 / 12 frames"
        assert t.progress.value == pytest.approx(100.0) and "12 frames at 256x256" in t.status.content

        t.source.value, t.format.value, t.size.value = "live", "mp4", "256"
        generation = app.export_turntable(None)  # no browser: the file is only written
        assert app.turntable.wait(generation, 120)
        live = app.turntable.last_path
        assert live != path and video_info(live) == (12, 256, 256)
    finally:
        app.close()
