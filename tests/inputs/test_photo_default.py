"""The photo path as the default (issue 15): MediaPipe checks that a segmented image shows a person and refuses
one that does not, partial bodies get a note, and without MediaPipe the core path still segments by colour and
says so. Stand-in detectors run everywhere; the tests on real photos need the photo extra."""

import importlib.util
import sys

import numpy as np
import pytest

import refu.inputs.mask
from refu.inputs.image import InputError, from_array
from refu.inputs.mask import MaskResult, NoPersonError, foreground_mask, partial_body
from refu.inputs.photo import LANDMARK_NAMES, PhotoPerson, detect_person, mediapipe_available, missing_parts

HAVE_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None


def _person_on_white():
    image = np.ones((120, 80, 3), np.float32)
    image[10:110, 25:55] = (0.2, 0.3, 0.6)
    return from_array(np.round(image * 255).astype(np.uint8))


def _busy_photo(seed=0):
    """A 120x80 picture of random colour blocks: no clean backdrop."""
    blocks = np.random.default_rng(seed).random((12, 8, 3))
    return from_array(np.round(np.kron(blocks, np.ones((10, 10, 1))) * 255).astype(np.uint8))


def _person(size=(120, 80), *, below_the_picture=(), low_visibility=()):
    """A stand-in detection: every landmark seen inside the picture except the named ones."""
    h, w = size
    keypoints = np.tile([w / 2, h / 2], (33, 1))
    visibility = np.full(33, 0.95)
    for name in below_the_picture:
        keypoints[LANDMARK_NAMES.index(name), 1] = h + 40.0  # MediaPipe extrapolates beyond the edge
        visibility[LANDMARK_NAMES.index(name)] = 0.9  # even a confident one outside the image is not seen
    for name in low_visibility:
        visibility[LANDMARK_NAMES.index(name)] = 0.2
    mask = np.zeros(size, np.float32)
    mask[:, w // 3:2 * w // 3] = 0.9
    return PhotoPerson(mask=mask, keypoints=keypoints, visibility=visibility, world_landmarks=np.zeros((33, 3)),
                       crop=None, note="found on the full image")


def _fake_mediapipe(monkeypatch, person):
    monkeypatch.setattr(refu.inputs.mask, "mediapipe_available", lambda: True)
    monkeypatch.setattr(refu.inputs.mask, "detect_person", lambda rgb: person)


@pytest.mark.parametrize("picture", [_person_on_white, _busy_photo])
def test_nobody_found_is_refused_with_how_to_go_on(monkeypatch, picture):
    _fake_mediapipe(monkeypatch, None)
    for choice in ("auto", "mediapipe"):
        with pytest.raises(NoPersonError) as err:
            foreground_mask(picture(), segmentation=choice)
        message = str(err.value)
        assert "no person found" in message and "--mask" in message and "\n" not in message
        assert isinstance(err.value, InputError)  # what callers of refu.inputs already catch
    assert foreground_mask(picture(), segmentation="colour").person is None  # asked for: never checked


def test_a_person_found_gives_mediapipes_mask_on_a_photo_and_keeps_the_colour_one_on_a_backdrop(monkeypatch):
    _fake_mediapipe(monkeypatch, _person())
    photo = foreground_mask(_busy_photo(), segmentation="auto")
    assert photo.source == "segmentation:mediapipe" and photo.person is not None and photo.mediapipe_tried
    assert photo.mask[:, 40].all() and not photo.mask[:, 10].any()
    backdrop = foreground_mask(_person_on_white(), segmentation="auto")
    assert backdrop.source == "segmentation:plain" and backdrop.person is not None
    assert np.array_equal(backdrop.mask, foreground_mask(_person_on_white(), segmentation="colour").mask)


def test_an_empty_mediapipe_mask_falls_back_to_the_colour_model_but_keeps_the_person(monkeypatch):
    person = _person()
    empty = PhotoPerson(mask=np.zeros_like(person.mask), keypoints=person.keypoints, visibility=person.visibility,
                        world_landmarks=person.world_landmarks, crop=None, note=person.note)
    _fake_mediapipe(monkeypatch, empty)
    found = foreground_mask(_busy_photo(), segmentation="auto")
    assert found.source.startswith("segmentation:") and found.source != "segmentation:mediapipe"
    assert found.person is empty and "its mask covers" in found.note
    with pytest.raises(InputError, match="covers 0.00%"):  # forced MediaPipe: its empty mask is the error
        foreground_mask(_busy_photo(), segmentation="mediapipe")


def test_without_mediapipe_the_core_path_segments_by_colour_and_says_so(monkeypatch):
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # hides an installed mediapipe: import raises
    assert not mediapipe_available()
    with pytest.raises(ImportError, match=r"pip install 'refu\[photo\]'"):
        detect_person(np.ones((32, 32, 3), np.float32))
    for picture in (_person_on_white, _busy_photo):
        found = foreground_mask(picture(), segmentation="auto")
        assert found.source.startswith("segmentation:") and found.person is None and not found.mediapipe_tried
        assert "MediaPipe not installed" in found.note and "no check that the foreground is a person" in found.note
    with pytest.raises(InputError, match=r"pip install 'refu\[photo\]'"):
        foreground_mask(_person_on_white(), segmentation="mediapipe")


def test_missing_parts_from_visibility_and_the_picture_edges():
    assert missing_parts(_person()) == ()
    half = _person(below_the_picture=("left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
                                      "right_heel", "left_foot_index", "right_foot_index"))
    assert missing_parts(half) == ("knees", "feet")
    assert missing_parts(_person(low_visibility=("left_hip", "right_hip"))) == ("hips",)
    assert missing_parts(_person(low_visibility=("left_hip",))) == ()  # one hip seen shows the hips
    assert missing_parts(_person(low_visibility=("left_hip", "right_hip")), min_visibility=0.1) == ()


def test_partial_body_notes_from_landmarks_or_from_the_mask_edges():
    def result(mask, person=None):
        return MaskResult(mask=mask, matte=mask, source="file", note="", person=person)

    whole = np.zeros((100, 60), np.float32)
    whole[5:95, 20:40] = 1.0
    assert partial_body(result(whole)) is None and partial_body(result(whole, _person((100, 60)))) is None
    half = _person((100, 60), below_the_picture=("left_knee", "right_knee", "left_ankle", "right_ankle",
                                                 "left_heel", "right_heel", "left_foot_index", "right_foot_index"))
    note = partial_body(result(whole, half))
    assert note.startswith("partial body: MediaPipe sees no knees or feet") and "whole bodies" in note
    cut = whole.copy()
    cut[95:] = 1.0  # the mask runs off the bottom edge and no detector looked
    assert "bottom edge" in partial_body(result(cut)) and partial_body(result(cut)).startswith("partial body?")
    cut[:, :] = 0.0
    cut[90:, 29:30] = 1.0  # one column touching the edge (1.7% of the row): a foot, not a cut
    assert partial_body(result(cut)) is None


# ------------------------------------------------------------------------ real photos (the photo extra)
needs_mediapipe = pytest.mark.skipif(not HAVE_MEDIAPIPE, reason="the photo extra (mediapipe 0.10.14) is not "
                                     "installed: pip install -c constraints.txt -e '.[dev,photo]'")


@needs_mediapipe
def test_mediapipe_finds_nobody_in_a_photo_of_a_cat():
    import skimage.data

    cat = from_array(skimage.data.chelsea(), name="chelsea.png")
    with pytest.raises(NoPersonError, match=r"no person found in chelsea\.png.*--mask"):
        foreground_mask(cat, segmentation="auto")


@needs_mediapipe
def test_a_half_body_portrait_is_found_and_partial():
    import skimage.data

    found = foreground_mask(from_array(skimage.data.astronaut()), segmentation="auto")
    assert found.source == "segmentation:mediapipe" and found.person is not None
    missing = missing_parts(found.person)
    assert {"knees", "feet"} <= set(missing) and "head" not in missing and "shoulders" not in missing
    assert partial_body(found).startswith("partial body: MediaPipe sees no")


def test_mediapipes_native_chatter_is_dropped_and_everything_else_passed_on():
    """In a fresh process (refu-recon's case: the main thread, stderr a real descriptor); a worker thread keeps
    the descriptor untouched."""
    import os
    import subprocess
    import textwrap
    from pathlib import Path

    script = textwrap.dedent("""
        import os, sys, threading
        from refu.inputs.photo import _mediapipe_chatter_dropped
        chatter = (b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\\n"
                   b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\\n"
                   b"W0000 00:00:1797616813.043893   13841 inference_feedback_manager.cc:114] Feedback manager\\n")
        with _mediapipe_chatter_dropped():
            os.write(2, chatter + b"E0000 00:00:1.0 1 graph.cc:1] a real error\\n")
            print("python's own line", file=sys.stderr)
        print("after", file=sys.stderr)
        def worker():
            with _mediapipe_chatter_dropped():
                os.write(2, b"I0000 00:00:2.0 2 gl.cc:3] from a worker\\n")
        t = threading.Thread(target=worker)
        t.start()
        t.join()
    """)
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines() == ["E0000 00:00:1.0 1 graph.cc:1] a real error", "python's own line", "after",
                                        "I0000 00:00:2.0 2 gl.cc:3] from a worker"], done.stderr
