"""Tests of the per-stage training samples: presets, stage contents, the source-canonical frame, determinism,
collation and DataLoader workers, and the errors a user meets.

Subjects are built in ``tmp_path`` as refu-layout folders: an asymmetric "person" (a torso box, an arm
sticking out to the subject's left, +X, and a nose on its front, +Z; disjoint closed shells) with vertex
colours that are an affine function of the metric position, so a colour tells where on the subject it
came from. The body model is injected: a fake that returns the same shape shrunk about the torso axis
(normalised with the body parameters, as a real backend does); one test uses the real Anny backend.
The frame tests rotate the loaded mesh by R_y(-theta) and check the sample against it: renders from
Camera(yaw 0 / 180), Embree hits of the sample's rays, projections of inside points and body voxels onto
the source mask; each has a control showing the same check fails in the un-rotated (world) frame.
"""

from __future__ import annotations

import json
import pickle
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from refu.body.frames import fit_normalisation
from refu.body.model import BodyMesh, BodyParams
from refu.cameras import Camera
from refu.data.dataset import (RefuDataset, SampleConfig, TrainingBatch, collate, source_canonical_rotation,
                               to_source_canonical)
from refu.data.inside import inside
from refu.data.mesh import TexturedMesh
from refu.data.render import MeshRenderer
from refu.data.scans import list_scan_folder, load_scan


def _person_parts(shrink: float = 1.0) -> trimesh.Trimesh:
    """Metric person (our axes): torso 0.4 x 1.7 x 0.25 m, a left arm out to x = 0.75 m, a nose; ``shrink``
    scales each part's extents (keeping its centre), for a body inside the 'clothes'."""
    parts = []
    for extents, centre in (((0.40, 1.70, 0.25), (0.0, 0.85, 0.0)),       # torso
                            ((0.50, 0.12, 0.12), (0.48, 1.35, 0.0)),       # arm (gap 0.03 m to the torso)
                            ((0.06, 0.06, 0.08), (0.0, 1.55, 0.18))):      # nose (gap 0.015 m)
        box = trimesh.creation.box(extents=np.asarray(extents) * shrink)
        box.apply_translation(centre)
        parts.append(box)
    return trimesh.util.concatenate(parts)


def _colour(metric: np.ndarray) -> np.ndarray:
    """Affine colour of metric positions (exactly interpolated across faces)."""
    return np.clip(np.stack([0.5 + 0.6 * metric[:, 0], metric[:, 1] / 1.8, 0.5 + 1.5 * metric[:, 2]], 1), 0, 1)


def _write_subject(root, sid: str, *, body: bool = True, inside_out: bool = False, mesh: TexturedMesh | None = None,
                   body_params: dict | None = None) -> None:
    person = _person_parts()
    norm = fit_normalisation(person.vertices)
    if mesh is None:
        faces = person.faces[:, ::-1] if inside_out else person.faces
        mesh = TexturedMesh(norm.apply(person.vertices), faces, vertex_colors=_colour(person.vertices))
    (root / sid).mkdir(parents=True)
    mesh.save_ply(root / sid / "mesh.ply")
    meta = {"id": sid, "height_cm": 170.0, "cm_per_unit": norm.cm_per_unit, "normalisation": norm.to_dict()}
    (root / sid / "meta.json").write_text(json.dumps(meta))
    if body:
        params = body_params or {"format": "refu.body/1", "backend": "anny", "shape": {}, "pose": {},
                                 "normalisation": norm.to_dict()}
        (root / sid / "body.json").write_text(json.dumps(params))


def _write_folder(root, ids=("a", "b"), *, splits=None, **kwargs):
    for sid in ids:
        _write_subject(root, sid, **kwargs)
    index = {"subjects": list(ids), "splits": splits or {"train": list(ids), "test": []}}
    (root / "index.json").write_text(json.dumps(index))
    return root


class ShrunkPersonBody:
    """A stand-in body model: the person's parts shrunk to 85 %, normalised by the parameters."""

    name = "anny"

    def pose(self, params: BodyParams) -> BodyMesh:
        body = _person_parts(shrink=0.85)
        v = params.normalisation.apply(np.asarray(body.vertices))
        return BodyMesh(vertices=v, faces=np.asarray(body.faces), joints=np.zeros((0, 3)), joint_names=(),
                        keypoints=np.zeros((0, 3)), keypoint_names=())


def _dataset(root, config: SampleConfig, **kwargs) -> RefuDataset:
    return RefuDataset(root, config=config, body_model_factory=ShrunkPersonBody, **kwargs)


def _rotated_mesh(root, sid: str, yaw: float) -> TexturedMesh:
    """The subject's mesh as loaded, turned into the source-canonical frame of ``yaw``."""
    info = next(s for s in list_scan_folder(root).subjects if s.id == sid)
    mesh = load_scan(info, with_body=False).mesh
    return replace(mesh, vertices=to_source_canonical(mesh.vertices, yaw))


def _mask_at(mask: torch.Tensor, camera: Camera, points: np.ndarray, *, dilate: int = 0) -> np.ndarray:
    """(N,) bool: whether ``points`` project onto the (optionally dilated) ``mask (1, H, W)``."""
    m = mask[0].numpy() > 0.5
    for _ in range(dilate):
        m = m | np.roll(m, 1, 0) | np.roll(m, -1, 0) | np.roll(m, 1, 1) | np.roll(m, -1, 1)
    uv, _ = camera.project(points)
    r = camera.resolution
    col = np.clip(np.floor((uv[:, 0] + 1) / 2 * r).astype(int), 0, r - 1)
    row = np.clip(np.floor((uv[:, 1] + 1) / 2 * r).astype(int), 0, r - 1)
    inside_image = (np.abs(uv) < 1).all(1)
    return inside_image & m[row, col]


def _voxel_points(volume: torch.Tensor) -> np.ndarray:
    """Centres (x, y, z) of the occupied voxels of a (1, D, H, W) = (z, y, x) volume over [-1, 1]^3."""
    d, h, w = np.nonzero(volume[0].numpy() > 0.5)
    n = volume.shape[-1]
    return np.stack([w, h, d], 1) * (2.0 / n) + (1.0 / n - 1.0)


# ------------------------------------------------------------------------------------ config
def test_presets_and_config_checks():
    paper, demo, test = SampleConfig.paper(), SampleConfig.demo(stage="fusion"), SampleConfig.test()
    assert (paper.image_size, paper.n_occupancy, paper.n_color, paper.n_rays, paper.body_resolution) == \
        (512, 5000, 5000, 1000, 128)
    assert paper.source_yaws is None and paper.camera.resolution == 512 and paper.stage == "initial"
    assert (demo.image_size, demo.body_resolution, demo.stage, demo.camera.resolution) == (256, 64, "fusion", 256)
    assert test.camera.resolution == test.image_size == 64
    assert SampleConfig(source_yaws=[0, 90]).source_yaws == (0.0, 90.0)
    ortho = SampleConfig(camera=Camera(model="orthographic", half_extent=1.1), image_size=128)
    assert ortho.back_camera(5.0) == Camera(model="orthographic", yaw=180.0, pitch=5.0, half_extent=1.1,
                                            resolution=128)
    with pytest.raises(ValueError, match="template at yaw 0"):
        SampleConfig(camera=Camera(yaw=30.0))
    with pytest.raises(ValueError, match="stage"):
        SampleConfig(stage="refinement")
    with pytest.raises(ValueError, match="source_yaws"):
        SampleConfig(source_yaws=())
    with pytest.raises(ValueError, match="pitch_range"):
        SampleConfig(pitch_range=(10.0, 0.0))


@pytest.mark.parametrize("stage", ["initial", "refine", "fusion"])
def test_stage_contents_and_shapes(tmp_path, stage):
    cfg = SampleConfig.test(stage=stage)
    s = _dataset(_write_folder(tmp_path), cfg)[1]
    assert s.subject_id == "b" and int(s.subject_index) == 1
    assert s.image.shape == (3, 64, 64) and s.mask.shape == (1, 64, 64) and s.body_volume.shape == (1, 32, 32, 32)
    assert s.image.dtype == torch.float32 and 0 <= float(s.image.min()) and float(s.image.max()) <= 1
    assert 0 <= float(s.source_yaw) < 360 and float(s.source_yaw) == int(s.source_yaw)  # one of 360 integer yaws
    assert s.source_camera.yaw == 0.0 and float(s.body_volume.sum()) > 0 and float(s.mask.sum()) > 0
    has_back, has_points = stage != "initial", stage != "refine"
    assert (s.back_image is not None, s.back_mask is not None, s.back_camera is not None) == (has_back,) * 3
    if has_back:
        assert s.back_image.shape == (3, 64, 64) and s.back_camera.yaw == 180.0
    point_fields = ("occ_points", "occ_alpha", "color_points", "color_rgb", "ray_origins", "ray_directions",
                    "ray_near", "ray_far", "ray_rgb", "ray_mask", "ray_camera")
    assert all((getattr(s, f) is not None) == has_points for f in point_fields)
    if has_points:
        assert s.occ_points.shape == (512, 3) and s.occ_alpha.shape == (512,) and s.color_rgb.shape == (256, 3)
        assert s.ray_origins.shape == (128, 3) and s.ray_mask.shape == (128,)
        assert 0.2 < float(s.occ_alpha.mean()) < 0.8  # near-surface points straddle the surface
        assert 0.3 < float(s.ray_mask.mean()) < 0.7  # half foreground, half background rays


# ----------------------------------------------------------------------------- canonical frame
@pytest.mark.parametrize("yaw, pitch, model", [(90.0, 0.0, "perspective"), (215.0, 8.0, "orthographic")])
def test_views_are_renders_of_the_canonical_subject(tmp_path, yaw, pitch, model):
    cfg = SampleConfig(stage="fusion", image_size=96, camera=Camera(model=model), source_yaws=(yaw,),
                       pitch_range=(pitch, pitch), n_occupancy=64, n_color=64, n_rays=64, body_resolution=16)
    s = _dataset(_write_folder(tmp_path), cfg)[0]
    assert float(s.source_yaw) == yaw and float(s.pitch) == pytest.approx(pitch)
    canonical = MeshRenderer(_rotated_mesh(tmp_path, "a", yaw))
    assert s.source_camera == cfg.source_camera(pitch) and s.back_camera == cfg.back_camera(pitch)
    for camera, image, mask in ((s.source_camera, s.image, s.mask), (s.back_camera, s.back_image, s.back_mask)):
        ref = canonical.render(camera)
        agree = (ref.mask > 0.5) == (mask[0].numpy() > 0.5)
        assert agree.mean() > 0.995
        both = agree & (ref.mask > 0.5)
        assert np.abs(ref.rgb[both] - image.permute(1, 2, 0).numpy()[both]).max() < 1e-3
    # Control: the world-frame subject seen from yaw 0 is another picture.
    world = MeshRenderer(_rotated_mesh(tmp_path, "a", 0.0)).render(s.source_camera)
    assert ((world.mask > 0.5) != (s.mask[0].numpy() > 0.5)).mean() > 0.02


@pytest.mark.parametrize("yaw", [90.0, 215.0])
def test_points_are_in_the_canonical_frame(tmp_path, yaw):
    cfg = replace(SampleConfig.test(), source_yaws=(yaw,), image_size=128, n_occupancy=2000, n_color=1000)
    s = _dataset(_write_folder(tmp_path), cfg)[0]
    points, alpha = s.occ_points.numpy(), s.occ_alpha.numpy() > 0.5
    # Labels are the canonical mesh's insides (winding here, parity in the sample).
    labels = inside(_rotated_mesh(tmp_path, "a", yaw), points, method="winding")
    assert (labels == alpha).mean() > 0.995
    # Inside points project onto the source mask with the yaw-0 camera; in the world frame they do not.
    on_mask = _mask_at(s.mask, s.source_camera, points[alpha], dilate=1)
    assert on_mask.all()
    world = points[alpha] @ source_canonical_rotation(yaw)  # back to the world frame
    assert _mask_at(s.mask, s.source_camera, world, dilate=1).mean() < 0.9
    # The uniform share covers the canonical box.
    uniform = points[-round(cfg.n_occupancy * cfg.uniform_fraction):]
    assert np.abs(uniform).max() <= 1.0 and np.abs(uniform).max(0).min() > 0.8
    # Colour points carry the colour of where they are on the canonical subject.
    norm = fit_normalisation(_person_parts().vertices)
    metric = norm.invert(s.color_points.numpy() @ source_canonical_rotation(yaw))
    err = np.abs(_colour(metric) - s.color_rgb.numpy()).max(1)
    assert np.quantile(err, 0.99) < 0.06
    wrong = np.abs(_colour(norm.invert(s.color_points.numpy())) - s.color_rgb.numpy()).max(1)
    assert np.median(wrong) > 0.1


def test_rays_hit_the_canonical_subject_with_their_colours(tmp_path):
    yaw = 130.0
    cfg = replace(SampleConfig.test(), source_yaws=(yaw,), n_rays=400, pitch_range=(-5.0, 5.0))
    s = _dataset(_write_folder(tmp_path), cfg)[1]
    o, d = s.ray_origins.numpy(), s.ray_directions.numpy()
    near, far = s.ray_near.numpy(), s.ray_far.numpy()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    hits = MeshRenderer(_rotated_mesh(tmp_path, "b", yaw)).cast(o, d)
    assert (hits.hit == (s.ray_mask.numpy() > 0.5)).mean() > 0.99
    both = hits.hit & (s.ray_mask.numpy() > 0.5)
    colours = _rotated_mesh(tmp_path, "b", yaw).colors_at(hits.face_ids[both], hits.barycentrics[both])
    assert (np.abs(colours - s.ray_rgb.numpy()[both]).max(1) < 2e-3).mean() > 0.99
    assert np.all(s.ray_rgb.numpy()[s.ray_mask.numpy() < 0.5] == 1.0)  # white background
    # Hits lie inside the rays' interval in the canonical box; the interval ends on the box.
    assert np.all((hits.t[both] >= near[both] - 1e-4) & (hits.t[both] <= far[both] + 1e-4))
    enter = o + near[:, None] * d
    assert np.allclose(np.abs(enter[far > near]).max(1), 1.0, atol=1e-4)
    # The ray camera is the canonical view: its rays through some pixel centres equal the sample's rays.
    uv, _ = s.ray_camera.project(o[both] + hits.t[both, None] * d[both])
    o2, d2 = s.ray_camera.rays(uv)
    assert np.allclose(d2, d[both], atol=1e-4) and np.allclose(o2, o[both], atol=1e-4)
    assert 0.0 <= s.ray_camera.yaw < 360.0 and abs(s.ray_camera.pitch) <= 5.0


def test_body_volume_projects_inside_the_source_mask(tmp_path):
    yaw = 90.0
    cfg = replace(SampleConfig.test(), source_yaws=(yaw,), image_size=128, body_resolution=48)
    s = _dataset(_write_folder(tmp_path), cfg)[0]
    voxels = _voxel_points(s.body_volume)
    assert len(voxels) > 100
    assert _mask_at(s.mask, s.source_camera, voxels, dilate=1).mean() > 0.97
    world = voxels @ source_canonical_rotation(yaw)
    assert _mask_at(s.mask, s.source_camera, world, dilate=1).mean() < 0.9


def test_real_anny_body_lines_up_with_a_body_shaped_subject(tmp_path):
    """Default body model (Anny): the subject's mesh IS the posed body, so V_O fills its silhouette."""
    from refu.body.anny_backend import AnnyBody

    anny = AnnyBody(verbose=False)
    params = BodyParams(shape={"height": 0.6}, pose={"upperarm01.L": (0.0, 0.4, 0.0)}, global_rotation=(0, 0.3, 0))
    metric = anny.pose(params)
    norm = fit_normalisation(metric.vertices)
    mesh = TexturedMesh(norm.apply(metric.vertices), metric.faces,
                        vertex_colors=np.full(metric.vertices.shape, 0.5, np.float32))
    body = params.with_normalisation(norm).to_dict()
    _write_folder(tmp_path, ids=("anny",), mesh=mesh, body_params=body)
    cfg = replace(SampleConfig.test(stage="refine"), source_yaws=(60.0,), image_size=128, body_resolution=64)
    s = RefuDataset(tmp_path, config=cfg, body_model_factory=lambda: anny)[0]
    voxels = _voxel_points(s.body_volume)
    assert _mask_at(s.mask, s.source_camera, voxels, dilate=1).mean() > 0.98
    # V_O holds the whole body, not a part of it: its volume is the mesh's.
    assert float(s.body_volume.sum()) * (2 / 64) ** 3 == pytest.approx(
        abs(trimesh.Trimesh(mesh.vertices, mesh.faces).volume), rel=0.2)


# ------------------------------------------------------------------------------- determinism
def test_samples_are_deterministic_per_seed_epoch_and_index(tmp_path):
    root = _write_folder(tmp_path)
    cfg = SampleConfig.test()
    a = _dataset(root, cfg, views_per_subject=3, cache_size=1)
    b = _dataset(root, cfg, views_per_subject=3, cache_size=1)
    assert len(a) == 6 and a[4].subject_id == "b"
    order = [5, 0, 3, 1]
    first = {i: a[i] for i in order}
    for i in reversed(order):  # other order, cache evicted in between
        assert torch.equal(first[i].occ_points, b[i].occ_points) and torch.equal(first[i].ray_rgb, b[i].ray_rgb)
        assert torch.equal(first[i].image, b[i].image) and first[i].source_yaw == b[i].source_yaw
    assert not torch.equal(a[0].occ_points, a[1].occ_points)
    b.set_epoch(1)
    assert b.epoch == 1 and not torch.equal(b[0].occ_points, first[0].occ_points)
    c = _dataset(root, cfg, seed=1, views_per_subject=3)
    assert not torch.equal(c[0].occ_points, first[0].occ_points)
    with pytest.raises(IndexError):
        a[6]


def test_collate_and_dataloader_workers(tmp_path):
    root = _write_folder(tmp_path, ids=("a", "b", "c"))
    ds = _dataset(root, SampleConfig.test(stage="fusion"), views_per_subject=2)
    reference = [ds[i] for i in range(4)]  # fills the parent's cache before the workers fork
    pickle.loads(pickle.dumps(ds))  # Embree scenes are dropped, not pickled
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate)
    batches = [b for _, b in zip(range(2), loader)]
    assert all(isinstance(b, TrainingBatch) and len(b) == 2 for b in batches)
    b0 = batches[0]
    assert b0.image.shape == (2, 3, 64, 64) and b0.body_volume.shape == (2, 1, 32, 32, 32)
    assert b0.occ_points.shape == (2, 512, 3) and b0.ray_near.shape == (2, 128)
    assert b0.subject_id == ("a", "a") and len(b0.back_camera) == 2 and b0.subject_index.tolist() == [0, 0]
    for batch, pair in zip(batches, (reference[:2], reference[2:])):
        for k, sample in enumerate(pair):
            assert torch.equal(batch.occ_points[k], sample.occ_points)
            assert torch.equal(batch.back_image[k], sample.back_image)
    assert b0.to("cpu").image.shape == b0.image.shape
    refine = _dataset(root, SampleConfig.test(stage="refine"))[0]
    with pytest.raises(ValueError, match="different stages"):
        collate([reference[0], refine])


# ------------------------------------------------------------------------------------ errors
def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        RefuDataset(tmp_path / "nowhere")
    root = _write_folder(tmp_path / "ok")
    with pytest.raises(ValueError, match="'test' of .* has no usable subjects"):
        RefuDataset(root, split="test")
    with pytest.raises(ValueError, match="'val' is not in"):
        RefuDataset(root, split="val")
    nobody = tmp_path / "nobody"
    _write_subject(nobody, "has", body=True)
    _write_subject(nobody, "lacks", body=False)
    with pytest.raises(ValueError, match="no splits.*split=None"):
        RefuDataset(nobody)
    with pytest.raises(ValueError, match=r"have no body parameters: lacks\. .*body\.json"):
        RefuDataset(nobody, split=None)

    class SmplxBody(ShrunkPersonBody):
        name = "smplx"

    ds = RefuDataset(root, config=SampleConfig.test(), body_model_factory=SmplxBody)
    with pytest.raises(ValueError, match="backend 'anny' but the body model is 'smplx'"):
        ds[0]


def test_inside_out_mesh_is_flipped_for_winding_labels(tmp_path):
    root = _write_folder(tmp_path, ids=("a",), inside_out=True)
    cfg = replace(SampleConfig.test(), inside_method="winding", source_yaws=(40.0,))
    with pytest.warns(UserWarning, match="inside out"):
        s = _dataset(root, cfg)[0]
    assert 0.2 < float(s.occ_alpha.mean()) < 0.8
    parity = inside(_rotated_mesh(root, "a", 40.0), s.occ_points.numpy(), method="parity")  # orientation-blind
    assert (parity == (s.occ_alpha.numpy() > 0.5)).mean() > 0.99
    with warnings.catch_warnings():  # parity labels need no flip, and say nothing
        warnings.simplefilter("error")
        _dataset(root, replace(cfg, inside_method="parity"))[0]


def test_warns_when_a_turned_subject_would_leave_the_box(tmp_path):
    wide = trimesh.creation.box(extents=(1.8, 1.8, 1.0))  # normalised: x in +-0.9, z in +-0.5, corners at r 1.03
    norm = fit_normalisation(wide.vertices)
    mesh = TexturedMesh(norm.apply(wide.vertices), wide.faces, vertex_colors=np.full((8, 3), 0.5, np.float32))
    _write_folder(tmp_path, ids=("wide",), mesh=mesh)
    with pytest.warns(UserWarning, match="reaches 1.0[0-9] units from the vertical axis"):
        _dataset(tmp_path, SampleConfig.test())[0]
