"""The grid-guided exact renderer: with nothing to skip it is its fixed-step twin; skipping the cells the
grid calls empty and stopping opaque rays lose at most what they promise; it agrees with the exact volume
renderer on a sharp analytic sphere for a fraction of the queries; an empty grid renders the background;
the back view through it matches the exact one; argument errors."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from refu.cameras import Camera
from refu.extraction.grid import evaluate_coarse_to_fine, evaluate_dense
from refu.refine.warp import render_back_view
from refu.rendering.guided import (OccupancyGuide, guide_from_grid, render_rays_guided, render_rays_reference)
from refu.rendering.volume import VolumeRendererConfig, render_image

FAST = settings(max_examples=6, deadline=None, derandomize=True)
KEYS = ("rgb_composited", "gamma", "uv_source")
WHITE = (1.0, 1.0, 1.0)


class Blobs:
    """Two soft balls with a gap between them, alpha exactly 0 below 0.02 (so "empty" is empty); counts the
    points it is asked about."""

    def __init__(self, sharpness: float = 1.0):
        self.count, self.sharpness = 0, sharpness

    def __call__(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        self.count += points.shape[0] * points.shape[1]
        a = (points - points.new_tensor([-0.45, 0.2, 0.1])).norm(dim=-1)
        b = (points - points.new_tensor([0.4, -0.3, -0.2])).norm(dim=-1)
        alpha = torch.maximum(torch.sigmoid((0.3 - a) / (0.03 / self.sharpness)),
                              torch.sigmoid((0.25 - b) / (0.06 / self.sharpness)))
        alpha = torch.where(alpha > 0.02, alpha, torch.zeros_like(alpha))
        return {"alpha": alpha, "rgb_composited": 0.5 + 0.5 * torch.cos(4.0 * points),
                "gamma": torch.sigmoid(points[..., :1] * 3.0), "uv_source": points[..., :2]}


def rays(camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    o, d = camera.rays()
    return torch.as_tensor(o).reshape(-1, 3).float(), torch.as_tensor(d).reshape(-1, 3).float()


@pytest.fixture(scope="module")
def blobs_guide() -> OccupancyGuide:
    return guide_from_grid(evaluate_dense(Blobs(), 64), resolution=32, eps=0.01)


def everything_occupied(resolution: int = 8) -> OccupancyGuide:
    """A guide that skips nothing."""
    return OccupancyGuide(distance=torch.zeros((resolution,) * 3, dtype=torch.uint8),
                          bounds=torch.tensor([[-1.0] * 3, [1.0] * 3]))


@FAST
@given(yaw=st.floats(-180.0, 180.0), pitch=st.floats(-80.0, 80.0), orthographic=st.booleans(),
       n_samples=st.sampled_from([37, 64, 128]))
def test_nothing_to_skip_is_the_fixed_step_twin_and_skipping_loses_at_most_eps(blobs_guide, yaw, pitch,
                                                                                orthographic, n_samples):
    camera = Camera(model="orthographic" if orthographic else "perspective", yaw=yaw, pitch=pitch, resolution=20)
    o, d = rays(camera)
    opts = dict(n_samples=n_samples, values=KEYS, background=WHITE, background_keys=("rgb_composited",))
    twin = render_rays_reference(Blobs(), o, d, **opts)
    full = render_rays_guided(Blobs(), everything_occupied(), o, d, early_stop=0.0, **opts)
    for key in KEYS:
        assert torch.allclose(full.values[key], twin.values[key], atol=1e-5), key
    assert torch.allclose(full.acc, twin.acc, atol=1e-5)
    # The grid's guide skips samples whose interpolated grid alpha is at most eps: a few, each of alpha
    # below ~0.05 (the field's own cut is 0.02), and the early stop drops at most 1e-3 of each ray. That is
    # up to ~0.15 at a silhouette pixel that grazes a ball's faint rim, and little on average.
    guided = render_rays_guided(Blobs(), blobs_guide, o, d, **opts)
    for key in KEYS:
        assert float((guided.values[key] - twin.values[key]).abs().max()) < 0.15, key
        assert float((guided.values[key] - twin.values[key]).abs().mean()) < 0.005, key
    assert float((guided.acc - twin.acc).abs().max()) < 0.2
    assert float((guided.acc - twin.acc).abs().mean()) < 0.005
    solid = twin.acc > 0.5
    assert torch.allclose(guided.depth[solid], twin.depth[solid], atol=0.02)


def test_early_stop_drops_at_most_its_fraction(blobs_guide):
    o, d = rays(Camera(yaw=30.0, resolution=24))
    opts = dict(values=KEYS, n_samples=96)
    never = render_rays_guided(Blobs(), blobs_guide, o, d, early_stop=0.0, **opts)
    stopped = render_rays_guided(Blobs(), blobs_guide, o, d, early_stop=1e-2, **opts)
    assert stopped.num_queries < never.num_queries
    assert float((stopped.acc - never.acc).abs().max()) <= 1e-2 + 1e-6
    for key in KEYS:
        assert float((stopped.values[key] - never.values[key]).abs().max()) <= 1e-2 * 1.0 + 1e-5, key


def test_agrees_with_the_exact_renderer_on_a_sharp_field_for_a_fraction_of_the_queries():
    field = Blobs(sharpness=4.0)
    grid = evaluate_coarse_to_fine(field, resolution=64, coarse=16)
    guide = guide_from_grid(grid, resolution=32)
    camera = Camera(yaw=180.0, resolution=48)
    exact_field = Blobs(sharpness=4.0)
    exact = render_image(exact_field, camera, config=VolumeRendererConfig.paper().deterministic(), values=KEYS)
    o, d = rays(camera)
    guided = render_rays_guided(field, guide, o, d, values=KEYS, background=WHITE,
                                background_keys=("rgb_composited",))
    mask_exact, mask_guided = exact.acc.reshape(-1) > 0.5, guided.acc > 0.5
    assert float((mask_exact != mask_guided).float().mean()) < 0.02  # silhouette pixels only
    both = mask_exact & mask_guided
    rgb_exact = exact.values["rgb_composited"].reshape(3, -1).T
    assert float((guided.values["rgb_composited"][both] - rgb_exact[both]).abs().mean()) < 0.02
    assert guided.num_queries * 4 < exact_field.count  # the exact one queries all 48 samples of every ray


def test_an_empty_grid_renders_the_background_for_one_query():
    def empty(points):
        return {"alpha": torch.zeros(points.shape[:-1]), "rgb_composited": torch.zeros_like(points)}

    guide = guide_from_grid(evaluate_dense(empty, 16), resolution=8)
    assert guide.bounds is None
    o, d = rays(Camera(resolution=8))
    out = render_rays_guided(empty, guide, o, d, background=WHITE, background_keys=("rgb_composited",))
    assert out.num_queries == 1
    assert torch.equal(out.acc, torch.zeros(64)) and torch.equal(out.depth, torch.zeros(64))
    assert torch.equal(out.values["rgb_composited"], torch.ones(64, 3))


def test_the_guided_back_view_matches_the_exact_one():
    field = Blobs(sharpness=4.0)
    source = Camera(resolution=40)
    config = VolumeRendererConfig.demo().deterministic()
    guide = guide_from_grid(evaluate_coarse_to_fine(field, resolution=64, coarse=16), resolution=32)
    exact = render_back_view(field, source, config=config)
    guided = render_back_view(field, source, config=config, guide=guide)
    assert guided.coarse_back.shape == exact.coarse_back.shape == (1, 3, 40, 40)
    assert float((guided.mask != exact.mask).float().mean()) < 0.02
    both = (guided.mask > 0.5) & (exact.mask > 0.5)
    assert float((guided.warp - exact.warp).abs()[both.expand_as(exact.warp)].mean()) < 0.01
    assert float((guided.coarse_back - exact.coarse_back).abs().mean()) < 0.02
    with pytest.raises(ValueError, match="footprint or guide"):
        render_back_view(field, source, config=config, guide=guide, footprint=exact.mask > 0.5)
    with pytest.raises(ValueError, match="one subject"):
        render_back_view(field, [source, source], config=config, guide=guide)


def test_argument_errors(blobs_guide):
    o, d = rays(Camera(resolution=4))
    with pytest.raises(ValueError, match="n_samples"):
        render_rays_guided(Blobs(), blobs_guide, o, d, n_samples=0)
    with pytest.raises(ValueError, match="early_stop"):
        render_rays_guided(Blobs(), blobs_guide, o, d, early_stop=1.0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        render_rays_guided(Blobs(), blobs_guide, o[None], d[None])
    with pytest.raises(ValueError, match="divisor"):
        guide_from_grid(evaluate_dense(Blobs(), 16), resolution=6)
    with pytest.raises(ValueError, match="uint8"):
        OccupancyGuide(distance=torch.zeros(4, 4, 4), bounds=None)
