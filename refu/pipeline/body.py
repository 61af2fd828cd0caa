"""Stage 2, the body: from given parameters (refu's own or SMPL / SMPL-X), a posed mesh, or an estimate followed
by body reference optimisation against the initial field and the mask (with MediaPipe's keypoints when the
``photo`` extra finds them), to a :class:`refu.pipeline.records.PosedBody`: the body posed by the body model it
was given and voxelised into V_O once. The estimate starts from MediaPipe's 3D world landmarks when there are
some (``refu.inputs.landmark_init``; opt-in: their depth corrected by a learned lifter, ``refu.body.pose_lifter``),
from the checkpoint's estimator otherwise (:class:`BodyStageSettings`).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from refu.body.model import BodyMesh, BodyModel, BodyParams
from refu.body.voxelize import voxelize
from refu.fields import ImplicitField
from refu.pipeline.records import FramedInputs, PosedBody, ReconstructionError
from refu.pipeline.stages import encode_initial

if TYPE_CHECKING:
    from refu.inputs.body_estimator import BodyEstimator
    from refu.inputs.body_fit import BodyFitWeights, KeypointTargets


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


@dataclass(frozen=True)
class BodyStageSettings:
    """How :func:`estimated_body` starts and fits the body (defaults: measured by ``benchmarks/bench_body_init.py``)."""

    start: Literal["landmarks", "lifter", "estimator"] = "landmarks"
    """``landmarks``: start from MediaPipe's 3D world landmarks when the keypoints carry them
    (``refu.inputs.landmark_init``), the estimator's sectors otherwise; ``lifter``: the same with the 3D landmarks
    first replaced by the learned lifter's (``refu.body.pose_lifter``, from MediaPipe's 2D and 3D landmarks; the
    fit's ``bones`` term follows them too); ``estimator``: always the estimator. ``benchmarks/bench_body_init.py
    --baseline`` on the 36 held-out views of ``data/demo/test`` (same cached inputs, one run): ``landmarks`` 13.79
    cm (PA 9.22, facing within 30 degrees in 94%), ``lifter`` 11.31 cm (PA 7.85; 92%: one side view at 30.x
    degrees); front views 14.55 -> 10.78 cm, away views 12.27 -> 12.36. The lifter learned the synthetic
    sampler's poses, which the held-out subjects share and photographs do not. On the README's real photograph
    (``scripts/make_photo_figure.py``) the lifted start folded both outstretched arms against the torso and the
    fused mesh lost them, where ``landmarks`` fits them (with ``limbs_from_image``, now the default, it keeps
    them). On the 19 real views with a face towards the camera of ``benchmarks/bench_real_multiview.py`` the
    lifter is worse than the landmarks: limbs 14.0 -> 23.0 degrees off (16.7 with ``limbs_from_image``), facing
    8.2 -> 17.0 degrees, PA-MPJPE 6.9 -> 10.8 cm (8.0). So ``landmarks`` stays the default and ``lifter`` is opt-in
    until it is trained on more than the sampler's poses."""
    lift_away: bool = True
    """With ``start="lifter"``: lift the landmarks of a person whose face is not turned towards the camera too
    (False: such a person keeps MediaPipe's own 3D landmarks, as with ``start="landmarks"``; measured as above:
    11.64 cm, PA 8.14, 92% within 30 degrees)."""
    limbs_from_image: bool = True
    """Turn the 3D landmarks' limb directions (MediaPipe's or the lifter's) to point where the 2D keypoints point in
    the image, keeping their elevation out of the image plane (:func:`refu.inputs.landmark_init.limbs_in_image`).
    On the 40 real views of ``benchmarks/bench_real_multiview.py`` (with ``away="landmarks"``): limbs 17.8 -> 17.1
    degrees off, PA-MPJPE 7.5 -> 7.3 cm, facing within 30 degrees 98% both; on the 36 held-out renders of
    ``bench_body_init.py`` 14.85 -> 14.92 cm (with ``away="estimator"``: 13.39 -> 13.47). With the lifter it is
    what keeps the lifted limbs on the photograph: on the README's photo the lifted start without it folded the
    arms against the torso, with it the arms lie on the picture's."""
    sectors: int = 2
    """The estimator's most likely facing directions fitted when it starts the body (lowest energy wins)."""
    estimator_after_landmarks: int = 0
    """Estimator sectors fitted too after a landmark start (0: the landmark start alone; on held-out renders the
    landmark start always had the lower energy, so extra sectors only cost time)."""
    away: Literal["landmarks", "estimator"] = "landmarks"
    """A person whose face is not turned towards the camera (seen from behind or the side) starts from
    ``landmarks``, or from the ``estimator``'s sectors that face within 90 degrees of the landmarks' facing
    (the landmarks when none does). ``landmarks`` since the eighth session: on real photographs
    (``benchmarks/bench_real_multiview.py``, Pose2Sim's four-camera demo, 21 views with no face towards the
    camera) the estimator's sectors fitted to limbs 39.4 degrees off, facing 41.5 degrees off (33% within 30) and
    PA-MPJPE 15.9 cm, the landmarks to 21.2 degrees, 15.8 (95%) and 8.1 cm: the estimator, trained on renders, does
    not carry over to photographs, as issue 15 asks (the estimator only where MediaPipe is absent or finds nobody).
    On the held-out renders the estimator was the better one (``bench_body_init.py``, 12 views facing away: 12.32
    cm against 17.35, facing within 30 degrees 83% against 100%; all 36 views 13.39 -> 14.85 cm): it learned
    those renders' bodies."""
    landmark_steps: int = 20
    """At most this many fit steps after a landmark start (it starts close: 50 steps fitted no better than 20)."""
    occupancy_vertices: int = 500
    """Skin vertices the fit's occupancy terms query per step (``BodyFitSettings.occupancy_vertices``; 2000 before:
    the field's forward and backward pass over them was a third of a step)."""
    coverage_pixels: int = 300
    """Mask pixels of the fit's coverage term (``BodyFitSettings.coverage_pixels``)."""
    lr: float = 0.01
    """The fit's learning rate (``BodyFitSettings.lr``)."""
    weights: BodyFitWeights | None = None
    """The fit's energy weights (None: ``BodyFitWeights()``)."""
    threads: int | None = 1
    """Torch threads while the body is fitted, restored after (None: as the caller set them). The fit's kernels
    are small (a body of 13,718 vertices, 500 field queries a step): on the shared 2-core machine two threads
    took 8-17 s for the stage that one thread ran in 1.4 s minutes later (OpenMP's waiting threads spin), and
    on a quiet moment two threads saved ~10% of a fit. Torch's thread count is process-wide, so other torch work
    of the process runs on one thread meanwhile."""

    def __post_init__(self) -> None:
        if self.start not in ("landmarks", "lifter", "estimator"):
            raise ValueError(f"start must be 'landmarks', 'lifter' or 'estimator', got {self.start!r}")
        if self.away not in ("landmarks", "estimator"):
            raise ValueError(f"away must be 'landmarks' or 'estimator', got {self.away!r}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be None or >= 1, got {self.threads!r}")
        if not 1 <= self.sectors or self.estimator_after_landmarks < 0 or self.landmark_steps < 0:
            raise ValueError("sectors must be >= 1, estimator_after_landmarks and landmark_steps >= 0")


LEGACY_BODY_STAGE = BodyStageSettings(start="estimator", sectors=2, occupancy_vertices=2000, coverage_pixels=500,
                                      threads=None)
"""The body stage before landmark starts (issue 15): two estimator sectors, 2000 occupancy vertices, the caller's
torch threads."""


def estimated_body(estimator: BodyEstimator | None, model: BodyModel, initial: ImplicitField, inputs: FramedInputs, *,
                   steps: int, resolution: int, keypoints: KeypointTargets | None = None,
                   settings: BodyStageSettings = BodyStageSettings()) -> PosedBody:
    """The body from MediaPipe's 3D landmarks when ``keypoints`` carry them (``refu.inputs.landmark_init``, with
    the estimator's shape when there is an estimator; a person whose face is not towards the camera from the
    estimator's sectors that agree with the landmarks' facing, ``settings.away``) or, without them, from the
    estimator's ``settings.sectors`` most likely facing directions; each start is refined by ``steps`` (at most
    ``settings.landmark_steps`` when there are landmarks) of body reference optimisation against the initial field
    conditioned on that body, the mask and ``keypoints``; the fit with the lower energy wins. A face turned towards
    the camera (``refu.inputs.landmark_init.face_towards_camera``) never ends with a body facing more than 90
    degrees away: such a fit is turned back to 90 degrees about the vertical. Runs on ``settings.threads`` torch
    threads."""
    with _torch_threads(settings.threads):
        return _estimated_body(estimator, model, initial, inputs, steps=steps, resolution=resolution,
                               keypoints=keypoints, settings=settings)


def _estimated_body(estimator: BodyEstimator | None, model: BodyModel, initial: ImplicitField, inputs: FramedInputs,
                    *, steps: int, resolution: int, keypoints: KeypointTargets | None,
                    settings: BodyStageSettings) -> PosedBody:
    """:func:`estimated_body` on the threads it set."""
    from refu.inputs.body_fit import BodyFitSettings, BodyFitWeights, optimise_body
    from refu.inputs.landmark_init import facing_camera

    candidates, landmark = _starts(estimator, model, inputs, keypoints, settings)
    dev = inputs.image.device if estimator is None else next(estimator.parameters()).device
    front = landmark is not None and landmark.face_visible
    if landmark is not None:
        keypoints = landmark.targets  # sides swapped back when the face said so
        steps = min(steps, settings.landmark_steps)
    if steps <= 0:
        source, rank, params = candidates[0]
        return posed_body(model.pose(params), resolution, params=params, estimated=params,
                          notes=(f"body: {_said(source, rank, landmark)}, no body reference optimisation "
                                 "(body_fit_steps = 0)",))
    weights = settings.weights or BodyFitWeights()
    fit_settings = BodyFitSettings(lr=settings.lr, occupancy_vertices=settings.occupancy_vertices,
                                   coverage_pixels=settings.coverage_pixels,
                                   pose_prior=_pose_prior() if weights.learned_pose_prior > 0 else None)
    best = None
    for source, rank, candidate in candidates:
        start = posed_body(model.pose(candidate), resolution, params=candidate)
        occupancy = encode_initial(initial, inputs, start)
        with torch.enable_grad():
            fit = optimise_body(model, candidate, occupancy=occupancy, mask=inputs.mask[0].to(dev),
                                camera=inputs.camera, steps=steps, keypoints=keypoints, settings=fit_settings,
                                weights=weights)
        energy = float(fit.losses[fit.best_step]["total"])
        if best is None or energy < best[0]:
            best = (energy, fit, rank, source)
    energy, fit, rank, source = best
    after, turned = fit.after, ""
    if front:
        R = Rotation.from_rotvec(after.global_rotation).as_matrix()
        R_front = facing_camera(R, inputs.camera)
        if not np.allclose(R, R_front):
            after = replace(after, global_rotation=tuple(float(a) for a in Rotation.from_matrix(R_front).as_rotvec()))
            turned = "; the fit faced away from a face seen from the front and was turned back to 90 degrees"
    note = (f"body: {_said(source, rank, landmark)}, {steps} steps of body reference optimisation "
            f"(energy {energy:.4g}){turned}")
    return posed_body(model.pose(after), resolution, params=after, estimated=fit.before, keypoints=keypoints,
                      notes=(note,), fit_energy=fit.losses[fit.best_step])


@lru_cache(maxsize=1)
def _pose_prior():
    """The tracked learned pose prior (``refu/body/pose_prior.npz``), loaded once; a missing file is a
    :class:`ReconstructionError` that says how to remake it."""
    from refu.body.pose_prior import default_pose_prior

    try:
        return default_pose_prior()
    except FileNotFoundError as error:
        raise ReconstructionError(str(error)) from error


@lru_cache(maxsize=1)
def _lifter():
    """The tracked pose lifter (``refu/body/pose_lifter.npz``), loaded once; a missing file is a
    :class:`ReconstructionError` that says how to remake it."""
    from refu.body.pose_lifter import default_lifter

    try:
        return default_lifter()
    except FileNotFoundError as error:
        raise ReconstructionError(str(error)) from error


def _starts(estimator: BodyEstimator | None, model: BodyModel, inputs: FramedInputs,
            keypoints: KeypointTargets | None, settings: BodyStageSettings) -> tuple[list[tuple[str, int, BodyParams]],
                                                                                      Any]:
    """The starts of the body fit, ``(source, estimator rank, params)`` each, and the landmarks'
    ``LandmarkPose`` (None without 3D landmarks); see :func:`estimated_body`."""
    from refu.inputs.landmark_init import face_towards_camera, landmark_body

    guess = None
    if estimator is not None:
        dev = next(estimator.parameters()).device
        guess = estimator.predict_sectors(inputs.image.to(dev), inputs.mask.to(dev), body=model,
                                          k=max(settings.sectors, settings.estimator_after_landmarks))[0]
    landmark = None
    if settings.start != "estimator" and keypoints is not None and keypoints.world is not None:
        lifter = _lifter() if settings.start == "lifter" else None
        if lifter is not None and not settings.lift_away and not face_towards_camera(keypoints, inputs.camera):
            lifter = None  # seen from behind or the side: MediaPipe's own 3D, as start="landmarks"
        landmark = landmark_body(model, keypoints, inputs.camera, shape=None if guess is None else guess[0].shape,
                                 lifter=lifter, limbs_from_image=settings.limbs_from_image)
    if landmark is None:
        if guess is None:
            raise ReconstructionError("no body parameters: this checkpoint has no body estimator and MediaPipe gave "
                                      "no 3D landmarks to start a body from")
        return [("estimator", r, g) for r, g in enumerate(guess[:settings.sectors])], None
    params, found = landmark
    if not found.face_visible and settings.away == "estimator" and guess is not None:
        agree = [("estimator", r, g) for r, g in enumerate(guess[:settings.sectors])
                 if _angle(_facing(g.global_rotation), found.facing_deg) <= 90.0]
        if agree:
            return agree, found
    return [("landmarks", 0, params)] + [("estimator", r, g) for r, g in enumerate(
        (guess or [])[:settings.estimator_after_landmarks])], found


@contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch threads (None: unchanged), then restore the caller's count."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _facing(rotvec) -> float:
    """Yaw (degrees) of the forward axis of a body with global rotation ``rotvec``."""
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return float(np.degrees(np.arctan2(R[0, 2], R[2, 2])))


def _angle(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _said(source: str, rank: int, landmark) -> str:
    """How the winning start was found, for the body note."""
    if source == "landmarks":
        lp = landmark
        lifted = " lifted by refu.body.pose_lifter" if "3D lifted" in lp.targets.source else ""
        return (f"estimated from MediaPipe's 3D landmarks{lifted} (facing {lp.facing_deg:.0f} degrees"
                f"{', face towards the camera' if lp.face_visible else ''}"
                f"{', its left and right swapped back' if lp.swapped else ''})")
    which = {0: "most likely", 1: "second most likely"}.get(rank, f"{rank + 1}th most likely")
    agreed = (f", agreeing with MediaPipe's facing of {landmark.facing_deg:.0f} degrees, face not towards the camera"
              if landmark is not None else "")
    return f"estimated ({which} facing direction of the estimator{agreed})"
