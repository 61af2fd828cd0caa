"""Fixtures of the viewer tests: an untrained test-preset checkpoint with all three stages (written in a
second, no training: the viewer's plumbing does not depend on what the networks learned), queried in large
chunks so reconstructions take seconds, and one framed sample with a posed body mesh (no body model)."""

from __future__ import annotations


import numpy as np
import pytest
import torch
import trimesh

from refu.body.model import BodyMesh
from refu.configs import preset
from refu_viewer.samples import Sample
from viewer_checkpoints import untrained_checkpoint


@pytest.fixture(scope="session")
def viewer_checkpoint(tmp_path_factory):
    return untrained_checkpoint(tmp_path_factory.mktemp("viewer") / "viewer.safetensors", preset("test"))


def make_sample(size: int = 64, name: str = "blob") -> Sample:
    """A framed person-shaped blob: a colour gradient in an upright ellipse, and a capsule body inside it."""
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    mask = ((xx / 0.3) ** 2 + (yy / 0.8) ** 2 < 1).float()[None]
    image = torch.stack([(xx + 1) / 2, (yy + 1) / 2, torch.full_like(xx, 0.4)]) * mask + (1 - mask)
    capsule = trimesh.creation.capsule(height=1.2, radius=0.25, count=[12, 12])
    capsule.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    body = BodyMesh(vertices=np.asarray(capsule.vertices, np.float64), faces=np.asarray(capsule.faces, np.int64),
                    joints=np.zeros((0, 3)), joint_names=(), keypoints=np.zeros((0, 3)), keypoint_names=())
    return Sample(name=name, image=image, mask=mask, body=body)


@pytest.fixture(scope="session")
def sample_factory():
    """``make_sample(size=64, name="blob")``."""
    return make_sample
