"""The stages compose into ``reconstruct`` and re-run from kept records: by hand, stage by stage, from the
kept inputs with ``rerun`` (the viewer's body edit), each giving the same meshes; the body model is the one
passed in; the records are immutable."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from refu.body.model import BodyParams
from refu.extraction.surfaces import Surfaces
from refu.pipeline import FramedInputs, PosedBody, ReconstructOptions, Reconstructor
from refu.pipeline.stages import (MESH_KEYS, GridSettings, build_surfaces, encode_fusion, encode_initial, frame_inputs, initial_grid,
                                  reconstruction_meshes, refine_back, render_back)

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00001"
OPTIONS = ReconstructOptions(resolution=32)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class CountingBody:
    """A body model that wraps another and counts its poses (is it the one used?)."""

    def __init__(self, model):
        self.model, self.poses = model, 0
        self.name = model.name

    def __getattr__(self, name):
        return getattr(self.model, name)

    def pose(self, params):
        self.poses += 1
        return self.model.pose(params)


@pytest.fixture(scope="module")
def run():
    from refu.body.anny_backend import AnnyBody

    body_model = CountingBody(AnnyBody(verbose=False))
    rec = Reconstructor.from_checkpoint(ROOT / "assets" / "demo.safetensors", body_model=body_model)
    # One thread here too: this module-scoped fixture runs before the tests' one_torch_thread, and the tests
    # compare bit for bit with what they recompute (float sums differ with the thread count).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = rec.reconstruct(SAMPLE / "image.png", SAMPLE / "mask.png", SAMPLE / "body.json", options=OPTIONS)
    finally:
        torch.set_num_threads(threads)
    return rec, out, body_model


def same_meshes(a, b):
    assert set(a) == set(b) == {"initial", "refined", "fused"}
    for name in a:
        assert np.array_equal(a[name].vertices, b[name].vertices), name
        assert np.array_equal(a[name].faces, b[name].faces), name
        assert np.array_equal(a[name].vertex_colors, b[name].vertex_colors), name


def test_the_stages_by_hand_give_what_reconstruct_gives(run):
    rec, out, _ = run
    inputs = frame_inputs(SAMPLE / "image.png", SAMPLE / "mask.png", camera=out.inputs.camera,
                          background=tuple(rec.preset.renderer.background or (1.0, 1.0, 1.0)))
    assert torch.equal(inputs.image, out.inputs.image) and torch.equal(inputs.mask, out.inputs.mask)
    body = rec.pose(str(SAMPLE / "body.json"), inputs, OPTIONS)
    assert torch.equal(body.volume, out.posed.volume)
    initial = encode_initial(rec.initial, inputs, body)
    band = (min(OPTIONS.band[0], OPTIONS.threshold), max(OPTIONS.band[1], OPTIONS.threshold))
    settings = GridSettings(resolution=OPTIONS.resolution, band=band, record=MESH_KEYS)
    grid = initial_grid(initial, settings)
    back = render_back(initial, inputs.camera, rec.preset.renderer, grid=grid)
    assert torch.equal(back.warp, out.back_view.warp)
    refined = refine_back(rec.generator, inputs, back)
    assert torch.equal(refined.image, out.refined.image)
    fusion = encode_fusion(rec.fusion, inputs, body, back, refined)
    surfaces = build_surfaces(initial, fusion, inputs, back, refined, grid=settings, grids={"initial": grid})
    same_meshes(reconstruction_meshes(surfaces, OPTIONS.threshold), out.meshes)
    # A later stage re-runs from the kept records of the earlier ones.
    assert torch.equal(refine_back(rec.generator, out.inputs, out.back_view).image, out.refined.image)


def test_rerun_from_the_kept_inputs_skips_them_and_follows_a_new_body(run):
    rec, out, body_model = run
    again = rec.rerun(out.inputs, SAMPLE / "body.json", options=OPTIONS)
    assert "inputs" not in again.timings and again.inputs is out.inputs
    same_meshes(again.meshes, out.meshes)
    assert again.notes == out.notes and again.missing == out.missing
    params = BodyParams.load(SAMPLE / "body.json")
    heavier = dataclasses.replace(params, shape={**params.shape, "weight": min(1.0, params.shape["weight"] + 0.4)})
    edited = rec.rerun(out.inputs, heavier, options=OPTIONS)
    assert edited.posed.params is heavier and not torch.equal(edited.posed.volume, out.posed.volume)
    assert edited.posed.volume.sum() > out.posed.volume.sum()
    assert body_model.poses >= 3  # the model passed in posed every body


def test_records_are_immutable_and_hold_no_flat_names(run):
    _, out, _ = run
    assert isinstance(out.inputs, FramedInputs) and isinstance(out.posed, PosedBody)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.inputs.image = None
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.meshes = {}
    with pytest.raises(TypeError):
        out.meshes["initial"] = None  # read-only: other thresholds come from out.surfaces
    # The record's old flat names are gone: each is read from its stage's record.
    for name in ("image", "mask", "source_camera", "framing", "mask_source", "body", "body_estimated", "body_mesh",
                 "body_volume", "keypoints", "keypoints_used", "refined_back", "grids", "extract", "field_for"):
        assert not hasattr(out, name), name
    assert out.inputs.mask_source == "file" and out.posed.params is not None
    assert set(out.surfaces.grids) == {"initial", "fusion"}
    assert out.surfaces.field_for("fused") is out.fusion_field
    assert out.surfaces.field_for("refined") is out.initial_field
    other = out.mesh("refined", 0.4)
    assert other.threshold == 0.4 and np.array_equal(other.vertices, out.mesh("initial", 0.4).vertices)


def test_the_cached_route_gives_the_field_query_routes_geometry_for_every_mesh(run):
    """The viewer's threshold slider asks ``rec.surfaces`` with its cached volumes attached: every mesh of the
    bundled sample gets the same surface as by the field-query route, with colours read from the cache (and
    the refined mesh recoloured from its views), and no field query is made."""
    from refu.rendering.cached import cache_field

    _, out, _ = run
    for field_name, query in (("initial", out.initial_field), ("fusion", out.fusion_field)):
        out.surfaces.attach_cache(field_name,
                                  cache_field(query, resolution=16, occupancy_grid=out.surfaces.grids[field_name]))
    exact = Surfaces(fields={"initial": out.initial_field, "fusion": out.fusion_field}, grids=out.surfaces.grids,
                     rules={n: out.surfaces.rule(n) for n in out.surfaces.names})
    for name in ("initial", "refined", "fused"):
        for tau in (0.35, 0.5, 0.7):
            assert out.surfaces.route(name, tau) == "cached" and exact.route(name, tau) == "field query"
            ours, ref = out.surfaces.mesh(name, tau), exact.mesh(name, tau)
            assert np.array_equal(ours.faces, ref.faces), (name, tau)
            assert np.allclose(ours.vertices, ref.vertices, atol=1e-6), (name, tau)
            assert ours.vertex_colors.shape == ref.vertex_colors.shape
            # Colours: trilinear reads of a 16^3 cache against queries at the vertices (0.08 seen at tau 0.35).
            assert np.abs(ours.vertex_colors - ref.vertex_colors).mean() < 0.12, (name, tau)
            assert ours.attributes["gamma"].shape == ref.attributes["gamma"].shape


def test_the_back_view_is_refined_mirror_averaged_by_default_and_once_when_asked(run):
    from refu.refine.generator import composite_refined, mirror_target_inputs

    rec, out, _ = run
    back, image = out.back_view, out.inputs.image[None]
    coarse = back.coarse_back.clamp(0, 1)
    with torch.no_grad():
        direct = rec.generator(image, coarse, back.warp, back.mask, noise_mode="const")
        mirrored = rec.generator(*mirror_target_inputs(image, coarse, back.warp, back.mask),
                                 noise_mode="const").flip(-1)
    once = refine_back(rec.generator, out.inputs, back, mirror_average=False).image
    assert torch.equal(once, composite_refined(direct[0].clamp(0, 1), coarse[0], back.mask[0]))
    averaged = composite_refined((0.5 * (direct + mirrored))[0].clamp(0, 1), coarse[0], back.mask[0])
    torch.testing.assert_close(out.refined.image, averaged)
    assert (once - out.refined.image).abs().max() > 0.01  # the two differ visibly on the mask
    plain = rec.rerun(out.inputs, SAMPLE / "body.json",
                      options=dataclasses.replace(OPTIONS, mirror_average=False))
    assert torch.equal(plain.refined.image, once)
