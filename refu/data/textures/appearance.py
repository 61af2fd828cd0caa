"""Skin, hair and shoe colours of refu-synth: the frozen looks :class:`SkinTone`, :class:`HairLook` and
:class:`ShoeLook`, a ``sample_*`` function for each (skin from very light to very dark with lip, brow and
iris colours; natural hair colours, sometimes with lighter ends; sneakers, leather shoes or boots), and the
painters that colour rest positions from them: skin with the face (lips, eyebrows, cheeks, eyes) placed by
the landmarks, hair as strand streaks running down from the crown, and each shoe read in its foot's frame
(sole band, stripe, heel tab, laces, welt).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from refu.data.textures.common import (
    BEIGE, BLACK, BLUE, CREAM, GREEN, GREY, LIGHT_GREY, NAVY, OLIVE, ORANGE, RED, RGB, SKY, WHITE, Landmarks,
    _columns, _grain, _hash01, _jitter, _mix, _pick, _waves,
)


@dataclass(frozen=True)
class HairLook:
    """Hair colour with strand streaks, a highlight colour and optionally lighter (or darker) ends."""

    color: RGB
    """Base sRGB colour."""
    highlight: RGB
    """Colour the brightest strands move towards."""
    tip_color: RGB
    """Colour of the ends (long hair below the eyes)."""
    tip_strength: float = 0.0
    """How far the ends move towards tip_color, [0, 1]."""
    streak: float = 0.25
    """Strand contrast, [0, 1]."""
    seed: int = 0
    """Seed of the strand noise."""


@dataclass(frozen=True)
class ShoeLook:
    """Shoe colours: upper, a sole band, and for sneakers a side stripe, heel tab and laces."""

    style: Literal["sneaker", "leather", "boot"]
    """Sneakers get stripes, a heel tab, lace bands and a rubber toe; leather and boots a welt and toe seam."""
    upper: RGB
    """sRGB of the upper."""
    sole: RGB
    """sRGB of the sole band."""
    accent: RGB
    """Side stripe and heel tab (sneakers), welt line (leather, boots)."""
    laces: RGB
    """sRGB of the laces."""
    stripe: Literal["none", "swoosh", "bars"] = "none"
    """Sneaker side decoration: a tapering swoosh or three slanted bars."""
    sole_height: float = 0.025
    """Height of the sole band above floor_y (metres)."""
    seed: int = 0
    """Seed of the leather/canvas grain."""


@dataclass(frozen=True)
class SkinTone:
    """Skin colour and the face colours painted from the landmarks."""

    base: RGB
    """sRGB skin albedo."""
    lip: RGB
    """sRGB of the lips."""
    brow: RGB
    """sRGB of the eyebrows."""
    iris: RGB
    """sRGB of the iris."""
    blush: float = 0.03
    """Redness added on the cheeks."""
    seed: int = 0
    """Seed of the low-frequency skin variation."""


_HAIRS: tuple[tuple[RGB, RGB, float], ...] = (  # colour, highlight, sampling weight
    ((0.045, 0.04, 0.035), (0.16, 0.14, 0.13), 0.25), ((0.13, 0.08, 0.05), (0.3, 0.2, 0.12), 0.22),
    ((0.28, 0.18, 0.1), (0.5, 0.36, 0.22), 0.16), ((0.45, 0.32, 0.19), (0.66, 0.52, 0.34), 0.08),
    ((0.74, 0.6, 0.38), (0.92, 0.84, 0.64), 0.1), ((0.5, 0.2, 0.09), (0.75, 0.42, 0.22), 0.07),
    ((0.5, 0.5, 0.5), (0.82, 0.82, 0.8), 0.08), ((0.76, 0.76, 0.74), (0.93, 0.93, 0.92), 0.04))


def sample_hair_look(rng: np.random.Generator) -> HairLook:
    """Black, dark/medium/light brown, blonde, red, grey or white hair; sometimes lighter ends."""
    w = np.array([h[2] for h in _HAIRS])
    base, highlight, _ = _HAIRS[int(rng.choice(len(_HAIRS), p=w / w.sum()))]
    base = _jitter(rng, base, 0.08)
    tips = rng.random() < 0.15
    tip = _jitter(rng, _pick(rng, ((0.8, 0.66, 0.42), (0.62, 0.45, 0.28), (0.55, 0.3, 0.4)))) if tips else base
    return HairLook(color=base, highlight=_jitter(rng, highlight, 0.05), tip_color=tip,
                    tip_strength=float(rng.uniform(0.5, 0.9)) if tips else 0.0,
                    streak=float(rng.uniform(0.2, 0.45)), seed=int(rng.integers(2**31)))


def hair_colors(look: HairLook, rest: np.ndarray, landmarks: Landmarks) -> np.ndarray:
    """Hair colours (N, 3) float32 sRGB: strand streaks running down from the crown, lighter ends.

    Strands are 5 mm x 3 cm cells round the head's vertical axis, blended bilinearly, over 1.2 cm wide
    streaks that run the whole length.
    """
    q, lm = _columns(rest), landmarks
    eye = (0.5 * (lm.eye_l + lm.eye_r)).tolist()
    theta = np.arctan2(q[0] - eye[0], q[2] - eye[2] + 0.075)
    fu, fy = theta * np.float32(0.09 / 0.005), q[1] * np.float32(1 / 0.03)
    iu, iy = np.floor(fu), np.floor(fy)
    gu, gy = fu - iu, fy - iy
    gy = gy * gy * (3 - 2 * gy)
    fine = sum(_hash01((iu + a, iy + b), look.seed) * (gu if a else 1 - gu) * (gy if b else 1 - gy)
               for a in (0, 1) for b in (0, 1))
    coarse = _hash01((np.floor(theta * np.float32(0.09 / 0.012)),), look.seed + 1)
    s = 0.65 * fine + 0.35 * coarse
    c = np.asarray(look.color, np.float32) * (1 + look.streak * (s - 0.5) * 1.6)[:, None]
    c = _mix(c, look.highlight, np.clip((s - 0.72) / 0.28, 0, 1) * look.streak * 1.5)
    if look.tip_strength > 0:
        c = _mix(c, look.tip_color, np.clip((eye[1] - 0.03 - q[1]) / 0.25, 0, 1) * look.tip_strength)
    return np.clip(c, 0, 1).astype(np.float32, copy=False)


def sample_shoe_look(rng: np.random.Generator) -> ShoeLook:
    """Sneakers (often white or with a side stripe), leather shoes (black, browns) or boots."""
    style = _pick(rng, ("sneaker", "sneaker", "sneaker", "leather", "leather", "boot"))
    if style == "sneaker":
        upper = _jitter(rng, _pick(rng, (WHITE, WHITE, BLACK, GREY, NAVY, RED, LIGHT_GREY, BEIGE, OLIVE, SKY)))
        sole = _pick(rng, (WHITE, WHITE, CREAM, BLACK, (0.62, 0.42, 0.22)) if upper != WHITE else (WHITE, CREAM, GREY))
        accent = _jitter(rng, _pick(rng, (BLACK, NAVY, RED, WHITE, BLUE, GREEN, ORANGE, GREY)))
        return ShoeLook(style=style, upper=upper, sole=sole, accent=accent, laces=_pick(rng, (WHITE, upper, accent)),
                        stripe=_pick(rng, ("swoosh", "bars", "none")), sole_height=float(rng.uniform(0.022, 0.035)),
                        seed=int(rng.integers(2**31)))
    leather = ((0.06, 0.05, 0.05), (0.06, 0.05, 0.05), (0.3, 0.17, 0.09), (0.48, 0.3, 0.16), (0.3, 0.08, 0.08))
    upper = _jitter(rng, _pick(rng, leather + ((0.55, 0.42, 0.28),) * (style == "boot")), 0.03)
    sole = _pick(rng, ((0.05, 0.05, 0.05), (0.35, 0.22, 0.12), (0.55, 0.38, 0.2)))
    return ShoeLook(style=style, upper=upper, sole=sole, accent=tuple(min(1.0, 1.35 * x + 0.04) for x in upper),
                    laces=tuple(0.6 * x for x in upper), sole_height=float(rng.uniform(0.012, 0.018) if style ==
                                                                          "leather" else rng.uniform(0.025, 0.035)),
                    seed=int(rng.integers(2**31)))


def shoe_colors(look: ShoeLook, rest: np.ndarray, landmarks: Landmarks) -> np.ndarray:
    """Shoe colours (N, 3) float32 sRGB: upper, sole band near the floor, stripe, heel tab, laces.

    Each point is read in its foot's frame: lateral offset from the ankle joint (outwards > 0), forward
    offset z from the ankle, height above floor_y.
    """
    pts, lm = _columns(rest), landmarks
    left = pts[0] >= lm.axis_x
    ankle = [np.where(left, np.float32(lm.leg_l[2, a]), np.float32(lm.leg_r[2, a])) for a in (0, 2)]
    lat = (pts[0] - ankle[0]) * np.where(left, np.float32(1), np.float32(-1))
    fz, q = pts[2] - ankle[1], pts[1] - np.float32(lm.floor_y + look.sole_height)  # q: height above the sole
    scale = (lm.head_top_y - lm.floor_y) / 1.625
    toe, heel = 0.19 * scale, -0.057 * scale
    c = np.asarray(look.upper, np.float32) * (1 + 0.04 * _waves(pts, look.seed, 0.06)
                                              + 0.02 * _grain(pts, 0.003, look.seed + 1))[:, None]
    top = (np.abs(lat) < 0.017) & (q > 0.03)
    if look.style == "sneaker":
        side = np.abs(lat) > 0.02
        if look.stripe == "swoosh":
            centre = 0.03 - 0.2 * (fz - 0.02)
            c[side & (np.abs(q - centre) < 0.008 * np.clip((toe - 0.03 - fz) / 0.08, 0, 1) + 0.002)
              & (fz > heel + 0.03) & (q > 0.004)] = look.accent
        elif look.stripe == "bars":
            k = (fz - 0.4 * q - 0.02) / 0.022
            c[side & (k > 0) & (k < 3) & (k % 1 < 0.55) & (q > 0.004) & (q < 0.055)] = look.accent
        c[(fz < heel + 0.025) & (q > 0.0) & (q < 0.05)] = look.accent
        laces = top & (fz > 0.03 * scale) & (fz < 0.12 * scale)
        crossing = ((fz[laces] / 0.016) % 1 < 0.6)[:, None]
        c[laces] = np.where(crossing, np.asarray(look.laces, np.float32), c[laces] * 0.85)
        c[(fz > toe - 0.035) & (q < 0.02)] = look.sole
    else:
        laces = top & (fz > 0.03 * scale) & (fz < 0.09 * scale) & ((fz / 0.014) % 1 < 0.5)
        c[laces] = look.laces
        c[(np.abs(fz - toe + 0.055) < 0.003) & (q > 0)] *= 0.7  # toe-cap seam
        c[(q > -0.004) & (q < 0.0)] = look.accent  # welt
    sole = np.flatnonzero(q < 0)
    c[sole] = np.asarray(look.sole, np.float32) * (1 + 0.03 * _grain(pts[:, sole], 0.004, look.seed + 2))[:, None]
    return np.clip(c, 0, 1).astype(np.float32, copy=False)


_SKIN_ANCHORS = np.array([(0.97, 0.82, 0.72), (0.93, 0.75, 0.63), (0.85, 0.64, 0.5), (0.73, 0.52, 0.37),
                          (0.55, 0.37, 0.25), (0.36, 0.23, 0.16), (0.24, 0.15, 0.11)], np.float64)
"""sRGB skin albedos from very light to very dark (Fitzpatrick I-VI and beyond)."""
_IRISES = ((0.22, 0.13, 0.07), (0.36, 0.22, 0.11), (0.42, 0.36, 0.18), (0.3, 0.42, 0.26), (0.3, 0.45, 0.62),
           (0.45, 0.5, 0.52))


def sample_skin_tone(rng: np.random.Generator, *, darkness: float | None = None) -> SkinTone:
    """A skin tone from very light to very dark with a jittered undertone, plus lip, brow and iris colours.

    darkness in [0, 1] (0 very light, 1 very dark) picks the tone; None draws it uniformly.
    """
    t = (rng.uniform(0, 1) if darkness is None else float(np.clip(darkness, 0, 1))) * (len(_SKIN_ANCHORS) - 1)
    k = min(int(t), len(_SKIN_ANCHORS) - 2)
    base = _SKIN_ANCHORS[k] + (t - k) * (_SKIN_ANCHORS[k + 1] - _SKIN_ANCHORS[k])
    base = np.clip(base * rng.uniform(0.96, 1.04) + np.array([0.015, 0.0, -0.015]) * rng.uniform(-1, 1), 0, 1)
    lip = np.clip(base * np.array([0.86, 0.6, 0.62]) + np.array([0.06, 0.0, 0.02]), 0, 1)
    brow = np.clip(base * rng.uniform(0.18, 0.4) * np.array([1.0, 0.9, 0.85]), 0, 1)
    light = t / (len(_SKIN_ANCHORS) - 1)
    w = np.array([1.0 + 4 * light, 2.0 + 3 * light, 1.0, 1.5 - light, 2.0 - 1.9 * light, 1.0 - 0.9 * light])
    iris = _IRISES[int(rng.choice(len(_IRISES), p=w / w.sum()))]
    return SkinTone(base=tuple(map(float, base)), lip=tuple(map(float, lip)), brow=tuple(map(float, brow)),
                    iris=_jitter(rng, iris, 0.05), blush=float(rng.uniform(0.0, 0.05)), seed=int(rng.integers(2**31)))


def skin_colors(tone: SkinTone, rest: np.ndarray, landmarks: Landmarks, *,
                eyeball: np.ndarray | None = None) -> np.ndarray:
    """Skin colours (N, 3) float32 sRGB with lips, eyebrows, cheeks and eyes painted from the landmarks.

    Args:
        tone: the skin tone.
        rest: (N, 3) rest-pose positions (metres, our axes).
        landmarks: the body's rest-pose landmarks.
        eyeball: optional (N,) bool, True on eyeball vertices (pass it: it is the robust way). The eye
            centres are then the bounding-box centres of the flagged points on each side of axis_x,
            whatever eye_l/eye_r say, so flag whole eyeballs; without it a point within eye_radius + 1 mm
            of eye_l/eye_r counts as eyeball.
            Eyeballs look along +Z: pupil within 11.5 degrees of it, iris within 30 degrees, sclera beyond
            (the thresholds fall between the vertex rings of Anny's 72-vertex eyes).
    """
    pts, lm = _columns(rest), landmarks
    n = pts.shape[1]
    if eyeball is not None and np.shape(eyeball) != (n,):
        raise ValueError(f"eyeball must be ({n},), got {np.shape(eyeball)}")
    tint = np.float32(0.025) * _waves(pts, tone.seed + 2, 0.15)
    c = np.asarray(tone.base, np.float32) * (1 + 0.04 * _waves(pts, tone.seed, 0.25)
                                             + 0.012 * _grain(pts, 0.004, tone.seed + 1))[:, None]
    c[:, 0] *= 1 + tint
    eyes = np.stack([lm.eye_l, lm.eye_r]).astype(np.float32)
    if eyeball is not None:
        for k, side in ((0, 1.0), (1, -1.0)):
            sel = np.asarray(eyeball, bool) & ((pts[0] - lm.axis_x) * side > 0)
            if sel.any():
                eyes[k] = 0.5 * (pts[:, sel].min(1) + pts[:, sel].max(1))
    face = np.flatnonzero((np.abs(pts[0] - eyes[:, 0].mean()) < 0.1) & (pts[1] > np.float32(lm.mouth[1] - 0.05))
                          & (pts[1] < eyes[0, 1] + 0.06) & (pts[2] > eyes[:, 2].min() - 0.05))
    q, cf = pts[:, face].T, c[face]
    m = (q - lm.mouth.astype(np.float32))
    r2 = (m[:, 0] / 0.024) ** 2 + (m[:, 1] / np.where(m[:, 1] > 0, 0.0105, 0.0125)) ** 2
    lips = (m[:, 2] > -0.035) & (r2 < 1.2)
    cf[lips] = _mix(cf[lips], np.asarray(tone.lip) * np.where(np.abs(m[lips, 1:2]) < 0.0025, 0.7, 1.0),
                    np.clip((1.2 - r2[lips]) / 0.4, 0, 1))
    cf[(m[:, 2] < -0.006) & (m[:, 2] > -0.02) & (r2 < 0.5)] = (0.3, 0.1, 0.1)  # mouth interior, not the chin
    for side, e in ((1.0, eyes[0]), (-1.0, eyes[1])):
        d = q - e
        t = (d[:, 0] - side * 0.004) / 0.025
        arc = 0.025 + 0.005 * (1 - t * t) - 0.003 * side * t
        thick = 0.005 * (1 - 0.35 * np.clip(side * t, 0, 1))
        w = np.clip((1 - np.abs(t)) / 0.25, 0, 1) * np.clip((thick - np.abs(d[:, 1] - arc)) / 0.0015 + 0.5, 0, 1)
        brow = (d[:, 2] > 0) & (w > 0)
        cf[brow] = _mix(cf[brow], tone.brow, 0.9 * w[brow])
        cheek = np.exp(-((d[:, 0] - side * 0.008) ** 2 + (d[:, 1] + 0.038) ** 2) / 0.02**2) * (d[:, 2] > 0)
        cf[:, 0] += tone.blush * cheek
        cf[:, 1:] -= 0.4 * tone.blush * cheek[:, None]
    d = np.linalg.norm(q[:, None, :] - eyes[None], axis=2)
    near = d.argmin(1)
    dn = d[np.arange(len(q)), near]
    on_eye = (dn < lm.eye_radius + 0.001) if eyeball is None else np.asarray(eyeball, bool)[face]
    cos = np.where(dn > 1e-6, (q[:, 2] - eyes[near, 2]) / np.maximum(dn, 1e-6), 1.0)[on_eye]
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    col = np.where((ang < 30)[:, None], np.asarray(tone.iris, np.float32) * (1 - 0.45 * (ang / 30) ** 2)[:, None],
                   np.float32([0.9, 0.88, 0.84]))
    col[ang < 11.5] = (0.03, 0.03, 0.035)
    cf[on_eye] = col
    c[face] = cf
    return np.clip(c, 0, 1).astype(np.float32, copy=False)
