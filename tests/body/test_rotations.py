"""The body prior's batched rotation maths (``refu.body.rotations``): rotations about +Y agree with the
cameras' and give back their yaw; yaw sectors ignore tilt; 6D and axis-angle round trips."""

import numpy as np
import torch

from refu.body.rotations import matrix_to_rotvec, rotation_6d_to_matrix, rotation_y, yaw_bin, yaw_of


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
