"""Preview sheet of refu-synth's procedural colours: sampled looks of every garment kind, skin tones, hair
and shoes painted on a capsule mannequin (parallel rays hit analytic capsules, each capsule wears a
layer), front and back side by side, with face and shoe close-ups underneath, written as a PNG.
:func:`main` is the ``python -m refu.data.textures --preview OUT.png`` command.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from refu.data.textures.appearance import (
    hair_colors, sample_hair_look, sample_shoe_look, sample_skin_tone, shoe_colors, skin_colors,
)
from refu.data.textures.common import Landmarks, example_landmarks
from refu.data.textures.garments import garment_colors, sample_garment_look


def _capsule_hits(origins: np.ndarray, d: np.ndarray, caps: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """First hits of parallel rays (origins (M, 3), direction d (3,)) on capsules -> (t (M,), part (M,)).

    Each capsule is (a (3,), b (3,), radius, z_scale); a z_scale != 1 stretches it into an ellipsoidal
    one along z. Misses get t = inf and part = -1.
    """
    best, part = np.full(len(origins), np.inf), np.full(len(origins), -1)
    for k, (a, b, r, kz) in enumerate(caps):
        sc = np.array([1.0, 1.0, kz])
        o, dd, a, b = origins / sc, d / sc, np.asarray(a) / sc, np.asarray(b) / sc
        ba, oa = b - a, o - a
        baba, bard, baoa, dd2 = ba @ ba, ba @ dd, oa @ ba, dd @ dd
        qa, qb = baba * dd2 - bard**2, baba * (oa @ dd) - baoa * bard
        qc = baba * (oa * oa).sum(1) - baoa**2 - r * r * baba
        disc = qb * qb - qa * qc
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-qb - np.sqrt(disc)) / qa
            along = baoa + t * bard
            t = np.where((disc >= 0) & (qa > 1e-12) & (along > 0) & (along < baba), t, np.inf)
            oc = np.where((along <= 0)[:, None] | (qa <= 1e-12), oa, o - b)
            cb, cc = oc @ dd, (oc * oc).sum(1) - r * r
            tc = (-cb - np.sqrt(cb * cb - dd2 * cc)) / dd2
        t = np.where(np.isinf(t) & (cb * cb - dd2 * cc >= 0), tc, t)
        hit = t < best
        best, part = np.where(hit, t, best), np.where(hit, k, part)
    return best, part


def _mannequin(lm: Landmarks, top: str | None, bottom: str | None, long_hair: bool):
    """Capsules of a rest-pose mannequin with the layer each one wears: [(a, b, r, z_scale, layer)]."""
    ax, az, e = lm.axis_x, lm.axis_z, 0.5 * (lm.eye_l + lm.eye_r)
    sleeve = {"tshirt": 0.45, "dress": 0.0}.get(top, 2.0) if top else 0.0
    caps = [((ax, lm.hip_y - 0.03, az), (ax, lm.hip_y + 0.04, az), 0.165, 0.62, "hips"),
            ((ax, lm.waist_y - 0.03, az), (ax, lm.chest_y + 0.02, az), 0.145, 0.66, "torso"),
            ((ax - 0.14, lm.neck_y - 0.09, az - 0.01), (ax + 0.14, lm.neck_y - 0.09, az - 0.01), 0.06, 1.3, "torso"),
            ((ax, lm.neck_y - 0.06, az - 0.01), (ax, e[1] - 0.05, az - 0.01), 0.055, 1.0, "skin"),
            ((e[0], e[1] - 0.03, e[2] - 0.077), (e[0], e[1] + 0.037, e[2] - 0.077), 0.077, 1.2, "head"),
            (lm.eye_l, lm.eye_l, lm.eye_radius, 1.0, "eye"), (lm.eye_r, lm.eye_r, lm.eye_radius, 1.0, "eye")]
    if long_hair:
        caps.append(((e[0], e[1] + 0.02, e[2] - 0.11), (e[0], lm.neck_y - 0.12, e[2] - 0.13), 0.085, 0.55, "hair"))
    for arm, leg in ((lm.arm_l, lm.leg_l), (lm.arm_r, lm.leg_r)):
        cut = arm[0] + min(sleeve, 1.0) * (arm[1] - arm[0])
        caps += [(arm[0], cut, 0.047, 1.0, "top"), (arm[0], arm[1], 0.045, 1.0, "skin"),
                 (arm[1], arm[2], 0.036 + 0.002 * (sleeve > 1), 1.0, "top" if sleeve > 1 else "skin"),
                 (arm[2], arm[2] + 0.5 * (arm[2] - arm[1]), 0.03, 1.0, "skin")]
        mid = 0.5 * (leg[0] + leg[1])
        sole = leg[2] + (0.0, lm.floor_y + 0.04 - leg[2][1], 0.0)
        caps += [(leg[0], mid, 0.082, 1.0, "thigh"), (mid, leg[1], 0.065, 1.0, "thigh"),
                 (leg[1], leg[2], 0.052, 1.0, "shin"), (leg[2], sole, 0.045, 1.0, "shoe"),
                 (sole - (0.0, 0.0, 0.02), sole + (0.0, -0.005, 0.15), 0.04, 1.0, "shoe")]
    if bottom == "skirt" or top == "dress":
        y0 = lm.waist_y if bottom == "skirt" else lm.chest_y
        hem = lm.knee_y + 0.05 if top == "dress" else lm.knee_y + 0.15
        for k in range(3):
            yk = y0 + (hem + 0.07 - y0) * (k + 1) / 3
            caps.append(((ax, y0 - 0.02, az), (ax, yk, az), 0.15 + 0.025 * k, 0.95, "skirt"))
    return caps


def _layer_of(layer: str, p: np.ndarray, lm: Landmarks, top: str | None, bottom: str | None) -> str:
    """Which look colours a mannequin point: 'top', 'bottom', 'skin', 'hair', 'eye' or 'shoe'."""
    hem = lm.hip_y - (0.1 if top == "jacket" else 0.05)
    if layer in ("hips", "torso"):
        if top and (p[1] > hem or top == "dress"):
            return "top"
        return "bottom" if bottom and bottom != "skirt" and p[1] < lm.waist_y else ("skirt" if bottom == "skirt"
                                                                                    else "skin")
    if layer == "head":
        e = 0.5 * (lm.eye_l + lm.eye_r)
        back = p[2] < e[2] - 0.06
        line = e[1] + 0.055 - 0.025 * min(1.0, abs(p[0] - e[0]) / 0.07) ** 2
        return "hair" if p[1] > line or (back and p[1] > lm.mouth[1]) else "skin"
    if layer in ("thigh", "shin") and bottom and bottom != "skirt":
        return "bottom" if p[1] > (lm.knee_y + 0.12 if bottom == "shorts" else lm.ankle_y + 0.03) else "skin"
    if layer == "skirt":
        return "top" if top == "dress" else "skirt"
    return {"thigh": "skin", "shin": "skin"}.get(layer, layer)


_PREVIEW_OUTFITS = [  # (top, wanted top look, bottom, wanted bottom look): every kind, pattern and detail shows
    ("tshirt", {"front_detail": "logo", "logo_shape": "letters"}, "jeans", {}),
    ("longsleeve", {"pattern": "stripes_h", "back_detail": "number"}, "trousers", {}),
    ("shirt", {"pattern": "plaid", "back_detail": "yoke"}, "jeans", {}),
    ("jacket", {"pattern": "denim"}, "trousers", {}),
    ("tshirt", {"pattern": "print", "back_detail": "number"}, "shorts", {"pattern": "camo"}),
    ("dress", {"pattern": "print"}, None, {}), ("shirt", {"pattern": "checks"}, "skirt", {"pattern": "plaid"}),
    ("longsleeve", {"front_detail": "logo", "logo_shape": "star"}, "jeans", {}),
    ("tshirt", {"pattern": "heather", "front_detail": "pocket"}, "skirt", {"pattern": "solid"}),
    ("jacket", {"front_detail": "zipper", "pattern": "solid"}, "jeans", {}),
    ("shirt", {"pattern": "stripes_v"}, "shorts", {"pattern": "denim"}), ("dress", {"pattern": "dots"}, None, {})]


def _preview_view(lm, caps, top, bottom, looks, axis, box, px):
    """The mannequin ``caps`` dressed in ``looks`` (landmarks ``lm``), rendered looking along -axis (0 = from
    +X, 2 = from +Z, -2 = from -Z) over box (cols, rows) in m, ``px`` m per pixel."""
    d = np.zeros(3)
    d[abs(axis)] = -np.sign(axis + 0.5)
    cols = 2 if abs(axis) == 0 else 0
    (x0, x1), (y0, y1) = box
    gx, gy = np.meshgrid(np.arange(x0, x1, px) + px / 2, np.arange(y1, y0, -px) - px / 2)
    o = np.full((gx.size, 3), -2.0 * d)
    o[:, cols], o[:, 1] = gx.ravel(), gy.ravel()
    t, part = _capsule_hits(o, d, [c[:4] for c in caps])
    img = np.full((len(o), 3), 0.82, np.float32)
    hit = np.flatnonzero(part >= 0)
    pts = o[hit] + t[hit, None] * d
    layers = np.array([_layer_of(caps[k][4], q, lm, top, bottom) for k, q in zip(part[hit], pts)])
    for name in np.unique(layers):
        sel = layers == name
        name = "skin" if name == "eye" else name  # only eye caps are visible: find eyes by the landmarks
        fn = {"skin": skin_colors, "hair": hair_colors, "shoe": shoe_colors}.get(name, garment_colors)
        img[hit[sel]] = fn(looks[name], pts[sel], lm)
    img = (img.reshape(gx.shape + (3,)) * 255).astype(np.uint8)[..., ::-1]
    return img if axis == 2 else img[:, ::-1]  # as a camera sees it: +X on the left from behind


def render_preview(path: str, *, seed: int = 0) -> np.ndarray:
    """Paint sampled looks of every garment kind on a capsule mannequin, front and back side by side,
    plus face close-ups of skin tones; write the PNG (OpenCV) and return it (H, W, 3) uint8 BGR."""
    import cv2

    lm = example_landmarks()
    head = _mannequin(lm, None, None, False)[4]  # put the mouth landmark on the mannequin's face
    t, _ = _capsule_hits(lm.mouth[None] + [0.0, 0.0, 1.0], np.array([0.0, 0.0, -1.0]), [head[:4]])
    lm = replace(lm, mouth=lm.mouth + [0.0, 0.0, 1.0 - t[0]])
    rng = np.random.default_rng(seed)

    def wanted(kind, attrs):
        for _ in range(500):
            look = sample_garment_look(kind, rng)
            if all(getattr(look, k) == val for k, val in attrs.items()):
                return look
        return look

    panels = []
    for top, top_attrs, bottom, bottom_attrs in _PREVIEW_OUTFITS:
        looks = {"top": wanted(top, top_attrs), "skin": sample_skin_tone(rng), "hair": sample_hair_look(rng),
                 "shoe": sample_shoe_look(rng)}
        if bottom:
            looks["bottom" if bottom != "skirt" else "skirt"] = wanted(bottom, bottom_attrs)
        caps = _mannequin(lm, top, bottom, long_hair=rng.random() < 0.4)
        box = ((-0.55, 0.55), (lm.floor_y - 0.02, lm.head_top_y + 0.03))
        panel = np.concatenate([_preview_view(lm, caps, top, bottom, looks, s, box, 0.0045) for s in (2, -2)], 1)
        label = f"{top}" + (f" + {bottom}" if bottom else "") + "   (front | back)"
        cv2.putText(panel, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(panel)
    close = []  # face close-ups over the skin range, then sneakers / shoes / boots from the outer side
    for k in range(6):
        looks = {"skin": sample_skin_tone(rng, darkness=k / 5), "hair": sample_hair_look(rng),
                 "top": sample_garment_look("tshirt", rng)}
        caps = _mannequin(lm, "tshirt", None, long_hair=k % 2 == 1)
        face = ((-0.11, 0.11), (lm.neck_y - 0.02, lm.head_top_y + 0.02))
        close.append(_preview_view(lm, caps, "tshirt", None, looks, 2, face, 0.0008))
    for k in range(4):
        looks = {"shoe": sample_shoe_look(rng), "skin": sample_skin_tone(rng),
                 "bottom": sample_garment_look("jeans", rng)}
        caps = _mannequin(lm, None, "jeans", long_hair=False)
        heel = lm.leg_l[2, 2] - 0.1
        foot = ((heel, heel + 0.4), (lm.floor_y - 0.01, lm.ankle_y + 0.2))
        shoe = _preview_view(lm, caps, None, "jeans", looks, 0, foot, 0.0008)
        close.append(cv2.resize(shoe, (int(shoe.shape[1] * close[0].shape[0] / shoe.shape[0]), close[0].shape[0])))
    rows = [np.concatenate(panels[i:i + 6], 1) for i in (0, 6)]
    strip = np.concatenate(close, 1)
    width = rows[0].shape[1]
    strip = cv2.resize(strip, (width, int(strip.shape[0] * width / strip.shape[1])), interpolation=cv2.INTER_AREA)
    out = np.concatenate(rows + [strip], 0)
    cv2.imwrite(path, out)
    return out


def main(argv: list[str] | None = None) -> None:
    """``python -m refu.data.textures --preview OUT.png [--seed S]``."""
    from refu.data import textures  # the command is described by the package's docstring

    parser = argparse.ArgumentParser(description=textures.__doc__.split("\n\n")[0])
    parser.add_argument("--preview", metavar="OUT.png", help="write a preview sheet of sampled looks")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampled looks")
    args = parser.parse_args(argv)
    if args.preview is None:
        parser.error("nothing to do: pass --preview OUT.png")
    render_preview(args.preview, seed=args.seed)
    print(f"wrote {args.preview}")
