"""Opt-in accessories of refu-synth whose back can be told from the front: a backpack.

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
class Accessories:
    backpack: BackpackSpec | None = None

    @property
    def names(self) -> list[str]:
        return ["backpack"] if self.backpack is not None else []


def _distinct(rng: np.random.Generator, options: tuple[tx.RGB, ...], away_from: tx.RGB, min_distance: float = 0.3):
    """A colour of ``options`` at least ``min_distance`` (sRGB, Euclidean) from ``away_from``, if any is."""
    far = [c for c in options if np.linalg.norm(np.subtract(c, away_from)) >= min_distance]
    return tx.common._pick(rng, tuple(far) or options)


def sample_accessories(seed: int, regions: BodyRegions, outer_top: tx.RGB, *, rate: float) -> Accessories:
    """The accessories of subject ``seed``: a backpack with probability ``rate`` (0 draws nothing).

    ``outer_top`` is the base colour of the outermost garment over the chest: the pack's colour is drawn to
    stand out from it, so the straps show on the front."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"the accessory rate must be in [0, 1], got {rate}")
    if rate == 0.0:
        return Accessories()
    rng = np.random.default_rng([int(seed), ACCESSORY_STREAM])
    if rng.random() >= rate:
        return Accessories()
    lm, u = regions.landmarks, rng.uniform
    color = tx.common._jitter(rng, _distinct(rng, _PACK_COLOURS, outer_top))
    trim = tuple(float(c) for c in np.clip(np.asarray(color) * u(0.35, 0.6) + u(0.0, 0.05), 0, 1))
    top = lm.neck_y - u(0.03, 0.08)
    pack = BackpackSpec(
        color=color, trim=trim, half_width=lm.torso_half_width * u(0.62, 0.8), top=top,
        height=min(u(0.3, 0.42), top - lm.waist_y + 0.06), depth=u(0.08, 0.14),
        strap_x=lm.torso_half_width * u(0.42, 0.55), strap_half_width=u(0.02, 0.028),
        strap_end=lm.chest_y - u(0.06, 0.13), chest_strap=lm.chest_y + u(0.0, 0.05))
    return Accessories(dataclasses.replace(pack, back_z=backpack_back_z(regions, pack)))


def backpack_back_z(regions: BodyRegions, pack: BackpackSpec) -> float:
    """z of the rest body's back where the pack rests: the torso's rearmost point inside the pack's outline."""
    rest = regions.rest
    sel = regions.is_part("torso") & (np.abs(rest[:, 0]) < pack.half_width) \
        & (rest[:, 1] > pack.bottom) & (rest[:, 1] < pack.top) & (rest[:, 2] < regions.landmarks.axis_z)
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
