"""Fixtures shared by the refinement tests."""

import pytest

from refu.configs import preset
from refu.training.field import FieldRunConfig, train_field


@pytest.fixture(scope="module")
def initial(tmp_path_factory):
    """(data folder, checkpoint) of a one-step test-preset initial stage on 2 synthetic subjects (per module)."""
    from refu.data.synth.folder import synthesise

    root = tmp_path_factory.mktemp("refine")
    data = root / "data"
    synthesise(data, subjects=2, seed=3, workers=1, voxel_size=0.012, test_fraction=0.0)
    run = FieldRunConfig(data=data, out=root / "init", preset=preset("test"), steps=1, preview_every=0)
    return data, train_field(run, progress=False)
