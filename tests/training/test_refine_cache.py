"""The refinement cache's renderers (``RefineRunConfig.cache_renderer``): both write a cache the trainer
trains from, a cache is never reused by the other renderer, and the guided views are close to the exact ones."""

import json
import math
from types import SimpleNamespace

import pytest
import torch

from refu.cameras import Camera
from refu.configs import preset
from refu.training.refine import RefineRunConfig, RefineTrainer, train_refine
from refu.training.refine_data import INPUT_KEYS, render_inputs


def _run(data, ckpt, out, **kw):
    return RefineRunConfig(data=data, out=out, preset=preset("test"), init_from=ckpt, checkpoint_every=2,
                           preview_every=0, log_every=1, **kw)


@pytest.mark.parametrize("renderer", ["exact", "guided"])
def test_each_renderer_writes_a_cache_the_trainer_trains_from(initial, tmp_path, renderer):
    data, ckpt = initial
    out = tmp_path / renderer
    train_refine(_run(data, ckpt, out, steps=1, cache_renderer=renderer), progress=False)
    manifest = json.loads((out / "cache" / "manifest.json").read_text())
    assert manifest["cache_renderer"] == renderer
    trainer = RefineTrainer(_run(data, ckpt, out, steps=2, cache_renderer=renderer), resume=True)
    assert trainer.settings().cache_renderer == renderer
    item = trainer.cache.read(0)
    assert item.coarse.shape == (3, 64, 64) and torch.isfinite(item.warp).all()
    assert set(trainer.step()) >= {"l1", "g_total"}


def test_a_cache_is_never_reused_by_the_other_renderer(initial, tmp_path):
    data, ckpt = initial
    out = tmp_path / "m"
    RefineTrainer(_run(data, ckpt, out, steps=1, cache_renderer="guided"))
    with pytest.raises(ValueError, match="rendered with --cache-renderer guided, this run asks for exact"):
        RefineTrainer(_run(data, ckpt, out, steps=1, cache_renderer="exact"))
    # A cache written before the option existed (no renderer in its manifest) was rendered exactly.
    path = out / "cache" / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["cache_renderer"]
    path.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="rendered with --cache-renderer exact, this run asks for guided"):
        RefineTrainer(_run(data, ckpt, out, steps=1, cache_renderer="guided"))
    RefineTrainer(_run(data, ckpt, out, steps=1, cache_renderer="exact"))


def test_cache_workers_render_the_same_files_once(initial, tmp_path):
    data, ckpt = initial
    one = RefineTrainer(_run(data, ckpt, tmp_path / "one", steps=1))
    two = RefineTrainer(_run(data, ckpt, tmp_path / "two", steps=1, cache_workers=2))
    names = sorted(p.name for p in (tmp_path / "two" / "cache").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "one" / "cache").iterdir())  # no temporary files left
    assert len(names) == len(two.dataset) + 1  # and the manifest
    for index in range(len(two.dataset)):
        a, b = one.cache.read(index), two.cache.read(index)
        assert all(torch.equal(getattr(a, k), getattr(b, k)) for k in INPUT_KEYS)
    with pytest.raises(ValueError, match="cache_workers must be at least 1"):
        RefineTrainer(_run(data, ckpt, tmp_path / "three", steps=1, cache_workers=0))


class BlobField:
    """A stand-in for the initial ``ImplicitField``: a soft-edged ellipsoid (alpha a sigmoid of its implicit
    function, 40 per unit) coloured by position, uv_source = pi_src(p) of the source camera."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera

    def encode(self, image, volume, cameras):
        return cameras

    def query_fn(self, cond):
        axes = torch.tensor([0.35, 0.7, 0.25])

        def query(points: torch.Tensor) -> dict[str, torch.Tensor]:
            level = 1.0 - (points / axes).norm(dim=-1)
            return {"alpha": torch.sigmoid(40.0 * level), "rgb_composited": (points * 0.5 + 0.5).clamp(0, 1),
                    "uv_source": self.camera.project(points)[0]}

        return query


def test_guided_views_are_close_to_the_exact_ones():
    camera = Camera(model="orthographic", resolution=64)
    S = camera.resolution
    sample = SimpleNamespace(image=torch.zeros(3, S, S), body_volume=torch.zeros(1), back_image=torch.zeros(3, S, S),
                             back_mask=torch.ones(1, S, S), source_camera=camera)
    field, test = BlobField(camera), preset("demo")  # the test preset samples rays too coarsely (8 + 8)
    exact, guided = (render_inputs(field, sample, preset=test, dilation=0, device=torch.device("cpu"), renderer=r)
                     for r in ("exact", "guided"))
    me, mg = exact.rendered_mask[0] > 0.5, guided.rendered_mask[0] > 0.5
    assert 0.1 < float(me.float().mean()) < 0.6  # the blob fills a good part of the view
    assert float((me ^ mg).sum()) <= 0.01 * float(me.sum())
    either, both = me | mg, me & mg
    mse = float(((exact.coarse - guided.coarse)[:, either] ** 2).mean())
    assert -10.0 * math.log10(mse) > 35.0
    assert float((exact.warp - guided.warp)[:, both].abs().max()) < 1e-3
    with pytest.raises(ValueError, match="renderer must be one of"):
        render_inputs(field, sample, preset=test, dilation=0, device=torch.device("cpu"), renderer="fast")
