"""Stage 2, the body: from given parameters (refu's own or SMPL / SMPL-X), a posed mesh, or the checkpoint's
estimator followed by body reference optimisation against the initial field and the mask (with MediaPipe's
keypoints when the ``photo`` extra finds them), to a :class:`refu.pipeline.records.PosedBody`: the body
posed by the body model it was given and voxelised into V_O once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from refu.body.model import BodyMesh, BodyModel, BodyParams
from refu.body.voxelize import voxelize
from refu.fields import ImplicitField
from refu.pipeline.records import FramedInputs, PosedBody, ReconstructionError
from refu.pipeline.stages import encode_initial

if TYPE_CHECKING:
    from refu.inputs.body_estimator import BodyEstimator
    from refu.inputs.body_fit import KeypointTargets


def posed_body(mesh: BodyMesh, resolution: int, *, params: BodyParams | None = None, **record: Any) -> PosedBody:
    """The record of ``mesh`` (posed from ``params``, or given as it is) with its V_O ``(1, D, D, D)`` at
    ``resolution``; ``record``: the other :class:`PosedBody` fields (estimated, keypoints, notes)."""
    volume = torch.from_numpy(np.ascontiguousarray(voxelize(mesh.vertices, mesh.faces, resolution=resolution),
                                                   dtype=np.float32))[None]
    return PosedBody(params=params, mesh=mesh, volume=volume, **record)


def checked_params(body: Any, model: BodyModel) -> BodyParams:
    """``body`` (``BodyParams`` or a ``refu.body/1`` JSON path) checked for the world box and for ``model``."""
    params = body if isinstance(body, BodyParams) else BodyParams.load(body)
    if params.normalisation is None:
        raise ReconstructionError("the body parameters carry no normalisation into the world box; "
                                  "write them with refu-synth's format (refu.body/1 with 'normalisation')")
    if params.backend != model.name:
        raise ReconstructionError(f"the body parameters are for {params.backend!r}, this installation "
                                  f"poses {model.name!r}")
    return params


def keypoints_for(inputs: FramedInputs, *, enabled: bool) -> tuple[KeypointTargets | None, tuple[str, ...]]:
    """MediaPipe's keypoints in the framed source view for the body fit, or None (extra not installed,
    not ``enabled``, nobody found, nothing visible), with a note saying which."""
    from refu.inputs.photo import detect_person, keypoint_targets, mediapipe_available

    if not enabled or inputs.to_uv is None:
        return None, ()
    person = inputs.person
    if person is None:
        if inputs.mediapipe_tried or not mediapipe_available():
            return None, ()
        person = detect_person(inputs.detect_rgb())
        if person is None:
            return None, ("keypoints: MediaPipe found no person, the body fit used none",)
    targets = keypoint_targets(person, to_uv=inputs.to_uv)
    if targets.count == 0:
        return None, ("keypoints: MediaPipe saw no landmark clearly enough, the body fit used none",)
    return targets, (f"keypoints: {targets.count} of MediaPipe's landmarks (and its 3D limb directions) joined the "
                     f"body fit ({person.note})",)


def estimated_body(estimator: BodyEstimator, model: BodyModel, initial: ImplicitField, inputs: FramedInputs, *,
                   steps: int, resolution: int, keypoints: KeypointTargets | None = None) -> PosedBody:
    """The estimator's two most likely facing directions, each refined by ``steps`` of body reference
    optimisation against the initial field conditioned on that body and against the mask; the fit with the
    lower energy wins (front/back confusion is the estimator's usual failure)."""
    from refu.inputs.body_fit import optimise_body

    dev = next(estimator.parameters()).device
    candidates = estimator.predict_sectors(inputs.image.to(dev), inputs.mask.to(dev), body=model, k=2)[0]
    if steps <= 0:
        return posed_body(model.pose(candidates[0]), resolution, params=candidates[0], estimated=candidates[0],
                          notes=("body: estimated, no body reference optimisation (body_fit_steps = 0)",))
    best = None
    for rank, candidate in enumerate(candidates):
        start = posed_body(model.pose(candidate), resolution, params=candidate)
        occupancy = encode_initial(initial, inputs, start)
        with torch.enable_grad():
            fit = optimise_body(model, candidate, occupancy=occupancy, mask=inputs.mask[0].to(dev),
                                camera=inputs.camera, steps=steps, keypoints=keypoints)
        energy = float(fit.losses[fit.best_step]["total"])
        if best is None or energy < best[0]:
            best = (energy, fit, rank)
    energy, fit, rank = best
    note = (f"body: estimated ({'most likely' if rank == 0 else 'second most likely'} facing direction), "
            f"{steps} steps of body reference optimisation (energy {energy:.4g})")
    return posed_body(model.pose(fit.after), resolution, params=fit.after, estimated=fit.before,
                      keypoints=keypoints, notes=(note,))
