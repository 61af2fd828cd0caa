"""Refinement generator: presets (paper on the meta device, demo and test with real forward/backward), the
warp of source features, locality of the spatial modulation through the whole generator, the Table 3
ablation modes, noise modes, config round-trips and input checks."""

import dataclasses
import json

import pytest
import torch

from refu.nets.discriminator import Discriminator, DiscriminatorConfig
from refu.refine.generator import RefineConfig, RefineGenerator, _warp_features
from refu.serialization import config_from_dict, config_to_dict

PAPER_PARAMETERS = 35_713_971  # incl. the residual gain


def _count(module):
    return sum(p.numel() for p in module.parameters())


def _identity_warp(batch, side):
    centres = (torch.arange(side) + 0.5) / side * 2 - 1
    y, x = torch.meshgrid(centres, centres, indexing="ij")
    return torch.stack([x, y])[None].expand(batch, 2, side, side).clone()


def _inputs(cfg, batch=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = cfg.resolution
    mask = torch.zeros(batch, 1, r, r)
    mask[..., r // 8: -r // 8, r // 4: -r // 4] = 1.0
    return (torch.rand(batch, 3, r, r, generator=g), torch.rand(batch, 3, r, r, generator=g),
            _identity_warp(batch, r), mask)


def _with_noise(gen):
    with torch.no_grad():
        for block in gen.blocks:
            block.noise_strength.fill_(0.2)
    return gen


def test_paper_preset_shapes():
    cfg = RefineConfig.paper()
    assert cfg.level_resolutions == (16, 32, 64, 128, 256, 512) and cfg.num_style_blocks == 12
    with torch.device("meta"):  # shapes only: a real 512^2 forward costs ~390 GFLOP
        gen = RefineGenerator(cfg)
        conditions = gen.modulation_conditions(*_inputs(cfg))
        out = gen(*_inputs(cfg), noise_mode="const")
    assert out.shape == (1, 3, 512, 512)
    expected = [(w, r, r) for w, r in zip(cfg.fpn_widths, cfg.level_resolutions)]
    assert [tuple(c.shape[1:]) for c in conditions] == expected
    assert [b.resolution for b in gen.blocks] == [16, 16, 32, 32, 64, 64, 128, 128, 256, 256, 512, 512]
    assert [tuple(b.conv.weight.shape[:2]) for b in gen.blocks][-4:] == [(128, 256), (128, 128), (64, 128), (64, 64)]
    assert _count(gen) == PAPER_PARAMETERS


@pytest.mark.parametrize("preset,params", [("demo", 626_376), ("test", 86_837)])
def test_demo_and_test_presets_train_with_the_discriminator(preset, params):
    torch.manual_seed(0)
    cfg = getattr(RefineConfig, preset)()
    gen, disc = RefineGenerator(cfg), Discriminator(cfg.discriminator)
    source, coarse, warp, mask = _inputs(cfg)
    refined = gen(source, coarse, warp, mask)
    assert refined.shape == (1, 3, cfg.resolution, cfg.resolution) and torch.isfinite(refined).all()
    loss = torch.nn.functional.softplus(-disc(refined, coarse)).mean() + (refined - source).abs().mean()
    loss.backward()
    for param in (gen.source_encoder.stem.weight, gen.from_rgb.weight, gen.blocks[0].modulate.to_alpha.weight,
                  gen.pyramid.lateral[0].weight, gen.to_rgb[-1].conv.weight, disc.from_input.weight):
        assert param.grad is not None and param.grad.abs().sum() > 0
    assert _count(gen) == params


def test_warp_reads_source_features_at_the_warped_coordinates():
    torch.manual_seed(1)
    features = torch.randn(2, 4, 8, 8)
    mask = torch.ones(2, 1, 32, 32)
    # the identity warp at 32^2 averages to the pixel centres of 8^2: an exact identity at every level
    torch.testing.assert_close(_warp_features(features, _identity_warp(2, 32), mask), features)
    mirror = _identity_warp(2, 32)
    mirror[:, 0] = -mirror[:, 0]  # the exact 180-degree warp of an orthographic camera
    torch.testing.assert_close(_warp_features(features, mirror, mask), features.flip(-1))
    # off the mask the output is 0 and the warp's value there never blends in at a coarser level
    mask[:, :, :, :16] = 0.0
    garbage = _identity_warp(2, 32)
    garbage[..., :16] = -2.0
    out = _warp_features(features, garbage, mask)
    assert out[..., :4].abs().max() == 0
    torch.testing.assert_close(out[..., 4:], features[..., 4:])


def test_spatial_modulation_is_local_through_the_generator():
    """A change in the source's top-left corner changes mostly the top-left of the output under the
    identity warp, the top-right under the mirror warp, and (AdaIN) everywhere without spatial modulation."""
    torch.manual_seed(2)

    def fraction_in_corner(modulation, warp_fn):
        cfg = RefineConfig.test(modulation=modulation)
        gen = _with_noise(RefineGenerator(cfg))
        source, coarse, warp, mask = _inputs(cfg)
        mask.fill_(1.0)
        warp = warp_fn(warp)
        changed = source.clone()
        changed[..., :16, :16] = torch.rand(1, 3, 16, 16)
        with torch.no_grad():
            diff = (gen(changed, coarse, warp, mask, noise_mode="const")
                    - gen(source, coarse, warp, mask, noise_mode="const")).square()
        return (diff[..., :32, :32].sum() / diff.sum()).item(), (diff[..., :32, 32:].sum() / diff.sum()).item()

    def mirrored(w):
        w[:, 0] = -w[:, 0]
        return w

    left, _ = fraction_in_corner("warped", lambda w: w)
    _, right = fraction_in_corner("warped", mirrored)
    pooled, _ = fraction_in_corner("adain", lambda w: w)
    assert left > 0.9 and right > 0.9  # ~0.98 measured
    assert pooled < 0.5  # ~0.25, the quadrant's share of the image


def test_ablation_modes_depend_on_the_right_inputs():
    cfg = RefineConfig.test()
    source, coarse, warp, mask = _inputs(cfg)
    other_source = torch.rand_like(source)
    other_warp = _identity_warp(1, cfg.resolution).flip(-1)
    outputs = {}
    for mode in ("warped", "coarse_target", "adain"):
        torch.manual_seed(3)
        gen = RefineGenerator(RefineConfig.test(modulation=mode)).eval()
        with torch.no_grad():
            outputs[mode] = [gen(s, coarse, w, mask, noise_mode="none")
                             for s, w in ((source, warp), (other_source, warp), (source, other_warp))]
        assert outputs[mode][0].shape == (1, 3, 64, 64)
    base, new_source, new_warp = outputs["coarse_target"]
    torch.testing.assert_close(new_source, base, rtol=0, atol=0)  # the source image is never read
    torch.testing.assert_close(new_warp, base, rtol=0, atol=0)
    base, new_source, new_warp = outputs["warped"]
    assert (new_source - base).abs().max() > 1e-3 and (new_warp - base).abs().max() > 1e-3
    base, new_source, new_warp = outputs["adain"]
    assert (new_source - base).abs().max() > 1e-3
    torch.testing.assert_close(new_warp, base, rtol=0, atol=0)  # the pooled style ignores the warp
    assert RefineGenerator(RefineConfig.test(modulation="adain")).blocks[0].modulate.modulation == "adain"


def test_noise_modes_through_the_generator():
    torch.manual_seed(4)
    cfg = RefineConfig.test()
    gen = _with_noise(RefineGenerator(cfg))
    inputs = _inputs(cfg, batch=2)
    with torch.no_grad():
        for mode in ("const", "none"):
            torch.testing.assert_close(gen(*inputs, noise_mode=mode), gen(*inputs, noise_mode=mode), rtol=0, atol=0)
        seeded = [gen(*inputs, generator=torch.Generator().manual_seed(5)) for _ in range(2)]
        torch.testing.assert_close(seeded[0], seeded[1], rtol=0, atol=0)
        assert not torch.allclose(gen(*inputs), gen(*inputs))
        assert not torch.allclose(gen(*inputs, noise_mode="const"), gen(*inputs, noise_mode="none"))


@pytest.mark.parametrize("preset", ["paper", "demo", "test"])
@pytest.mark.parametrize("modulation", ["warped", "coarse_target", "adain"])
def test_config_round_trips_through_asdict_and_json(preset, modulation):
    cfg = getattr(RefineConfig, preset)(modulation=modulation)
    assert config_from_dict(RefineConfig, dataclasses.asdict(cfg)) == cfg
    assert config_from_dict(RefineConfig, json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    assert cfg.discriminator.resolution == cfg.resolution


def test_config_checks():
    with pytest.raises(ValueError, match="fpn_widths must hold 4"):
        dataclasses.replace(RefineConfig.test(), fpn_widths=(8, 8))
    with pytest.raises(ValueError, match="discriminator.resolution"):
        dataclasses.replace(RefineConfig.test(), discriminator=DiscriminatorConfig.demo())
    with pytest.raises(ValueError, match="base resolution"):
        dataclasses.replace(RefineConfig.test(), resolution=16)
    with pytest.raises(ValueError, match="modulation"):
        dataclasses.replace(RefineConfig.test(), modulation="spade")


def test_inputs_are_checked_by_name():
    cfg = RefineConfig.test()
    gen = RefineGenerator(cfg)
    source, coarse, warp, mask = _inputs(cfg)
    with pytest.raises(ValueError, match="source_image must be"):
        gen(source[..., :32, :32], coarse, warp, mask)
    with pytest.raises(ValueError, match="warp must be"):
        gen(source, coarse, warp.permute(0, 2, 3, 1), mask)
    with pytest.raises(ValueError, match="mask must be"):
        gen(source, coarse, warp, mask[:, 0])
    with pytest.raises(ValueError, match="coarse_target must be"):
        gen(source, coarse[:, :1], warp, mask)
    with pytest.raises(ValueError, match="source_image must be"):
        gen(torch.cat([source, source]), coarse, warp, mask)


def test_residual_generator_starts_as_the_coarse_view_and_learns_a_correction():
    cfg = RefineConfig.test()
    gen = RefineGenerator(cfg)
    r = cfg.resolution
    coarse = torch.rand(1, 3, r, r)
    args = (torch.rand(1, 3, r, r), coarse, torch.zeros(1, 2, r, r), torch.ones(1, 1, r, r))
    assert float(gen.residual_gain.detach()) == pytest.approx(0.1)
    with torch.no_grad():
        gen.residual_gain.zero_()
    assert torch.equal(gen(*args, noise_mode="const"), coarse)  # the correction is all in the gain
    with torch.no_grad():
        gen.residual_gain.fill_(0.1)
    out = gen(*args, noise_mode="const")
    (out - torch.rand_like(out)).abs().mean().backward()
    assert gen.residual_gain.grad is not None and gen.residual_gain.grad.abs() > 0


def test_the_shown_refined_view_keeps_the_coarse_view_off_the_rendered_mask():
    from refu.refine.generator import composite_refined

    refined, coarse = torch.full((1, 3, 4, 4), 0.2), torch.full((1, 3, 4, 4), 0.9)
    mask = torch.zeros(1, 1, 4, 4)
    mask[..., :2, :] = 1
    out = composite_refined(refined, coarse, mask)
    assert torch.equal(out[..., :2, :], refined[..., :2, :]) and torch.equal(out[..., 2:, :], coarse[..., 2:, :])
    with pytest.raises(ValueError, match="one-channel"):
        composite_refined(refined, coarse, torch.zeros(1, 3, 4, 4))


def test_warped_features_never_read_the_off_mask_warp_value_where_the_mask_is_wider():
    """Issue 16: in training the mask is the ground truth's, wider here than the rendered warp's support; the
    coarse levels' sampling coordinates must average only the warp's own pixels, never its -2 "outside"."""
    from refu.refine.generator import _warp_features
    from refu.refine.warp import OUTSIDE_FLOW

    H = 32
    ys, xs = torch.meshgrid(torch.linspace(-0.9, 0.9, H), torch.linspace(-0.9, 0.9, H), indexing="ij")
    warp = torch.stack([xs, ys])[None].clone()  # the identity warp
    rendered = torch.zeros(1, 1, H, H)
    rendered[..., 8:24, 8:20] = 1.0
    warp = torch.where(rendered > 0, warp, torch.full_like(warp, OUTSIDE_FLOW))
    wide = torch.zeros(1, 1, H, H)
    wide[..., 6:26, 6:24] = 1.0  # the ground-truth mask: two pixels wider on every side
    # Features that read out the x coordinate they are sampled at (align_corners=False pixel centres).
    features = torch.linspace(-1 + 1 / 8, 1 - 1 / 8, 8).expand(1, 1, 8, 8).contiguous()
    out = _warp_features(features, warp, wide)  # at 8 x 8: every coarse pixel averages 4 x 4 fine ones
    coverage = torch.nn.functional.interpolate(rendered, size=(8, 8), mode="area")
    assert float(out[coverage == 0].abs().max()) == 0.0  # off the warp: nothing, not a read at -2
    xs_mean = torch.nn.functional.interpolate((warp[:, :1] * rendered).clamp(-1, 1), size=(8, 8), mode="area")
    expected = (xs_mean / coverage.clamp_min(1e-6)).clamp(-1 + 1 / 8, 1 - 1 / 8)  # inside the outer pixel centres
    inside = coverage > 0
    # The value read is the mean x of the warp's own pixels (times the coverage of warp and mask), so the
    # -2 values of the pixels the wide mask adds never pull it towards the left edge.
    assert torch.allclose(out[inside] / coverage[inside], expected[inside], atol=1e-5)


def test_with_the_rendered_mask_the_warped_features_are_as_before():
    """At inference the mask is the warp's own support: the fix changes nothing there (the bundled
    checkpoint's outputs stay; tests/pipeline/test_sample_meshes.py pins them)."""
    from refu.refine.generator import _warp_features
    from refu.refine.warp import OUTSIDE_FLOW

    torch.manual_seed(0)
    H = 32
    warp = torch.rand(1, 2, H, H) * 1.8 - 0.9
    mask = (torch.rand(1, 1, H, H) > 0.4).float()
    warp = torch.where(mask > 0, warp, torch.full_like(warp, OUTSIDE_FLOW))
    features = torch.randn(1, 5, 8, 8)
    m = torch.nn.functional.interpolate(mask, size=(8, 8), mode="area")
    flow = torch.nn.functional.interpolate(warp * mask, size=(8, 8), mode="area")
    grid = (flow / m.clamp_min(1e-6)).permute(0, 2, 3, 1)
    before = torch.nn.functional.grid_sample(features, grid, mode="bilinear", padding_mode="zeros",
                                             align_corners=False) * m
    assert torch.allclose(_warp_features(features, warp, mask), before, atol=1e-6)


def _random_warp_inputs(seed=3, side=32):
    """A source image, coarse view and mask, with a warp pointing anywhere in [-1, 1] on the mask and at
    OUTSIDE_FLOW off it."""
    from refu.refine.warp import OUTSIDE_FLOW

    g = torch.Generator().manual_seed(seed)
    mask = (torch.rand(1, 1, side, side, generator=g) > 0.4).float()
    flow = torch.rand(1, 2, side, side, generator=g) * 2 - 1
    flow = torch.where(mask > 0, flow, torch.full_like(flow, OUTSIDE_FLOW))
    return torch.rand(1, 3, side, side, generator=g), torch.rand(1, 3, side, side, generator=g), flow, mask


def test_mirrored_inputs_point_at_the_mirrored_source_pixels():
    from refu.refine.generator import mirror_target_inputs
    from refu.refine.warp import OUTSIDE_FLOW, warp

    source, coarse, flow, mask = _random_warp_inputs()
    m_source, m_coarse, m_flow, m_mask = mirror_target_inputs(source, coarse, flow, mask)
    assert torch.equal(m_source, source.flip(-1)) and torch.equal(m_coarse, coarse.flip(-1))
    assert torch.equal(m_mask, mask.flip(-1))
    # off the mask the warp still says "outside", on it the mirrored warp reads the mirrored source
    assert torch.equal(m_flow == OUTSIDE_FLOW, (flow == OUTSIDE_FLOW).flip(-1))
    torch.testing.assert_close(warp(m_source, m_flow, mask=m_mask), warp(source, flow, mask=mask).flip(-1))
    # and a second mirror gives the inputs back
    for a, b in zip(mirror_target_inputs(m_source, m_coarse, m_flow, m_mask), (source, coarse, flow, mask)):
        assert torch.equal(a, b)


def test_the_mirror_average_is_mirror_equivariant_and_averages_the_two_outputs():
    from refu.refine.generator import mirror_target_inputs, refine_mirror_averaged

    cfg = RefineConfig.test()
    torch.manual_seed(0)
    gen = _with_noise(RefineGenerator(cfg)).eval()
    with torch.no_grad():
        gen.residual_gain.fill_(1.0)  # a generator that changes the coarse view visibly
        inputs = _random_warp_inputs(side=cfg.resolution)
        averaged = refine_mirror_averaged(gen, *inputs, noise_mode="const")
        direct = gen(*inputs, noise_mode="const")
        mirrored = gen(*mirror_target_inputs(*inputs), noise_mode="const").flip(-1)
        again = refine_mirror_averaged(gen, *mirror_target_inputs(*inputs), noise_mode="const")
    torch.testing.assert_close(averaged, 0.5 * (direct + mirrored))
    assert (direct - mirrored).abs().mean() > 1e-3  # the generator alone is not symmetric ...
    torch.testing.assert_close(again, averaged.flip(-1))  # ... the average is
