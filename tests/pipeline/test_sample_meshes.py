"""The bundled sample at fixed settings gives the same three meshes, vertex for vertex, as the reference
recorded in ``tests/fixtures/sample_meshes.json`` (made by the code before the pipeline became a chain of
stages; issue 18). Any refactor of the pipeline, the field contract or the surfaces must keep it.

The sample's own body is used (the estimator and the body fit are not part of what is pinned), one torch
thread (reductions then run in one fixed order). Each array is kept as its shape, the sha256 of its values
rounded to 1e-6, and three moments (sum, sum of squares, and the sum weighted by each element's position,
which moves when vertices are reordered). Equal hashes pass; otherwise the moments must agree to 1e-6
relative: another CPU's float rounding (a fresh machine gave vertex sums 1.2e-8 apart, so other hashes) is
allowed, a changed or reordered mesh is not. Regenerate only on purpose:
``REFU_REGEN_SAMPLE_MESHES=1 pytest tests/pipeline/test_sample_meshes.py`` and say why in the commit.
"""

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from refu.pipeline import ReconstructOptions, Reconstructor

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "tests" / "fixtures" / "sample_meshes.json"
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00000"
# The reference twins (the exact back view, colours queried at every vertex) are what is pinned.
OPTIONS = ReconstructOptions(resolution=64, threshold=0.5, back_view="exact", mesh_colours="query")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _digest(array: np.ndarray | None) -> dict | None:
    if array is None:
        return None
    a = np.asarray(array)
    rounded = np.round(a.astype(np.float64), 6) if a.dtype.kind == "f" else a.astype(np.int64)
    rounded = rounded + 0.0 if a.dtype.kind == "f" else rounded  # -0.0 and 0.0 hash alike
    flat = np.asarray(a, np.float64).reshape(-1)
    position = (np.arange(len(flat)) + 1.0) / max(len(flat), 1)
    return {"shape": list(a.shape), "sum": float(flat.sum()),
            "moments": [float(flat.sum()), float((flat ** 2).sum()), float((flat * position).sum())],
            "sha256": hashlib.sha256(np.ascontiguousarray(rounded).tobytes()).hexdigest()}


def sample_digests() -> dict:
    rec = Reconstructor.from_checkpoint(ROOT / "assets" / "demo.safetensors")
    out = rec.reconstruct(SAMPLE / "image.png", SAMPLE / "mask.png", SAMPLE / "body.json", options=OPTIONS)
    meshes = {}
    for name in ("initial", "refined", "fused"):
        mesh = out.meshes[name]
        meshes[name] = {"vertices": _digest(mesh.vertices), "faces": _digest(mesh.faces),
                        "colours": _digest(mesh.vertex_colors),
                        "gamma": _digest(mesh.attributes.get("gamma"))}
    return meshes


def test_the_bundled_sample_gives_the_recorded_meshes_vertex_for_vertex():
    got = sample_digests()
    if os.environ.get("REFU_REGEN_SAMPLE_MESHES") == "1":
        REFERENCE.write_text(json.dumps({"sample": SAMPLE.name, "resolution": OPTIONS.resolution,
                                         "threshold": OPTIONS.threshold, "meshes": got}, indent=1) + "\n")
        pytest.skip(f"regenerated {REFERENCE}")
    want = json.loads(REFERENCE.read_text())["meshes"]
    for name in ("initial", "refined", "fused"):
        for key in ("vertices", "faces", "colours", "gamma"):
            g, w = got[name][key], want[name][key]
            message = f"{name} mesh {key}: {g} != {w}"
            if g is None or w is None:
                assert g == w, message
                continue
            assert g["shape"] == w["shape"], message
            if g["sha256"] != w["sha256"]:  # another CPU's rounding passes, another mesh does not
                scale = max(1.0, g["moments"][1] ** 0.5)
                assert g["moments"] == pytest.approx(w["moments"], rel=1e-6, abs=1e-6 * scale), message
