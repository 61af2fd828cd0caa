"""A/B comparison and ground truth in the viewer, driven from Python: split images and frames, the coarse |
refined back-view slider, pinning as B (and ``set_b``), the side-by-side meshes, a second checkpoint
reconstructing the same input, distances to the true surface and the metrics ``refu-eval`` computes."""

from __future__ import annotations

import socket

import numpy as np
import pytest
import torch

from refu.configs import preset
from refu.evaluation.protocol import EvalConfig, evaluate_view
from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.compare import back_split_image, side_offset, split_frame, split_image
from refu_viewer.frames import Frame
from refu_viewer.truth import (DISTANCE_MODE, distance_colours, metrics_markdown, scale_bar, surface_distances,
                               truth_metrics)
from truth_subject import CM_PER_UNIT, true_capsule, with_truth


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------------------ pure parts
def test_split_image_takes_a_left_and_b_right_with_a_line():
    a, b = np.zeros((4, 10, 3), np.uint8), np.full((4, 10, 3), 200, np.uint8)
    out = split_image(a, b, 0.3)
    # Column 3 is the first of B's; the 2-pixel line covers columns 2 and 3.
    assert (out[:, :2] == 0).all() and (out[:, 4:] == 200).all() and (out[:, 2:4] == (230, 40, 40)).all()
    assert (split_image(a, b, 0.0, line=None) == 200).all() and (split_image(a, b, 1.0) == 0).all()
    small = np.full((2, 5, 3), 7, np.uint8)  # a preview of B at another size is scaled to A's
    assert split_image(a, small, 0.5, line=None)[:, 5:].min() == 7


def test_split_frame_composes_colour_and_depth():
    fa = Frame(rgb=np.zeros((2, 8, 3), np.uint8), depth=np.full((2, 8), 1.0, np.float32), mode="c'",
               renderer="exact", seconds=0.1)
    fb = Frame(rgb=np.full((2, 8, 3), 9, np.uint8), depth=np.full((2, 8), 5.0, np.float32), mode="c'",
               renderer="cached", seconds=0.2)
    out = split_frame(fa, fb, 0.5)
    assert out.depth[:, :4].max() == 1.0 and out.depth[:, 4:].min() == 5.0
    assert out.rgb[0, 7, 0] == 9 and out.renderer == "exact | cached" and out.seconds == pytest.approx(0.3)


def test_distances_to_a_known_surface_are_in_cm():
    capsule = true_capsule()
    from conftest import make_sample

    truth = with_truth(make_sample()).truth
    on = surface_distances(capsule.vertices, truth)
    assert on.max() < 1e-3
    # Points 0.1 units out from the capsule's side (radius 0.25 about the y axis) are 10 cm off.
    points = np.array([[0.35, 0.0, 0.0], [0.0, 0.0, -0.35], [0.0, 0.1, 0.35]])
    assert surface_distances(points, truth) == pytest.approx([0.1 * CM_PER_UNIT] * 3, abs=0.3)
    colours = distance_colours(np.array([0.0, 1.5, 3.0, 30.0]), scale_cm=3.0)
    assert colours.shape == (4, 3) and np.allclose(colours[2], colours[3])  # beyond the scale: its end colour
    assert colours[0, 2] > colours[0, 0] and colours[3, 0] > colours[3, 2]  # blue near, red far
    bar = scale_bar(3.0)
    assert bar.shape == (44, 240, 3) and bar.dtype == np.uint8


def test_side_offset_clears_a():
    class M:
        def __init__(self, x0, x1):
            self.vertices = np.array([[x0, 0, 0], [x1, 0, 0]], np.float32)
            self.is_empty = False

    assert side_offset([M(-0.4, 0.5)], [M(-0.3, 0.6)], gap=0.1) == pytest.approx(0.9)
    assert side_offset([], [M(0, 1)]) > 2.0


# ------------------------------------------------------------------------------------------ in the app
@pytest.fixture(scope="module")
def app(viewer_checkpoint, sample_factory):
    config = ViewerConfig(preview_height=16, full_height=24, cache_resolution=32, grid_resolutions=("32",),
                          grid_resolution="32")
    viewer = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint), port=free_port(), config=config,
                       samples=[with_truth(sample_factory()), sample_factory(name="plain")],
                       reconstructor_b=Reconstructor.from_checkpoint(viewer_checkpoint))
    yield viewer
    viewer.close()


@pytest.fixture(scope="module")
def landed(app):
    job = app.submit(app.samples["data/blob"])
    assert app.jobs.wait(job, 120)
    assert app.current is not None and app.current.number == job.number
    assert app.compare.wait(app.compare._worker.generation, 120)  # --ckpt-b's B of the same input
    return app


def test_the_metrics_are_refu_evals(landed):
    app = landed
    cur = app.current
    app._score_truth()
    assert app.truth.wait_idle(120)
    truth = app.truth.truth_for(cur.rec)
    assert truth is not None and truth.subject_id == "blob"
    rows, _ = evaluate_view(cur.shown_reconstruction(), truth, truth.vertices, truth.faces, EvalConfig())
    shown = app.truth.last_tables["A"]
    assert [r["stage"] for r in shown] == [r["stage"] for r in rows] == ["initial", "refined", "fused"]
    for mine, theirs in zip(shown, rows):
        for key in ("p2s_cm", "chamfer_cm", "psnr", "ssim"):
            assert mine[key] == theirs[key]
    assert truth_metrics(cur.shown_reconstruction(), truth)[0]["p2s_cm"] == rows[0]["p2s_cm"]
    assert f"{rows[2]['p2s_cm']:.3f}" in app.truth.panel.metrics.content
    assert "P2S" in metrics_markdown({"A": rows})


def test_the_distance_mode_colours_meshes_by_their_distance(landed):
    app, p = landed, landed.panels
    p.colour_mode.value = DISTANCE_MODE
    try:
        cur = app.current
        fused = cur.meshes["fused"]
        d = surface_distances(fused.vertices, app.truth.truth_for(cur.rec))
        expected = distance_colours(d, scale_cm=app.truth.scale_cm)
        shown, mode = app._scene_colours(cur.meshes, cur.rec)
        assert mode == "colour" and np.array_equal(shown["fused"].vertex_colors, expected)
        sent = app.scene.handles["/meshes/fused"]  # the scene got the recoloured mesh
        assert sent is not None
        app.truth.panel.scale.value = 10.0  # another scale recolours
        shown2, _ = app._scene_colours(cur.meshes, cur.rec)
        assert not np.array_equal(shown2["fused"].vertex_colors, expected)
        # GLB export in this mode holds the distance colours, not an error.
        exported, _vis, export_mode = app._coloured(cur)
        assert export_mode == "colour" and np.array_equal(exported.meshes["fused"].vertex_colors,
                                                          shown2["fused"].vertex_colors)
    finally:
        p.colour_mode.value = "colour"
        app.truth.panel.scale.value = 3.0


def test_an_input_without_truth_is_grey_in_the_distance_mode(landed):
    app = landed
    cur = app.current

    class OtherInputs:  # a reconstruction of another input: no truth recorded for it
        pass

    other = type("Rec", (), {"inputs": OtherInputs()})()
    coloured = app.truth.recolour(cur.meshes, other)
    assert np.allclose(coloured["fused"].vertex_colors, 0.55)


def test_the_back_view_slider_composes_coarse_and_refined(landed):
    app, p = landed, landed.panels
    rec = app.current.rec
    p.back_split.value = 0.0
    all_refined = back_split_image(rec, 0.0)
    p.back_split.value = 1.0
    all_coarse = back_split_image(rec, 1.0)
    half = back_split_image(rec, 0.5)
    assert np.array_equal(half[:, :127], all_coarse[:, :127]) and np.array_equal(half[:, 129:], all_refined[:, 129:])
    assert not np.array_equal(all_coarse, all_refined)
    p.back_split.value = 0.5
    assert p.back_compare.image.shape == (256, 256, 3)


def test_the_second_checkpoint_reconstructs_the_same_input_as_b(landed):
    app = landed
    cur = app.current
    assert app.compare.wait(app.compare._worker.generation, 120)
    b = app.compare.b
    assert b is not None and b.number == cur.number and b.rec is not cur.rec and app.compare.label == "--ckpt-b"
    assert torch.equal(b.rec.inputs.image, cur.rec.inputs.image)
    assert app.truth.truth_for(b.rec) is not None  # B of a data subject is scored too
    app._score_truth()
    assert app.truth.wait_idle(120) and set(app.truth.last_tables) == {"A", "B"}


def test_pinning_keeps_b_while_a_changes_and_split_renders_both(landed):
    app, c = landed, landed.compare.panel
    app.pin_b()
    pinned = app.compare.b
    assert pinned is app.current and "pinned" in app.compare.label
    app.panels.threshold.value = 0.45  # A changes...
    app.thresholds.wait(app.thresholds.generation, 60)
    assert app.current is not pinned and app.compare.b is pinned  # ...B does not
    assert all(m.threshold == 0.5 for m in pinned.meshes.values())

    # Split: the live frame is A left, B right; B drawn blank shows as background on the right only.
    from refu_viewer.app import RenderRequest
    from refu_viewer.camera import named_view

    c.mode.value = "split"
    c.split.value = 0.5
    view = named_view(app.current.rec.inputs.camera, "front")
    request = RenderRequest(view=view, live=True, field="fusion", mode="alpha", reconstruction=app.current.number)
    a_only = app._render_one(app.current, request, "full", lambda: False)
    empty = type(pinned)(number=pinned.number, rec=pinned.rec, name="empty", meshes=pinned.meshes,
                         exact={"fusion": _Blank(), "initial": _Blank()})
    app.compare.set_b(empty, label="blank")
    split = app._render(request, "full", lambda: False)
    W = split.rgb.shape[1]
    assert np.array_equal(split.rgb[:, :W // 2 - 1], a_only.rgb[:, :W // 2 - 1])
    assert (split.rgb[:, W // 2 + 1:] == 0).all()  # alpha mode: nothing of the blank field
    assert a_only.rgb[:, W // 2 + 1:].max() > 0  # ...where A has occupancy

    # Side by side: B's shown meshes beside A's, with labels; off removes them.
    app.compare.set_b(pinned, label="pinned")
    c.mode.value = "side by side"
    names = app.compare.show_b_meshes(app.server, app.current.meshes, app._visibility().meshes, app._scene_colours)
    assert "/compare/b/fused" in names
    c.mode.value = "off"
    assert app.compare.show_b_meshes(app.server, app.current.meshes, {"fused": True}, app._scene_colours) == []
    app.compare.set_b(None)
    assert app.compare.b is None and "none" in c.status.content
    app.panels.threshold.value = 0.5


class _Blank:
    """A ray renderer of an empty field (no occupancy anywhere)."""

    name = "blank"

    def __call__(self, origins, directions, near, far, keys):
        from refu_viewer.frames import RayPass

        R = origins.shape[0]
        return RayPass(values={k: origins.new_zeros(R, 3) for k in keys}, acc=origins.new_zeros(R),
                       t=origins.new_zeros(R))


def test_refu_view_refuses_a_missing_b_checkpoint(viewer_checkpoint, tmp_path, capsys):
    from refu_viewer.cli import build_parser, main

    assert build_parser().parse_args(["--ckpt-b", "b.safetensors"]).ckpt_b.name == "b.safetensors"
    assert main(["--ckpt", str(viewer_checkpoint), "--ckpt-b", str(tmp_path / "none.safetensors")]) == 2
    assert "--ckpt-b" in capsys.readouterr().err


def test_a_dataset_subject_s_truth_is_its_mesh_in_the_source_frame(tmp_path):
    """``dataset_truth`` (what ``dataset_samples`` attaches): the scan's mesh turned into the source-canonical
    frame of the sample's yaw, with its cm scale and the sample's back view."""
    import trimesh

    from refu.data.dataset import source_canonical_rotation
    from refu.data.scans import list_scan_folder, load_scan
    from refu_viewer.truth import dataset_truth

    person = trimesh.creation.box(extents=(0.4, 1.7, 0.25))
    person.apply_translation((0.3, 0.85, 0.0))  # off the axis: a turn shows
    (tmp_path / "alice").mkdir()
    person.export(tmp_path / "alice" / "scan.ply")
    listing = list_scan_folder(tmp_path, units="m", up_axis="y")
    scan = load_scan(listing.subjects[0])
    cam = preset("test").camera.with_yaw(180.0)

    class Dataset:
        subjects, views_per_subject = listing.subjects, 1

    class Item:  # the fields of a refine-stage TrainingSample that dataset_truth reads
        subject_id, source_yaw, cm_per_unit = "alice", torch.tensor(90.0), torch.tensor(scan.cm_per_unit)
        image, back_camera = torch.zeros(3, 64, 64), cam
        back_image, back_mask = torch.ones(3, 64, 64), torch.ones(1, 64, 64)

    truth = dataset_truth(Dataset(), 0, Item())
    expected = np.asarray(scan.mesh.vertices) @ source_canonical_rotation(90.0).T
    np.testing.assert_allclose(truth.vertices, expected, atol=1e-6)
    assert not np.allclose(truth.vertices, scan.mesh.vertices, atol=1e-3)
    assert truth.cm_per_unit == pytest.approx(scan.cm_per_unit) and truth.back_camera is cam
    Item.back_image = None
    with pytest.raises(ValueError, match="back view"):
        dataset_truth(Dataset(), 0, Item())
