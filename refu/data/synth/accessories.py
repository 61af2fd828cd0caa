"""Opt-in accessories of refu-synth whose back can be told from the front: a backpack and a hood.

Issue 16's refiner has to paint a back that the source image does not show. On the plain subjects the back
differs from the front by things the front does not predict (a back number, seams, the hair's length), so the
best guess of the back from the front is close to the coarse view (an L1-only refiner gains 1.8%). A
backpack is the everyday counter-example: its two shoulder straps and the strap across the chest show on the
front, in the pack's colour, and the pack itself covers most of the upper back. A network that sees the
straps can learn to paint the pack.

Accessories are drawn from their own random stream, keyed by the subject's seed (``[seed, ACCESSORY_STREAM]``),
and only when a rate above 0 is asked for, so every subject built without them (the seeded demo subjects
included) is exactly what it was. Geometry: the straps are a layer over the upper torso (coverage and
thickness per body vertex, like a garment), the pack a rounded box in the upper torso's rest frame; both
belong to one layer, ``backpack``, and take its colours from :func:`backpack_colors`.

A hood (``kinds`` holds ``"hood"``; not drawn by default, so folders made before it stay as they were) is the
second: a hoodie's hood lies on the upper back in the top's fabric, and on the front only its crossed rim
round the neck and two drawstrings show. Its draws come from a stream of their own
(``[seed, ACCESSORY_STREAM, HOOD_STREAM]``), so a subject's backpack is the same with or without hoods asked
for. Geometry: the rim and strings are a layer over the top (like the straps), the hood a flattened half
ellipsoid standing off the upper back, both in the ``hood`` layer (:func:`hood_colors`); a backpack, where
both are drawn, is worn over it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from refu.data import textures as tx
from refu.data.synth.garments import smoothstep
from refu.data.synth.regions import BodyRegions

ACCESSORY_STREAM = 0xACCE55
"""Second word of the accessories' seed sequence ``[subject seed, ACCESSORY_STREAM]``."""
HOOD_STREAM = 1
"""Third word of the hood's seed sequence ``[subject seed, ACCESSORY_STREAM, HOOD_STREAM]``."""
KINDS = ("backpack", "hood")
"""Every opt-in accessory, in the order a subject's ``meta.json`` lists them (a backpack is worn over a hood)."""
DEFAULT_KINDS = ("backpack",)
"""What ``--accessories`` draws unless told otherwise: the kinds it drew before hoods existed."""
STRING_HALF_WIDTH = 0.008
"""Half the width of a drawstring (m): wider than a real one, so the body mesh's vertices (1-2 cm apart on
the chest) carry it."""
_STRING_COLOURS: tuple[tx.RGB, ...] = (tx.WHITE, tx.WHITE, tx.CREAM, tx.BLACK, tx.LIGHT_GREY, tx.CHARCOAL)

_PACK_COLOURS: tuple[tx.RGB, ...] = (tx.BLACK, tx.BLACK, tx.NAVY, tx.RED, tx.ORANGE, tx.GREEN, tx.YELLOW,
                                     tx.GREY, tx.TEAL, tx.BURGUNDY, tx.OLIVE, tx.BLUE, tx.PURPLE, tx.MUSTARD)


@dataclass(frozen=True)
class BackpackSpec:
    """A backpack in the rest pose (metres, our axes: +Y up, facing +Z)."""

    color: tx.RGB
    """sRGB of the pack and its straps."""
    trim: tx.RGB
    """sRGB of the front pocket, the zipper line and the buckles."""
    half_width: float
    """Half the pack's width (x)."""
    top: float
    """Height of the pack's top edge."""
    height: float
    """Height of the pack."""
    depth: float
    """How far the pack stands off the back (z)."""
    strap_x: float
    """|x| of each shoulder strap's centre line."""
    strap_half_width: float
    strap_end: float
    """Height where the straps end on the front (a buckle)."""
    chest_strap: float
    """Height of the strap across the chest joining the two (front)."""
    back_z: float = 0.0
    """z of the rest body's back where the pack rests (:func:`backpack_back_z`, set by :func:`sample_accessories`)."""

    @property
    def bottom(self) -> float:
        return self.top - self.height


@dataclass(frozen=True)
class HoodSpec:
    """A hood lying on the upper back, in the rest pose (metres, +Y up, facing +Z)."""

    color: tx.RGB
    """The outer top's base sRGB colour (the hood is coloured with the top's own pattern, :func:`hood_colors`;
    its lining is drawn from this)."""
    lining: tx.RGB
    """sRGB of the inside, seen at the opening along its top edge."""
    string: tx.RGB
    """sRGB of the drawstrings (front)."""
    half_width: float
    """Half the hood's width (x)."""
    top: float
    """Height of the hood's top edge (where it folds over at the neck)."""
    height: float
    """Height of the hood on the back."""
    depth: float
    """How far the hood stands off the back (z)."""
    rim_y: float
    """Height of the rim's crossing on the front, below the neck."""
    string_x: float
    """|x| of each drawstring."""
    string_end: float
    """Height where the drawstrings end on the chest."""
    back_z: float = 0.0
    """z of the rest body's back under the hood (set by :func:`sample_accessories`)."""
    front_z: float = 0.0
    """z halfway between the back and the front of the torso and neck from ``string_end`` up to ``top``
    (set by :func:`sample_accessories`): the rim and strings are on the side above it. ``Landmarks.axis_z``
    (the median z of the torso's vertices at the chest) sits in front of that on some bodies."""

    @property
    def bottom(self) -> float:
        return self.top - self.height


@dataclass(frozen=True)
class Accessories:
    backpack: BackpackSpec | None = None
    hood: HoodSpec | None = None

    @property
    def names(self) -> list[str]:
        return [k for k in KINDS if getattr(self, k) is not None]


def check_kinds(kinds) -> tuple[str, ...]:
    """``kinds`` (names of :data:`KINDS`) as a duplicate-free tuple in :data:`KINDS` order; ValueError for
    another name or none."""
    kinds = tuple(kinds)
    if unknown := [k for k in kinds if k not in KINDS]:
        raise ValueError(f"unknown accessory kind(s) {', '.join(unknown)}; the kinds are {', '.join(KINDS)}")
    if not kinds:
        raise ValueError(f"name at least one accessory kind of {', '.join(KINDS)}")
    return tuple(k for k in KINDS if k in kinds)


def _distinct(rng: np.random.Generator, options: tuple[tx.RGB, ...], away_from: tx.RGB, min_distance: float = 0.3):
    """A colour of ``options`` at least ``min_distance`` (sRGB, Euclidean) from ``away_from``, if any is."""
    far = [c for c in options if np.linalg.norm(np.subtract(c, away_from)) >= min_distance]
    return tx.common._pick(rng, tuple(far) or options)


def sample_accessories(seed: int, regions: BodyRegions, outer_top: tx.RGB | None, *, rate: float,
                       kinds=DEFAULT_KINDS) -> Accessories:
    """The accessories of subject ``seed``: each kind of ``kinds`` with probability ``rate`` (0 draws nothing).

    ``outer_top`` is the base colour of the outermost garment over the chest (None: no top): the pack's
    colour is drawn to stand out from it, so the straps show on the front, and a hood takes it (no top, no
    hood)."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"the accessory rate must be in [0, 1], got {rate}")
    kinds = check_kinds(kinds)
    if rate == 0.0:
        return Accessories()
    pack = _sample_backpack(seed, regions, tx.GREY if outer_top is None else outer_top, rate) \
        if "backpack" in kinds else None
    hood = _sample_hood(seed, regions, outer_top, rate) if "hood" in kinds and outer_top is not None else None
    return Accessories(backpack=pack, hood=hood)


def _sample_hood(seed: int, regions: BodyRegions, outer_top: tx.RGB, rate: float) -> HoodSpec | None:
    rng = np.random.default_rng([int(seed), ACCESSORY_STREAM, HOOD_STREAM])
    if rng.random() >= rate:
        return None
    lm, u = regions.landmarks, rng.uniform
    lining = tuple(float(c) for c in np.clip(np.asarray(outer_top) * u(0.6, 0.8) + u(0.0, 0.06), 0, 1))
    string = _distinct(rng, _STRING_COLOURS, outer_top, 0.25)
    top = lm.neck_y + u(0.0, 0.03)
    hood = HoodSpec(color=tuple(float(c) for c in outer_top), lining=lining, string=string,
                    half_width=lm.torso_half_width * u(0.5, 0.68), top=top, height=u(0.2, 0.28), depth=u(0.035, 0.06),
                    rim_y=lm.neck_y - u(0.03, 0.06), string_x=u(0.022, 0.04), string_end=lm.neck_y - u(0.13, 0.22))
    rest = regions.rest
    upper = regions.is_part("torso", "neck") & (rest[:, 1] > hood.string_end) & (rest[:, 1] < hood.top)
    front_z = float(0.5 * (rest[upper, 2].min() + rest[upper, 2].max())) if upper.any() else lm.axis_z
    return dataclasses.replace(hood, back_z=_back_z(regions, hood.half_width, hood.bottom, hood.top),
                               front_z=front_z)


def _sample_backpack(seed: int, regions: BodyRegions, outer_top: tx.RGB, rate: float) -> BackpackSpec | None:
    rng = np.random.default_rng([int(seed), ACCESSORY_STREAM])
    if rng.random() >= rate:
        return None
    lm, u = regions.landmarks, rng.uniform
    color = tx.common._jitter(rng, _distinct(rng, _PACK_COLOURS, outer_top))
    trim = tuple(float(c) for c in np.clip(np.asarray(color) * u(0.35, 0.6) + u(0.0, 0.05), 0, 1))
    top = lm.neck_y - u(0.03, 0.08)
    pack = BackpackSpec(
        color=color, trim=trim, half_width=lm.torso_half_width * u(0.62, 0.8), top=top,
        height=min(u(0.3, 0.42), top - lm.waist_y + 0.06), depth=u(0.08, 0.14),
        strap_x=lm.torso_half_width * u(0.42, 0.55), strap_half_width=u(0.02, 0.028),
        strap_end=lm.chest_y - u(0.06, 0.13), chest_strap=lm.chest_y + u(0.0, 0.05))
    return dataclasses.replace(pack, back_z=backpack_back_z(regions, pack))


def backpack_back_z(regions: BodyRegions, pack: BackpackSpec) -> float:
    """z of the rest body's back where the pack rests: the torso's rearmost point inside the pack's outline."""
    return _back_z(regions, pack.half_width, pack.bottom, pack.top)


def _back_z(regions: BodyRegions, half_width: float, bottom: float, top: float) -> float:
    """The torso's rearmost rest z inside ``|x| < half_width``, ``bottom < y < top``."""
    rest = regions.rest
    sel = regions.is_part("torso") & (np.abs(rest[:, 0]) < half_width) \
        & (rest[:, 1] > bottom) & (rest[:, 1] < top) & (rest[:, 2] < regions.landmarks.axis_z)
    return float(rest[sel, 2].min()) if sel.any() else regions.landmarks.axis_z - regions.landmarks.torso_half_depth


def strap_layer(pack: BackpackSpec, regions: BodyRegions, over: float) -> tuple[np.ndarray, np.ndarray]:
    """Per body vertex (coverage, thickness) of the straps: over each shoulder from the back down to
    ``strap_end`` on the front, and across the chest; ``over`` (m) is the thickest garment's offset."""
    lm, rest = regions.landmarks, regions.rest
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    upper = regions.is_part("torso") & (y > pack.bottom)
    front = z > lm.axis_z
    edge = 0.006
    across = smoothstep((pack.strap_half_width - np.abs(np.abs(x) - pack.strap_x)) / edge + 0.5)
    shoulder = np.where(front, smoothstep((y - pack.strap_end) / edge + 0.5), 1.0)
    chest = smoothstep((0.5 * pack.strap_half_width - np.abs(y - pack.chest_strap)) / edge + 0.5) \
        * (np.abs(x) < pack.strap_x) * front
    cov = np.where(upper, np.maximum(across * shoulder, chest), 0.0)
    return cov, np.full(len(rest), over + 0.004)


def pack_sdf(pack: BackpackSpec):
    """Signed distance (rest points (N, 3) -> (N,), negative inside) of the pack: a rounded box standing
    ``depth`` off the back (``pack.back_z``) from 1 cm inside it, a little narrower at the top."""
    r = 0.03
    z0, z1 = pack.back_z - pack.depth, pack.back_z + 0.01
    centre = np.array([0.0, pack.bottom + 0.5 * pack.height, 0.5 * (z0 + z1)])

    def sdf(q: np.ndarray) -> np.ndarray:
        s = np.clip((q[:, 1] - pack.bottom) / pack.height, 0.0, 1.0)
        half = np.stack([pack.half_width * (1.0 - 0.15 * s), np.full(len(q), 0.5 * pack.height),
                         np.full(len(q), 0.5 * (z1 - z0))], 1)
        d = np.abs(q - centre) - (half - r)
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(1), 0.0) - r

    lower = np.array([-pack.half_width, pack.bottom, z0]) - 0.01
    upper = np.array([pack.half_width, pack.top, z1]) + 0.01
    return sdf, lower, upper


def backpack_colors(pack: BackpackSpec, rest: np.ndarray, lm: tx.Landmarks) -> np.ndarray:
    """sRGB (N, 3) of the backpack layer at rest points (N, 3): the pack's colour with a darker front pocket
    on its lower half and a zipper line round it; buckles at the straps' ends; slight fabric noise."""
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    base = np.asarray(pack.color, np.float32)
    trim = np.asarray(pack.trim, np.float32)
    noise = tx.common._grain(rest.T.astype(np.float32), 0.012, seed=17)
    colors = np.clip(base[None] * (0.94 + 0.08 * noise[:, None]), 0, 1).astype(np.float32)
    on_pack = z < pack.back_z - 0.02
    outer = on_pack & (z < pack.back_z - 0.6 * pack.depth)  # the face away from the back
    pocket_top = pack.bottom + 0.45 * pack.height
    pocket = outer & (y < pocket_top) & (np.abs(x) < 0.75 * pack.half_width)
    zipper = outer & (np.abs(y - pocket_top) < 0.006) & (np.abs(x) < 0.75 * pack.half_width)
    colors[pocket] = 0.55 * colors[pocket] + 0.45 * trim
    colors[zipper] = trim * 0.6
    buckle = ~on_pack & (z > lm.axis_z) & (np.abs(y - pack.strap_end - 0.015) < 0.012)
    buckle |= ~on_pack & (z > lm.axis_z) & (np.abs(y - pack.chest_strap) < 0.012) & (np.abs(x) < 0.015)
    colors[buckle] = trim
    return colors


def hood_layer(hood: HoodSpec, regions: BodyRegions, over: float) -> tuple[np.ndarray, np.ndarray]:
    """Per body vertex (coverage, thickness) of what of the hood lies on the body: its rim, a band from the
    back of the neck down both sides to its crossing at ``rim_y`` on the front, and the two drawstrings
    hanging from there to ``string_end``; ``over`` (m) is the thickest garment's offset there."""
    lm, rest = regions.landmarks, regions.rest
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    front = z > hood.front_z
    edge = 0.006
    near_neck = regions.is_part("torso", "neck") & (y > hood.string_end - 0.03) & (y < hood.top + 0.02)
    # the rim: a band 2.5-3.5 cm wide whose lower edge runs from the hood's top at the back, round the neck,
    # down to the crossing on the front
    spread = np.clip(np.abs(x) / max(lm.torso_half_width * 0.35, 1e-3), 0.0, 1.0)
    rim_low = np.where(front, hood.rim_y + (hood.top - 0.02 - hood.rim_y) * spread, hood.top - 0.03)
    rim = smoothstep((y - rim_low) / edge + 0.5) * smoothstep((rim_low + 0.035 - y) / edge + 0.5)
    strings = smoothstep((STRING_HALF_WIDTH - np.abs(np.abs(x) - hood.string_x)) / 0.004 + 0.5) * front \
        * smoothstep((y - hood.string_end) / 0.004 + 0.5) * smoothstep((hood.rim_y + 0.01 - y) / edge + 0.5)
    cov = np.where(near_neck, np.maximum(rim, strings), 0.0)
    return cov, np.where(strings > rim, over + 0.003, over + 0.005)


def hood_sdf(hood: HoodSpec):
    """Signed distance (rest points (N, 3) -> (N,), negative inside) of the hood on the back: a half
    ellipsoid flattened against the back (``hood.back_z``), from 1 cm inside the body to ``depth`` behind,
    fullest near its top where it folds, narrowing to a rounded point at its bottom (a hood's peak)."""
    z0, z1 = hood.back_z - hood.depth, hood.back_z + 0.01
    cy, cz = hood.top - 0.5 * hood.height, 0.5 * (z0 + z1)

    def sdf(q: np.ndarray) -> np.ndarray:
        s = np.clip((hood.top - q[:, 1]) / hood.height, 0.0, 1.0)  # 0 at the top, 1 at the peak
        a = hood.half_width * (1.0 - 0.55 * s ** 2) + 1e-3
        c = 0.5 * (z1 - z0) * (1.0 - 0.4 * s) + 1e-3
        b = 0.5 * hood.height
        e = np.sqrt((q[:, 0] / a) ** 2 + ((q[:, 1] - cy) / b) ** 2 + ((q[:, 2] - cz) / c) ** 2)
        return (e - 1.0) * np.minimum(np.minimum(a, c), b)

    lower = np.array([-hood.half_width, hood.bottom, z0]) - 0.01
    upper = np.array([hood.half_width, hood.top, z1]) + 0.01
    return sdf, lower, upper


def hood_colors(hood: HoodSpec, rest: np.ndarray, lm: tx.Landmarks, base: np.ndarray) -> np.ndarray:
    """sRGB (N, 3) of the hood layer at rest points (N, 3), over ``base`` (N, 3), the outer top's own colours
    at those points (the hood is of the top's fabric): a darker centre seam down the hood, the lining along
    the opening at its top and on the rim round the neck, the drawstrings on the front with darker tips."""
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    colors = np.array(base, np.float32, copy=True)
    behind = z < hood.back_z - 0.005
    colors[behind & (np.abs(x) < 0.005)] *= 0.7  # the seam
    lining = np.asarray(hood.lining, np.float32)
    colors[behind & (y > hood.top - 0.025)] = lining
    front = z > hood.front_z
    string = front & (np.abs(np.abs(x) - hood.string_x) < STRING_HALF_WIDTH) & (y < hood.rim_y + 0.005)
    colors[front & ~string & (y > hood.rim_y - 0.005)] = lining  # the rim, its inside showing
    colors[string] = np.asarray(hood.string, np.float32)
    colors[string & (y < hood.string_end + 0.02)] = np.asarray(hood.string, np.float32) * 0.55  # the tips
    return colors
