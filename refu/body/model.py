"""The body-model interface: parameters in, posed mesh and keypoints out, in our world frame.

`BodyParams` is the serialisable description of one body (backend name, shape, per-joint pose,
global placement, and the normalisation into the world box); it round-trips through the JSON format
``refu.body/1`` that the data pipeline writes beside every subject and that users may pass at inference.
`BodyModel` is the protocol a backend implements (Anny by default, SMPL/SMPL-X when a user supplies the
licensed model files). Nothing here assumes Anny: pose is a mapping joint-name -> axis-angle in the
backend's own convention, shape a mapping name -> value.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from refu.body.frames import Normalisation

BODY_FORMAT = "refu.body/1"


@dataclass(frozen=True)
class BodyParams:
    """One body: shape, pose and placement. Angles in radians."""

    backend: str = "anny"
    """Name of the body model these parameters belong to ("anny", "smplx", "smpl")."""
    shape: dict[str, float] = field(default_factory=dict)
    """Shape parameters by name (Anny phenotypes in [0, 1]); missing ones take the backend default."""
    pose: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """Per-joint axis-angle rotations (radians) in the backend's convention; missing joints are at rest."""
    global_rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Axis-angle (radians) in our world axes, applied about the body's root after posing."""
    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Metres in our axes, applied after the global rotation."""
    normalisation: Normalisation | None = None
    """Maps the metric body into the world box; None keeps it in metres."""

    def __post_init__(self) -> None:
        values = [*self.shape.values(), *self.global_rotation, *self.translation_m]
        values += [a for rot in self.pose.values() for a in rot]
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError("body parameters contain NaN or inf")
        for name, rot in self.pose.items():
            if len(rot) != 3:
                raise ValueError(f"pose[{name!r}] must be an axis-angle triple, got {len(rot)} values")

    def with_normalisation(self, normalisation: Normalisation | None) -> BodyParams:
        return replace(self, normalisation=normalisation)

    # -------------------------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        return {
            "format": BODY_FORMAT,
            "backend": self.backend,
            "shape": {k: float(v) for k, v in self.shape.items()},
            "pose": {k: [float(a) for a in v] for k, v in self.pose.items()},
            "global_rotation": [float(a) for a in self.global_rotation],
            "translation_m": [float(a) for a in self.translation_m],
            "normalisation": None if self.normalisation is None else self.normalisation.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> BodyParams:
        if not isinstance(d, dict) or d.get("format") != BODY_FORMAT:
            raise ValueError(f"not a body-parameter file: expected \"format\": \"{BODY_FORMAT}\"")
        try:
            norm = d.get("normalisation")
            return cls(
                backend=str(d["backend"]),
                shape={str(k): float(v) for k, v in d.get("shape", {}).items()},
                pose={str(k): tuple(float(a) for a in v) for k, v in d.get("pose", {}).items()},
                global_rotation=tuple(float(a) for a in d.get("global_rotation", (0, 0, 0))),
                translation_m=tuple(float(a) for a in d.get("translation_m", (0, 0, 0))),
                normalisation=None if norm is None else Normalisation.from_dict(norm),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"malformed body-parameter file: {err}") from err

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> BodyParams:
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
        return cls.from_dict(data)


@dataclass(frozen=True, eq=False)
class BodyMesh:
    """A posed body in our world frame (world box if normalised, else metres)."""

    vertices: np.ndarray
    """(V, 3) float64."""
    faces: np.ndarray
    """(F, 3) int64, outward-facing."""
    joints: np.ndarray
    """(J, 3) joint (bone head) positions."""
    joint_names: tuple[str, ...]
    """Names of the J joints."""
    keypoints: np.ndarray
    """(K, 3) keypoints (COCO-17 order first, then backend extras)."""
    keypoint_names: tuple[str, ...]
    """Names of the K keypoints."""

    def joint(self, name: str) -> np.ndarray:
        return self.joints[self.joint_names.index(name)]


@runtime_checkable
class BodyModel(Protocol):
    """What every body backend provides."""

    name: str
    """Backend name, matching ``BodyParams.backend``."""

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) triangle indices shared by every body of this model."""

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the joints a pose may rotate."""

    def default_shape(self) -> dict[str, float]:
        """Shape parameters of the average body."""

    def pose(self, params: BodyParams) -> BodyMesh:
        """Posed mesh, joints and keypoints for one body (normalised if ``params.normalisation``)."""

    def rest(self, params: BodyParams) -> BodyMesh:
        """The same body in the backend's rest pose, metres, our axes, root at the origin."""
