"""Seeded samplers of plausible body shapes and everyday poses for the Anny backend.

Poses are written once for the body's left side in Anny's local-ref axes (X = the body's left,
Y = its back, Z = up; degrees) and mirrored to the right: mirroring across the sagittal plane maps an
axis-angle (rx, ry, rz) to (rx, -ry, -rz). Signs measured on Anny 0.6: about X, +angle swings a
thigh or an upper arm backwards and bends a knee; -angle swings a thigh forwards; about Y, +angle
lowers the left arm from the A-pose (rest arms ~48 degrees below horizontal) and -angle raises it;
+X about spine/neck bones bends forwards.

Every pose gets a random perturbation (a few degrees on the main joints) and the shape sampler draws
phenotypes from ranges that keep bodies plausible (adults mostly, some teenagers). All draws come from
one ``np.random.Generator``, so a seed reproduces a subject exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from refu.body.model import BodyParams

Deg3 = tuple[float, float, float]

_ARMS_DOWN: dict[str, Deg3] = {"upperarm01.L": (0, 38, 0), "lowerarm01.L": (-8, 0, 0)}

# Left-side (and central) bones only; `_mirror` adds the right side. Degrees.
POSES: dict[str, dict[str, Deg3]] = {
    "a_pose": {},
    "standing": {**_ARMS_DOWN, "upperleg01.L": (0, -3, 0)},
    "relaxed": {"upperarm01.L": (5, 30, 0), "lowerarm01.L": (-20, 0, 0), "upperleg01.L": (-4, -4, 0),
                "spine03": (3, 0, 0)},
    "walking_l": {"upperleg01.L": (-25, 0, 0), "lowerleg01.L": (15, 0, 0), "upperleg01.R": (15, 0, 0),
                  "lowerleg01.R": (25, 0, 0), "upperarm01.L": (18, 36, 0), "upperarm01.R": (-18, -36, 0),
                  "lowerarm01.L": (-10, 0, 0), "lowerarm01.R": (-30, 0, 0)},
    "t_pose": {"upperarm01.L": (0, -45, 0)},
    "arms_up": {"upperarm01.L": (0, -115, 0), "lowerarm01.L": (0, -10, 0)},
    "arms_forward": {"upperarm01.L": (-55, 38, 0), "lowerarm01.L": (-10, 0, 0)},
    "wave_l": {"upperarm01.L": (0, -95, 0), "lowerarm01.L": (0, -60, 0), "upperarm01.R": (0, -38, 0),
               "lowerarm01.R": (-8, 0, 0)},
    "hands_on_hips": {"upperarm01.L": (8, 8, 0), "lowerarm01.L": (-35, 0, -75)},
    "arms_crossed": {"upperarm01.L": (-35, 28, 20), "lowerarm01.L": (-5, 0, -105)},
    "bend_forward": {**_ARMS_DOWN, "spine03": (18, 0, 0), "spine01": (12, 0, 0), "neck01": (-10, 0, 0)},
    "lean_side": {**_ARMS_DOWN, "spine03": (0, 12, 0), "spine01": (0, 8, 0), "upperleg01.L": (0, -6, 0)},
    "twist": {**_ARMS_DOWN, "spine03": (0, 0, 20), "spine01": (0, 0, 12), "neck01": (0, 0, -12)},
    "step_wide": {**_ARMS_DOWN, "upperleg01.L": (0, -16, 0)},
    # Harder ones.
    "squat": {"upperleg01.L": (-75, -12, 0), "lowerleg01.L": (100, 0, 0), "foot.L": (-20, 0, 0),
              "spine03": (20, 0, 0), "upperarm01.L": (-60, 35, 0)},
    "lunge": {"upperleg01.L": (-60, 0, 0), "lowerleg01.L": (65, 0, 0), "upperleg01.R": (25, 0, 0),
              "lowerleg01.R": (35, 0, 0), "upperarm01.L": (0, 20, 0), "upperarm01.R": (0, -20, 0)},
    "kick_l": {"upperleg01.L": (-70, 0, 0), "lowerleg01.L": (30, 0, 0), "upperarm01.L": (0, -20, 0),
               "upperarm01.R": (0, 10, 0), "spine03": (-5, 0, 0)},
    "reach_up_r": {"upperarm01.R": (0, 115, 0), "upperarm01.L": (0, 35, 0), "spine03": (0, 8, 0),
                   "upperleg01.R": (0, 4, 0)},
}
"""Named everyday poses (and a few harder ones), left side + spine; the right side is mirrored."""

HARD_POSES = ("squat", "lunge", "kick_l", "reach_up_r")

# Per-joint perturbation (degrees, 1 sigma) added to every sampled pose.
_JITTER: dict[str, float] = {"upperarm01": 8.0, "lowerarm01": 8.0, "upperleg01": 4.0, "lowerleg01": 4.0,
                             "spine03": 3.0, "spine01": 2.0, "neck01": 6.0, "head": 6.0}
_CENTRAL = ("spine03", "spine01", "neck01", "head")


def _mirror_name(name: str) -> str | None:
    if name.endswith(".L"):
        return name[:-2] + ".R"
    if name.endswith(".R"):
        return name[:-2] + ".L"
    return None


def _mirror(pose: dict[str, Deg3]) -> dict[str, Deg3]:
    """Complete a left-side pose with its mirrored right side (explicit right-side entries win)."""
    out = dict(pose)
    for name, (rx, ry, rz) in pose.items():
        other = _mirror_name(name)
        if other is not None and other not in pose:
            out[other] = (rx, -ry, -rz)
    return out


def pose_by_name(name: str) -> dict[str, tuple[float, float, float]]:
    """The named pose as Anny local-ref axis-angles (radians), both sides."""
    if name not in POSES:
        raise ValueError(f"unknown pose {name!r}; known: {sorted(POSES)}")
    return {k: _deg_to_rotvec(v) for k, v in _mirror(POSES[name]).items()}


def _deg_to_rotvec(euler_deg: Deg3) -> tuple[float, float, float]:
    """Small-rotation composition X then Y then Z (degrees) -> axis-angle (radians)."""
    from scipy.spatial.transform import Rotation

    return tuple(float(a) for a in Rotation.from_euler("XYZ", euler_deg, degrees=True).as_rotvec())


@dataclass(frozen=True)
class ShapeRanges:
    """Ranges the shape sampler draws Anny phenotypes from (all in [0, 1])."""

    age: tuple[float, float] = (0.45, 0.95)
    """0.5 ~ young adult in Anny's anchors; above ages the body, below 0.45 reaches children."""
    muscle: tuple[float, float] = (0.15, 0.85)
    weight: tuple[float, float] = (0.1, 0.9)
    height: tuple[float, float] = (0.1, 0.9)
    proportions: tuple[float, float] = (0.25, 0.75)


def sample_shape(rng: np.random.Generator, ranges: ShapeRanges = ShapeRanges()) -> dict[str, float]:
    """Phenotypes of one plausible body. Gender is mostly near one end (but not only)."""
    gender = float(np.clip(rng.choice([0.0, 1.0]) + rng.normal(0.0, 0.12), 0.0, 1.0))
    out = {"gender": abs(gender)}
    for name in ("age", "muscle", "weight", "height", "proportions"):
        lo, hi = getattr(ranges, name)
        # Triangular around the middle of the range: extremes are rarer than average bodies.
        out[name] = float(rng.triangular(lo, 0.5 * (lo + hi), hi))
    return out


def sample_pose(rng: np.random.Generator, *, names: tuple[str, ...] | None = None,
                hard_fraction: float = 0.15, jitter: float = 1.0) -> tuple[str, dict[str, tuple[float, float, float]]]:
    """A named pose with random perturbation: returns (name, Anny local-ref axis-angles in radians)."""
    if names is None:
        easy = tuple(n for n in POSES if n not in HARD_POSES and n != "a_pose")
        names = HARD_POSES if rng.random() < hard_fraction else easy
    name = str(rng.choice(list(names)))
    pose = _mirror(POSES[name])
    out: dict[str, Deg3] = {}
    for base, sigma in _JITTER.items():
        bones = [base] if base in _CENTRAL else [f"{base}.L", f"{base}.R"]
        for bone in bones:
            rx, ry, rz = pose.get(bone, (0.0, 0.0, 0.0))
            d = rng.normal(0.0, sigma * jitter, size=3)
            out[bone] = (rx + d[0], ry + d[1], rz + 0.5 * d[2])
    for bone, v in pose.items():
        out.setdefault(bone, v)
    return name, {k: _deg_to_rotvec(v) for k, v in out.items()}


def sample_body(rng: np.random.Generator, *, shape_ranges: ShapeRanges = ShapeRanges(),
                pose_names: tuple[str, ...] | None = None, hard_fraction: float = 0.15,
                max_yaw_deg: float = 20.0) -> tuple[str, BodyParams]:
    """A random Anny body: shape, a perturbed everyday pose and a small yaw about +Y (the subject
    still faces roughly +Z; views around it come from the cameras). Returns (pose name, params)."""
    shape = sample_shape(rng, shape_ranges)
    name, pose = sample_pose(rng, names=pose_names, hard_fraction=hard_fraction)
    yaw = math.radians(float(rng.uniform(-max_yaw_deg, max_yaw_deg)))
    return name, BodyParams(backend="anny", shape=shape, pose=pose, global_rotation=(0.0, yaw, 0.0))
