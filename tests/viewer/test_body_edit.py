"""The body fit's overlay and hand corrections: the pure edits (yaw, joint angles, phenotypes) do what they
say and only that, the history's draft / undo stack keeps the right bodies and reconstructions and loses no
edit of two threads, the overlay draws each body where the camera sees it, the saved JSON is what
``refu-recon --body`` reads; then in the app (no browser): a yaw edit re-runs from the kept inputs, undo
shows the kept reconstruction again, a re-fit starts from the edited body and fills the energy table."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh

from refu.body.model import BodyMesh, BodyParams
from refu.cameras import Camera
from refu.inputs.body_fit import KeypointTargets
from refu.pipeline import Reconstructor
from refu.pipeline.body import checked_params
from refu_viewer.body_edit import (BodyRerun, EditHistory, body_json, describe_change, facing_yaw, joint_angles,
                                   reconstruct_or_rerun, with_facing_yaw, with_joint_angle, with_joint_angles,
                                   with_phenotype)
from refu_viewer.overlay import OVERLAY_COLOURS, draw_body, draw_landmarks, energy_markdown, fit_overlay, silhouette
from refu_viewer.samples import Sample

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00001"


@pytest.fixture(scope="module")
def body() -> BodyParams:
    return BodyParams.load(SAMPLE / "body.json")


def _forward(params: BodyParams) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(params.global_rotation).as_matrix() @ np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------------------------------- edits
def test_the_yaw_edit_turns_the_body_about_up_only(body):
    tilted = with_joint_angles(body, "head", (5.0, 0.0, 0.0))
    tilted = BodyParams(**{**tilted.__dict__, "global_rotation": (0.2, 0.3, 0.1)})
    for yaw in (-170.0, -30.0, 0.0, 45.0, 180.0):
        turned = with_facing_yaw(tilted, yaw)
        assert (facing_yaw(turned) - yaw + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-6)
        # Only the global rotation changes, and only about +Y: the forward vector keeps its height.
        assert _forward(turned)[1] == pytest.approx(_forward(tilted)[1], abs=1e-9)
        assert turned.pose == tilted.pose and turned.shape == tilted.shape
        assert turned.normalisation == tilted.normalisation and turned.translation_m == tilted.translation_m
    # Setting the yaw it already has changes nothing (the panel following the draft is no edit).
    assert with_facing_yaw(body, facing_yaw(body)) is body
    assert facing_yaw(BodyParams(global_rotation=(0.0, math.pi / 2, 0.0))) == pytest.approx(90.0)


def test_joint_angles_round_trip_and_one_axis_reads_the_others_from_the_body(body):
    edited = with_joint_angles(body, "upperarm01.L", (10.0, -20.0, 30.0))
    assert joint_angles(edited, "upperarm01.L") == pytest.approx((10.0, -20.0, 30.0), abs=1e-9)
    assert {k: v for k, v in edited.pose.items() if k != "upperarm01.L"} == \
        {k: v for k, v in body.pose.items() if k != "upperarm01.L"}
    one = with_joint_angle(edited, "upperarm01.L", 1, 15.0)
    assert joint_angles(one, "upperarm01.L") == pytest.approx((10.0, 15.0, 30.0), abs=1e-9)
    assert with_joint_angle(edited, "upperarm01.L", 2, joint_angles(edited, "upperarm01.L")[2]) is edited
    assert joint_angles(BodyParams(), "foot.L") == (0.0, 0.0, 0.0)  # a joint at rest
    with pytest.raises(ValueError, match="finite"):
        with_joint_angles(body, "head", (0.0, float("nan"), 0.0))


def test_phenotype_edits_are_checked_and_described(body):
    heavier = with_phenotype(body, "weight", 0.9)
    assert heavier.shape["weight"] == 0.9 and heavier.pose == body.pose
    assert with_phenotype(body, "weight", body.shape["weight"]) is body
    with pytest.raises(ValueError, match="unknown phenotype"):
        with_phenotype(body, "beard", 0.5)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        with_phenotype(body, "age", 1.5)
    turned = with_joint_angles(with_facing_yaw(heavier, facing_yaw(body) + 30.0), "head", (0.0, 0.0, 20.0))
    assert describe_change(body, turned) == "yaw +30 deg, head, weight"
    assert describe_change(body, body) == "no change"


def test_the_saved_body_is_what_refu_recon_reads(body, tmp_path):
    edited = with_phenotype(with_facing_yaw(body, 100.0), "height", 0.7)
    path = tmp_path / "body.json"
    path.write_bytes(body_json(edited))
    assert json.loads(path.read_text())["format"] == "refu.body/1"

    class Anny:  # checked_params only reads the model's name (refu-recon --body goes through it)
        name = "anny"

    assert checked_params(path, Anny()) == edited


# ------------------------------------------------------------------------------------------- history
def test_the_history_pushes_undoes_and_drops_old_reconstructions(body):
    h = EditHistory(keep=2)
    assert h.draft is None and h.edit(lambda p: p) is None and h.undo() is None
    h.start(body, "rec0", "given")
    assert not h.dirty and not h.can_undo
    h.edit(lambda p: with_phenotype(p, "weight", 0.8))
    assert h.dirty and h.top.params == body
    assert h.next_label(h.draft) == "edit 1: weight"
    h.push(h.draft, "rec1", "edit 1: weight")
    h.push(with_phenotype(h.draft, "age", 0.2), "rec2", "edit 2: age")
    assert [s.rec for s in h.steps] == [None, "rec1", "rec2"]  # keep=2: the oldest dropped its reconstruction
    assert h.kept() == 2 and not h.dirty
    back = h.undo()
    assert back.rec == "rec1" and h.draft == back.params and h.draft.shape["weight"] == 0.8
    back = h.undo()
    assert back.rec is None and back.params == body and not h.can_undo and h.undo() is None
    assert h.restored(body, "rec0 again") and h.top.rec == "rec0 again"
    assert not h.restored(with_phenotype(body, "age", 0.9), "other")  # not the body on top: not recorded
    h.edit(lambda p: with_phenotype(p, "muscle", 0.1))
    assert h.reset_draft() == body and not h.dirty
    # Edits made while a re-run computes stay in the draft when it lands; without them the draft follows it.
    asked = h.edit(lambda p: with_phenotype(p, "muscle", 0.2))
    later = h.edit(lambda p: with_phenotype(p, "age", 0.7))
    fitted = with_phenotype(asked, "height", 0.4)  # what a re-fit made of it
    h.push(fitted, "rec3", "edit 3: muscle", submitted=asked)
    assert h.top.params == fitted and h.draft == later and h.dirty
    h.push(with_phenotype(later, "height", 0.3), "rec4", "edit 4: age", submitted=later)
    assert h.draft == h.top.params and not h.dirty
    h.start(None, "mesh rec", "given")
    assert h.draft is None and h.top is None
    with pytest.raises(ValueError):
        EditHistory(keep=0)


def test_two_threads_editing_at_once_lose_no_edit(body):
    h = EditHistory()
    h.start(body, None, "given")
    values = np.linspace(0.0, 1.0, 101)

    def drag(name):
        for v in values:
            h.edit(lambda p, v=v: with_phenotype(p, name, float(v)))

    threads = [threading.Thread(target=drag, args=(n,)) for n in ("weight", "age")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert h.draft.shape["weight"] == 1.0 and h.draft.shape["age"] == 1.0


def test_jobs_rerun_from_kept_inputs_or_show_a_kept_reconstruction():
    calls = []

    class Fake:
        def reconstruct(self, image, mask, body, **kw):
            calls.append(("reconstruct", image, body))
            return "full"

        def rerun(self, inputs, body, **kw):
            calls.append(("rerun", inputs, body))
            return "rerun"

    run = reconstruct_or_rerun(Fake())
    assert run("image.png", None, "b", options=None) == "full"
    assert run(BodyRerun(inputs="kept inputs", kind="edit", label="edit 1"), None, "b2", options=None) == "rerun"
    assert run(BodyRerun(inputs="kept inputs", kind="undo", label="given", kept="old rec"), None, "b", options=None) \
        == "old rec"
    assert calls == [("reconstruct", "image.png", "b"), ("rerun", "kept inputs", "b2")]


# ------------------------------------------------------------------------------------------- overlay
def _box_body(half: float = 0.5) -> BodyMesh:
    box = trimesh.creation.box(extents=(2 * half, 2 * half, 0.2))
    kp = np.array([[-0.2, 0.3, 0.1], [0.2, 0.3, 0.1]])
    return BodyMesh(vertices=np.asarray(box.vertices, np.float64), faces=np.asarray(box.faces, np.int64),
                    joints=np.zeros((0, 3)), joint_names=(), keypoints=kp,
                    keypoint_names=("left_shoulder", "right_shoulder"))


def test_the_silhouette_is_the_projected_body():
    cam = Camera(model="orthographic", half_extent=1.0, resolution=64)
    mask = silhouette(cam, _box_body(0.5), 100)
    # The box covers [-0.5, 0.5]^2 of the [-1, 1]^2 image: the middle half of each side.
    assert (mask > 0).sum() == pytest.approx(50 * 50, rel=0.05)
    assert mask[50, 50] == 255 and mask[10, 10] == 0 and mask[50, 80] == 0
    behind = Camera(model="perspective", distance=3.0, resolution=64)
    far = _box_body(0.5)
    moved = BodyMesh(vertices=far.vertices + [0, 0, 5.0], faces=far.faces, joints=far.joints, joint_names=(),
                     keypoints=far.keypoints, keypoint_names=far.keypoint_names)
    assert silhouette(behind, moved, 100).sum() == 0  # behind the camera: nothing drawn


def test_bodies_and_landmarks_are_drawn_where_the_camera_sees_them():
    cam = Camera(model="orthographic", half_extent=1.0, resolution=64)
    canvas = np.full((100, 100, 3), 255, np.uint8)
    draw_body(canvas, cam, _box_body(0.5), OVERLAY_COLOURS["used"])
    blue = (canvas == OVERLAY_COLOURS["used"]).all(-1)
    assert blue[25, 50] or blue[24, 50] or blue[26, 50], "the outline's top edge"
    assert blue[34:36, 40:60].any(), "the skeleton's shoulder line at y = -0.3"
    assert not blue[60, 50] and not blue[5, 5], "inside and outside the outline stay blank"
    targets = KeypointTargets(names=("nose", "left_wrist", "right_wrist"), uv=np.array([[0.0, -0.8], [0.5, 0.5],
                              [0.9, 0.9]]), weight=np.array([1.0, 0.5, 0.0]))
    canvas = np.full((100, 100, 3), 255, np.uint8)
    assert draw_landmarks(canvas, targets.uv, targets.weight, OVERLAY_COLOURS["landmarks"]) == 2
    red = (np.abs(canvas.astype(int) - OVERLAY_COLOURS["landmarks"]).sum(-1) < 60)
    assert red[6:14, 45:55].any() and red[70:80, 70:80].any() and not red[90:100, 90:100].any()


def test_the_fit_overlay_and_the_energy_table():
    cam = Camera(model="orthographic", half_extent=1.0, resolution=64)
    image = np.full((64, 64, 3), 128, np.uint8)
    out = fit_overlay(image, cam, used=_box_body(0.5), estimated=_box_body(0.3), size=128)
    assert out.shape == (128, 128, 3) and out.dtype == np.uint8
    for name in ("used", "estimated"):
        assert (out == OVERLAY_COLOURS[name]).all(-1).any(), name
    assert not (out == OVERLAY_COLOURS["edited"]).all(-1).any()
    with pytest.raises(ValueError, match=r"\(S, S, 3\)"):
        fit_overlay(np.zeros((64, 32, 3), np.uint8), cam)
    table = energy_markdown({"inside": 0.5, "coverage": 0.1, "pose_prior": 2.0, "total": 0.63})
    assert "| inside | 0.5 | 1 | 0.5 |" in table and "| coverage | 0.1 | 0.3 | 0.03 |" in table
    assert "| pose_prior | 2 | 0.05 | 0.1 |" in table and "**0.63**" in table and "keypoints" not in table
    assert "No body fit ran" in energy_markdown(None)


# ------------------------------------------------------------------------------------------- in the app
@pytest.fixture(scope="module")
def app(viewer_checkpoint, anny_body, body):
    from refu_viewer.app import ViewerApp, ViewerConfig
    from refu_viewer.snapshot import free_port

    reconstructor = Reconstructor.from_checkpoint(viewer_checkpoint, body_model=anny_body)
    config = ViewerConfig(preview_height=16, full_height=24, cache_resolution=32, grid_resolutions=("32",),
                          grid_resolution="32")
    sample = Sample(name="bundled", image=SAMPLE / "image.png", mask=SAMPLE / "mask.png", body=body)
    viewer = ViewerApp(reconstructor, samples=[sample], port=free_port(), config=config)
    job = viewer.submit(sample)
    assert viewer.jobs.wait(job, 300)
    yield viewer
    viewer.close()


def _settle(app) -> None:
    assert app.body.preview.wait(app.body.preview.generation, 60)


def test_an_edit_re_runs_from_the_kept_inputs_and_undo_shows_the_kept_reconstruction(app, body):
    _settle(app)
    p, first = app.body, app.current
    assert not p.yaw.disabled and p.undo.disabled and p.history.top.label == "given"
    assert p.yaw.value == pytest.approx(facing_yaw(body))
    assert p.overlay.image.shape == (384, 384, 3) and "No body fit ran" in p.energy.content
    p.yaw.value = 60.0
    p.angles[2].value = 25.0  # the joint shown in the dropdown
    assert p.history.dirty and facing_yaw(p.history.draft) == pytest.approx(60.0)
    _settle(app)
    assert p._edited_handle is not None and p._edited_handle.name == "/body/edited"
    assert "Draft: yaw" in p.status.content
    job = p.submit_rerun()
    assert app.jobs.wait(job, 300)
    edited = app.current
    assert edited.number > first.number and edited.rec.inputs is first.rec.inputs  # no decoding/framing again
    assert "inputs" not in edited.rec.timings
    assert facing_yaw(edited.rec.posed.params) == pytest.approx(60.0)
    assert joint_angles(edited.rec.posed.params, str(p.joint.value))[2] == pytest.approx(25.0)
    assert not np.allclose(edited.rec.posed.mesh.vertices, first.rec.posed.mesh.vertices)
    _settle(app)
    assert not p.history.dirty and p._edited_handle is None and not p.undo.disabled
    saved = BodyParams.from_dict(json.loads(p.send_body(None)))
    assert saved == edited.rec.posed.params
    job = p.submit_undo()
    assert app.jobs.wait(job, 60)
    back = app.current
    assert back.rec is first.rec and back.number > edited.number  # the kept reconstruction, shown again
    assert p.yaw.value == pytest.approx(facing_yaw(body)) and p.history.draft == body and p.undo.disabled
    assert app.body.submit_undo() is None  # nothing below the first body


def test_a_re_fit_starts_from_the_edited_body(app, body):
    p = app.body
    p.shape["weight"].value = 0.85
    start = p.history.draft
    p.refit.value = True
    try:
        job = p.submit_rerun()
        assert app.jobs.wait(job, 300)
    finally:
        p.refit.value = False
    rec = app.current.rec
    assert rec.posed.estimated == start and rec.posed.params != start
    assert rec.posed.fit_energy is not None and rec.posed.fit_energy["total"] >= 0
    assert "| inside |" in p.energy.content and "**total**" in p.energy.content
    assert p.history.top.params == rec.posed.params and p.history.draft == rec.posed.params
    assert "inputs" not in rec.timings  # from the kept inputs
    # What a second checkpoint (the compare view's --ckpt-b) reconstructs for this edit: the sample's own files
    # with the body A used, not fitted again.
    plain, options = p.plain_request(job, rec)
    assert plain.image == SAMPLE / "image.png" and plain.mask == SAMPLE / "mask.png" and plain.body == rec.posed.params
    assert not options.refit_body and job.options.refit_body and options.resolution == job.options.resolution
    assert job.sample.name == "bundled" and job.sample.body == start

    # The image's landmarks stay on the overlay after a re-run without a fit (which detects none).
    if rec.posed.keypoints is not None:  # MediaPipe (the photo extra) found some
        assert p.landmarks is rec.posed.keypoints
        p.shape["age"].value = 0.3
        job = p.submit_rerun()
        assert app.jobs.wait(job, 300)
        assert app.current.rec.posed.keypoints is None and p.landmarks is rec.posed.keypoints
