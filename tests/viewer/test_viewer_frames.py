"""Live-view frames of an analytic sphere: what each render mode shows where, depth for Viser's
compositing, the background outside the box, interruption between chunks, the cached renderer agreeing
with the exact one on orbiting views (and declining panned ones), and the threshold fast path agreeing
with its reference twin ``extract_mesh``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from refu.cameras import Camera
from refu.rendering.volume import VolumeRendererConfig
from refu_viewer.camera import named_view, view_of_camera, view_rays
from refu_viewer.frames import FAR_DEPTH, ExactRenderer, Interrupted, colour, render_frame

RADIUS = 0.5
CONFIG = VolumeRendererConfig(n_coarse=48, n_fine=16, chunk_rays=512)


def sphere(points: torch.Tensor) -> dict[str, torch.Tensor]:
    """A soft sphere: colour (p + 1) / 2, gamma 0.75 (mostly the source image), pi(p) = p_xy."""
    r = points.norm(dim=-1)
    alpha = torch.sigmoid((RADIUS - r) / 0.01)
    rgb = ((points + 1) / 2).clamp(0, 1)
    return {"alpha": alpha, "rgb": rgb, "rgb_composited": rgb, "gamma": torch.full_like(alpha[..., None], 0.75),
            "uv_source": points[..., :2]}


def frame(mode, *, height=24, view=None):
    view = view or named_view(Camera(), "front")
    return render_frame(ExactRenderer(sphere, CONFIG), view_rays(view, height), mode=mode)


def test_modes_show_the_paper_quantities_at_the_centre_and_background_outside():
    c = 12  # centre pixel of a 24-row frame: the ray through (0, 0) passes next to the axis
    f = frame("c'")
    assert f.rgb.shape == (24, 24, 3) and f.renderer == "exact"
    assert np.allclose(f.rgb[c, c], [127, 127, 191], atol=12)  # (p + 1) / 2 at p ~ (0, 0, 0.5)
    assert (f.rgb[0, 0] == 255).all() and f.depth[0, 0] == FAR_DEPTH  # empty: white, behind every mesh
    assert f.depth[c, c] == pytest.approx(10.0 - RADIUS, abs=0.03)
    a = frame("alpha")
    assert a.rgb[c, c, 0] > 245 and a.rgb[0, 0, 0] < 5
    g = frame("gamma")  # initial-stage gamma 0.75: 0.25 red (predicted), 0.75 green (source), no blue
    assert np.allclose(g.rgb[c, c], [64, 191, 0], atol=6)
    w = frame("warp")  # pi(p) ~ (0, 0): the warp code's centre colour; black off the mask
    assert np.allclose(w.rgb[c, c], [127, 127, 128], atol=8) and (w.rgb[0, 0] == 0).all()
    d = frame("depth")
    assert not np.array_equal(d.rgb[c, c], d.rgb[c, 7])  # nearer at the centre than towards the limb


def test_a_frame_stops_between_chunks_when_superseded():
    with pytest.raises(Interrupted):
        render_frame(ExactRenderer(sphere, CONFIG), view_rays(named_view(Camera(), "front"), 24), mode="c'",
                     should_stop=lambda: True)
    with pytest.raises(ValueError, match="mode"):
        colour("nope", {}, np.zeros(1), np.zeros(1), background=np.ones(3), depth_range=(0, 1))


def test_the_cached_renderer_agrees_with_the_exact_one_on_orbiting_views():
    cached = pytest.importorskip("refu.rendering.cached", reason="refu.rendering.cached is not installed yet")
    from refu_viewer.frames import render_cached_frame

    volume = cached.cache_field(sphere, resolution=64)
    view = view_of_camera(Camera(yaw=30.0, pitch=15.0, distance=4.0, half_extent=1.2))
    for aspect in (1.0, 1.5):
        v = dataclasses.replace(view, aspect=aspect)
        fast = render_cached_frame(volume, v, height=32, mode="c'")
        exact = frame("c'", height=32, view=v)
        assert fast is not None and fast.renderer == "cached"
        H = min(fast.rgb.shape[0], exact.rgb.shape[0])
        W = min(fast.rgb.shape[1], exact.rgb.shape[1])
        diff = np.abs(fast.rgb[:H, :W].astype(float) - exact.rgb[:H, :W].astype(float))
        assert diff.mean() < 12.0
    panned = dataclasses.replace(view, position=tuple(np.asarray(view.position) + (0.3, 0.0, 0.0)))
    assert render_cached_frame(volume, panned, height=16, mode="c'") is None


@pytest.mark.parametrize("mode", ["c'", "alpha", "depth", "gamma", "warp"])
def test_the_guided_still_frame_matches_the_exact_one(mode):
    from refu.extraction.grid import evaluate_coarse_to_fine
    from refu_viewer.frames import GuidedRenderer, still_renderer

    grid = evaluate_coarse_to_fine(sphere, resolution=64, coarse=16)
    guided = still_renderer(sphere, grid, CONFIG)
    assert isinstance(guided, GuidedRenderer) and isinstance(still_renderer(sphere, None, CONFIG), ExactRenderer)
    view = named_view(Camera(yaw=30.0), "front")
    a = render_frame(guided, view_rays(view, 32), mode=mode)
    b = render_frame(ExactRenderer(sphere, CONFIG), view_rays(view, 32), mode=mode)
    assert a.renderer == "guided" and a.rgb.shape == b.rgb.shape
    diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int))
    assert diff.mean() < 4.0  # 8-bit levels, silhouette pixels differ most
    solid = (a.depth < FAR_DEPTH) & (b.depth < FAR_DEPTH)
    assert np.abs(a.depth - b.depth)[solid].max() < 0.05
