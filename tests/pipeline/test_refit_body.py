"""Body reference optimisation from a given body (``ReconstructOptions.refit_body``: the viewer's corrected
body as the fit's start) and the fit's energy terms kept in ``PosedBody.fit_energy``, from an estimate too."""

from pathlib import Path

import pytest

from refu.body.model import BodyParams
from refu.inputs.body_fit import BodyFitWeights
from refu.pipeline import ReconstructOptions, Reconstructor

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00001"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def reconstructor(anny_body):
    return Reconstructor.from_checkpoint(ROOT / "assets" / "demo.safetensors", body_model=anny_body)


def test_a_given_body_is_fitted_only_when_asked(reconstructor):
    body = BodyParams.load(SAMPLE / "body.json")
    first = reconstructor.reconstruct(SAMPLE / "image.png", SAMPLE / "mask.png", body,
                                      options=ReconstructOptions(resolution=32, keypoints="off"))
    assert first.posed.params == body and first.posed.estimated is None and first.posed.fit_energy is None
    refit = reconstructor.rerun(first.inputs, body, options=ReconstructOptions(resolution=32, refit_body=True,
                                                                               body_fit_steps=3, keypoints="off"))
    posed = refit.posed
    assert posed.estimated == body and posed.params != body  # the fit started from the given body and moved
    assert posed.params.normalisation is not None and posed.keypoints is None
    assert {"inside", "silhouette", "coverage", "pose_prior", "total"} <= set(posed.fit_energy)
    weights = BodyFitWeights()
    assert posed.fit_energy["total"] == pytest.approx(sum(getattr(weights, k) * v for k, v in posed.fit_energy.items()
                                                          if k != "total"), rel=1e-5)
    with pytest.raises(TypeError):
        posed.fit_energy["total"] = 0.0  # read-only: the record is shared
    assert any("3 steps of body reference optimisation from it" in n for n in refit.notes)
    unfitted = reconstructor.rerun(first.inputs, body, options=ReconstructOptions(resolution=32, refit_body=True,
                                                                                  body_fit_steps=0))
    assert unfitted.posed.params == body and unfitted.posed.fit_energy is None


def test_an_estimated_body_keeps_its_fit_energy(reconstructor):
    rec = reconstructor.reconstruct(SAMPLE / "image.png", SAMPLE / "mask.png", None,
                                    options=ReconstructOptions(resolution=32, body_fit_steps=2, keypoints="off"))
    assert rec.posed.estimated is not None and rec.posed.fit_energy is not None
    assert rec.posed.fit_energy["total"] > 0
