"""Shared ground of refu-synth's procedural colours: the body's rest-pose :class:`Landmarks`, the colour
and pattern vocabularies (type aliases, named sRGB colours, palettes, tartans, camouflages, lettering and
seven-segment glyphs) and the small pure helpers every painter uses: the rest-point check, a lattice hash,
white and plane-wave noise, blends and soft bands, the closing-radius rule and the cylindrical chart round
a limb, and the random pick and jitter of the ``sample_*`` functions. Points are rest-pose positions in
metres, our axes (+Y up, facing +Z, +X the person's left, origin at the body root, A-pose); the helpers
take them as (3, N) float32 columns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

RGB = tuple[float, float, float]
GarmentKind = Literal["tshirt", "longsleeve", "shirt", "jacket", "trousers", "jeans", "shorts", "skirt", "dress"]
Pattern = Literal["solid", "heather", "stripes_h", "stripes_v", "checks", "plaid", "dots", "print", "denim",
                  "gradient", "camo"]
FrontDetail = Literal["none", "logo", "pocket", "buttons", "zipper", "fly"]
BackDetail = Literal["none", "number", "yoke", "pockets", "welts", "zipper"]
LogoShape = Literal["circle", "star", "stripes", "letters"]
GARMENT_KINDS: tuple[GarmentKind, ...] = ("tshirt", "longsleeve", "shirt", "jacket", "trousers", "jeans",
                                          "shorts", "skirt", "dress")
_LOWER = ("trousers", "jeans", "shorts")

# Named sRGB colours shared by the palettes below.
WHITE, CREAM, BLACK, CHARCOAL = (0.92, 0.92, 0.9), (0.9, 0.86, 0.76), (0.07, 0.07, 0.08), (0.22, 0.22, 0.24)
GREY, LIGHT_GREY, NAVY, BLUE = (0.52, 0.52, 0.53), (0.75, 0.75, 0.76), (0.11, 0.15, 0.29), (0.17, 0.33, 0.66)
SKY, RED, BURGUNDY, GREEN = (0.58, 0.73, 0.88), (0.72, 0.12, 0.13), (0.42, 0.09, 0.15), (0.15, 0.4, 0.25)
FOREST, OLIVE, KHAKI, BEIGE = (0.12, 0.26, 0.17), (0.37, 0.37, 0.21), (0.74, 0.66, 0.5), (0.82, 0.75, 0.62)
BROWN, CAMEL, MUSTARD, ORANGE = (0.38, 0.25, 0.16), (0.68, 0.5, 0.31), (0.82, 0.63, 0.16), (0.9, 0.46, 0.14)
PINK, LAVENDER, TEAL, YELLOW = (0.92, 0.62, 0.7), (0.66, 0.59, 0.8), (0.08, 0.44, 0.47), (0.94, 0.83, 0.3)
PURPLE, CORAL, MINT, GOLD = (0.38, 0.18, 0.45), (0.93, 0.45, 0.4), (0.64, 0.85, 0.74), (0.8, 0.6, 0.28)
DENIMS: tuple[RGB, ...] = ((0.1, 0.14, 0.26), (0.18, 0.27, 0.44), (0.4, 0.51, 0.66), (0.11, 0.11, 0.13),
                           (0.36, 0.37, 0.4))
"""Dark, mid and light indigo, black and grey denim."""
_TOPS = (WHITE, WHITE, BLACK, BLACK, GREY, LIGHT_GREY, NAVY, NAVY, RED, BLUE, GREEN, OLIVE, MUSTARD, PINK,
         SKY, BURGUNDY, CHARCOAL, ORANGE, TEAL, YELLOW, LAVENDER, CORAL, MINT, CREAM)
_SHIRTS = (WHITE, WHITE, SKY, SKY, PINK, NAVY, BLACK, OLIVE, BURGUNDY, KHAKI, LIGHT_GREY, CREAM, LAVENDER)
_JACKETS = (BLACK, BLACK, NAVY, OLIVE, CAMEL, BROWN, CHARCOAL, GREY, KHAKI, BURGUNDY, FOREST)
_CHINOS = (KHAKI, KHAKI, BEIGE, OLIVE, NAVY, NAVY, BLACK, CHARCOAL, GREY, BROWN, CAMEL, CREAM)
_SKIRTS = (BLACK, BLACK, NAVY, BURGUNDY, CAMEL, GREY, OLIVE, PINK, WHITE, MUSTARD, FOREST)
_DRESSES = (BLACK, NAVY, RED, BURGUNDY, GREEN, PINK, SKY, YELLOW, WHITE, LAVENDER, CORAL, TEAL, MUSTARD)
_TARTANS: tuple[tuple[RGB, ...], ...] = (
    (RED, NAVY, FOREST, YELLOW), (NAVY, FOREST, BLACK, BLUE), (RED, BLACK), (CHARCOAL, LIGHT_GREY, WHITE),
    (CAMEL, BROWN, CREAM, RED), (BLUE, SKY, WHITE, NAVY), (FOREST, OLIVE, BLACK, MUSTARD), (BURGUNDY, NAVY, CREAM))
_CAMOS: tuple[tuple[RGB, ...], ...] = (((0.4, 0.4, 0.26), (0.24, 0.27, 0.16), (0.5, 0.43, 0.3), (0.12, 0.12, 0.1)),
                                       ((0.62, 0.6, 0.56), (0.36, 0.36, 0.36), (0.2, 0.2, 0.21), (0.85, 0.84, 0.82)))
# 3x5 bar glyphs for chest lettering ('#' = ink), rows top to bottom: A C E F H I L O P R S T U V X Y Z D G M.
_GLYPHS = np.array([[[c == "#" for c in row] for row in g.split()] for g in (
    ".#. #.# ### #.# #.#", "### #.. #.. #.. ###", "### #.. ##. #.. ###", "### #.. ##. #.. #..",
    "#.# #.# ### #.# #.#", "### .#. .#. .#. ###", "#.. #.. #.. #.. ###", "### #.# #.# #.# ###",
    "### #.# ### #.. #..", "##. #.# ##. #.# #.#", "### #.. ### ..# ###", "### .#. .#. .#. .#.",
    "#.# #.# #.# #.# ###", "#.# #.# #.# #.# .#.", "#.# #.# .#. #.# #.#", "#.# #.# .#. .#. .#.",
    "### ..# .#. #.. ###", "##. #.# #.# #.# ##.", "### #.. #.# #.# ###", "#.# ### ### #.# #.#")])
_SEVEN_SEGMENTS = np.array([[c == "1" for c in s] for s in (  # segments a b c d e f g per digit
    "1111110", "0110000", "1101101", "1111001", "0110011", "1011011", "1011111", "1110000", "1111111",
    "1111011")])


@dataclass(frozen=True, eq=False)
class Landmarks:
    """Rest-pose body landmarks (metres, our axes, origin at the body root between the hips, A-pose)."""

    axis_x: float
    """x of the vertical body axis through the torso."""
    axis_z: float
    """z of the vertical body axis through the torso."""
    neck_y: float
    """Height of the neck base."""
    chest_y: float
    """Height of the chest (nipple line)."""
    waist_y: float
    """Height of the natural waist; trousers and skirts end at it (waistband just below)."""
    hip_y: float
    """Height of the hip joints."""
    crotch_y: float
    """Height of the crotch."""
    knee_y: float
    """Height of the knee joints."""
    ankle_y: float
    """Height of the ankle joints."""
    torso_half_width: float
    """Half the torso's width at the chest (x)."""
    torso_half_depth: float
    """Half the torso's depth at the chest (z), measured from the axis."""
    eye_l: np.ndarray
    """(3,) centre of the left (+X) eyeball."""
    eye_r: np.ndarray
    """(3,) centre of the right eyeball."""
    mouth: np.ndarray
    """(3,) front surface point between the lips."""
    head_top_y: float
    """Height of the top of the head."""
    floor_y: float | None = None
    """Height of the soles; None -> ankle_y - 0.07."""
    eye_radius: float = 0.016
    """Eyeball radius (Anny's eyes: 1.6 cm)."""
    arm_l: np.ndarray | None = None
    """(3, 3) left shoulder, elbow and wrist joint centres; None -> typical A-pose proportions."""
    arm_r: np.ndarray | None = None
    """(3, 3) right shoulder, elbow and wrist joint centres; None -> mirror of the default."""
    leg_l: np.ndarray | None = None
    """(3, 3) left hip, knee and ankle joint centres; None -> typical proportions."""
    leg_r: np.ndarray | None = None
    """(3, 3) right hip, knee and ankle joint centres; None -> mirror of the default."""

    def __post_init__(self) -> None:
        for name in ("axis_x", "axis_z", "neck_y", "chest_y", "waist_y", "hip_y", "crotch_y", "knee_y", "ankle_y",
                     "torso_half_width", "torso_half_depth", "head_top_y", "eye_radius"):
            object.__setattr__(self, name, float(getattr(self, name)))  # numpy scalars would promote to float64
        for name in ("eye_l", "eye_r", "mouth"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,):
                raise ValueError(f"{name} must be (3,), got {value.shape}")
            object.__setattr__(self, name, value)
        floor = self.ankle_y - 0.07 if self.floor_y is None else float(self.floor_y)
        object.__setattr__(self, "floor_y", floor)
        s = (self.head_top_y - floor) / 1.625  # defaults scale Anny's default adult (1.625 m)
        w, ax, az = self.torso_half_width, self.axis_x, self.axis_z
        for name, side in (("arm_l", 1.0), ("arm_r", -1.0), ("leg_l", 1.0), ("leg_r", -1.0)):
            value = getattr(self, name)
            if value is None and name.startswith("arm"):
                sh = np.array([ax + side * 1.18 * w, self.neck_y - 0.073 * s, az - 0.027 * s])
                el = sh + s * np.array([side * 0.169, -0.188, 0.006])
                value = [sh, el, el + s * np.array([side * 0.116, -0.118, 0.155])]
            elif value is None:
                value = [[ax + side * 0.73 * w, self.hip_y, az - 0.044 * s],
                         [ax + side * 0.95 * w, self.knee_y, az - 0.012 * s],
                         [ax + side * 1.21 * w, self.ankle_y, az - 0.04 * s]]
            value = np.asarray(value, dtype=np.float64)
            if value.shape != (3, 3):
                raise ValueError(f"{name} must be (3, 3), got {value.shape}")
            object.__setattr__(self, name, value)


def example_landmarks() -> Landmarks:
    """Landmarks of Anny's default adult (1.625 m) in its rest pose, measured from the model."""
    return Landmarks(
        axis_x=0.0, axis_z=0.04, neck_y=0.5, chest_y=0.3, waist_y=0.15, hip_y=0.0, crotch_y=-0.07,
        knee_y=-0.396, ankle_y=-0.796, torso_half_width=0.14, torso_half_depth=0.093,
        eye_l=np.array([0.0297, 0.6486, 0.1076]), eye_r=np.array([-0.0295, 0.6486, 0.1076]),
        mouth=np.array([0.0, 0.59, 0.138]), head_top_y=0.759, floor_y=-0.866,
        arm_l=np.array([[0.165, 0.427, 0.013], [0.334, 0.239, 0.019], [0.45, 0.121, 0.174]]),
        arm_r=np.array([[-0.165, 0.427, 0.013], [-0.334, 0.239, 0.019], [-0.45, 0.121, 0.174]]),
        leg_l=np.array([[0.102, -0.007, -0.004], [0.133, -0.396, 0.028], [0.17, -0.796, 0.0]]),
        leg_r=np.array([[-0.102, -0.007, -0.004], [-0.133, -0.396, 0.028], [-0.17, -0.796, 0.0]]))


def _columns(rest: np.ndarray) -> np.ndarray:
    """Check rest points (N, 3) and return them as contiguous float32 rows x, y, z: (3, N)."""
    p = np.asarray(rest)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"rest must be (N, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("rest contains NaN or inf")
    return np.ascontiguousarray(p.T, dtype=np.float32)


def _hash01(cells: tuple[np.ndarray, ...], seed: int) -> np.ndarray:
    """Integer lattice cells -> uniform float32 in [0, 1) (a multiply-xorshift hash)."""
    h = np.full(cells[0].shape, (seed * 0x9E3779B1 + 0x632BE5AB) & 0xFFFFFFFF, dtype=np.uint32)
    for k, c in zip((0x8DA6B343, 0xD8163841, 0xCB1AB31F), cells):
        h ^= c.astype(np.int32).view(np.uint32) * np.uint32(k)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(2.0**-24)


def _grain(q: np.ndarray, cell: float | tuple[float, float, float], seed: int) -> np.ndarray:
    """White noise in [-1, 1] on axis-aligned cells of size ``cell`` (metres) at points q (3, N)."""
    inv = 1.0 / np.broadcast_to(np.asarray(cell, dtype=np.float32), (3,))
    return 2.0 * _hash01(tuple(np.floor(q[k] * inv[k]) for k in range(3)), seed) - 1.0


def _waves(q: np.ndarray, seed: int, wavelength: float, n: int = 3) -> np.ndarray:
    """Smooth solid noise in about [-1, 1] at points q (3, N): n plane waves of random direction."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    k = (d / np.linalg.norm(d, axis=1, keepdims=True) * (2 * np.pi / (wavelength * rng.uniform(0.6, 1.4, (n, 1)))))
    k, phase = k.astype(np.float32), rng.uniform(0, 2 * np.pi, n).astype(np.float32)
    acc = np.zeros(q.shape[1], np.float32)
    for j in range(n):
        acc += np.sin(q[0] * k[j, 0] + q[1] * k[j, 1] + q[2] * k[j, 2] + phase[j])
    return acc * np.float32(1.4 / n)


def _slubs(q: np.ndarray, seed: int) -> np.ndarray:
    """Denim's vertical yarn streaks: white noise on 6 mm x 6 cm cells, in [-1, 1]."""
    return _grain(q, (0.006, 0.06, 0.006), seed)


def _mix(c: np.ndarray, color, w) -> np.ndarray:
    """Blend colours c (M, 3) towards color ((3,) or (M, 3)) by weight w (M,) or scalar."""
    w = np.asarray(w, dtype=np.float32)
    return c + (np.asarray(color, dtype=np.float32) - c) * (w[:, None] if w.ndim else w)


def _band(phase: np.ndarray, duty: float, soft: float) -> np.ndarray:
    """Weight of the band [0, duty) of each unit period, edges softened over ``soft`` periods."""
    g = phase - 0.5 * duty
    return np.clip(0.5 + (0.5 * duty - np.abs(g - np.round(g))) / soft, 0.0, 1.0)


def _closing_radius(radius: float, period: float) -> float:
    """Chart radius near ``radius`` whose circumference is a whole number of ``period`` repeats."""
    return max(1, round(2 * np.pi * radius / period)) * period / (2 * np.pi)


def _limb_chart(q: np.ndarray, idx: np.ndarray, joints: np.ndarray,
                side: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chart of points q[:, idx] (q (3, N)) round a joint polyline (K, 3): arc length s, angle theta and
    distance from the axis, each (M,).

    A point belongs to the segment between the planes bisecting the joints; theta is 0 at the front
    (+Z) and +pi/2 towards the body's midline below the limb (inner leg, underarm).
    """
    joints = joints.astype(np.float32)
    dn = np.diff(joints, axis=0)
    length = np.linalg.norm(dn, axis=1)
    dn /= length[:, None]
    x, y, z = q[0, idx], q[1, idx], q[2, idx]
    seg = np.zeros(len(idx), np.int8)
    for j in range(1, len(joints) - 1):
        n = dn[j - 1] + dn[j]
        seg += ((x - joints[j, 0]) * n[0] + (y - joints[j, 1]) * n[1] + (z - joints[j, 2]) * n[2] > 0)
    s, theta, dist = (np.empty(len(idx), np.float32) for _ in range(3))
    for k in range(len(dn)):
        i = np.flatnonzero(seg == k)
        d = dn[k]
        front = np.array([0.0, 0.0, 1.0], np.float32) - d[2] * d
        front /= np.linalg.norm(front)
        inner = side * np.cross(d, front)
        r = [c[i] - joints[k, a] for a, c in enumerate((x, y, z))]
        t = r[0] * d[0] + r[1] * d[1] + r[2] * d[2]
        r = [r[a] - t * d[a] for a in range(3)]
        s[i] = t + length[:k].sum()
        theta[i] = np.arctan2(sum(r[a] * inner[a] for a in range(3)), sum(r[a] * front[a] for a in range(3)))
        dist[i] = np.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
    return s, theta, dist


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def _jitter(rng: np.random.Generator, color: RGB, amount: float = 0.04) -> RGB:
    scale = 1.0 + rng.uniform(-amount, amount)
    return tuple(float(np.clip(x * scale + rng.uniform(-amount, amount) * 0.5, 0, 1)) for x in color)
