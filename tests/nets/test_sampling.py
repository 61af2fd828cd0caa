"""Index order of feature sampling: volumes are read by world (x, y, z) with +Y up, images by (u, v) with
v down, both with align_corners=False."""

import pytest
import torch

from refu.cameras import Camera
from refu.nets.sampling import sample_image, sample_volume, voxel_centres


@pytest.mark.parametrize("dhw", [(0, 0, 0), (3, 1, 6), (1, 4, 2), (2, 5, 7)])
def test_hot_voxel_is_read_at_its_world_centre(dhw):
    D, H, W = 4, 6, 8  # distinct sizes catch any transposition
    volume = torch.zeros(1, 1, D, H, W)
    volume[0, 0, dhw[0], dhw[1], dhw[2]] = 1.0
    centres = voxel_centres((D, H, W))
    point = centres[dhw].reshape(1, 1, 3)
    expected = torch.tensor([
        -1 + (2 * dhw[2] + 1) / W,  # x from w
        -1 + (2 * dhw[1] + 1) / H,  # y from h (not flipped)
        -1 + (2 * dhw[0] + 1) / D,  # z from d
    ])
    torch.testing.assert_close(point.reshape(3), expected)
    assert sample_volume(volume, point).item() == pytest.approx(1.0)
    # every other voxel centre reads 0
    values = sample_volume(volume, centres.reshape(1, -1, 3)).reshape(D, H, W)
    assert values.sum().item() == pytest.approx(1.0)
    assert values[dhw].item() == pytest.approx(1.0)


def test_volume_axes_follow_world_x_y_up_z():
    D, H, W = 4, 6, 8
    d, h, w = torch.meshgrid(torch.arange(D), torch.arange(H), torch.arange(W), indexing="ij")
    volume = torch.stack([w, h, d]).float()[None]  # channel k = index along x, y, z
    pts = torch.tensor([[[0.9, -0.9, -0.9], [-0.9, 0.9, -0.9], [-0.9, -0.9, 0.9]]])
    out = sample_volume(volume, pts)[0]
    # +x reads the last W column, +y (up) the last H row, +z the last D slab
    assert out[0, 0] > out[1, 0] and out[1, 1] > out[0, 1] and out[2, 2] > out[0, 2]
    torch.testing.assert_close(out[0], torch.tensor([W - 1.0, 0.0, 0.0]))
    torch.testing.assert_close(out[1], torch.tensor([0.0, H - 1.0, 0.0]))


def test_image_y_is_down_and_volume_y_is_up_for_the_same_point():
    """A world point above the origin projects to the upper half of the image (v < 0, small row index)
    but reads the upper half of the volume (large h index)."""
    point = torch.tensor([[[0.0, 0.5, 0.0]]])
    uv, _ = Camera(model="orthographic").project(point)
    assert uv[0, 0, 1] < 0
    rows = torch.arange(8.0).reshape(1, 1, 8, 1).expand(1, 1, 8, 8)  # value = row index
    assert sample_image(rows, uv).item() == pytest.approx(1.5)  # v = -0.5 -> row centre 1.5 (upper half)
    hs = torch.arange(8.0).reshape(1, 1, 1, 8, 1).expand(1, 1, 8, 8, 8)  # value = h index
    assert sample_volume(hs, point).item() == pytest.approx(5.5)  # y = +0.5 -> h = 5.5 (upper half)


@pytest.mark.parametrize("ij", [(0, 0), (2, 5), (6, 1)])
def test_hot_pixel_is_read_at_its_uv(ij):
    H, W = 7, 9
    image = torch.zeros(2, 3, H, W)
    image[1, 2, ij[0], ij[1]] = 1.0
    uv = torch.tensor([[-1 + (2 * ij[1] + 1) / W, -1 + (2 * ij[0] + 1) / H]]).expand(2, 1, 2)
    out = sample_image(image, uv)
    assert out.shape == (2, 1, 3)
    torch.testing.assert_close(out[1, 0], torch.tensor([0.0, 0.0, 1.0]))
    assert out[0].abs().sum() == 0


def test_bound_scales_the_box_and_padding_modes():
    volume = torch.ones(1, 2, 4, 4, 4)
    inside = torch.tensor([[[1.5, -1.5, 0.3]]])
    assert torch.allclose(sample_volume(volume, inside, bound=2.0), torch.ones(1, 1, 2))
    outside = torch.tensor([[[3.0, 0.0, 0.0]]])
    assert sample_volume(volume, outside, bound=2.0).min() == 1.0  # border repeats
    assert sample_volume(volume, outside, bound=2.0, padding_mode="zeros").max() == 0.0
    image = torch.ones(1, 1, 4, 4)
    far = torch.tensor([[[0.0, 5.0]]])
    assert sample_image(image, far).item() == 1.0
    assert sample_image(image, far, padding_mode="zeros").item() == 0.0


def test_dtype_follows_the_feature_and_gradients_reach_points():
    volume = torch.rand(1, 3, 4, 4, 4, dtype=torch.float64)
    points = (torch.rand(1, 5, 3) * 1.6 - 0.8).requires_grad_()
    out = sample_volume(volume, points)
    assert out.dtype == torch.float64 and out.shape == (1, 5, 3)
    out.sum().backward()
    assert points.grad is not None and points.grad.abs().sum() > 0


def test_voxel_centres_of_a_two_cube():
    c = voxel_centres((2, 2, 2))
    assert c.shape == (2, 2, 2, 3)
    torch.testing.assert_close(c[1, 0, 1], torch.tensor([0.5, -0.5, 0.5]))
    torch.testing.assert_close(c[0, 1, 0], torch.tensor([-0.5, 0.5, -0.5]))


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="volume"):
        sample_volume(torch.zeros(1, 4, 4, 4), torch.zeros(1, 2, 3))
    with pytest.raises(ValueError, match="points"):
        sample_volume(torch.zeros(1, 1, 4, 4, 4), torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="points"):
        sample_volume(torch.zeros(2, 1, 4, 4, 4), torch.zeros(1, 2, 3))
    with pytest.raises(ValueError, match="feature"):
        sample_image(torch.zeros(1, 4, 4), torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="uv"):
        sample_image(torch.zeros(1, 1, 4, 4), torch.zeros(1, 2, 3))
