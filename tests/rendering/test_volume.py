"""The volume renderer against its loop twin, analytic scenes (opaque slab, empty box, sphere) and autograd."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from refu.cameras import Camera
from refu.rendering.samplers import RaySamples, stratified_samples
from refu.rendering.volume import (VolumeRendererConfig, render_image, render_rays, render_rays_loop)

FAST = settings(max_examples=25, deadline=None, derandomize=True)
GREEN = (0.1, 0.9, 0.2)
RED = (0.8, 0.1, 0.1)


def soft_sphere(r0: float = 0.6, s: float = 0.05):
    """alpha = sigmoid((r0 - |p|) / s), a smooth colour, and the 2-channel value pi(p) = p_xy."""
    def query(points: torch.Tensor) -> dict[str, torch.Tensor]:
        r = points.norm(dim=-1)
        return {"alpha": torch.sigmoid((r0 - r) / s), "rgb": 0.5 + 0.5 * torch.sin(3.0 * points),
                "uv_source": points[..., :2]}
    return query


def random_rays(seed: int, n: int, dtype=torch.float32):
    """Rays from around z = 3 towards the box, with their box interval; the last one misses the box."""
    g = torch.Generator().manual_seed(seed)
    o = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64) + 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    d = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64) + 0.25 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    o[-1], d[-1] = torch.tensor([0.0, 3.0, 3.0]), torch.tensor([0.0, 1.0, 0.0])
    d = d / d.norm(dim=-1, keepdim=True)
    near, far = Camera().box_interval(o.numpy(), d.numpy())
    return tuple(torch.as_tensor(a, dtype=dtype) for a in (o, d, near, far))


@pytest.mark.parametrize("perturb", [False, True])
def test_batched_renderer_agrees_with_the_loop_twin(perturb):
    config = replace(VolumeRendererConfig.test(), perturb=perturb, chunk_rays=16)
    o, d, near, far = random_rays(0, 40)
    assert far[-1] == near[-1]
    keys = ("rgb", "uv_source")
    fast = render_rays(soft_sphere(), o, d, near, far, config=config, values=keys,
                       generator=torch.Generator().manual_seed(5))
    slow = render_rays_loop(soft_sphere(), o, d, near, far, config=config, values=keys,
                            generator=torch.Generator().manual_seed(5))
    for a, b in ((fast.fine, slow.fine), (fast.coarse, slow.coarse)):
        for k in keys:
            assert a.values[k].shape == (40, 3 if k == "rgb" else 2)
            assert torch.allclose(a.values[k], b.values[k], atol=1e-5), k
        assert torch.allclose(a.acc, b.acc, atol=1e-5)
        assert torch.allclose(a.depth, b.depth, atol=1e-5)
    assert 0.5 < fast.acc.max() <= 1 + 1e-6 and fast.acc[-1] == 0  # the scene is hit, the stray ray is empty
    assert not torch.allclose(fast.fine.depth, fast.coarse.depth)  # the fine pass does something


def test_result_does_not_depend_on_the_chunk_size():
    o, d, near, far = random_rays(1, 37)
    renders = [render_rays(soft_sphere(), o, d, near, far, values=("rgb", "uv_source"),
                           config=replace(VolumeRendererConfig.test(), chunk_rays=c),
                           generator=torch.Generator().manual_seed(2)) for c in (5, 1000)]
    for k in ("rgb", "uv_source"):
        assert torch.allclose(renders[0].values[k], renders[1].values[k], atol=1e-6)
    assert torch.allclose(renders[0].depth, renders[1].depth, atol=1e-5)


def slab(z0: float):
    """Opaque (alpha = 1, green) where z <= z0, empty (alpha = 0, red) in front."""
    def query(points: torch.Tensor) -> dict[str, torch.Tensor]:
        inside = points[..., 2] <= z0
        rgb = torch.where(inside[..., None], points.new_tensor(GREEN), points.new_tensor(RED))
        return {"alpha": inside.to(points.dtype), "rgb": rgb}
    return query


def slab_rays(seed: int, n: int):
    g = torch.Generator().manual_seed(seed)
    o = torch.cat([torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5, torch.full((n, 1), 3.0,
                                                                                      dtype=torch.float64)], -1)
    d = torch.cat([0.4 * (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5),
                   -torch.ones(n, 1, dtype=torch.float64)], -1)
    d = d / d.norm(dim=-1, keepdim=True)
    near, far = 2.0 / -d[:, 2], 4.0 / -d[:, 2]  # z from 1 down to -1
    return o, d, near, far


@FAST
@given(z0=st.floats(-0.9, 0.9), seed=st.integers(0, 2**16), perturb=st.booleans())
def test_opaque_slab_renders_its_colour_and_the_first_depth_inside(z0, seed, perturb):
    config = replace(VolumeRendererConfig.paper(), perturb=perturb)
    o, d, near, far = slab_rays(seed, 12)
    out = render_rays(slab(z0), o, d, near, far, config=config, keep_samples=True,
                      generator=torch.Generator().manual_seed(seed))
    t_plane = (3.0 - z0) / -d[:, 2]
    spacing = (far - near) / config.n_coarse
    # Jittered neighbours can be two bins apart; fine samples fill the face's bin (n_fine = 16 of them).
    bounds = {"coarse": 2.0 if perturb else 1.0, "fine": 1.2 if perturb else 0.6}
    for name, p in (("fine", out.fine), ("coarse", out.coarse)):
        assert torch.allclose(p.values["rgb"], torch.tensor(GREEN, dtype=p.acc.dtype).expand(12, 3), atol=1e-9)
        assert torch.allclose(p.acc, torch.ones_like(p.acc), atol=1e-9)
        # Depth is exactly the first sample inside the slab ...
        z = o[:, 2:] + p.t * d[:, 2:]
        first_inside = torch.where(z <= z0, p.t, torch.full_like(p.t, math.inf)).min(dim=-1).values
        assert torch.allclose(p.depth, first_inside, atol=1e-9)
        # ... which is behind the slab's face by less than the sample spacing there.
        assert (p.depth >= t_plane - 1e-9).all()
        assert (p.depth - t_plane <= bounds[name] * spacing + 1e-9).all(), name


@FAST
@given(seed=st.integers(0, 2**16), j=st.integers(0, 31))
def test_opaque_slab_with_a_sample_on_its_face_renders_the_exact_depth(seed, j):
    config = VolumeRendererConfig.paper().deterministic()
    o, d, near, far = slab_rays(seed, 1)
    # Put the slab's face through coarse sample j (the eps behind an opaque sample moves depth by ~1e-11).
    t_j = stratified_samples(near, far, config.n_coarse, perturb=False)[:, j]
    z0 = float(RaySamples(o, d, t_j[:, None]).points[0, 0, 2])
    out = render_rays(slab(z0), o, d, near, far, config=config)
    assert torch.allclose(out.depth, t_j, atol=1e-9, rtol=0)
    assert torch.allclose(out.coarse.depth, t_j, atol=1e-9, rtol=0)
    assert torch.allclose(out.values["rgb"], torch.tensor([GREEN], dtype=torch.float64), atol=1e-9)


def test_empty_scene_renders_nothing_but_the_background():
    def empty(points):
        return {"alpha": points.new_zeros(points.shape[:-1]), "rgb": torch.rand_like(points),
                "uv_source": points[..., :2]}
    o, d, near, far = random_rays(3, 20)
    bg = torch.rand(20, 3, generator=torch.Generator().manual_seed(0))
    for background, expected in ((None, torch.ones(20, 3)), (bg, bg)):
        out = render_rays(empty, o, d, near, far, config=VolumeRendererConfig.test(), background=background,
                          values=("rgb", "uv_source"), generator=torch.Generator().manual_seed(1))
        for p in (out.fine, out.coarse):
            assert (p.acc == 0).all() and (p.depth == 0).all()
            assert torch.equal(p.values["rgb"], expected)
            assert (p.values["uv_source"] == 0).all()  # not a colour: no background


@pytest.mark.parametrize("model,distance", [("orthographic", 10.0), ("perspective", 3.0)])
def test_sphere_image_mask_area_and_depth(model, distance):
    r0, res = 0.5, 64
    cam = Camera(model=model, distance=distance, resolution=res)
    with torch.no_grad():
        img = render_image(soft_sphere(r0=r0, s=0.0005), cam, config=VolumeRendererConfig.paper().deterministic(),
                           values=("rgb", "uv_source"))
    assert img.values["rgb"].shape == (3, res, res) and img.values["uv_source"].shape == (2, res, res)
    assert img.acc.shape == img.depth.shape == (res, res)
    # Silhouette radius in normalised image coordinates (1 for the image's half-width).
    radius = r0 if model == "orthographic" else r0 / math.sqrt(distance**2 - r0**2) * distance
    area_px = math.pi * (radius * res / 2) ** 2
    centres_inside = int((np.linalg.norm(cam.pixel_centres(), axis=-1) < radius).sum())
    area = img.acc.sum().item()
    # The pixel lattice alone is ~8 px off pi r^2 here; the renderer adds at most a few more.
    assert abs(area - area_px) < 12, (area, area_px)
    assert abs(area - centres_inside) < 5, (area, centres_inside)
    # Centre pixels see the sphere's front at camera depth distance - r0; corners see nothing.
    c = res // 2
    assert torch.allclose(img.depth[c - 1:c + 1, c - 1:c + 1], torch.tensor(distance - r0), atol=0.01)
    assert img.acc[0, 0] == 0 and img.depth[0, 0] == 0
    assert torch.allclose(img.values["rgb"][:, 0, 0], torch.ones(3))


def test_back_view_of_an_off_centre_sphere_is_the_mirrored_front_view():
    centre = torch.tensor([0.3, 0.2, 0.0])
    sphere = soft_sphere(r0=0.4, s=0.01)

    def shifted(points):
        return sphere(points - centre)

    cam = Camera(model="orthographic", resolution=32)
    config = VolumeRendererConfig.test().deterministic()
    with torch.no_grad():
        front = render_image(shifted, cam, config=config)
        back = render_image(shifted, cam.with_yaw(180.0), config=config)
    # +X is the viewer's right in the source view and +Y is up (image rows run down).
    assert front.acc[:, 16:].sum() > 2 * front.acc[:, :16].sum()
    assert front.acc[:16].sum() > 1.5 * front.acc[16:].sum()
    # Seen from behind, the same rays (mirrored left-right) cross the same alphas.
    assert torch.allclose(front.acc, back.acc.flip(-1), atol=1e-5)
    assert torch.allclose(front.depth, back.depth.flip(-1), atol=1e-4)


def test_batched_subjects_match_separate_renders():
    radii = torch.tensor([0.4, 0.7])

    def batched(points):  # (B, N, 3): one sphere radius per subject
        r = points.norm(dim=-1)
        return {"alpha": torch.sigmoid((radii[:, None] - r) / 0.05), "rgb": 0.5 + 0.5 * torch.sin(3.0 * points)}

    rays = [random_rays(s, 30) for s in (7, 8)]
    stacked = [torch.stack(x) for x in zip(*rays)]
    config = VolumeRendererConfig.test().deterministic()
    out = render_rays(batched, *stacked, config=config)
    assert out.values["rgb"].shape == (2, 30, 3) and out.acc.shape == (2, 30)
    for b in range(2):
        single = render_rays(soft_sphere(r0=float(radii[b])), *rays[b], config=config)
        assert torch.allclose(out.acc[b], single.acc, atol=1e-5)
        assert torch.allclose(out.depth[b], single.depth, atol=1e-5)
        assert torch.allclose(out.values["rgb"][b], single.values["rgb"], atol=1e-5)
        assert torch.allclose(out.coarse.values["rgb"][b], single.coarse.values["rgb"], atol=1e-5)
    assert not torch.allclose(out.acc[0], out.acc[1])


class TinyField(torch.nn.Module):
    """A point MLP standing in for the implicit field."""

    def __init__(self) -> None:
        super().__init__()
        self.mlp = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4))

    def forward(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self.mlp(points)
        return {"alpha": torch.sigmoid(3.0 * out[..., 0] + 1.0), "rgb": torch.sigmoid(out[..., 1:])}


def test_gradients_flow_to_the_field_parameters():
    torch.manual_seed(0)
    field = TinyField()
    o, d, near, far = random_rays(4, 32)
    out = render_rays(field, o, d, near, far, config=VolumeRendererConfig.test(),
                      generator=torch.Generator().manual_seed(0))
    loss = (out.values["rgb"] - 0.3).abs().mean() + (out.coarse.values["rgb"] - 0.3).abs().mean() + out.acc.mean()
    loss.backward()
    for name, p in field.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    with torch.no_grad():
        again = render_rays(field, o, d, near, far, config=VolumeRendererConfig.test().deterministic())
    assert not again.values["rgb"].requires_grad


def test_coarse_pass_gradient_matches_finite_differences():
    # With n_fine = 0 the samples do not move with the field, so the render is smooth in it.
    config = replace(VolumeRendererConfig.test(), n_fine=0, perturb=False)
    o, d, near, far = random_rays(5, 6, dtype=torch.float64)

    def render(radius, sharpness):
        def query(points):
            r = points.norm(dim=-1)
            return {"alpha": torch.sigmoid((radius - r) * sharpness), "rgb": torch.sin(points) * radius}
        out = render_rays(query, o, d, near, far, config=config)
        return out.values["rgb"], out.acc, out.depth

    radius = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    sharpness = torch.tensor(8.0, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(render, (radius, sharpness))


def test_render_image_follows_the_query_dtype_and_accepts_dataclass_outputs():
    @dataclass(frozen=True)
    class Outputs:
        alpha: torch.Tensor
        rgb: torch.Tensor

    class Field64(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("r0", torch.tensor(0.5, dtype=torch.float64))

        def forward(self, points):
            assert points.dtype == torch.float64
            a = torch.sigmoid((self.r0 - points.norm(dim=-1)) / 0.05)
            return Outputs(alpha=a, rgb=points.abs())

    img = render_image(Field64(), Camera(resolution=8), config=VolumeRendererConfig.test().deterministic())
    assert img.values["rgb"].dtype == torch.float64 and img.values["rgb"].shape == (3, 8, 8)
    with pytest.raises(KeyError, match="uv_source"):
        render_image(Field64(), Camera(resolution=4), config=VolumeRendererConfig.test(), values=("uv_source",))


def test_bad_inputs_are_named():
    o, d, near, far = random_rays(6, 4)
    cfg = VolumeRendererConfig.test()
    with pytest.raises(ValueError, match="near"):
        render_rays(soft_sphere(), o, d, near[:3], far, config=cfg)
    with pytest.raises(ValueError, match="directions"):
        render_rays(soft_sphere(), o, d[:, :2], near, far, config=cfg)
    with pytest.raises(ValueError, match="alpha"):
        render_rays(lambda p: {"alpha": p, "rgb": p}, o, d, near, far, config=cfg)
    with pytest.raises(ValueError, match="'rgb'"):
        render_rays(lambda p: {"alpha": p[..., 0], "rgb": p[..., 0]}, o, d, near, far, config=cfg)
    with pytest.raises(ValueError, match="n_coarse"):
        VolumeRendererConfig(n_coarse=0)


def test_presets():
    assert VolumeRendererConfig.paper().n_samples == 48
    assert VolumeRendererConfig.demo().n_samples < 48
    assert VolumeRendererConfig.test().chunk_rays < VolumeRendererConfig.paper().chunk_rays
    assert not VolumeRendererConfig.paper().deterministic().perturb
    assert np.allclose(VolumeRendererConfig.paper().background, 1.0)
