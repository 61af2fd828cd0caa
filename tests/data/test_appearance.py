"""Tests of the photo-like source appearance (``refu.data.appearance``): flat is the identity, shading lights only
the subject and follows its normals, photographs fill exactly the off-mask pixels, a seed reproduces a view, the
camera effects keep shape and range, the packaged photographs are found (and a missing source is a clear error),
and in a dataset sample only the source image changes."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from refu.body.frames import fit_normalisation
from refu.body.model import BodyMesh, BodyParams
from refu.cameras import Camera
from refu.data import appearance as ap
from refu.data.appearance import AppearanceConfig, Light, PhotoBank, apply_appearance, face_normals
from refu.data.dataset import RefuDataset, SampleConfig
from refu.data.mesh import TexturedMesh
from refu.data.render import MeshRenderer

CAMERA = Camera(model="orthographic", half_extent=1.0, resolution=48)


def _sphere_view(color=(0.6, 0.5, 0.4)):
    """A unit-ish sphere seen by CAMERA (yaw 0: camera frame x = world +X, y = world -Y), its camera normals."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
    mesh = TexturedMesh(np.asarray(sphere.vertices), np.asarray(sphere.faces),
                        vertex_colors=np.broadcast_to(np.float32(color), sphere.vertices.shape).copy())
    view = MeshRenderer(mesh).render(CAMERA)
    return view, face_normals(mesh.vertices, mesh.faces) @ CAMERA.R_world_cam.astype(np.float32)


def _only(**kw) -> AppearanceConfig:
    return replace(AppearanceConfig(), **kw)


# ------------------------------------------------------------------------------------ config
def test_flat_is_the_identity_and_draws_nothing():
    view, normals = _sphere_view()
    rng = np.random.default_rng(3)
    state = rng.bit_generator.state
    assert AppearanceConfig().is_flat and AppearanceConfig.flat() == AppearanceConfig()
    assert apply_appearance(view, normals, AppearanceConfig(), rng) is view.rgb
    assert rng.bit_generator.state == state
    assert not AppearanceConfig.photo().is_flat and AppearanceConfig.photo("heldout").backgrounds == "heldout"
    with pytest.raises(ValueError, match="jpeg_probability"):
        AppearanceConfig(jpeg_probability=1.5)
    with pytest.raises(ValueError, match="backgrounds"):
        AppearanceConfig(backgrounds="internet")
    with pytest.raises(ValueError, match="jpeg_quality_range"):
        AppearanceConfig(jpeg_quality_range=(50, 101))


# ----------------------------------------------------------------------------------- shading
def test_a_sphere_lit_from_plus_x_is_brighter_on_plus_x():
    view, normals = _sphere_view()
    on = view.mask > 0.5
    pixel_normals = ap.camera_pixel_normals(view, normals)
    assert (pixel_normals[:, 2] <= 0).all()  # turned towards the camera
    inside_out = ap.camera_pixel_normals(view, -normals)  # faces wound the other way: the same visible normals
    assert np.array_equal(inside_out, pixel_normals)
    light = Light("directional", direction=(1.0, 0.0, 0.0), ambient=0.2, strength=0.8)
    out = ap.shade(view.rgb, view.mask, pixel_normals, light)
    assert np.array_equal(out[~on], view.rgb[~on])  # only the subject's pixels change
    lum = out.mean(-1)
    cols = np.arange(48)
    right = lum[on & (cols[None] > 30)].mean()
    left = lum[on & (cols[None] < 17)].mean()
    assert right > left + 0.2
    # Irradiance follows n.l: the darkest pixels are those facing away (n_x < 0), lit by the ambient alone.
    e = ap.irradiance(light, pixel_normals)
    assert np.allclose(e[pixel_normals[:, 0] < 0], 0.2) and e.max() == pytest.approx(1.0, abs=0.02)
    # The same through SH: a band-1 x term (Y11) brightens +x too; a flipped normal field reverses it.
    sh = Light("sh", coefficients=(1.0 / 0.282095, 0.0, 0.0, 0.8) + (0.0,) * 5)
    lit = ap.shade(view.rgb, view.mask, pixel_normals, sh).mean(-1)
    assert lit[on & (cols[None] > 30)].mean() > lit[on & (cols[None] < 17)].mean() + 0.1
    flipped = pixel_normals * np.array([-1, 1, 1], np.float32)
    dark = ap.shade(view.rgb, view.mask, flipped, light).mean(-1)
    assert dark[on & (cols[None] > 30)].mean() < dark[on & (cols[None] < 17)].mean()


def test_shading_is_in_linear_light_and_a_white_light_of_one_keeps_the_albedo():
    view, normals = _sphere_view()
    unit = Light("sh")  # uniform irradiance 1
    out = ap.shade(view.rgb, view.mask, ap.camera_pixel_normals(view, normals), unit)
    assert np.allclose(out, view.rgb, atol=1e-5)
    half = Light("directional", direction=(0.0, 0.0, -1.0), ambient=0.5, strength=0.0)
    out = ap.shade(view.rgb, view.mask, ap.camera_pixel_normals(view, normals), half)
    on = view.mask > 0.5
    expected = ap.linear_to_srgb(ap.srgb_to_linear(np.float32(0.6)) * 0.5)
    assert np.allclose(out[on][:, 0], expected, atol=1e-5) and expected > 0.3  # not 0.6 * 0.5 in sRGB


def test_random_lights_stay_positive_and_in_range():
    cfg = AppearanceConfig.photo()
    directions = ap._sphere_directions(2000)
    kinds = set()
    for seed in range(40):
        light = ap.draw_light(cfg, np.random.default_rng(seed))
        kinds.add(light.kind)
        e = ap.irradiance(light, directions)
        assert e.min() >= min(cfg.shadow_range[0], cfg.ambient_range[0]) * 0.95
        assert e.max() <= max(cfg.highlight_range[1], cfg.peak_range[1]) * 1.05
        assert abs(np.mean(light.color) - 1) < 1e-6 and max(abs(c - 1) for c in light.color) < 2 * cfg.tint
    assert kinds == {"sh", "directional"}


# ------------------------------------------------------------------------------- backgrounds
def test_photographs_fill_exactly_the_off_mask_pixels():
    view, normals = _sphere_view()
    on = view.mask > 0.5
    out = apply_appearance(view, normals, _only(background_probability=1.0), np.random.default_rng(0))
    assert out.shape == view.rgb.shape and out.dtype == np.float32
    assert np.array_equal(out[on], view.rgb[on])
    changed = np.abs(out - view.rgb).max(-1) > 1e-6
    assert changed[~on].mean() > 0.95 and not changed[on].any()


def test_packaged_photographs_are_found_and_kept_apart():
    train, heldout = PhotoBank("train"), PhotoBank("heldout")
    assert len(train) >= 7 and len(heldout) == len(ap.HELDOUT_PHOTOS)
    assert not set(train.names) & set(heldout.names)
    assert all(p.dtype == np.uint8 and p.ndim == 3 and p.shape[2] == 3 for p in train.photos + heldout.photos)
    assert train.photos[0].shape[1] == 2 * train.photos[0].shape[0]  # equirectangular 2:1
    crop = train.crop(32, np.random.default_rng(0), (0.3, 0.9))
    assert crop.shape == (32, 32, 3) and crop.dtype == np.float32 and 0 <= crop.min() and crop.max() <= 1
    view, normals = _sphere_view()
    with pytest.raises(ValueError, match="'train' bank"):
        apply_appearance(view, normals, _only(background_probability=1.0, backgrounds="heldout"),
                         np.random.default_rng(0), photos=train)


def test_a_missing_background_source_is_a_clear_error(tmp_path, monkeypatch):
    import importlib.resources

    monkeypatch.setattr(importlib.resources, "files", lambda package: tmp_path)
    with pytest.raises(FileNotFoundError, match="no HDRI jpgs in .*viser"):
        PhotoBank("train")


# -------------------------------------------------------------------------------- determinism
def test_a_seed_reproduces_a_view_and_another_seed_changes_it():
    view, normals = _sphere_view()
    cfg, bank = AppearanceConfig.photo(), PhotoBank("train")
    a = apply_appearance(view, normals, cfg, np.random.default_rng([4, 1]), photos=bank)
    b = apply_appearance(view, normals, cfg, np.random.default_rng([4, 1]), photos=bank)
    c = apply_appearance(view, normals, cfg, np.random.default_rng([4, 2]), photos=bank)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.min() >= 0 and a.max() <= 1


def test_jitter_blur_and_jpeg_keep_shape_and_range():
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, size=(40, 40, 3)).astype(np.float32)
    blurred = ap.blur(image, 1.5)
    assert blurred.shape == image.shape and blurred.dtype == np.float32 and blurred.std() < 0.5 * image.std()
    assert np.array_equal(ap.jpeg(image, 95).shape, image.shape)
    smooth = ap.blur(image, 3.0)
    coded = ap.jpeg(smooth, 20)
    assert coded.dtype == np.float32 and 0 <= coded.min() and coded.max() <= 1
    assert 0 < np.abs(coded - smooth).mean() < 0.05
    jittered = ap.jitter_colour(image, rng, AppearanceConfig())
    assert jittered.shape == image.shape and 0 <= jittered.min() and jittered.max() <= 1
    zero = replace(AppearanceConfig(), brightness=0, contrast=0, saturation=0, hue_deg=0)
    assert np.allclose(ap.jitter_colour(image, rng, zero), image, atol=1e-5)
    view, normals = _sphere_view()
    out = apply_appearance(view, normals, _only(blur_probability=1.0, jpeg_probability=1.0, jitter_probability=1.0),
                           np.random.default_rng(1))
    assert out.shape == view.rgb.shape and out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1


# ----------------------------------------------------------------------------------- dataset
class _BoxBody:
    """Stand-in body model: the subject's box, shrunk, normalised by the parameters."""

    name = "anny"

    def pose(self, params: BodyParams) -> BodyMesh:
        box = trimesh.creation.box(extents=(0.3, 1.5, 0.2))
        box.apply_translation((0.0, 0.85, 0.0))
        v = params.normalisation.apply(np.asarray(box.vertices))
        return BodyMesh(vertices=v, faces=np.asarray(box.faces), joints=np.zeros((0, 3)), joint_names=(),
                        keypoints=np.zeros((0, 3)), keypoint_names=())


def _folder(root):
    """One refu-layout subject: a 0.4 x 1.7 x 0.25 m box person with an arm, coloured by position."""
    parts = [trimesh.creation.box(extents=e) for e in ((0.4, 1.7, 0.25), (0.5, 0.12, 0.12))]
    parts[0].apply_translation((0.0, 0.85, 0.0))
    parts[1].apply_translation((0.48, 1.35, 0.0))
    person = trimesh.util.concatenate(parts)
    norm = fit_normalisation(person.vertices)
    colors = np.clip(np.stack([0.5 + 0.6 * person.vertices[:, 0], person.vertices[:, 1] / 1.8,
                               0.5 + 1.5 * person.vertices[:, 2]], 1), 0, 1).astype(np.float32)
    (root / "a").mkdir(parents=True)
    mesh = TexturedMesh(norm.apply(person.vertices), np.asarray(person.faces), vertex_colors=colors)
    mesh.save_ply(root / "a" / "mesh.ply")
    (root / "a" / "meta.json").write_text(json.dumps({"id": "a", "height_cm": 170.0, "cm_per_unit": norm.cm_per_unit,
                                                      "normalisation": norm.to_dict()}))
    (root / "a" / "body.json").write_text(json.dumps({"format": "refu.body/1", "backend": "anny", "shape": {},
                                                      "pose": {}, "normalisation": norm.to_dict()}))
    (root / "index.json").write_text(json.dumps({"subjects": ["a"], "splits": {"train": ["a"], "test": []}}))
    return root


def test_a_photo_sample_differs_from_flat_only_in_the_source_image(tmp_path):
    root = _folder(tmp_path)
    flat_cfg = SampleConfig.test(stage="fusion")
    assert flat_cfg.appearance == AppearanceConfig()  # the default is flat
    photo_cfg = replace(flat_cfg, appearance=AppearanceConfig.photo())
    make = lambda cfg: RefuDataset(root, config=cfg, body_model_factory=_BoxBody, views_per_subject=3)  # noqa: E731
    flat, photo, again = make(flat_cfg), make(photo_cfg), make(photo_cfg)
    for i in range(3):
        a, b = flat[i], photo[i]
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if f.name == "image":
                assert not torch.equal(x, y) and x.shape == y.shape and 0 <= float(y.min()) and float(y.max()) <= 1
            elif isinstance(x, torch.Tensor):
                assert torch.equal(x, y), f.name  # targets, mask, points, rays: all the flat ones
            else:
                assert x == y, f.name
        assert torch.equal(b.image, again[i].image)  # reproducible per (seed, subject, view)
        on = a.mask[0] > 0.5
        assert not torch.equal(a.image[:, ~on], b.image[:, ~on])  # the backdrop changed
    assert not torch.equal(photo[0].image, photo[1].image)
    with pytest.raises(TypeError, match="appearance"):
        SampleConfig(appearance="photo")


def test_the_pipeline_cut_out_keeps_the_person_and_whitens_the_far_backdrop():
    view, normals = _sphere_view()
    on = view.mask > 0.5
    photo = apply_appearance(view, normals, _only(background_probability=1.0), np.random.default_rng(5))
    import cv2

    for error in (-2, 0, 3):
        out = ap.recomposite(photo, view.mask, (1.0, 1.0, 1.0), error)
        band = max(error, 0) + 3
        far = cv2.dilate(on.astype(np.uint8), np.ones((2 * band + 1,) * 2, np.uint8)) == 0
        deep = cv2.erode(on.astype(np.uint8), np.ones((2 * (-min(error, 0) + 3) + 1,) * 2, np.uint8)) > 0
        assert np.allclose(out[far], 1.0) and np.allclose(out[deep], photo[deep], atol=1e-6)
    grown, shrunk = (ap.recomposite(photo, view.mask, (1.0, 1.0, 1.0), e) for e in (3, -2))
    assert (np.abs(grown - 1).max(-1) > 1e-3)[~on].sum() > 0  # a loose mask lets some backdrop through
    assert (np.abs(shrunk - photo).max(-1) > 1e-3)[on].sum() > 0  # a tight one whitens the person's rim
    cfg = _only(background_probability=1.0, recomposite_probability=1.0)
    out = apply_appearance(view, normals, cfg, np.random.default_rng(5))
    assert out.shape == view.rgb.shape and (np.abs(out - 1).max(-1) < 1e-6)[~on].mean() > 0.6


def test_shading_a_view_from_the_view_cache_renders_it_for_its_faces(tmp_path):
    from refu.data.thuman import ScanOptions

    root = _folder(tmp_path / "data")
    cfg = replace(SampleConfig.test(stage="fusion"), source_yaws=(17.0,),
                  appearance=_only(shading_probability=1.0))
    live = RefuDataset(root, config=cfg, body_model_factory=_BoxBody)
    cached = RefuDataset(root, config=cfg, body_model_factory=_BoxBody,
                         scans=ScanOptions(view_cache=tmp_path / "views"))
    cached.views.render_subject("a", live._subject(0).renderer, yaws=(17, 197))
    assert cached.views.load("a", 17.0) is not None and cached.views.load("a", 17.0).face_ids is None
    a, b = live[0], cached[0]
    assert torch.equal(a.image, b.image)  # the shaded source is the live render's, not the 8-bit PNG's
    assert (a.back_image - b.back_image).abs().max() <= 0.5 / 255 + 1e-6  # the back view still came from the PNG
    assert not torch.equal(a.back_image, b.back_image)
