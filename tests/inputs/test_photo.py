import importlib.util

import numpy as np
import pytest

from refu.inputs.photo import LANDMARK_NAMES, PoseResult, detect_person, mediapipe_available


def small_person_image():
    """White 200x300 picture with a dark 'person' box in the lower right (rows 120-179, cols 220-259)."""
    image = np.ones((200, 300, 3), np.float32)
    image[120:180, 220:260] = (0.2, 0.3, 0.4)
    return image


def upright_landmarks(visibility=0.9):
    """(33, 4) normalised landmarks of an upright stand-in person: every landmark at the picture's centre except
    the shoulders (10% above it) and the hips (10% below it)."""
    lm = np.zeros((33, 4))
    lm[:, :2] = 0.5
    lm[:, 3] = visibility
    for name, dy in (("left_shoulder", -0.1), ("right_shoulder", -0.1), ("left_hip", 0.1), ("right_hip", 0.1)):
        lm[LANDMARK_NAMES.index(name), 1] += dy
    return lm


def fake_runner(calls, *, only_smaller_than=None, only_larger_than=None, landmarks=None):
    """A detector that sees an upright person at the picture's centre (``landmarks`` if given), only on pictures
    smaller (in height) than ``only_smaller_than`` / larger than ``only_larger_than``."""
    def run(image):
        calls.append(image.shape)
        if only_smaller_than is not None and image.shape[0] >= only_smaller_than[0]:
            return None
        if only_larger_than is not None and image.shape[0] <= only_larger_than[0]:
            return None
        h, w = image.shape[:2]
        world = np.tile([0.1, 0.2, 0.3], (33, 1))
        lm = upright_landmarks() if landmarks is None else landmarks
        return PoseResult(landmarks=lm, world_landmarks=world, mask=np.full((h, w), 0.8, np.float32))
    return run


def test_landmark_names_and_availability_flag():
    assert len(LANDMARK_NAMES) == 33 and LANDMARK_NAMES[0] == "nose" and LANDMARK_NAMES[-1] == "right_foot_index"
    assert mediapipe_available() == (importlib.util.find_spec("mediapipe") is not None)


@pytest.mark.skipif(importlib.util.find_spec("mediapipe") is not None, reason="mediapipe is installed here")
def test_without_mediapipe_the_error_says_how_to_install():
    with pytest.raises(ImportError, match=r"pip install 'refu\[photo\]'"):
        detect_person(small_person_image())


def test_found_on_the_full_image_maps_to_pixels():
    calls = []
    person = detect_person(small_person_image(), runner=fake_runner(calls))
    assert len(calls) == 1 and calls[0] == (200, 300, 3) and person.crop is None
    assert person.note == "found on the full image"
    np.testing.assert_allclose(person.keypoints[0], [149.5, 99.5])  # x = 0.5 * 300 - 0.5
    np.testing.assert_allclose(person.keypoints[LANDMARK_NAMES.index("left_hip")], [149.5, 119.5])
    assert person.mask.shape == (200, 300) and np.allclose(person.mask, 0.8)
    np.testing.assert_allclose(person.world_landmarks_ours[0], [0.1, -0.2, -0.3])
    assert np.allclose(person.visibility, 0.9)


def test_retries_on_the_plain_background_box_then_says_so():
    calls = []
    person = detect_person(small_person_image(), runner=fake_runner(calls, only_smaller_than=(200,)))
    assert len(calls) == 4 and calls[1] == (350, 450, 3) and calls[2] == (500, 600, 3)  # full, padded twice, box
    x0, y0, x1, y1 = person.crop
    assert (x0, y0) == (214, 111) and (x1, y1) == (266, 189)  # the box grown by 15% of its size
    assert "retry crop (plain-background mask box)" in person.note
    np.testing.assert_allclose(person.keypoints[0], [(x0 + x1) / 2 - 0.5, (y0 + y1) / 2 - 0.5])
    assert person.mask[150, 240] == pytest.approx(0.8) and person.mask[10, 10] == 0.0


def test_centred_crop_is_the_last_retry_and_none_when_nobody():
    calls = []
    blank = np.ones((200, 300, 3), np.float32)  # no plain-background foreground: only the centred crop
    person = detect_person(blank, runner=fake_runner(calls, only_smaller_than=(200,)))
    assert person.crop == (75, 10, 225, 190) and "centred crop" in person.note
    nobody = []
    assert detect_person(blank, runner=lambda im: nobody.append(im.shape)) is None and len(nobody) == 4
    once = []
    assert detect_person(blank, retry_on_crop=False, runner=lambda im: once.append(im.shape)) is None
    assert len(once) == 1


def test_padded_retry_maps_back_and_keeps_only_the_image_part_of_the_mask():
    image = small_person_image()
    image[:, :10] = (0.9, 0.1, 0.1)  # a red left edge: the replicated border must carry it outwards
    calls, pictures = [], []
    run = fake_runner(calls, only_larger_than=(200,))
    person = detect_person(image, runner=lambda im: pictures.append(im) or run(im))
    assert len(calls) == 2 and calls[1] == (350, 450, 3)  # 25% of the long side (300) on every side
    assert person.crop == (-75, -75, 375, 275) and "padded by 25% (replicated border)" in person.note
    assert np.array_equal(pictures[1][100, 0], [230, 26, 26]) and np.array_equal(pictures[1][0, 200], [255, 255, 255])
    np.testing.assert_allclose(person.keypoints[0], [-75 + 0.5 * 450 - 0.5, -75 + 0.5 * 350 - 0.5])
    assert person.mask.shape == (200, 300) and np.allclose(person.mask, 0.8)


def test_implausible_detections_are_refused_and_the_next_picture_tried():
    lying = upright_landmarks()
    for name in ("left_hip", "right_hip"):  # hips beside the shoulders: a torso lying on its side
        lm = lying[LANDMARK_NAMES.index(name)]
        lm[0], lm[1] = 0.75, 0.4
    calls = []
    assert detect_person(small_person_image(), retry_on_crop=False, runner=fake_runner(calls, landmarks=lying)) is None

    def lying_on_full_image(image):
        return fake_runner([], landmarks=lying if image.shape[:2] == (200, 300) else None)(image)
    person = detect_person(small_person_image(), runner=lying_on_full_image)
    assert "padded by 25%" in person.note and "refused as implausible: the full image: torso 90 deg from upright" \
        in person.note


def test_what_makes_a_detection_implausible():
    from refu.inputs.photo import PhotoPerson, implausible_person

    def person(keypoints=None, mask=None, visibility=None):
        h, w = 100, 80
        kp = np.tile([40.0, 50.0], (33, 1))
        kp[[11, 12], 1], kp[[23, 24], 1] = 35.0, 65.0
        return PhotoPerson(mask=np.full((h, w), 0.9, np.float32) if mask is None else mask,
                           keypoints=kp if keypoints is None else keypoints,
                           visibility=np.full(33, 0.9) if visibility is None else visibility,
                           world_landmarks=np.zeros((33, 3)), crop=None, note="")
    good = person()
    assert implausible_person(good) is None
    kp = good.keypoints.copy()
    kp[12] = (-3.0, 35.0)
    assert implausible_person(person(keypoints=kp)) == "a shoulder lies outside the picture"
    kp = good.keypoints.copy()
    kp[[23, 24]] = (60.0, 55.0)  # 20 px right of and 20 px below the shoulders: 45 degrees
    dim = np.full(33, 0.8)  # seen, but not clearly enough to lean past 40 degrees
    assert implausible_person(person(keypoints=kp, visibility=dim)) == "torso 45 deg from upright"
    assert implausible_person(person(keypoints=kp)) is None  # visibility 0.9: a clearly seen body may lean to 65
    kp[[23, 24]] = (55.0, 53.0)  # 15 right, 18 below: 40 degrees, the limit
    assert implausible_person(person(keypoints=kp, visibility=dim)) is None
    kp[[23, 24]] = (80.0, 44.0)  # 40 right, 9 below: 77 degrees, too far even for a clearly seen body
    assert implausible_person(person(keypoints=kp)) == "torso 77 deg from upright"
    kp = good.keypoints.copy()
    kp[[23, 24]] = kp[[11, 12]]
    assert implausible_person(person(keypoints=kp)).startswith("no torso")
    mask = np.zeros((100, 80), np.float32)
    mask[30:40, 35:45] = 1.0  # only the shoulders (and within 2 px of them) on the mask
    assert implausible_person(person(mask=mask)) == "6% of the seen landmarks on its mask"
    mask[30:70, 35:45] = 1.0
    assert implausible_person(person(mask=mask)) is None
    assert implausible_person(person(visibility=np.full(33, 0.3))) == "no landmark seen"
    unseen_knees = np.full(33, 0.9)
    unseen_knees[[LANDMARK_NAMES.index("left_knee"), LANDMARK_NAMES.index("right_knee")]] = (0.2, 0.4)
    assert implausible_person(person(visibility=unseen_knees)) == "both knees lie in the picture unseen"
    unseen_knees[LANDMARK_NAMES.index("left_knee")] = 0.5  # one seen knee is enough (the other may be hidden)
    assert implausible_person(person(visibility=unseen_knees)) is None
    kp = good.keypoints.copy()
    kp[[25, 26], 1] = 100.0  # unseen below the picture: a half-body portrait
    unseen_knees[[25, 26]] = 0.1
    assert implausible_person(person(keypoints=kp, visibility=unseen_knees)) is None


def test_input_checks():
    with pytest.raises(ValueError, match=r"rgb must be an \(H, W, 3\)"):
        detect_person(np.zeros((10, 10)), runner=fake_runner([]))
    with pytest.raises(ValueError, match="NaN"):
        detect_person(np.full((10, 10, 3), np.nan), runner=fake_runner([]))


def test_mediapipe_on_a_synthetic_render(request):
    pytest.importorskip("mediapipe", reason="the photo extra (mediapipe 0.10.14) is not installed")
    from refu.cameras import Camera
    from refu.data.render import MeshRenderer
    from refu.data.synth.build import build_subject
    from refu.inputs.mask import mask_iou

    subject = build_subject(request.getfixturevalue("anny_body"), 7, voxel_size=0.012)
    view = MeshRenderer(subject.mesh).render(Camera(resolution=512))
    person = detect_person(view.rgb)
    assert person is not None and person.keypoints.shape == (33, 2)
    assert mask_iou(person.mask, view.mask) > 0.85
    ys, xs = np.nonzero(view.mask)
    nose = person.keypoints[0]
    assert xs.min() <= nose[0] <= xs.max() and ys.min() <= nose[1] <= ys.min() + 0.2 * (ys.max() - ys.min())


def test_the_detection_before_the_padded_passes_and_checks_is_still_there():
    lying = upright_landmarks()
    lying[[LANDMARK_NAMES.index("left_hip"), LANDMARK_NAMES.index("right_hip")], :2] = (0.75, 0.4)
    calls = []
    person = detect_person(small_person_image(), runner=fake_runner(calls, landmarks=lying), pads=(), check=False)
    assert person is not None and person.note == "found on the full image" and len(calls) == 1
    calls = []
    assert detect_person(np.ones((200, 300, 3), np.float32), runner=lambda im: calls.append(im.shape), pads=(),
                         check=False) is None and len(calls) == 2  # full image and centred crop, as before
    with pytest.raises(ValueError, match="pads"):
        detect_person(small_person_image(), runner=fake_runner([]), pads=(0.0,))


def test_mediapipe_calls_nobody_in_photos_it_used_to_see_people_in():
    """A whole scikit-image photo (the cat is test_photo_default's), and a crop of the motorcycle photo in which
    MediaPipe alone "finds" a person (its tank and mirror read as a torso): refused by the plausibility check,
    called a person without it."""
    pytest.importorskip("mediapipe", reason="the photo extra (mediapipe 0.10.14) is not installed")
    import skimage.data

    from refu.data.appearance import PhotoBank

    assert detect_person(skimage.data.coffee()) is None
    crop = np.round(PhotoBank("heldout").crop(256, np.random.default_rng([99, 16, 1]), (0.35, 1.0)) * 255)
    crop = crop.astype(np.uint8)  # benchmarks/bench_detect.py's "heldout crop 16"
    assert detect_person(crop, pads=(), check=False) is not None
    assert detect_person(crop) is None
