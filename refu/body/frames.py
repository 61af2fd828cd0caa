"""Frame conversions and the normalisation of a subject into the world box.

Our world frame (see ``refu.cameras``): +Y up, the subject faces +Z, +X is the subject's left,
subjects normalised into [-1, 1]^3. Anny's native frame is Z-up, metres, facing -Y, +X its left:
``R_world_anny`` maps one to the other and is used at the body-model boundary only.

Normalisation: a subject (clothed scan, or a body alone) given in metres in our axes is scaled so
that its vertical extent is ``TARGET_HEIGHT`` world units and centred on the box centre (bounding-box
centre in x, y and z). If some other extent would then leave the box with less than ``BOX_MARGIN``
to spare (arms stretched wide), the scale shrinks to keep it inside. This matches the inference-time
framing (crop by the mask's bounding box). ``Normalisation.cm_per_unit`` records the scale back to
centimetres so metrics are reported in cm as in the paper.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

TARGET_HEIGHT = 1.8
"""Vertical extent of a normalised subject in world units (the box is 2 units tall)."""
BOX_MARGIN = 0.05
"""Smallest gap (world units) kept between a normalised subject and the box faces."""

R_world_anny = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""(3, 3) rotation from Anny's axes (Z up, faces -Y) to ours (Y up, faces +Z); +X stays the left."""


def anny_to_world_axes(points: np.ndarray) -> np.ndarray:
    """Points ``(..., 3)`` in Anny's axes -> our axes (same units)."""
    return points @ R_world_anny.T


@dataclass(frozen=True)
class Normalisation:
    """Similarity ``p_world = scale * p_metric + translation`` from metres (our axes) to the box."""

    scale: float
    """World units per metre."""
    translation: tuple[float, float, float]
    """World-frame offset applied after scaling."""

    @property
    def cm_per_unit(self) -> float:
        """Centimetres per world unit (for metrics in cm)."""
        return 100.0 / self.scale

    def apply(self, points_metric: np.ndarray) -> np.ndarray:
        """Metric points ``(..., 3)`` in our axes -> world box."""
        return points_metric * self.scale + np.asarray(self.translation)

    def invert(self, points_world: np.ndarray) -> np.ndarray:
        """World-box points ``(..., 3)`` -> metres in our axes."""
        return (points_world - np.asarray(self.translation)) / self.scale

    def to_dict(self) -> dict:
        d = asdict(self)
        d["translation"] = list(self.translation)
        d["cm_per_unit"] = self.cm_per_unit
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        return cls(scale=float(d["scale"]), translation=tuple(float(x) for x in d["translation"]))


def fit_normalisation(points_metric: np.ndarray, *, target_height: float = TARGET_HEIGHT,
                      margin: float = BOX_MARGIN) -> Normalisation:
    """The normalisation that brings ``points_metric (N, 3)`` (metres, our axes, Y up) into the box."""
    points_metric = np.asarray(points_metric, dtype=np.float64)
    if points_metric.ndim != 2 or points_metric.shape[1] != 3 or len(points_metric) == 0:
        raise ValueError(f"points_metric must be (N, 3) with N > 0, got {points_metric.shape}")
    if not np.isfinite(points_metric).all():
        raise ValueError("points_metric contains NaN or inf")
    lo, hi = points_metric.min(0), points_metric.max(0)
    extent = hi - lo
    if extent[1] <= 0:
        raise ValueError("subject has no vertical extent")
    scale = target_height / extent[1]
    widest = float(extent.max()) * scale
    if widest > 2.0 - 2.0 * margin:
        scale *= (2.0 - 2.0 * margin) / widest
    centre = 0.5 * (lo + hi)
    return Normalisation(scale=float(scale), translation=tuple(float(x) for x in -centre * scale))
