import numpy as np
import pytest

from refu.body.model import BodyParams
from refu.data import textures as tx
from refu.data.synth.garments import GarmentSpec, garment_layer, hair_layer, sample_outfit, shoe_layer
from refu.data.synth.regions import body_regions


@pytest.fixture(scope="module")
def regions(anny_body):
    rest = anny_body.rest(BodyParams())
    bi, bw = anny_body.vertex_bone_weights
    return body_regions(rest.vertices, dict(zip(rest.joint_names, rest.joints)), rest.joint_names, bi, bw,
                        dict(zip(rest.keypoint_names, rest.keypoints)))


def test_landmarks_are_ordered(regions):
    lm = regions.landmarks
    assert lm.head_top_y > lm.neck_y > lm.chest_y > lm.waist_y > lm.hip_y > lm.knee_y > lm.ankle_y
    assert lm.eye_l[0] > 0 > lm.eye_r[0] and lm.mouth[1] < lm.eye_l[1]


def test_tshirt_covers_torso_and_upper_arm_not_forearm_or_face(regions):
    rng = np.random.default_rng(0)
    spec = GarmentSpec("tshirt", tx.sample_garment_look("tshirt", rng), thickness=0.006, sleeve_t=0.3,
                       hem_y=regions.landmarks.hip_y - 0.05)
    cov, thick = garment_layer(spec, regions)
    mean = lambda *parts: cov[regions.is_part(*parts)].mean()  # noqa: E731
    assert mean("torso") > 0.8 and mean("upperarm") > 0.4
    assert mean("lowerarm") < 0.05 and mean("head") == 0 and mean("hand") == 0
    assert (thick > 0).all()


def test_trousers_cover_legs_to_the_ankle_and_shorts_stop_above_the_knee(regions):
    rng = np.random.default_rng(0)
    lm = regions.landmarks
    long = GarmentSpec("jeans", tx.sample_garment_look("jeans", rng), thickness=0.007, hem_y=lm.waist_y, leg_t=1.0)
    short = GarmentSpec("shorts", tx.sample_garment_look("shorts", rng), thickness=0.007, hem_y=lm.waist_y, leg_t=0.3)
    shin = regions.is_part("shin")
    assert garment_layer(long, regions)[0][shin].mean() > 0.9
    assert garment_layer(short, regions)[0][shin].mean() == 0
    assert garment_layer(short, regions)[0][regions.is_part("torso") & (regions.rest[:, 1] < lm.hip_y)].mean() > 0.9


def test_outfits_hair_and_shoes(regions):
    kinds = set()
    for seed in range(40):
        rng = np.random.default_rng(seed)
        o = sample_outfit(rng, regions, gender=float(seed % 2))
        kinds |= {g.kind for g in o.garments}
        assert hair_layer(o.hair, regions)[0][regions.is_part("head")].max() > 0.9
        assert shoe_layer(o.shoes, regions)[0][regions.is_part("foot")].min() == 1.0
    assert {"jeans", "trousers", "shorts", "skirt", "dress", "tshirt", "jacket"} <= kinds
