"""The reconstruction's two back-view routes on the bundled sample: the guided default (the initial field's
grid first, the field queried only near its surface) against the exact reference twin. The initial mesh does
not depend on the back view and is the same vertex for vertex; the back view, its mask and warp agree within
the stated tolerance; the refined and fused results follow from it and stay close."""

from pathlib import Path

import numpy as np
import pytest
import torch

from refu.pipeline import ReconstructOptions, Reconstructor

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00002"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(10 * torch.log10(1.0 / ((a - b) ** 2).mean()))


@pytest.fixture(scope="module")
def both():
    rec = Reconstructor.from_checkpoint(ROOT / "assets" / "demo.safetensors")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return {mode: rec.reconstruct(SAMPLE / "image.png", SAMPLE / "mask.png", SAMPLE / "body.json",
                                      options=ReconstructOptions(resolution=64, back_view=mode))
                for mode in ("exact", "guided")}
    finally:
        torch.set_num_threads(threads)


def test_the_initial_mesh_is_the_same_either_way(both):
    a, b = both["exact"].meshes["initial"], both["guided"].meshes["initial"]
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.vertex_colors, b.vertex_colors)


def test_the_guided_back_view_is_within_tolerance_of_the_exact_one(both):
    exact, guided = both["exact"].back_view, both["guided"].back_view
    assert psnr(guided.coarse_back, exact.coarse_back) > 35.0  # 41.4 dB measured on sample 00000 at 256^3
    inter = float(((guided.mask > 0.5) & (exact.mask > 0.5)).sum())
    union = float(((guided.mask > 0.5) | (exact.mask > 0.5)).sum())
    assert inter / union > 0.97
    both_in = ((guided.mask > 0.5) & (exact.mask > 0.5)).expand_as(exact.warp)
    assert float((guided.warp - exact.warp).abs()[both_in].mean()) < 0.01  # image units (2 = full width)
    assert psnr(both["guided"].refined.image, both["exact"].refined.image) > 30.0


def test_the_fused_mesh_stays_close(both):
    from scipy.spatial import cKDTree

    a, b = both["exact"].meshes["fused"].vertices, both["guided"].meshes["fused"].vertices
    assert abs(len(a) - len(b)) < 0.05 * len(a)
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    voxel = 2.0 / 64
    assert 0.5 * (d_ab.mean() + d_ba.mean()) < 0.25 * voxel
