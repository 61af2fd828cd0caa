"""The body prior's batched rotation maths (``refu.body.rotations``): rotations about +Y agree with the
cameras' and give back their yaw; yaw sectors ignore tilt; 6D and axis-angle round trips; shortest arcs turn
one direction onto another without twist; body frames from left and up axes."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from refu.body.rotations import (frame_from_axes, matrix_to_rotvec, rotation_6d_to_matrix, rotation_y, shortest_arc,
                                 yaw_bin, yaw_of)


def test_rotation_y_and_yaw_sectors():
    from refu.cameras import rotation_y as reference

    angles = torch.tensor([0.0, 30.0, -75.0, 200.0])
    expected = torch.tensor(np.stack([reference(float(a)) for a in angles]), dtype=torch.float32)
    assert torch.allclose(rotation_y(angles), expected, atol=1e-6)
    assert torch.allclose(yaw_of(rotation_y(angles)), torch.tensor([0.0, 30.0, -75.0, -160.0]), atol=1e-4)
    # Sector k of 8 is centred on k * 45 degrees; a tilt about X does not change the way the body faces.
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.8, -0.6], [0.0, 0.6, 0.8]])
    R = rotation_y(torch.tensor([0.0, 44.0, 46.0, 180.0, 337.0, -10.0])) @ tilt
    assert yaw_bin(R, 8).tolist() == [0, 1, 1, 4, 7, 0]


def test_6d_and_axis_angle_round_trip():
    R = rotation_y(torch.tensor([10.0, -120.0]))
    d6 = torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)
    assert torch.allclose(rotation_6d_to_matrix(d6), R, atol=1e-6)
    assert torch.allclose(matrix_to_rotvec(R), torch.tensor([[0.0, float(np.deg2rad(10.0)), 0.0],
                                                             [0.0, float(np.deg2rad(-120.0)), 0.0]]), atol=1e-5)


def test_shortest_arc_and_body_frames():
    a = torch.tensor([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.3, -0.2, 0.9], [0.0, 0.0, 1.0]], dtype=torch.float64)
    b = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [-0.5, 0.4, 0.1], [0.0, 0.0, -3.0]], dtype=torch.float64)
    R = shortest_arc(a, b)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-9)
    assert torch.allclose(torch.linalg.det(R), torch.ones(4, dtype=R.dtype))
    turned = (R @ a[..., None])[..., 0]
    assert torch.allclose(turned / turned.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True), atol=1e-9)
    assert torch.allclose(R[1], torch.eye(3, dtype=R.dtype))  # same direction: no rotation
    # No twist: the axis is perpendicular to both directions.
    axis = torch.as_tensor(Rotation.from_matrix(R[2].numpy()).as_rotvec())
    assert abs(float(axis @ a[2])) < 1e-9 and abs(float(axis @ b[2])) < 1e-9
    F = frame_from_axes(torch.tensor([2.0, 0.1, 0.0]), torch.tensor([0.2, 1.0, 0.0]))
    assert torch.allclose(F @ F.T, torch.eye(3), atol=1e-6) and float(torch.linalg.det(F)) == pytest.approx(1.0)
    assert float(F[2, 2]) == pytest.approx(1.0, abs=1e-6)  # left +X, up +Y: faces +Z
