"""The fusion field with T = 3 target views (the 4-view variant, supplementary C.2): shapes, gammas, each view
sampled at its own camera, refusals, and the 2-view field's weights expanded to a 4-view field that answers
alike."""

import dataclasses

import pytest
import torch

from refu.cameras import Camera
from refu.fields import FieldConfig, ImplicitField, composite_views, decode_views
from refu.nets.implicit_mlp import composite_fusion, decode_fusion
from refu.training.target_views import expand_fusion_state

CAM = Camera(resolution=64)
YAWS = (180.0, 90.0, 270.0)


def _four(seed=0):
    torch.manual_seed(seed)
    config = dataclasses.replace(FieldConfig.test(stage="fusion"), target_views=3)
    return ImplicitField(config).eval()


def _inputs(B=2, T=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, 3, 64, 64, generator=g), torch.rand(B, 1, 32, 32, 32, generator=g),
            torch.rand(B, T, 3, 64, 64, generator=g))


def test_config_counts_views_outputs_and_refuses_other_counts():
    config = _four().config
    assert config.num_images == 4 and config.num_gammas == 5 and config.mlp.out_features == 9
    assert FieldConfig.test(stage="fusion").mlp.out_features == 7 and FieldConfig.test().num_targets == 0
    with pytest.raises(ValueError, match="target_views"):
        dataclasses.replace(FieldConfig.test(stage="fusion"), target_views=2)


def test_three_target_views_shapes_gammas_and_per_view_sampling():
    field = _four()
    image, volume, targets = _inputs()
    cams = [CAM.with_yaw(y) for y in YAWS]
    with torch.no_grad():
        cond = field.encode(image, volume, CAM, back_image=targets, back_camera=cams)
        assert cond.num_targets == 3 and cond.back_image.shape == (6, 3, 64, 64) and len(cond.back_camera) == 6
        points = torch.rand(2, 300, 3) * 1.6 - 0.8
        out = field.query(cond, points)
    assert out.gamma.shape == (2, 300, 5) and torch.allclose(out.gamma.sum(-1), torch.ones(2, 300), atol=1e-5)
    assert out.back_rgb.shape == (2, 300, 9) and out.uv_back.shape == (2, 300, 6)
    # View t's colour is its own image sampled at its own camera's projection.
    for t, cam in enumerate(cams):
        uv = cam.project(points)[0]
        assert torch.allclose(out.uv_back[..., 2 * t:2 * t + 2], uv, atol=1e-6)
        grid = uv[:, :, None, :]
        want = torch.nn.functional.grid_sample(targets[:, t], grid, align_corners=False)[..., 0].permute(0, 2, 1)
        assert torch.allclose(out.back_rgb[..., 3 * t:3 * t + 3], want, atol=1e-5)
    expect = composite_views(out.gamma, out.source_rgb, [out.back_rgb[..., 3 * t:3 * t + 3] for t in range(3)], out.rgb)
    assert torch.allclose(out.rgb_composited, expect)
    # The condition of one subject answers as the batch does for it.
    one = field.query(cond.select(1), points[1:])
    assert torch.allclose(one.rgb_composited, out.rgb_composited[1:], atol=1e-6)
    # Per-subject cameras per view are taken too.
    with torch.no_grad():
        again = field.encode(image, volume, CAM, back_image=targets, back_camera=[[c, c] for c in cams])
    assert again.back_camera == cond.back_camera


def test_a_wrong_number_of_views_is_refused():
    field = _four()
    image, volume, targets = _inputs()
    cams = [CAM.with_yaw(y) for y in YAWS]
    with pytest.raises(ValueError, match="target_views = 3"):
        field.encode(image, volume, CAM, back_image=targets[:, :2], back_camera=cams[:2])
    with pytest.raises(ValueError, match=r"\(B, 3, 3, H, W\)"):
        field.encode(image, volume, CAM, back_image=targets[:, 0], back_camera=cams[0])
    with pytest.raises(ValueError, match="3 entries"):
        field.encode(image, volume, CAM, back_image=targets, back_camera=cams[:2])
    torch.manual_seed(0)
    two = ImplicitField(FieldConfig.test(stage="fusion"))
    with pytest.raises(ValueError, match="target_views = 1"):
        two.encode(image, volume, CAM, back_image=targets, back_camera=cams)


def test_general_decoding_and_compositing_reduce_to_the_2_view_ones():
    raw = torch.randn(4, 10, 7)
    a, b = decode_views(raw, 1), decode_fusion(raw)
    assert torch.equal(a.gamma, b.gamma) and torch.equal(a.alpha, b.alpha)
    src, back, rgb = torch.rand(4, 10, 3), torch.rand(4, 10, 3), torch.rand(4, 10, 3)
    assert torch.allclose(composite_views(b.gamma, src, [back], rgb), composite_fusion(b.gamma, src, back, rgb))
    with pytest.raises(ValueError, match="gamma"):
        composite_views(b.gamma, src, [back, back], rgb)


def test_a_2_view_field_expanded_to_4_views_answers_alike():
    torch.manual_seed(3)
    two_config = FieldConfig.test(stage="fusion")
    two, four = ImplicitField(two_config).eval(), _four(seed=9)
    four.load_state_dict(expand_fusion_state(two.state_dict(), two_config, four.config))
    image, volume, targets = _inputs(B=1)
    points = torch.rand(1, 400, 3) * 1.6 - 0.8
    with torch.no_grad():
        o2 = two.query(two.encode(image, volume, CAM, back_image=targets[:, 0], back_camera=CAM.with_yaw(180.0)),
                       points)
        o4 = four.query(four.encode(image, volume, CAM, back_image=targets,
                                    back_camera=[CAM.with_yaw(y) for y in YAWS]), points)
    assert torch.allclose(o2.alpha, o4.alpha, atol=1e-6) and torch.allclose(o2.rgb, o4.rgb, atol=1e-6)
    assert torch.allclose(o2.rgb_composited, o4.rgb_composited, atol=1e-6)
    assert float(o4.gamma[..., 2:4].max()) < 1e-10
    with pytest.raises(ValueError, match="1-target"):
        expand_fusion_state(two.state_dict(), four.config, four.config)
