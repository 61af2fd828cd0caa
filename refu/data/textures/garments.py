"""Garment colours of refu-synth: :class:`GarmentLook` (colours, an all-over pattern, one front and one
back detail), :func:`sample_garment_look`, which draws a plausible look per garment kind, and
:func:`garment_colors`, which paints one from rest positions: chart the garment (flat-blended panels round
the torso, a cylinder round each arm or trouser leg, repeats rounded to close up), lay the pattern, fade
denim where it rubs, paint logos, numbers, pockets, fastenings and waistbands at fixed places on the front
or the back, and darken the seams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from refu.data.textures.common import (
    _CAMOS, _CHINOS, _DRESSES, _GLYPHS, _JACKETS, _LOWER, _SEVEN_SEGMENTS, _SHIRTS, _SKIRTS, _TARTANS, _TOPS,
    BLACK, BLUE, BROWN, CHARCOAL, CREAM, DENIMS, GARMENT_KINDS, GOLD, GREEN, GREY, NAVY, ORANGE, RED, RGB, WHITE,
    YELLOW, BackDetail, FrontDetail, GarmentKind, Landmarks, LogoShape, Pattern, _band, _closing_radius, _columns,
    _grain, _hash01, _jitter, _limb_chart, _mix, _pick, _slubs, _waves,
)


@dataclass(frozen=True)
class GarmentLook:
    """Appearance of one garment: colours, an all-over pattern, and one front and one back detail."""

    kind: GarmentKind
    """Which garment this colours (sets the charts, the details' places and the gradient's range)."""
    pattern: Pattern = "solid"
    """All-over pattern."""
    colors: tuple[RGB, ...] = (GREY,)
    """sRGB in [0, 1]: the base first, then the pattern's accents (plaid: its sett colours)."""
    period: float = 0.05
    """Horizontal (or stripe) repeat in metres; camo blob size; denim twill has its own scale."""
    period_y: float = 0.05
    """Vertical repeat in metres (checks, plaid, dots, print)."""
    duty: float = 0.5
    """Accent share of a stripe or check repeat; dot/motif diameter as a share of the repeat."""
    sett: tuple[tuple[int, float], ...] = ()
    """Plaid half-sett: (colour index, width share) stripes, mirrored at both ends."""
    wear: float = 0.0
    """Denim fading at thighs, knees and seat, in [0, 1]."""
    front_detail: FrontDetail = "none"
    """What the front carries (logo on the chest, chest pocket, buttons or zipper down the centre, fly)."""
    back_detail: BackDetail = "none"
    """What the back carries (number on the upper back, yoke, seat pockets or welts, zipper)."""
    detail_colors: tuple[RGB, RGB] = (WHITE, BLACK)
    """Ink of logos and numbers (second: outline/second tone); buttons, stitching, zipper tape."""
    logo_shape: LogoShape = "circle"
    """Shape of a chest logo."""
    logo_size: float = 0.12
    """Height of the logo in metres."""
    number_size: float = 0.2
    """Height of the back number's digits in metres."""
    logo_offset: tuple[float, float] = (0.0, 0.04)
    """Logo centre from the centre front at chest_y: (towards +X, up), metres; logos print flat in x, y."""
    glyphs: tuple[int, ...] = ()
    """Letter-logo glyph indices (0..19: A C E F H I L O P R S T U V X Y Z D G M)."""
    digits: tuple[int, ...] = ()
    """Digits of a back number."""
    seed: int = 0
    """Seed of the look's noise and motif placement."""

    def __post_init__(self) -> None:
        if not self.colors or np.any(np.asarray(self.colors) < 0) or np.any(np.asarray(self.colors) > 1):
            raise ValueError("colors must be a non-empty tuple of sRGB triples in [0, 1]")
        for name in ("period", "period_y", "duty", "wear", "logo_size", "number_size"):
            object.__setattr__(self, name, float(getattr(self, name)))  # numpy scalars would promote to float64
        if self.period <= 0 or self.period_y <= 0 or not 0 < self.duty < 1:
            raise ValueError("period and period_y must be > 0 and duty in (0, 1)")


def _garment_chart(look: GarmentLook, q: np.ndarray, lm: Landmarks):
    """(u, v, region, theta, radius): chart coordinates (m) of rest points q (3, N) for the look's kind.

    region 0 torso, 1/2 left/right arm, 3/4 left/right leg; theta the angle round that part (0 =
    front); u closes up round each part for the look's horizontal period; radius the part's nominal one.
    """
    n, dx = q.shape[1], q[0] - lm.axis_x
    v = q[1].copy()
    if look.kind in _LOWER:  # each half of the trousers is charted round its own leg
        region, theta, radius = np.empty(n, np.int8), np.empty(n, np.float32), np.float32(0.6 * lm.torso_half_width)
        for side, joints, reg in ((1.0, lm.leg_l, 3), (-1.0, lm.leg_r, 4)):
            i = np.flatnonzero(dx * side >= 0)
            up = joints[0] + [0.0, lm.waist_y - lm.hip_y + 0.25, 0.0]
            _, theta[i], _ = _limb_chart(q, i, np.vstack([up, joints]), side)
            region[i] = reg
        u = theta * np.float32(_closing_radius(float(radius), look.period))
        return u, v, region, theta, radius
    region = np.zeros(n, np.int8)
    theta = np.arctan2(dx, q[2] - lm.axis_z)
    hw, hd = lm.torso_half_width, lm.torso_half_depth
    r_torso = math.hypot(hw, hd) / math.sqrt(2) * (1.4 if look.kind == "skirt" else 1.0)  # skirts flare
    r_close = _closing_radius(r_torso, look.period)
    # On the front and back the cloth hangs as flat panels: blend the angle chart towards x there, so
    # vertical stripes stay parallel instead of fanning in towards the neck and the waist.
    panel = np.where(np.abs(theta) <= 0.5 * np.pi, dx, np.sign(theta) * np.float32(np.pi * r_close) - dx)
    w = np.clip(np.abs(q[2] - lm.axis_z) * np.float32(2 / hd), 0, 1)
    w *= np.clip((1.25 * hw - np.abs(dx)) * np.float32(2 / hw), 0, 1)
    u = theta * np.float32(r_close) + w * (panel - theta * np.float32(r_close))
    radius = np.full(n, r_torso, np.float32)
    if look.kind != "skirt":
        r_arm = 0.32 * hw
        for side, joints, reg in ((1.0, lm.arm_l, 1), (-1.0, lm.arm_r, 2)):
            i = np.flatnonzero(dx * side > float(abs(joints[0, 0] - lm.axis_x) + 0.02))
            s, th, dist = _limb_chart(q, i, joints, side)
            keep = dist < 0.12
            i, s, th = i[keep], s[keep], th[keep]
            region[i], theta[i], radius[i], v[i] = reg, th, r_arm, np.float32(joints[0, 1]) - s
            u[i] = th * np.float32(_closing_radius(r_arm, look.period))
    return u, v, region, theta, radius


def _pattern(look: GarmentLook, u: np.ndarray, v: np.ndarray, q: np.ndarray, lm: Landmarks) -> np.ndarray:
    """All-over pattern colours (M, 3) at chart coordinates u, v (m) of rest points q (3, M)."""
    cols = np.asarray(look.colors, np.float32)
    c = np.broadcast_to(cols[0], (len(u), 3)).copy()
    acc = cols[1:] if len(cols) > 1 else cols[:1] * 0.55
    pu, pv, pat = look.period, look.period_y, look.pattern
    if pat in ("stripes_h", "stripes_v"):
        phase = (v if pat == "stripes_h" else u) * np.float32(1 / pu)
        w = _band(phase, look.duty, 0.004 / pu)
        if len(acc) == 1:
            return _mix(c, acc[0], w)
        return _mix(c, acc[np.floor(phase).astype(np.int64) % len(acc)], w)
    if pat == "checks":
        return _mix(c, acc[0], 0.5 * (_band(u * np.float32(1 / pu), look.duty, 0.004 / pu)
                                      + _band(v * np.float32(1 / pv), look.duty, 0.004 / pv)))
    if pat == "plaid":
        ids = np.array([i for i, _ in look.sett] or [0, 1], np.int64) % len(cols)
        cum = np.cumsum([w for _, w in look.sett] or [0.5, 0.5])
        cum = (cum / cum[-1]).astype(np.float32)

        def stripe(x):
            g = x - np.round(x)
            return ids[np.minimum(np.searchsorted(cum, 2 * np.abs(g), side="right"), len(ids) - 1)]

        c = cols[stripe(u * np.float32(1 / pu))] + cols[stripe(v * np.float32(1 / pv))]
        return c * (0.5 + 0.0175 * np.sin((u + v) * np.float32(2 * np.pi / 0.02)))[:, None]
    if pat in ("dots", "print"):
        j = np.floor(v * np.float32(1 / pv))
        fu = u * np.float32(1 / pu) - 0.5 * (j % 2)
        i = np.floor(fu + 0.5)
        du, dv = (fu - i) * pu, (v * np.float32(1 / pv) - j - 0.5) * pv
        r = np.hypot(du, dv)
        size = 0.5 * look.duty * min(pu, pv)
        if pat == "dots":
            return _mix(c, acc[0], np.clip((size - r) / 0.003 + 0.5, 0, 1))
        h = _hash01((i, j), look.seed)
        size = np.minimum(size * (0.75 + 0.5 * _hash01((j, i), look.seed + 1)), 0.45 * min(pu, pv))
        petal = r < size * (0.5 + 0.5 * np.abs(np.cos(2.5 * (np.arctan2(dv, du) + h * np.float32(2 * np.pi)))))
        kk = (h * 7).astype(np.int64) % max(1, len(acc) - 1)
        c[petal] = acc[kk[petal]]
        c[r < 0.28 * size] = acc[-1]
    elif pat == "gradient":
        top, bottom = {"dress": (lm.neck_y, lm.knee_y), "skirt": (lm.waist_y, lm.knee_y)}.get(
            look.kind, (lm.waist_y, lm.ankle_y) if look.kind in _LOWER else (lm.neck_y, lm.hip_y - 0.05))
        t = np.clip((top - q[1]) / (top - bottom), 0, 1)
        c = _mix(c, acc[0], t * t * (3 - 2 * t))
    elif pat == "camo":
        w1, w2 = _waves(q, look.seed, pu, 5), _waves(q, look.seed + 7, 0.6 * pu, 4)
        c[w1 > -0.15] = acc[0]
        c[w1 > 0.35] = acc[min(1, len(acc) - 1)]
        c[(w2 > 0.45) & (w1 < 0.2)] = acc[-1]
    elif pat == "heather":
        c *= (1.0 + 0.07 * _grain(q, 0.003, look.seed) + 0.05 * _grain(q, (0.004, 0.03, 0.004), look.seed + 1))[:, None]
    elif pat == "denim":
        twill = np.sin((u + v) * np.float32(2 * np.pi / 0.018))
        c *= (1.0 + 0.03 * _slubs(q, look.seed) + 0.025 * twill + 0.025 * _grain(q, 0.003, look.seed + 1))[:, None]
    return c


def _denim_wear(look: GarmentLook, c, q, theta, region, lm: Landmarks) -> np.ndarray:
    """Lighten denim where it rubs: front thighs, knees and seat on legs, a soft mottle elsewhere."""
    y = q[1]
    if look.kind in _LOWER:
        t2 = theta * theta
        fade = np.exp(-(((y - 0.5 * (lm.hip_y + lm.knee_y)) * np.float32(1 / 0.13)) ** 2) - t2 * np.float32(1 / 0.81))
        fade += 0.8 * np.exp(-(((y - lm.knee_y) * np.float32(1 / 0.05)) ** 2) - t2 * np.float32(1 / 0.49))
        fade += 0.5 * np.exp(-(((y - lm.hip_y + 0.05) * np.float32(1 / 0.07)) ** 2)
                             - ((np.abs(theta) - np.float32(np.pi)) * np.float32(1 / 0.8)) ** 2)
    else:
        fade = 0.6 * np.clip(0.5 + 0.6 * _waves(q, look.seed + 3, 0.3), 0, 1)
    fade = np.minimum(fade, 1) * look.wear * (0.85 + 0.15 * _slubs(q, look.seed))
    return _mix(c, 1.0 - (1.0 - c) * 0.6, fade)


def _glyph_ink(x: np.ndarray, y: np.ndarray, look: GarmentLook) -> tuple[np.ndarray, np.ndarray]:
    """Logo masks (ink, second tone) at logo-centred coordinates x (right), y (up) in metres."""
    h = 0.5 * look.logo_size
    r = np.hypot(x, y)
    if look.logo_shape == "circle":
        return r < h, r < 0.5 * h
    if look.logo_shape == "star":
        a = np.abs((np.arctan2(x, y) + np.pi / 5) % (2 * np.pi / 5) - np.pi / 5)
        px, py = r * np.cos(a) - h, r * np.sin(a)
        ix, iy = 0.4 * h * math.cos(math.pi / 5) - h, 0.4 * h * math.sin(math.pi / 5)
        return ix * py - iy * px >= 0, np.zeros_like(px, bool)
    if look.logo_shape == "stripes":
        box = (np.abs(x) < 1.3 * h) & (np.abs(y) < h)
        band = np.floor((y + 0.45 * x + h) / (0.4 * h)).astype(np.int64)
        return box & (band % 2 == 0), box & (band % 2 == 0) & (band == 2)
    n = max(1, len(look.glyphs))
    cell = look.logo_size / 5
    col = np.floor((x + (4 * n - 1) * cell / 2) / cell).astype(np.int64)
    row = np.floor((h - y) / cell).astype(np.int64)
    ok = (col >= 0) & (col < 4 * n - 1) & (row >= 0) & (row < 5) & (col % 4 != 3)
    g = np.asarray(look.glyphs or (0,), np.int64)[np.clip(col // 4, 0, n - 1)] % len(_GLYPHS)
    return ok & _GLYPHS[g, np.clip(row, 0, 4), np.clip(col % 4, 0, 2)], np.zeros_like(ok)


def _number_ink(x: np.ndarray, y: np.ndarray, look: GarmentLook) -> tuple[np.ndarray, np.ndarray]:
    """Seven-segment number masks (fill, outline) at number-centred coordinates (metres)."""
    digits = np.asarray(look.digits or (7,), np.int64) % 10
    hgt, outline = look.number_size, 0.012
    wid, t, gap = 0.56 * hgt, 0.17 * hgt, 0.25 * hgt
    lx = x + (len(digits) * (wid + gap) - gap) / 2
    k = np.clip(np.floor(lx / (wid + gap)).astype(np.int64), 0, len(digits) - 1)
    lx, ly = lx - k * (wid + gap), y + hgt / 2
    lit = _SEVEN_SEGMENTS[digits[k]]
    masks = []
    for o in (0.0, outline):
        xs = lambda lo, hi: (lx >= lo - o) & (lx <= hi + o)  # noqa: E731
        ys = lambda lo, hi: (ly >= lo - o) & (ly <= hi + o)  # noqa: E731
        segs = (xs(0, wid) & ys(hgt - t, hgt), xs(wid - t, wid) & ys(hgt / 2, hgt), xs(wid - t, wid) & ys(0, hgt / 2),
                xs(0, wid) & ys(0, t), xs(0, t) & ys(0, hgt / 2), xs(0, t) & ys(hgt / 2, hgt),
                xs(0, wid) & ys((hgt - t) / 2, (hgt + t) / 2))
        masks.append(np.any(np.stack(segs, 1) & lit, axis=1))
    return masks[0], masks[1] & ~masks[0]


def _paint_details(look: GarmentLook, c, q, u, v, region, theta, lm: Landmarks) -> None:
    """Front and back details, in place on colours c (N, 3) of rest points q (3, N)."""
    ink, ink2 = (np.asarray(x, np.float32) for x in look.detail_colors)
    y, dx, dz = q[1], q[0] - lm.axis_x, q[2] - lm.axis_z  # logos print flat: front u = dx, back u = -dx
    neck_top = lm.neck_y - 0.035
    hem = lm.waist_y if look.kind == "dress" else lm.hip_y - 0.05
    fd, bd = look.front_detail, look.back_detail

    def torso(front: bool, *conds) -> np.ndarray:
        m = (region == 0) & ((dz > 0) if front else (dz < 0))
        for cond in conds:
            m &= cond
        return np.flatnonzero(m)

    if fd == "logo":
        cy = lm.chest_y + look.logo_offset[1]
        i = torso(True, np.abs(y - cy) < look.logo_size, np.abs(dx) < 0.2)
        m1, m2 = _glyph_ink(dx[i] - look.logo_offset[0], y[i] - cy, look)
        c[i[m1]], c[i[m2]] = ink, ink2
    elif fd == "pocket":
        i = torso(True, dx > 0.04, dx < 0.16, np.abs(y - lm.chest_y - 0.02) < 0.065)
        c[i] = _pattern(look, u[i] + 0.37 * look.period, v[i] + 0.21 * look.period_y, q[:, i], lm) * 0.96
        edge = np.minimum(np.minimum(dx[i] - 0.04, 0.16 - dx[i]), y[i] - lm.chest_y + 0.045)
        c[i[(edge < 0.005) | (np.abs(y[i] - lm.chest_y - 0.07) < 0.003)]] *= 0.8
    elif fd in ("buttons", "zipper"):
        i = torso(True, np.abs(dx) < 0.02, y < neck_top, y > hem)
        a, yi = np.abs(dx[i]), y[i]
        if fd == "buttons":
            c[i[a < 0.017]] *= 0.95
            c[i[(a > 0.013) & (a < 0.017)]] *= 0.85
            spacing = (neck_top - 0.03 - hem) / max(1, round((neck_top - 0.03 - hem) / 0.09))
            rb = np.hypot(a, (neck_top - 0.03 - yi) - np.round((neck_top - 0.03 - yi) / spacing) * spacing)
            c[i[rb < 0.009]] = ink2
            c[i[rb < 0.0075]] = ink
        else:
            c[i[a < 0.014]] = ink2
            c[i[(a < 0.005) | ((a < 0.009) & (yi > neck_top - 0.055) & (yi < neck_top - 0.015))]] = ink
    elif fd == "fly":  # J-stitch of the fly, the front pockets' openings
        j = np.flatnonzero((dz > 0) & (y > lm.crotch_y - 0.05) & (y < lm.waist_y - 0.04))
        yf, dj, yj = lm.crotch_y + 0.06, dx[j], y[j]
        d = np.where(yj >= yf, np.abs(dj - 0.035), np.abs(np.hypot(dj, yj - yf) - 0.035) + 1.0 * (dj < 0))
        hx = np.abs(dj) - (0.72 * lm.torso_half_width + 0.035)
        e = np.hypot(hx / 0.085, (yj - lm.waist_y) / 0.1)
        c[j[(np.abs(dj) < 0.004) | ((np.abs(e - 1) < 0.05) & (hx < 0))]] *= 0.7
        c[j[(d < 0.004) | ((np.abs(e - 0.9) < 0.05) & (hx < 0))]] = ink
    if look.kind in _LOWER or look.kind == "skirt":  # waistband, and a shank button on jeans
        i = np.flatnonzero(y > lm.waist_y - 0.043)
        c[i] *= np.where(np.abs(y[i] - lm.waist_y + 0.04) < 0.003, 0.69, 0.92).astype(np.float32)[:, None]
        if look.kind == "jeans":
            c[i[(dz[i] > 0) & (np.hypot(dx[i], y[i] - lm.waist_y + 0.02) < 0.009)]] = GOLD
    if bd == "number":
        cy = lm.chest_y + 0.05
        i = torso(False, np.abs(y - cy) < look.number_size, np.abs(dx) < 0.25)
        m1, m2 = _number_ink(-dx[i], y[i] - cy, look)
        c[i[m1]], c[i[m2]] = ink, ink2
    elif bd == "yoke":
        yoke = float(lm.arm_l[0, 1] - 0.09)
        i = torso(False, y > yoke - 0.004)
        top = y[i] > yoke
        c[i[top]] = _pattern(look, v[i[top]] + 0.5 * look.period, u[i[top]], q[:, i[top]], lm)
        c[i[y[i] < yoke + 0.004]] *= 0.75
    elif bd in ("pockets", "welts"):
        i = np.flatnonzero((dz < 0) & (np.abs(y - lm.waist_y + 0.15) < 0.1) & (np.abs(np.abs(dx) - 0.085) < 0.075))
        ax, ay = np.abs(np.abs(dx[i]) - 0.085), y[i] - (lm.waist_y - 0.075)
        if bd == "pockets":
            tip = ay + 0.15 - 0.025 * ax / 0.0675
            inside = (ax < 0.0675) & (ay < 0) & (tip > 0)
            edge = np.minimum(np.minimum(0.0675 - ax, -ay), tip)
            c[i[inside]] *= 0.92
            c[i[inside & ((edge < 0.005) | (np.abs(ay + 0.02) < 0.003))]] = ink
        else:
            c[i[(ax < 0.065) & (np.abs(ay + 0.02) < 0.005)]] *= 0.45
    elif bd == "zipper":
        i = torso(False, np.abs(dx) < 0.01, y < neck_top, y > lm.waist_y - 0.15)
        c[i[np.abs(dx[i]) < 0.004]] *= 0.7
        c[i[(y[i] > neck_top - 0.04) & (np.abs(dx[i]) < 0.008)]] = ink


def garment_colors(look: GarmentLook, rest: np.ndarray, landmarks: Landmarks) -> np.ndarray:
    """Colours of a garment's vertices from their rest positions.

    Args:
        look: the garment's appearance.
        rest: (N, 3) rest-pose positions (metres, our axes).
        landmarks: the body's rest-pose landmarks.

    Returns:
        (N, 3) float32 sRGB in [0, 1].
    """
    q, lm = _columns(rest), landmarks
    u, v, region, theta, radius = _garment_chart(look, q, lm)
    c = _pattern(look, u, v, q, lm)
    if look.pattern == "denim" or look.wear > 0:
        c = _denim_wear(look, c, q, theta, region, lm)
    # Seams darken: torso sides, inner and outer leg, under the arm, round the armhole, trousers' centre.
    seam = ((np.abs(theta) - np.float32(0.5 * np.pi)) * radius * np.float32(1 / 0.005)) ** 2
    if look.kind in _LOWER:
        seam = np.minimum(seam, ((q[0] - lm.axis_x) * np.float32(1 / 0.004)) ** 2)
    elif look.kind != "skirt":
        arm = np.flatnonzero(region > 0)
        armhole = float(abs(lm.arm_l[0, 0] - lm.axis_x) + 0.02)
        seam[arm] = np.minimum(seam[arm], ((np.abs(q[0, arm] - lm.axis_x) - armhole) * np.float32(1 / 0.005)) ** 2)
    _paint_details(look, c, q, u, v, region, theta, lm)
    shade = 1.0 - 0.2 * np.exp(-seam) + 0.025 * _waves(q, look.seed + 11, 0.3) + 0.02 * _grain(q, 0.004, look.seed + 12)
    return np.clip(c * shade[:, None], 0.0, 1.0).astype(np.float32, copy=False)


def sample_garment_look(kind: GarmentKind, rng: np.random.Generator) -> GarmentLook:
    """A plausible random look for a garment kind (palette, pattern and details per kind)."""
    if kind not in GARMENT_KINDS:
        raise ValueError(f"kind must be one of {GARMENT_KINDS}, got {kind!r}")
    palette = {"tshirt": _TOPS, "longsleeve": _TOPS, "shirt": _SHIRTS, "jacket": _JACKETS, "trousers": _CHINOS,
               "shorts": _CHINOS, "skirt": _SKIRTS, "dress": _DRESSES, "jeans": DENIMS}[kind]
    patterns = {"tshirt": ("solid",) * 5 + ("heather", "stripes_h", "stripes_h", "print", "gradient", "dots", "camo"),
                "longsleeve": ("solid",) * 4 + ("heather", "stripes_h", "stripes_h", "stripes_h", "gradient"),
                "shirt": ("solid", "solid", "checks", "checks", "plaid", "plaid", "plaid", "stripes_v", "stripes_v",
                          "print", "denim"),
                "jacket": ("solid",) * 6 + ("denim", "denim", "camo", "plaid", "checks"),
                "trousers": ("solid",) * 8 + ("camo", "checks", "stripes_v"),
                "jeans": ("denim",),
                "shorts": ("solid",) * 5 + ("denim", "denim", "camo", "plaid", "stripes_v"),
                "skirt": ("solid",) * 4 + ("plaid", "plaid", "checks", "dots", "print", "denim", "stripes_h"),
                "dress": ("solid",) * 3 + ("print", "print", "dots", "stripes_h", "gradient", "checks")}[kind]
    pattern = _pick(rng, patterns)
    base = _jitter(rng, _pick(rng, palette))
    others = [c for c in _TOPS + _SHIRTS + _DRESSES if c != base]
    colors: tuple[RGB, ...] = (base,)
    period = period_y = float(rng.uniform(0.03, 0.1))
    duty, sett, wear = float(rng.uniform(0.3, 0.6)), (), 0.0
    if pattern in ("stripes_h", "stripes_v"):
        colors = (base,) + tuple(_jitter(rng, _pick(rng, others)) for _ in range(int(rng.integers(1, 3))))
        duty = float(np.clip(duty, 0.016 / period, 1 - 0.016 / period))
    elif pattern == "checks":
        period = period_y = float(rng.choice([rng.uniform(0.03, 0.05), rng.uniform(0.08, 0.14)]))
        colors, duty = ((WHITE if rng.random() < 0.6 else base), _jitter(rng, _pick(rng, others))), 0.5
    elif pattern == "plaid":
        colors = tuple(_jitter(rng, c, 0.03) for c in _pick(rng, _TARTANS))
        period = period_y = float(rng.uniform(0.08, 0.18))
        n = int(rng.integers(3, 7))
        sett = tuple((int(i), float(w)) for i, w in zip(
            np.r_[0, rng.integers(0, len(colors), n - 1)], rng.uniform(0.12, 1.0, n) ** 1.5 + 0.02 / period))
    elif pattern in ("dots", "print"):
        n_acc = 1 if pattern == "dots" else int(rng.integers(2, 4))
        colors = (base,) + tuple(_jitter(rng, _pick(rng, others)) for _ in range(n_acc))
        period = float(rng.uniform(0.04, 0.07) if pattern == "dots" else rng.uniform(0.06, 0.1))
        period_y = period * float(rng.uniform(0.85, 1.15))
        duty = float(rng.uniform(0.35, 0.5) if pattern == "dots" else rng.uniform(0.55, 0.8))
    elif pattern == "gradient":
        colors = (base, _jitter(rng, _pick(rng, others)))
    elif pattern == "camo":
        colors, period = tuple(_jitter(rng, c, 0.02) for c in _pick(rng, _CAMOS)), float(rng.uniform(0.12, 0.22))
    elif pattern == "denim":
        colors, wear = (_jitter(rng, _pick(rng, DENIMS), 0.03),), float(rng.uniform(0.2, 0.8))
    logo_shape: LogoShape = _pick(rng, ("circle", "star", "stripes", "letters", "letters"))
    glyphs = tuple(int(g) for g in rng.integers(0, len(_GLYPHS), int(rng.integers(2, 5))))
    cell = rng.uniform(0.015, min(0.026, 0.26 / (4 * len(glyphs) - 1)))  # letter strokes >= 1.5 cm
    size = float(5 * cell if logo_shape == "letters" else rng.uniform(0.08, 0.18))
    offset = (0.0, float(rng.uniform(0.0, 0.06)))
    if logo_shape in ("circle", "star") and rng.random() < 0.4:  # small left-chest emblem
        size, offset = float(rng.uniform(0.05, 0.07)), (0.08, 0.07)
    choice = {"tshirt": (("logo", "logo", "none", "none", "pocket"), ("none", "none", "none", "number")),
              "longsleeve": (("logo", "none", "none"), ("none", "none", "number")),
              "shirt": (("buttons",), ("yoke", "yoke", "none")),
              "jacket": (("zipper", "zipper", "buttons"), ("none", "yoke")),
              "trousers": (("fly",), ("welts", "pockets")), "jeans": (("fly",), ("pockets",)),
              "shorts": (("fly", "none"), ("pockets", "welts", "none")),
              "skirt": (("none",), ("zipper", "none")),
              "dress": (("none", "none", "buttons"), ("zipper", "none"))}[kind]
    front, back = _pick(rng, choice[0]), _pick(rng, choice[1])
    inks = [_jitter(rng, _pick(rng, (BLACK, NAVY, RED, WHITE, YELLOW, CREAM, ORANGE, BLUE, GREEN))) for _ in range(4)]
    contrast = [min(np.abs(np.subtract(i, c)).sum() for c in colors) for i in inks]  # print stands out
    ink = inks[int(np.argmax(contrast))]
    ink2 = _jitter(rng, _pick(rng, _TOPS))
    if kind in _LOWER:  # topstitching: gold on denim, a darker tone otherwise
        ink = tuple(0.55 * g + 0.45 * x for g, x in zip(GOLD, colors[0])) if pattern == "denim" else tuple(
            0.7 * x for x in colors[0])
    elif front == "buttons":
        ink, ink2 = _pick(rng, (CREAM, WHITE, BROWN, BLACK, CHARCOAL)), (0.3, 0.3, 0.3)
    elif front == "zipper":
        ink, ink2 = _pick(rng, ((0.65, 0.65, 0.67), GOLD, BLACK)), _pick(rng, (BLACK, CHARCOAL, colors[0]))
    digits = tuple(int(d) for d in rng.integers(0, 10, int(rng.integers(1, 3))))
    return GarmentLook(kind=kind, pattern=pattern, colors=colors, period=period, period_y=period_y, duty=duty,
                       sett=sett, wear=wear, front_detail=front, back_detail=back, detail_colors=(ink, ink2),
                       logo_shape=logo_shape, logo_size=size, logo_offset=offset, glyphs=glyphs,
                       digits=digits, number_size=float(rng.uniform(0.15, 0.22)), seed=int(rng.integers(2**31)))
