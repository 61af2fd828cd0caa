"""Shared fixtures: one Anny body model per test session (its cache is built by `refu-setup`)."""

import pytest


@pytest.fixture(scope="session")
def anny_body():
    from refu.body.anny_backend import AnnyBody

    return AnnyBody(verbose=True)


@pytest.fixture
def one_torch_thread():
    """One torch thread for the test (modules opt in with ``pytestmark``): on a shared 2-core machine small
    kernels ran up to 10x slower with two OpenMP threads (see ``BodyRunConfig.threads``); results do not
    depend on it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def trained_test_checkpoints(tmp_path_factory):
    """A 2-subject synthetic folder (one train, one test subject) and test-preset checkpoints trained for a
    step or two per stage: ``initial`` (initial only) and ``full`` (initial, refine, fusion)."""
    import json

    from refu.configs import preset
    from refu.data.synth.folder import synthesise
    from refu.training.field import FieldRunConfig, train_field
    from refu.training.refine import RefineRunConfig, train_refine

    root = tmp_path_factory.mktemp("trained")
    data = root / "data"
    synthesise(data, subjects=2, seed=5, workers=1, voxel_size=0.012, test_fraction=0.0)
    index = json.loads((data / "index.json").read_text())
    first, second = index["subjects"]
    index["splits"] = {"train": [first], "test": [second]}
    (data / "index.json").write_text(json.dumps(index))
    p = preset("test")
    initial = train_field(FieldRunConfig(data=data, out=root / "i", preset=p, steps=2, preview_every=0), progress=False)
    refine = train_refine(RefineRunConfig(data=data, out=root / "r", preset=p, init_from=initial, steps=1,
                                          preview_every=0), progress=False)
    full = train_field(FieldRunConfig(data=data, out=root / "f", preset=p, steps=1, preview_every=0, stage="fusion",
                                      init_from=refine), progress=False)
    return {"data": data, "initial": initial, "full": full}
