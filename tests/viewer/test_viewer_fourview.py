"""The viewer with a 4-view checkpoint (supplementary C.2): the Warp folder shows the coarse and refined right,
back and left views, the 2-view default hides that picture, and the live gamma mode reads T + 2 gammas."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from refu.configs import preset
from refu.pipeline import Reconstructor
from refu.training.target_views import preset_with_views
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.frames import colour
from refu_viewer.panels import TARGET_ORDER, target_view_grid
from viewer_checkpoints import untrained_checkpoint


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def four_checkpoint(tmp_path_factory):
    """An untrained test-preset checkpoint whose fusion field takes the back, left and right views."""
    return untrained_checkpoint(tmp_path_factory.mktemp("four") / "four.safetensors",
                                preset_with_views(preset("test"), 4))


@pytest.fixture(scope="module")
def landed(four_checkpoint, sample_factory):
    reconstructor = Reconstructor.from_checkpoint(four_checkpoint)
    assert reconstructor.target_views() == 3
    config = ViewerConfig(preview_height=16, full_height=24, cache_resolution=32, grid_resolutions=("32",),
                          grid_resolution="32")
    app = ViewerApp(reconstructor, samples=[sample_factory()], port=free_port(), config=config)
    try:
        job = app.submit(app.samples["blob"])
        assert app.jobs.wait(job, 180)
        assert app.current is not None and app.current.number == job.number
        yield app
    finally:
        app.close()


def test_the_warp_folder_shows_every_target_view_coarse_and_refined(landed):
    rec, p = landed.current.rec, landed.panels
    assert [v.name for v in rec.target_views] == ["back", "left", "right"]
    assert p.target_views.visible
    grid = np.asarray(p.target_views.image)
    tile = 128
    assert grid.shape == (2 * (tile + 14), 3 * tile, 3)
    # Each column is its own view: the right view's coarse render is not the left one's (tiles below the caption).
    cells = {name: grid[14:14 + tile, k * tile:(k + 1) * tile] for k, name in enumerate(TARGET_ORDER)}
    assert not np.array_equal(cells["right"], cells["left"])
    assert np.array_equal(grid, target_view_grid(rec.target_views))


def test_a_view_the_reconstruction_lacks_is_an_absent_tile(landed):
    rec = landed.current.rec
    only_back = target_view_grid([v for v in rec.target_views if v.name == "back"], tile=32)
    assert only_back.shape == (2 * (32 + 14), 96, 3)
    grey = only_back[14:46, 0:32]  # the right view's coarse tile
    assert (grey == 235).all() and not (only_back[14:46, 32:64] == 235).all()


def test_the_live_gamma_mode_reads_the_four_view_gammas():
    # 5 gammas (source, back, left, right, predicted): green = source, blue = the target views' sum, red = predicted.
    g = np.array([[0.5, 0.1, 0.1, 0.1, 0.2]], np.float32)
    out = colour("gamma", {"gamma": g}, np.ones(1, np.float32), np.zeros(1, np.float32),
                 background=np.ones(3, np.float32), depth_range=(0.0, 1.0))
    np.testing.assert_allclose(out, [[0.2, 0.5, 0.3]], atol=1e-6)
    with pytest.raises(ValueError, match="4-view"):
        colour("gamma", {"gamma": g[:, :2]}, np.ones(1, np.float32), np.zeros(1, np.float32),
               background=np.ones(3, np.float32), depth_range=(0.0, 1.0))
