"""Tests of refu.data.textures: determinism, ranges, front/back details, seam continuity, stripe
periods, the skin-tone range and the painted eyes. Nothing is written to disk."""

from dataclasses import replace

import numpy as np
import pytest

from refu.data.textures import (
    GARMENT_KINDS, NAVY, WHITE, GarmentLook, example_landmarks, garment_colors, hair_colors,
    sample_garment_look, sample_hair_look, sample_shoe_look, sample_skin_tone, shoe_colors, skin_colors,
)

LM = example_landmarks()


def _luminance(c: np.ndarray) -> np.ndarray:
    return c @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def _torso_points(theta: np.ndarray, y: np.ndarray, radius: float = 0.12) -> np.ndarray:
    """Rest points on a vertical cylinder round the body axis at angles theta (0 = front) and heights y."""
    return np.stack([LM.axis_x + radius * np.sin(theta), y, LM.axis_z + radius * np.cos(theta)], 1)


def _body_cloud(n: int = 4000) -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.uniform([-0.6, LM.floor_y, -0.15], [0.6, LM.head_top_y, 0.2], size=(n, 3))


@pytest.mark.parametrize("kind", GARMENT_KINDS)
def test_garment_looks_are_deterministic_and_in_range(kind):
    pts = _body_cloud()
    a = sample_garment_look(kind, np.random.default_rng(7))
    b = sample_garment_look(kind, np.random.default_rng(7))
    assert a == b
    ca, cb = garment_colors(a, pts, LM), garment_colors(b, pts, LM)
    assert ca.shape == (len(pts), 3) and ca.dtype == np.float32
    assert np.array_equal(ca, cb)
    assert ca.min() >= 0.0 and ca.max() <= 1.0


def test_every_pattern_and_detail_is_sampled_and_paints_in_range():
    pts = _body_cloud(2000)
    rng = np.random.default_rng(0)
    patterns, fronts, backs = set(), set(), set()
    for i in range(400):
        look = sample_garment_look(GARMENT_KINDS[i % len(GARMENT_KINDS)], rng)
        patterns.add(look.pattern), fronts.add(look.front_detail), backs.add(look.back_detail)
        if i < 60:
            c = garment_colors(look, pts, LM)
            assert c.min() >= 0.0 and c.max() <= 1.0 and np.isfinite(c).all()
    assert patterns == {"solid", "heather", "stripes_h", "stripes_v", "checks", "plaid", "dots", "print", "denim",
                        "gradient", "camo"}
    assert fronts == {"none", "logo", "pocket", "buttons", "zipper", "fly"}
    assert backs == {"none", "number", "yoke", "pockets", "welts", "zipper"}


def test_jeans_are_denim_blues_greys_or_black():
    rng = np.random.default_rng(3)
    for _ in range(30):
        look = sample_garment_look("jeans", rng)
        r, g, b = look.colors[0]
        assert look.pattern == "denim" and b >= r - 0.02 and look.back_detail == "pockets"


def test_body_looks_are_deterministic_and_in_range():
    pts = _body_cloud()
    for sample, paint in ((sample_hair_look, hair_colors), (sample_shoe_look, shoe_colors),
                          (sample_skin_tone, skin_colors)):
        a, b = sample(np.random.default_rng(5)), sample(np.random.default_rng(5))
        assert a == b
        ca = paint(a, pts, LM)
        assert ca.shape == (len(pts), 3) and ca.dtype == np.float32
        assert np.array_equal(ca, paint(b, pts, LM))
        assert ca.min() >= 0.0 and ca.max() <= 1.0


def test_rest_shape_is_checked():
    look = sample_garment_look("tshirt", np.random.default_rng(0))
    with pytest.raises(ValueError, match="rest"):
        garment_colors(look, np.zeros((5, 2)), LM)
    with pytest.raises(ValueError, match="eyeball"):
        skin_colors(sample_skin_tone(np.random.default_rng(0)), np.zeros((5, 3)), LM, eyeball=np.ones(4, bool))


def _solid(kind, **kw) -> GarmentLook:
    return GarmentLook(kind=kind, pattern="solid", colors=(WHITE,), detail_colors=(NAVY, NAVY), **kw)


def test_logo_is_on_the_front_chest_only():
    look = _solid("tshirt", front_detail="logo", logo_shape="circle", logo_size=0.14, logo_offset=(0.0, 0.03))
    chest = _torso_points(np.array([0.0, np.pi]), np.full(2, LM.chest_y + 0.03), radius=LM.torso_half_depth)
    front, back = garment_colors(look, chest, LM)
    assert np.abs(front - np.array(NAVY)).max() < 0.08
    assert np.abs(back - np.array(WHITE)).max() < 0.08


def test_number_is_on_the_upper_back_only():
    look = _solid("longsleeve", back_detail="number", digits=(8,), number_size=0.2)
    # The middle bar of an 8 sits at the number's centre, chest_y + 5 cm, on the back centre line.
    pts = _torso_points(np.array([np.pi, 0.0]), np.full(2, LM.chest_y + 0.05), radius=LM.torso_half_depth)
    back, front = garment_colors(look, pts, LM)
    assert np.abs(back - np.array(NAVY)).max() < 0.08
    assert np.abs(front - np.array(WHITE)).max() < 0.08


def test_jeans_have_back_pockets_not_front_ones():
    look = replace(sample_garment_look("jeans", np.random.default_rng(2)), wear=0.0)
    y = LM.waist_y - 0.075 - 0.02  # the back pockets' top hem stitch line, through their centres
    pts = np.array([[LM.axis_x + 0.085, y, LM.axis_z - 0.1], [LM.axis_x + 0.085, y, LM.axis_z + 0.1]])
    back, front = garment_colors(look, pts, LM)
    assert np.abs(back - np.array(look.detail_colors[0])).max() < 0.1
    assert np.abs(front - back).max() > 0.05


def test_horizontal_stripes_carry_across_the_side_seam():
    look = GarmentLook(kind="tshirt", pattern="stripes_h", colors=(WHITE, NAVY), period=0.06, duty=0.5)
    y = LM.chest_y + np.linspace(-0.1, 0.1, 41)
    for seam in (0.5 * np.pi, -0.5 * np.pi):
        left = garment_colors(look, _torso_points(np.full_like(y, seam - 0.01), y), LM)
        right = garment_colors(look, _torso_points(np.full_like(y, seam + 0.01), y), LM)
        assert np.abs(left - right).max() < 0.06
    lum = _luminance(left)
    assert lum.max() - lum.min() > 0.5  # the stripes are there


@pytest.mark.parametrize("period", [0.03, 0.055, 0.1])
def test_stripe_period_measured_from_colours(period):
    look = GarmentLook(kind="tshirt", pattern="stripes_h", colors=(WHITE, NAVY), period=period, duty=0.5)
    y = np.arange(LM.waist_y, LM.chest_y + 0.12, 0.0005)
    lum = _luminance(garment_colors(look, _torso_points(np.full_like(y, 0.3), y), LM))
    dark = lum < 0.5 * (lum.min() + lum.max())
    starts = y[1:][dark[1:] & ~dark[:-1]]
    assert len(starts) >= 2
    assert np.diff(starts).mean() == pytest.approx(period, abs=0.002)


def test_skin_tones_span_light_to_dark():
    rng = np.random.default_rng(0)
    lum = np.array([_luminance(np.array(sample_skin_tone(rng).base, np.float32)) for _ in range(300)])
    assert lum.min() < 0.3 and lum.max() > 0.7
    assert _luminance(np.array(sample_skin_tone(rng, darkness=0.0).base, np.float32)) > 0.7
    assert _luminance(np.array(sample_skin_tone(rng, darkness=1.0).base, np.float32)) < 0.3


def test_eyes_paint_pupil_iris_and_the_cheek_stays_skin():
    tone = replace(sample_skin_tone(np.random.default_rng(4)), iris=(0.2, 0.5, 0.7))
    r = LM.eye_radius
    pts = np.array([LM.eye_l + [0, 0, r], LM.eye_r + [0, 0, r],  # gaze centres: pupil
                    LM.eye_l + r * np.array([np.sin(0.37), 0, np.cos(0.37)]),  # 21 degrees off: iris
                    LM.eye_l + r * np.array([np.sin(1.0), 0, np.cos(1.0)]),  # 57 degrees off: sclera
                    [LM.eye_l[0] + 0.02, LM.eye_l[1] - 0.035, LM.eye_l[2] + 0.01],  # cheek
                    [LM.axis_x + 0.05, LM.chest_y, LM.axis_z + 0.1]])  # chest skin, for reference
    c = skin_colors(tone, pts, LM)
    assert c[:2].max() < 0.1
    ratio = c[2] / np.array(tone.iris)  # the iris colour, darkening towards its rim
    assert ratio.std() < 0.05 and 0.5 < ratio.mean() < 1.05
    assert c[3].min() > 0.75
    assert np.abs(c[4] - np.array(tone.base)).max() < 0.12 and np.abs(c[4] - c[5]).max() < 0.12


def test_an_eyeball_mask_finds_the_eyes_whatever_the_landmarks_say():
    tone = replace(sample_skin_tone(np.random.default_rng(4)), iris=(0.2, 0.5, 0.7))
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(400, 3))
    sphere = LM.eye_radius * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    eyeballs = np.concatenate([LM.eye_l + sphere, LM.eye_r + sphere])
    gaze = np.array([LM.eye_l + [0, 0, LM.eye_radius], LM.eye_r + [0, 0, LM.eye_radius]])
    pts = np.concatenate([eyeballs, gaze, [LM.eye_l + [0, 0.02, 0.02]]])  # last: eyelid skin just outside
    mask = np.r_[np.ones(len(eyeballs) + 2, bool), False]
    moved = replace(LM, eye_l=LM.eye_l + [0.008, 0, 0.016], eye_r=LM.eye_r + [0.008, 0, 0.016])  # off the centres
    c = skin_colors(tone, pts, moved, eyeball=mask)
    assert c[-3:-1].max() < 0.1  # pupils at the gaze centres
    assert np.abs(c[-1] - np.array(tone.base)).max() < 0.12  # the lid stays skin


def test_lips_and_brows_differ_from_skin():
    tone = sample_skin_tone(np.random.default_rng(8), darkness=0.2)
    pts = np.array([LM.mouth, LM.eye_l + [0.004, 0.028, 0.015], LM.mouth + [0.05, 0.0, -0.01]])
    lip, brow, cheek = skin_colors(tone, pts, LM)
    assert lip[0] - lip[1] > cheek[0] - cheek[1] + 0.05  # redder
    assert _luminance(brow) < _luminance(cheek) - 0.2


def test_shoe_sole_band_contrasts_with_the_upper():
    look = replace(sample_shoe_look(np.random.default_rng(1)), style="leather", upper=(0.05, 0.05, 0.05),
                   sole=(0.9, 0.9, 0.9), sole_height=0.02)
    ankle = LM.leg_l[2]
    pts = np.array([[ankle[0] + 0.04, LM.floor_y + 0.01, ankle[2] + 0.05],
                    [ankle[0] + 0.04, LM.floor_y + 0.05, ankle[2] + 0.05]])
    sole, upper = shoe_colors(look, pts, LM)
    assert sole.min() > 0.8 and upper.max() < 0.15


def test_hair_has_strand_streaks():
    look = replace(sample_hair_look(np.random.default_rng(2)), streak=0.4)
    e = 0.5 * (LM.eye_l + LM.eye_r)
    theta = np.arange(-1.0, 1.0, 0.005 / 0.09)  # 5 mm steps round the head
    across = np.stack([e[0] + 0.09 * np.sin(theta), np.full_like(theta, e[1] + 0.05),
                       e[2] - 0.075 + 0.09 * np.cos(theta)], 1)
    along = np.stack([np.full(len(theta), e[0] - 0.09), e[1] + 0.05 - 0.005 * np.arange(len(theta)),
                      np.full(len(theta), e[2] - 0.075)], 1)  # 5 mm steps down the side of the head
    step_across = np.abs(np.diff(_luminance(hair_colors(look, across, LM)))).mean()
    step_along = np.abs(np.diff(_luminance(hair_colors(look, along, LM)))).mean()
    assert step_across > 2 * step_along
