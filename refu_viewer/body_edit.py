"""Hand corrections of a body fit: pure edits of a :class:`refu.body.model.BodyParams` (facing direction, one
joint's rotation as three angles, one shape phenotype), the :class:`EditHistory` (the draft body being edited
and the undo stack of bodies with their reconstructions) and the :class:`BodyRerun` request that re-runs the
pipeline from the body on the viewer's reconstruction worker.

Angles: the facing yaw is the body's forward direction (+Z at zero global rotation: facing the source
camera) about the world's +Y, in degrees; turning it rotates the global rotation about +Y, so the body turns
in place about its root. A joint's three angles are the extrinsic x-y-z Euler angles (degrees) of its Anny
``local-ref`` rotation, whose axes are Anny's world-aligned ones (x = the body's left, y = its back, z = up).

Threads: the history is shared by every browser (the panel's controls are the server's, so every browser
sees and edits one draft); each change is one read-modify-write under its lock, so two browsers editing at
once never lose an edit, and a reconstruction landing is recorded under the same lock.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from refu.body.model import BodyParams

PHENOTYPE_NAMES = ("gender", "age", "muscle", "weight", "height", "proportions")
"""Anny's shape phenotypes, each in [0, 1] (``refu.body.anny_backend.PHENOTYPES``, without importing Anny)."""
EDIT_JOINTS = ("spine01", "spine03", "neck01", "head", "upperarm01.L", "upperarm01.R", "lowerarm01.L",
               "lowerarm01.R", "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R")
"""The bones offered for editing: the ones the synthetic data poses and the body fit optimises
(``refu.body.posing.POSED_JOINTS``); a body's other posed bones are added after them."""
TOLERANCE = 1e-6
"""Changes smaller than this (degrees, phenotype units) are no edit: setting a control to the draft's own
value, as the panel does when it follows the draft, changes nothing."""


def _rotation(rotvec) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(rotvec, np.float64)).as_matrix()


def _rotvec(matrix: np.ndarray) -> tuple[float, float, float]:
    from scipy.spatial.transform import Rotation

    return tuple(float(a) for a in Rotation.from_matrix(matrix).as_rotvec())


def facing_yaw(params: BodyParams) -> float:
    """Degrees about +Y from the source camera's direction (+Z) to the body's forward direction, in (-180, 180]."""
    forward = _rotation(params.global_rotation) @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.atan2(forward[0], forward[2]))


def with_facing_yaw(params: BodyParams, yaw: float) -> BodyParams:
    """``params`` turned about +Y (about its root, tilt kept) to face ``yaw`` degrees (see :func:`facing_yaw`)."""
    turn = (float(yaw) - facing_yaw(params) + 180.0) % 360.0 - 180.0
    if abs(turn) <= TOLERANCE:
        return params
    delta = math.radians(turn)
    c, s = math.cos(delta), math.sin(delta)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return dataclasses.replace(params, global_rotation=_rotvec(turn @ _rotation(params.global_rotation)))


def joint_angles(params: BodyParams, joint: str) -> tuple[float, float, float]:
    """The x, y, z Euler angles (degrees, extrinsic) of ``joint``'s rotation (zeros at rest)."""
    from scipy.spatial.transform import Rotation

    rotvec = params.pose.get(joint, (0.0, 0.0, 0.0))
    return tuple(float(a) for a in Rotation.from_rotvec(np.asarray(rotvec, np.float64)).as_euler("xyz", degrees=True))


def with_joint_angles(params: BodyParams, joint: str, angles: tuple[float, float, float]) -> BodyParams:
    """``params`` with ``joint`` rotated by the x, y, z Euler ``angles`` (degrees, extrinsic)."""
    from scipy.spatial.transform import Rotation

    if len(angles) != 3 or not all(math.isfinite(float(a)) for a in angles):
        raise ValueError(f"angles must be three finite numbers (degrees), got {angles!r}")
    rotvec = Rotation.from_euler("xyz", [float(a) for a in angles], degrees=True).as_rotvec()
    return dataclasses.replace(params, pose={**params.pose, joint: tuple(float(a) for a in rotvec)})


def with_joint_angle(params: BodyParams, joint: str, axis: int, degrees: float) -> BodyParams:
    """``params`` with one of ``joint``'s Euler angles (``axis`` 0, 1, 2 = x, y, z) set to ``degrees``; the other
    two are read from ``params`` (never from a control that may still show another joint)."""
    angles = list(joint_angles(params, joint))
    if abs(angles[axis] - float(degrees)) <= TOLERANCE:
        return params
    angles[axis] = float(degrees)
    return with_joint_angles(params, joint, tuple(angles))


def with_phenotype(params: BodyParams, name: str, value: float) -> BodyParams:
    """``params`` with shape phenotype ``name`` set to ``value`` in [0, 1]."""
    if name not in PHENOTYPE_NAMES:
        raise ValueError(f"unknown phenotype {name!r}; known: {PHENOTYPE_NAMES}")
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"phenotype {name} must be in [0, 1], got {value!r}")
    if abs(params.shape.get(name, 0.5) - float(value)) <= TOLERANCE:
        return params
    return dataclasses.replace(params, shape={**params.shape, name: float(value)})


def editable_joints(params: BodyParams | None) -> tuple[str, ...]:
    """:data:`EDIT_JOINTS`, then the other bones ``params`` poses (sorted)."""
    extra = sorted(set(params.pose) - set(EDIT_JOINTS)) if params is not None else []
    return (*EDIT_JOINTS, *extra)


def describe_change(before: BodyParams, after: BodyParams) -> str:
    """What differs between two bodies, in words ("yaw +12 deg, upperarm01.L, weight"), or "no change"."""
    parts = []
    turn = (facing_yaw(after) - facing_yaw(before) + 180.0) % 360.0 - 180.0
    if abs(turn) > 0.05 or not np.allclose(before.global_rotation, after.global_rotation, atol=1e-6):
        parts.append(f"yaw {turn:+.0f} deg")
    for joint in sorted(set(before.pose) | set(after.pose)):
        if not np.allclose(before.pose.get(joint, (0, 0, 0)), after.pose.get(joint, (0, 0, 0)), atol=1e-6):
            parts.append(joint)
    parts += [n for n in PHENOTYPE_NAMES if abs(before.shape.get(n, 0.5) - after.shape.get(n, 0.5)) > TOLERANCE]
    if before.translation_m != after.translation_m or before.normalisation != after.normalisation:
        parts.append("placement")
    return ", ".join(parts) or "no change"


def body_json(params: BodyParams) -> bytes:
    """``params`` as ``refu.body/1`` JSON (what ``BodyParams.save`` writes and ``refu-recon --body`` reads)."""
    return json.dumps(params.to_dict(), indent=1).encode()


# ------------------------------------------------------------------------------------------- history
@dataclass(frozen=True, eq=False)
class Step:
    """One body of the undo stack and the reconstruction made from it (None once dropped to save memory)."""

    params: BodyParams
    """The body the reconstruction used (``rec.posed.params``)."""
    rec: object | None
    """Its ``refu.pipeline.Reconstruction``, or None (undo to this step re-runs from ``params``)."""
    label: str
    """How it came about ("estimated", "edit 2: yaw +30 deg", ...)."""


class EditHistory:
    """The draft body being edited and the undo stack of (body, reconstruction) steps, bottom = the first
    reconstruction; the last ``keep`` steps keep their reconstruction (older ones keep only the body)."""

    def __init__(self, *, keep: int = 3) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1 (the reconstruction on screen), got {keep}")
        self.keep = int(keep)
        self._lock = threading.Lock()
        self._steps: list[Step] = []
        self._draft: BodyParams | None = None
        self._edits = 0

    # ---------------------------------------------------------------------------------------- reading
    @property
    def draft(self) -> BodyParams | None:
        """The body being edited (None: nothing to edit, e.g. a posed mesh was given)."""
        with self._lock:
            return self._draft

    @property
    def top(self) -> Step | None:
        """The step on screen."""
        with self._lock:
            return self._steps[-1] if self._steps else None

    @property
    def steps(self) -> tuple[Step, ...]:
        """Every step, bottom first."""
        with self._lock:
            return tuple(self._steps)

    @property
    def dirty(self) -> bool:
        """Whether the draft differs from the body on screen (edited, not yet re-run)."""
        with self._lock:
            return bool(self._steps) and self._draft is not None and self._draft != self._steps[-1].params

    @property
    def can_undo(self) -> bool:
        """Whether there is a step below the one on screen."""
        with self._lock:
            return len(self._steps) > 1

    # ---------------------------------------------------------------------------------------- changes
    def start(self, params: BodyParams | None, rec: object, label: str) -> None:
        """A new reconstruction (not a body edit) landed: the history starts again from its body."""
        with self._lock:
            self._steps = [] if params is None else [Step(params, rec, label)]
            self._draft = params
            self._edits = 0

    def edit(self, change: Callable[[BodyParams], BodyParams]) -> BodyParams | None:
        """Apply ``change`` to the draft (one atomic read-modify-write); returns the new draft (None: nothing to
        edit)."""
        with self._lock:
            if self._draft is None:
                return None
            self._draft = change(self._draft)
            return self._draft

    def reset_draft(self) -> BodyParams | None:
        """Drop the edits not yet re-run: the draft is the body on screen again."""
        with self._lock:
            if self._steps:
                self._draft = self._steps[-1].params
            return self._draft

    def next_label(self, params: BodyParams) -> str:
        """The label a re-run from ``params`` will get ("edit N: what changed")."""
        with self._lock:
            below = self._steps[-1].params if self._steps else params
            return f"edit {self._edits + 1}: {describe_change(below, params)}"

    def push(self, params: BodyParams, rec: object, label: str, *, submitted: BodyParams | None = None) -> None:
        """A re-run from an edited body landed: it goes on top and becomes the draft, unless the draft was
        edited again after the re-run was asked for (from ``submitted``): those edits stay."""
        with self._lock:
            self._steps.append(Step(params, rec, label))
            if submitted is None or self._draft == submitted:
                self._draft = params
            self._edits += 1
            self._drop_old()

    def undo(self) -> Step | None:
        """Pop the step on screen; returns the one below it (now the top and the draft), or None when there is
        none (nothing changes)."""
        with self._lock:
            if len(self._steps) < 2:
                return None
            self._steps.pop()
            self._draft = self._steps[-1].params
            return self._steps[-1]

    def restored(self, params: BodyParams, rec: object) -> bool:
        """The undo's reconstruction landed: the top step keeps it (when the top is still that body); True if
        it was recorded."""
        with self._lock:
            if not self._steps or self._steps[-1].params != params:
                return False
            top = self._steps[-1]
            self._steps[-1] = dataclasses.replace(top, rec=rec)
            self._drop_old()
            return True

    def kept(self) -> int:
        """How many steps keep their reconstruction."""
        with self._lock:
            return sum(s.rec is not None for s in self._steps)

    def _drop_old(self) -> None:
        for i in range(max(0, len(self._steps) - self.keep)):
            if self._steps[i].rec is not None:
                self._steps[i] = dataclasses.replace(self._steps[i], rec=None)


# ------------------------------------------------------------------------------------------- jobs
@dataclass(frozen=True, eq=False)
class BodyRerun:
    """A reconstruction job from kept framed inputs and a body: what a body-edit job's ``Sample.image`` holds
    (the job's ``Sample.body`` is the body)."""

    inputs: object
    """``rec.inputs`` (``refu.pipeline.FramedInputs``) of the reconstruction on screen."""
    kind: Literal["edit", "undo"]
    """``edit``: a re-run from an edited body; ``undo``: back to the step below."""
    label: str
    """The step's label in the history."""
    kept: object | None = None
    """For an undo: the step's kept ``Reconstruction`` (shown again as it is, no computation), else None."""


def reconstruct_or_rerun(reconstructor) -> Callable:
    """The reconstruction jobs' function: ``reconstructor.reconstruct(image, mask, body, ...)``, except for a
    :class:`BodyRerun` image: ``reconstructor.rerun(image.inputs, body, ...)`` (every stage after the inputs:
    no decoding, segmenting or framing again), or the kept reconstruction of an undo."""
    def run(image, mask, body, *, options, progress=None, cancel=None):
        if not isinstance(image, BodyRerun):
            return reconstructor.reconstruct(image, mask, body, options=options, progress=progress, cancel=cancel)
        if image.kept is not None:
            return image.kept
        return reconstructor.rerun(image.inputs, body, options=options, progress=progress, cancel=cancel)
    return run
