"""Outfits: which garments a subject wears, and where on the body each one lies and how thick it is.

An outfit is sampled from a seeded generator: a top (T-shirt, long sleeves, shirt, optionally a
jacket over it) and a bottom (jeans, trousers, shorts, a skirt), or a dress; hair; shoes; a skin tone.
Each garment becomes a *layer*: a soft coverage weight and an outward thickness per body vertex,
written in the rest-pose charts of `refu.data.synth.regions` (sleeve length along the arm, leg length
down the leg, necklines by angle around the body axis), plus wrinkle amplitude and, for skirts and
dresses, a flared cone that hangs from the hips. Thicknesses are metres; a tucked top is made thinner
than the trousers over it, an untucked one thicker, so the outer one shows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from refu.data import textures as tx
from refu.data.synth.regions import BodyRegions

HairStyle = Literal["buzz", "short", "medium", "long", "bun"]
ShoeKind = Literal["sneakers", "shoes", "boots"]


@dataclass(frozen=True)
class GarmentSpec:
    """Shape parameters of one garment (metres, rest-pose charts)."""

    kind: tx.GarmentKind
    look: tx.GarmentLook
    thickness: float
    """Base outward offset from the skin."""
    flare: float = 0.0
    """Extra offset reached at the hem (loose trouser legs, T-shirt sleeves, a loose hem)."""
    sleeve_t: float = -1.0
    """Arm coverage ends at this arm_t (0 shoulder, 1 wrist); < 0 sleeveless; tops only."""
    hem_y: float = 0.0
    """Tops: rest height of the lower hem. Bottoms: rest height of the waistband (top edge)."""
    leg_t: float = 0.0
    """Bottoms: leg coverage ends at this leg_t (0 hip, 1 ankle)."""
    neckline: Literal["crew", "v", "collar", "scoop"] = "crew"
    wrinkle: float = 0.003
    """Wrinkle displacement amplitude."""
    skirt_hem_t: float = 0.0
    """Skirts and dresses: the cone's hem at this leg_t (0 = no cone)."""
    skirt_flare: float = 0.0
    """Skirts and dresses: outward growth of the cone per metre of drop."""


@dataclass(frozen=True)
class HairSpec:
    style: HairStyle
    look: tx.HairLook
    thickness: float
    length: float
    """Long hair: how far below the head the curtain at the back reaches (metres)."""


@dataclass(frozen=True)
class ShoeSpec:
    kind: ShoeKind
    look: tx.ShoeLook
    thickness: float
    shaft: float
    """How far above the ankle the shoe reaches (metres)."""
    sole: float


@dataclass(frozen=True)
class Outfit:
    garments: tuple[GarmentSpec, ...]
    """Inner to outer."""
    hair: HairSpec
    shoes: ShoeSpec
    skin: tx.SkinTone

    @property
    def names(self) -> list[str]:
        return [g.kind for g in self.garments] + [f"hair:{self.hair.style}", f"shoes:{self.shoes.kind}"]


def sample_outfit(rng: np.random.Generator, regions: BodyRegions, *, gender: float) -> Outfit:
    """A plausible outfit for a body (the hem heights are placed from its rest landmarks)."""
    lm = regions.landmarks
    u = rng.uniform
    garments: list[GarmentSpec] = []
    tucked = bool(rng.random() < 0.3)
    feminine = gender > 0.5
    if rng.random() < (0.25 if feminine else 0.03):
        sleeve = float(rng.choice([-1.0, 0.2, 0.4, 0.95]))
        hem_t = float(u(0.3, 0.85))
        garments.append(GarmentSpec("dress", tx.sample_garment_look("dress", rng), thickness=u(0.005, 0.008),
                                    flare=u(0.0, 0.01), sleeve_t=sleeve, hem_y=lm.hip_y - 0.1,
                                    neckline=str(rng.choice(["crew", "v", "scoop"])), wrinkle=u(0.002, 0.004),
                                    skirt_hem_t=hem_t, skirt_flare=u(0.08, 0.35)))
    else:
        bottom = str(rng.choice(["jeans", "trousers", "shorts", "skirt"],
                                p=[0.35, 0.3, 0.2, 0.15] if feminine else [0.4, 0.38, 0.2, 0.02]))
        waist = lm.waist_y + u(-0.06, 0.0)
        b_thick = {"jeans": u(0.006, 0.009), "trousers": u(0.008, 0.013), "shorts": u(0.008, 0.014),
                   "skirt": u(0.006, 0.01)}[bottom]
        leg_t = {"jeans": u(0.96, 1.02), "trousers": u(0.96, 1.03), "shorts": u(0.22, 0.45),
                 "skirt": 0.12}[bottom]
        spec = GarmentSpec(bottom, tx.sample_garment_look(bottom, rng), thickness=b_thick,
                           flare={"jeans": u(0.0, 0.008), "trousers": u(0.004, 0.02),
                                  "shorts": u(0.004, 0.015), "skirt": 0.0}[bottom],
                           hem_y=waist, leg_t=leg_t, wrinkle=u(0.002, 0.005),
                           skirt_hem_t=u(0.3, 0.75) if bottom == "skirt" else 0.0,
                           skirt_flare=u(0.1, 0.4) if bottom == "skirt" else 0.0)
        top = str(rng.choice(["tshirt", "longsleeve", "shirt"], p=[0.5, 0.25, 0.25]))
        sleeve = {"tshirt": u(0.22, 0.42), "longsleeve": u(0.93, 1.0), "shirt": float(rng.choice([0.4, 0.97]))}[top]
        top_thick = u(0.005, 0.009)
        if not tucked:  # an untucked top lies over the trousers: thicker than them where both are.
            top_thick = max(top_thick, b_thick + 0.003)
        top_spec = GarmentSpec(top, tx.sample_garment_look(top, rng), thickness=top_thick,
                               flare=u(0.0, 0.012), sleeve_t=sleeve,
                               hem_y=(waist - 0.06) if tucked else lm.hip_y - u(0.02, 0.1),
                               neckline="collar" if top == "shirt" else str(rng.choice(["crew", "crew", "v", "scoop"])),
                               wrinkle=u(0.002, 0.0045))
        if tucked:
            spec = GarmentSpec(**{**spec.__dict__, "thickness": max(b_thick, top_thick + 0.003)})
            garments += [top_spec, spec]
        else:
            garments += [spec, top_spec]
        if rng.random() < 0.25:
            garments.append(GarmentSpec("jacket", tx.sample_garment_look("jacket", rng), thickness=u(0.016, 0.024),
                                        flare=u(0.0, 0.01), sleeve_t=u(0.95, 1.02),
                                        hem_y=lm.hip_y - u(0.04, 0.14), neckline="collar", wrinkle=u(0.003, 0.006)))
    style = str(rng.choice(["buzz", "short", "medium", "long", "bun"],
                           p=[0.05, 0.2, 0.25, 0.35, 0.15] if feminine else [0.2, 0.55, 0.17, 0.06, 0.02]))
    hair = HairSpec(style, tx.sample_hair_look(rng),
                    thickness={"buzz": u(0.003, 0.005), "short": u(0.01, 0.022), "medium": u(0.012, 0.022),
                               "long": u(0.01, 0.018), "bun": u(0.008, 0.014)}[style],
                    length=u(0.18, 0.38) if style == "long" else 0.0)
    kind = str(rng.choice(["sneakers", "shoes", "boots"], p=[0.5, 0.32, 0.18]))
    shoes = ShoeSpec(kind, tx.sample_shoe_look(rng), thickness=u(0.007, 0.011),
                     shaft={"sneakers": 0.025, "shoes": 0.0, "boots": u(0.08, 0.16)}[kind],
                     sole=u(0.008, 0.02))
    return Outfit(tuple(garments), hair, shoes, tx.sample_skin_tone(rng))


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _soft_below(value: np.ndarray, limit: float, width: float) -> np.ndarray:
    """1 well below ``limit``, 0 above it, a smooth ramp ``width`` wide (NaN -> 0)."""
    out = smoothstep((limit - value) / width + 0.5)
    return np.nan_to_num(out, nan=0.0)


def _angle(regions: BodyRegions) -> np.ndarray:
    lm = regions.landmarks
    return np.arctan2(regions.rest[:, 0] - lm.axis_x, regions.rest[:, 2] - lm.axis_z)


def garment_layer(spec: GarmentSpec, regions: BodyRegions) -> tuple[np.ndarray, np.ndarray]:
    """Per body vertex ``(coverage in [0, 1], thickness in metres)`` of one garment."""
    lm, rest = regions.landmarks, regions.rest
    y = rest[:, 1]
    torso = regions.is_part("torso")
    arms = regions.is_part("upperarm", "lowerarm", "hand")
    legs = regions.is_part("thigh", "shin", "foot")
    front = np.maximum(np.cos(_angle(regions)), 0.0)
    cov = np.zeros(len(rest))
    thick = np.full(len(rest), spec.thickness)
    if spec.kind in ("tshirt", "longsleeve", "shirt", "jacket", "dress"):
        drop = {"crew": 0.02 + 0.035 * front ** 2, "v": 0.025 + 0.13 * front ** 6,
                "scoop": 0.03 + 0.09 * front ** 2, "collar": 0.0 + 0.07 * front ** 8}[spec.neckline]
        neck_line = lm.neck_y - drop
        body_cov = _soft_below(y, neck_line, 0.014) * (1.0 - _soft_below(y, spec.hem_y, 0.004 + 0.6 * spec.thickness))
        arm_t = np.nan_to_num(regions.arm_t, nan=-1.0)
        on_arm = (arms | (torso & (arm_t > 0.0)))
        sleeve = _soft_below(arm_t, spec.sleeve_t, 0.03) if spec.sleeve_t > 0 else \
            _soft_below(arm_t, 0.02, 0.03)
        # Thigh vertices reach up to the groin crease: a top covers them above its hem too.
        cov = np.where(torso | legs, body_cov, 0.0)
        cov = np.where(on_arm, np.minimum(np.where(torso, body_cov, 1.0), sleeve), cov)
        if spec.neckline == "collar":  # a standing collar: covers the neck's base, thicker.
            collar = regions.is_part("neck") & (y < lm.neck_y + 0.035) & (front < 0.6)
            cov = np.where(collar, 1.0, cov)
            thick = np.where(collar, spec.thickness + 0.004, thick)
        # Looser towards the lower hem and towards the sleeve ends.
        hem_gain = smoothstep((lm.chest_y - y) / max(lm.chest_y - spec.hem_y, 1e-3))
        sleeve_gain = np.clip(arm_t / max(spec.sleeve_t, 0.1), 0.0, 1.0) if spec.sleeve_t > 0 else 0.0
        thick = thick + spec.flare * np.where(on_arm, sleeve_gain, hem_gain)
        if spec.kind == "dress":  # the skirt part: like a bottom over the hips and upper thighs.
            hips = torso & (y < lm.waist_y + 0.02)
            cov = np.where(hips, 1.0, cov)
            cov = np.where(legs, _soft_below(np.nan_to_num(regions.leg_t, nan=2.0), 0.12, 0.04), cov)
    else:
        leg_t = np.nan_to_num(regions.leg_t, nan=2.0)
        waist_cov = _soft_below(y, spec.hem_y, 0.006)
        cov = np.where(torso, waist_cov, 0.0)
        cov = np.where(legs, _soft_below(leg_t, spec.leg_t, 0.03), cov)
        # Waistband a little proud; legs looser towards the hem.
        band = smoothstep(1.0 - np.abs(y - spec.hem_y + 0.02) / 0.02)
        thick = thick + 0.003 * np.where(torso, band, 0.0)
        thick = thick + spec.flare * np.where(legs, np.clip(leg_t / max(spec.leg_t, 0.1), 0, 1) ** 1.5, 0.0)
    return cov, thick


def hair_layer(spec: HairSpec, regions: BodyRegions) -> tuple[np.ndarray, np.ndarray]:
    """Per body vertex (coverage, thickness) of the hair over the scalp."""
    lm, rest = regions.landmarks, regions.rest
    head = regions.is_part("head", "neck")
    eye_y = 0.5 * (lm.eye_l[1] + lm.eye_r[1])
    head_z = 0.5 * (lm.eye_l[2] + lm.eye_r[2]) - 0.09  # roughly the skull's centre line
    ang = np.arctan2(rest[:, 0], rest[:, 2] - head_z)
    c = np.cos(ang)  # 1 at the face, -1 at the back of the head
    back_drop = {"buzz": -0.02, "short": -0.045, "medium": -0.09, "long": -0.11, "bun": -0.06}[spec.style]
    front_rise = 0.05 if spec.style != "buzz" else 0.06
    line = eye_y + np.where(c > 0, front_rise * c + 0.012 * (1 - c), 0.012 * (1 + c) + back_drop * (-c))
    cov = np.where(head, _soft_below(-rest[:, 1], -line, 0.01), 0.0)
    top_gain = smoothstep((rest[:, 1] - eye_y) / max(lm.head_top_y - eye_y, 1e-3))
    thick = spec.thickness * (0.6 + 0.6 * top_gain)
    if spec.style in ("medium", "long"):  # fuller at the sides and back.
        thick = thick + 0.006 * np.clip(-c + 0.3, 0.0, 1.0)
    return cov, thick


def shoe_layer(spec: ShoeSpec, regions: BodyRegions) -> tuple[np.ndarray, np.ndarray]:
    """Per body vertex (coverage, thickness) of the shoes, thicker under the sole."""
    lm, rest = regions.landmarks, regions.rest
    y = rest[:, 1]
    feet = regions.is_part("foot")
    shins = regions.is_part("shin")
    cov = np.where(feet, 1.0, 0.0)
    cov = np.where(shins, _soft_below(y, lm.ankle_y + spec.shaft, 0.01), cov)
    floor = float(y[feet].min()) if feet.any() else lm.ankle_y - 0.08
    thick = spec.thickness + spec.sole * smoothstep((floor + 0.03 - y) / 0.025)
    return cov, thick
