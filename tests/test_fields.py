"""ImplicitField: encode/query shapes (test and demo presets), chunking, gradients, pi(p) against the
source pixels, c' compositing, the fusion stage's back view, and the field inside the volume renderer."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from refu.cameras import Camera
from refu.fields import FieldCondition, FieldConfig, FieldOutputs, ImplicitField, project_points
from refu.rendering.volume import VolumeRendererConfig, render_image, render_rays


def make_field(stage: str = "initial", *, preset: str = "test", seed: int = 0, **overrides) -> ImplicitField:
    torch.manual_seed(seed)
    config = dataclasses.replace(getattr(FieldConfig, preset)(stage=stage), **overrides)
    return ImplicitField(config).eval()


def inputs(config: FieldConfig, batch: int, *, seed: int = 1, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    s, v = config.hourglass.input_size, config.volume.input_size
    image = torch.rand(batch, 3, s, s, generator=g, dtype=dtype)
    volume = (torch.rand(batch, 1, v, v, v, generator=g) > 0.5).to(dtype)
    return image, volume


def box_points(batch: int, n: int, *, seed: int = 2, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, n, 3, generator=g, dtype=dtype) * 2.0 - 1.0


def pixel_pattern(size: int, *, batch: int = 1, dtype=torch.float32) -> torch.Tensor:
    """(B, 3, size, size): red = column / size, green = row / size, blue = 0.25 (+ 0.5 for image b = 1)."""
    idx = torch.arange(size, dtype=dtype) / size
    rows, cols = torch.meshgrid(idx, idx, indexing="ij")
    img = torch.stack([cols, rows, torch.full_like(rows, 0.25)])
    return torch.stack([img + torch.tensor([0.0, 0.0, 0.5 * b], dtype=dtype)[:, None, None] for b in range(batch)])


def encode(field: ImplicitField, batch: int, *, dtype=torch.float32, camera=Camera(), back_image=None):
    image, volume = inputs(field.config, batch, dtype=dtype)
    if field.config.stage == "initial":
        return field.encode(image, volume, camera)
    back = torch.flip(image, dims=(-1,)) if back_image is None else back_image
    return field.encode(image, volume, camera, back_image=back, back_camera=camera.with_yaw(180.0))


@pytest.mark.parametrize("preset", ["test", "demo"])
@pytest.mark.parametrize("stage", ["initial", "fusion"])
def test_encode_and_query_shapes(preset, stage):
    field = make_field(stage, preset=preset)
    cfg = field.config
    B, N = (2, 300) if preset == "test" else (1, 200)
    with torch.no_grad():
        cond = encode(field, B)
        out = field.query(cond, box_points(B, N))
    f = cfg.hourglass.input_size // 4
    assert cond.num_stacks == cfg.hourglass.num_stacks and cond.stage == stage and cond.batch_size == B
    for feats in (cond.image_features,) + ((cond.back_features,) if stage == "fusion" else ()):
        assert all(t.shape == (B, cfg.hourglass.out_channels, f, f) for t in feats)
    v = cfg.volume.input_size // 4
    assert cond.volume_features.shape == (B, cfg.volume.out_channels, v, v, v)
    n_gamma = 1 if stage == "initial" else 3
    expected = {"alpha": (B, N), "rgb": (B, N, 3), "gamma": (B, N, n_gamma), "rgb_composited": (B, N, 3),
                "source_rgb": (B, N, 3), "uv_source": (B, N, 2)}
    if stage == "fusion":
        expected |= {"back_rgb": (B, N, 3), "uv_back": (B, N, 2)}
    for f_ in dataclasses.fields(FieldOutputs):
        value = getattr(out, f_.name)
        if f_.name in expected:
            assert value.shape == expected[f_.name], f_.name
            assert torch.isfinite(value).all(), f_.name
        else:
            assert value is None, f_.name
    assert ((out.alpha >= 0) & (out.alpha <= 1)).all() and ((out.rgb >= 0) & (out.rgb <= 1)).all()


def test_chunking_gives_the_same_answer_as_one_chunk():
    small = make_field(chunk=7).double()  # 7 // B = 3 points per MLP call, with a ragged last chunk
    big = make_field(chunk=10**6).double()
    big.load_state_dict(small.state_dict())
    pts = box_points(2, 301, dtype=torch.float64)
    with torch.no_grad():
        a = small.query(encode(small, 2, dtype=torch.float64), pts)
        b = big.query(encode(big, 2, dtype=torch.float64), pts)
    for f in dataclasses.fields(FieldOutputs):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert (x is None) == (y is None), f.name
        if x is not None:
            assert x.dtype == torch.float64
            assert torch.allclose(x, y, rtol=0, atol=1e-12), f.name


@pytest.mark.parametrize("stage", ["initial", "fusion"])
def test_gradients_reach_every_encoder_and_the_mlp(stage):
    field = make_field(stage).train()
    cond = encode(field, 2)
    out = field.query(cond, box_points(2, 500), stack=0)
    out2 = field.query(cond, box_points(2, 500, seed=3))  # last stack too: intermediate supervision
    (out.alpha.mean() + out.rgb_composited.mean() + out2.alpha.mean() + out2.rgb.mean()).backward()
    modules = {"image_encoder": field.image_encoder, "volume_encoder": field.volume_encoder, "mlp": field.mlp}
    if stage == "fusion":
        modules["back_image_encoder"] = field.back_image_encoder
    else:
        assert field.back_image_encoder is None
    for name, module in modules.items():
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads) > 0, name


def test_source_rgb_is_the_pixel_a_point_projects_onto():
    field = make_field()
    size = field.config.hourglass.input_size
    image = pixel_pattern(size, batch=2)
    _, volume = inputs(field.config, 2)
    cams = (Camera(), Camera(pitch=20.0))  # one camera per subject
    g = torch.Generator().manual_seed(4)
    rows = torch.randint(0, size, (2, 50), generator=g)
    cols = torch.randint(0, size, (2, 50), generator=g)
    uv = torch.stack([(2 * cols + 1) / size - 1.0, (2 * rows + 1) / size - 1.0], dim=-1)  # pixel centres
    depth = 9.2 + 1.6 * torch.rand(2, 50, generator=g)  # inside the box along the ray
    points = torch.stack([cams[b].unproject(uv[b], depth[b]) for b in range(2)])
    with torch.no_grad():
        out = field.query(field.encode(image, volume, cams), points)
    assert torch.allclose(out.uv_source, uv, atol=1e-5)
    expected = torch.stack([image[b][:, rows[b], cols[b]].T for b in range(2)])  # (2, 50, 3)
    assert torch.allclose(out.source_rgb, expected, atol=1e-5)
    # The frame: a point high in the box lands in the top rows (y down in the image, +Y up in the world).
    with torch.no_grad():
        top = field.query(field.encode(image, volume, Camera()), torch.tensor([[[0.0, 0.9, 0.0]]] * 2))
    assert top.uv_source[0, 0, 1] < -0.85 and top.source_rgb[0, 0, 1] < 0.1


def test_composited_colour_blends_source_and_prediction_with_gamma():
    field = make_field()
    with torch.no_grad():
        out = field.query(encode(field, 2), box_points(2, 200))
    assert ((out.gamma > 0) & (out.gamma < 1)).all()
    blend = out.gamma * out.source_rgb + (1.0 - out.gamma) * out.rgb
    assert torch.allclose(out.rgb_composited, blend, atol=1e-6)


def test_fusion_gammas_sum_to_one_and_the_back_view_is_read_at_its_own_projection():
    field = make_field("fusion")
    size = field.config.hourglass.input_size
    image, volume = inputs(field.config, 2)
    back = pixel_pattern(size, batch=2)
    cam = Camera(model="orthographic")
    back_cam = cam.with_yaw(180.0)
    pts = box_points(2, 400) * 0.9
    with torch.no_grad():
        cond = field.encode(image, volume, cam, back_image=back, back_camera=back_cam)
        out = field.query(cond, pts)
    assert torch.allclose(out.gamma.sum(-1), torch.ones(2, 400), atol=1e-6) and (out.gamma > 0).all()
    uv_back = back_cam.project(pts)[0]
    assert torch.allclose(out.uv_back, uv_back, atol=1e-6)
    # Orthographic 180-degree views are exact mirrors: u flips, v stays.
    assert torch.allclose(out.uv_back, out.uv_source * torch.tensor([-1.0, 1.0]), atol=1e-5)
    # The pattern is linear in pixel index, so bilinear sampling inside the image recovers the position.
    assert torch.allclose(out.back_rgb[..., 0], (uv_back[..., 0] + 1) / 2 - 0.5 / size, atol=1e-5)
    assert torch.allclose(out.back_rgb[..., 1], (uv_back[..., 1] + 1) / 2 - 0.5 / size, atol=1e-5)
    assert torch.allclose(out.back_rgb[..., 2], torch.tensor([[0.25], [0.75]]).expand(2, 400))
    g = out.gamma
    blend = g[..., :1] * out.source_rgb + g[..., 1:2] * out.back_rgb + g[..., 2:] * out.rgb
    assert torch.allclose(out.rgb_composited, blend, atol=1e-6)


def test_the_field_plugs_into_the_volume_renderer():
    field = make_field()
    renderer = dataclasses.replace(VolumeRendererConfig.test(), chunk_rays=100)
    cam = Camera(resolution=16)
    with torch.no_grad():
        cond = encode(field, 2, camera=cam)
        query = field.query_fn(cond)
        # Batched rays (B, R, 3), as in training: one view per subject.
        o, d = (torch.as_tensor(a, dtype=torch.float32).reshape(1, -1, 3).expand(2, -1, -1) for a in cam.rays())
        near, far = cam.box_interval(o, d)
        rays = render_rays(query, o, d, near, far, config=renderer.deterministic(),
                           values=("rgb", "rgb_composited", "uv_source", "gamma"))
        assert rays.values["rgb_composited"].shape == (2, 256, 3) and rays.acc.shape == (2, 256)
        # One subject's image from its own source camera: every sample on a pixel's ray projects back onto
        # that pixel, so the composited (premultiplied) warp is mask * pixel centre.
        image = render_image(field.query_fn(cond.select(1)), cam, config=renderer.deterministic(),
                             values=("rgb", "rgb_composited", "uv_source", "gamma"))
    assert image.values["rgb"].shape == (3, 16, 16) and image.values["gamma"].shape == (1, 16, 16)
    assert image.acc.min() > 0.5 and image.acc.max() <= 1.0 + 1e-6
    pixels = torch.as_tensor(cam.pixel_centres(), dtype=torch.float32).permute(2, 0, 1)
    assert torch.allclose(image.values["uv_source"], image.acc * pixels, atol=1e-4)
    assert torch.allclose(image.values["rgb_composited"], rays.values["rgb_composited"][1].T.reshape(3, 16, 16),
                          atol=1e-5)


def test_project_points_uses_each_subjects_camera():
    pts = box_points(2, 10)
    cams = (Camera(), Camera(yaw=90.0))
    uv = project_points(cams, pts)
    assert torch.allclose(uv[1], cams[1].project(pts[1])[0]) and torch.allclose(uv[0], cams[0].project(pts[0])[0])
    with pytest.raises(ValueError, match="one camera per subject"):
        project_points(cams[:1], pts)


def test_entry_points_name_the_bad_argument():
    field = make_field()
    image, volume = inputs(field.config, 2)
    with pytest.raises(ValueError, match="image must be"):
        field.encode(image[:, :1], volume, Camera())
    with pytest.raises(ValueError, match="image height and width"):
        field.encode(image[..., :60, :60], volume, Camera())
    with pytest.raises(ValueError, match="body_volume must be"):
        field.encode(image, volume[:, 0], Camera())
    with pytest.raises(ValueError, match="body_volume must have batch size 2"):
        field.encode(image, volume[:1], Camera())
    with pytest.raises(ValueError, match="camera must be"):
        field.encode(image, volume, [Camera()] * 3)
    with pytest.raises(ValueError, match="fusion stage"):
        field.encode(image, volume, Camera(), back_image=image, back_camera=Camera(yaw=180.0))
    cond = field.encode(image, volume, Camera())
    with pytest.raises(ValueError, match="points must be"):
        field.query(cond, torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="stack must"):
        field.query(cond, torch.zeros(2, 5, 3), stack=cond.num_stacks)
    fusion = make_field("fusion")
    with pytest.raises(ValueError, match="needs back_image"):
        fusion.encode(image, volume, Camera())
    with pytest.raises(ValueError, match="back_image must have batch size 2"):
        fusion.encode(image, volume, Camera(), back_image=image[:1], back_camera=Camera(yaw=180.0))
    with pytest.raises(ValueError, match="condition is for the 'initial' stage"):
        fusion.query(cond, torch.zeros(2, 5, 3))
    with pytest.raises(ValueError, match="camera must hold 2"):
        dataclasses.replace(cond, camera=(Camera(),))


def test_select_keeps_one_subject():
    field = make_field("fusion")
    pts = box_points(2, 50)
    with torch.no_grad():
        cond = encode(field, 2)
        both = field.query(cond, pts)
        one = field.query(cond.select(-1), pts[1:])
    assert isinstance(cond.select(0), FieldCondition) and cond.select(0).batch_size == 1
    assert torch.allclose(one.rgb_composited, both.rgb_composited[1:], atol=1e-6)
    assert torch.allclose(one.uv_back, both.uv_back[1:])


def test_one_reader_for_every_query_result():
    """``read_output`` is the query contract every reader uses: FieldOutputs or a mapping, alpha (B, N) or
    (B, N, 1) -> (B, N, 1), values (B, N, C); what is missing or mis-shaped is named."""
    from refu.fields import FieldOutputs, query_like, read_output

    B, N = 2, 5
    out = FieldOutputs(alpha=torch.rand(B, N), rgb=torch.rand(B, N, 3), gamma=torch.rand(B, N, 1),
                       rgb_composited=torch.rand(B, N, 3), source_rgb=torch.rand(B, N, 3),
                       uv_source=torch.rand(B, N, 2))
    assert torch.equal(read_output(out, "alpha", batch=B, points=N), out.alpha[..., None])
    assert read_output({"alpha": out.alpha[..., None]}, "alpha", batch=B, points=N).shape == (B, N, 1)
    assert read_output(out, "uv_source", batch=B, points=N) is out.uv_source
    with pytest.raises(KeyError, match="back_rgb"):
        read_output(out, "back_rgb", batch=B, points=N)  # None in the initial stage: not there
    with pytest.raises(KeyError, match=r"available: \['alpha'\]"):
        read_output({"alpha": out.alpha}, "rgb", batch=B, points=N)
    with pytest.raises(ValueError, match="'rgb' must be .B, N, C."):
        read_output({"rgb": out.alpha}, "rgb", batch=B, points=N)
    with pytest.raises(ValueError, match="'alpha' must be"):
        read_output({"alpha": out.rgb}, "alpha", batch=B, points=N)
    with pytest.raises(ValueError, match="select"):
        read_output(out, "alpha", batch=1, points=N)
    assert query_like(lambda p: p).dtype == torch.float32
    assert query_like(torch.nn.Linear(2, 2).double()).dtype == torch.float64
