"""Refinement losses (eq. 8-11): masked L1, VGG perceptual loss, non-saturating GAN losses, R1, weights;
discriminator feature matching (pix2pixHD)."""

import math

import pytest
import torch

from refu.nets.vgg import VGGFeatures, WeightsFileError
from refu.training.refine_losses import (
    PAPER_VGG_LAYERS, PAPER_VGG_WEIGHTS, PerceptualLoss, RefineLossWeights, discriminator_adv_loss,
    feature_matching_loss, generator_adv_loss, generator_total, masked_l1, masked_l2, perceptual_loss_from,
    r1_penalty,
)


def images_and_mask(seed=0, size=16):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(2, 3, size, size, generator=g)
    mask = torch.zeros(2, 1, size, size)
    mask[:, :, size // 4: 3 * size // 4, size // 4: 3 * size // 4] = 1
    return target, mask


# ------------------------------------------------------------------------------------------- eq. 8
def test_masked_l1_ignores_outside_and_is_the_mean_over_masked_elements():
    target, mask = images_and_mask()
    pred = torch.where(mask.bool(), target, torch.rand_like(target))
    assert float(masked_l1(pred, target, mask)) == 0.0
    pred = target + 0.5 * mask + 3.0 * (1 - mask)  # off by 0.5 inside, by 3 outside
    assert float(masked_l1(pred, target, mask)) == pytest.approx(0.5)
    # A per-channel mask counts its own elements; a soft mask weights both the sum and the count.
    assert float(masked_l1(pred, target, mask.expand_as(target))) == pytest.approx(0.5)
    assert float(masked_l1(target + 0.25, target, 0.5 * mask)) == pytest.approx(0.25)


def test_masked_l1_empty_mask_is_zero_with_finite_gradient():
    target, mask = images_and_mask()
    pred = torch.rand_like(target, requires_grad=True)
    loss = masked_l1(pred, target, torch.zeros_like(mask))
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(pred.grad).all()


def test_masked_l1_checks_shapes():
    target, mask = images_and_mask()
    with pytest.raises(ValueError, match="mask"):
        masked_l1(target, target, mask[:, :, :8])
    with pytest.raises(ValueError, match="target"):
        masked_l1(target, target[:1], mask)


def test_masked_l2_is_the_mean_squared_error_over_masked_elements():
    target, mask = images_and_mask()
    pred = target + 0.5 * mask + 3.0 * (1 - mask)  # off by 0.5 inside, by 3 outside
    assert float(masked_l2(pred, target, mask)) == pytest.approx(0.25)
    assert float(masked_l2(pred, target, mask.expand_as(target))) == pytest.approx(0.25)
    assert float(masked_l2(target + 0.5, target, 0.5 * mask)) == pytest.approx(0.25 * 0.5)  # mask squared
    # Half the masked pixels off by 0.2, half by 0: L1 0.1, squared error 0.02 (the mean squared, not L1's).
    half = mask.clone()
    half[:, :, :, : half.shape[-1] // 2] = 0
    assert float(masked_l2(target + 0.2 * half, target, mask)) == pytest.approx(0.02)
    assert float(masked_l1(target + 0.2 * half, target, mask)) == pytest.approx(0.1)
    empty = torch.rand_like(target, requires_grad=True)
    loss = masked_l2(empty, target, torch.zeros_like(mask))
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(empty.grad).all()
    with pytest.raises(ValueError, match="mask"):
        masked_l2(target, target, mask[:, :, :8])


# ------------------------------------------------------------------------------------------- eq. 9
@pytest.fixture(scope="module")
def vgg19():
    torch.manual_seed(0)
    return VGGFeatures("vgg19")


def test_perceptual_loss_zero_when_identical_inside_the_mask(vgg19):
    loss = PerceptualLoss(vgg19)
    target, mask = images_and_mask()
    pred = torch.where(mask.bool(), target, torch.rand_like(target))
    assert float(loss(pred, target, mask)) == 0.0
    assert float(loss(torch.rand_like(target), target, mask)) > 0


def test_perceptual_loss_is_the_weighted_sum_of_layer_means(vgg19):
    loss = PerceptualLoss(vgg19)
    assert loss.layers == PAPER_VGG_LAYERS and loss.layer_weights == PAPER_VGG_WEIGHTS
    target, mask = images_and_mask(1)
    pred = torch.rand_like(target)
    with torch.no_grad():
        fp, ft = vgg19(pred * mask, PAPER_VGG_LAYERS), vgg19(target * mask, PAPER_VGG_LAYERS)
        expected = sum(w * (a - b).abs().mean() for w, a, b in zip(PAPER_VGG_WEIGHTS, fp, ft))
        torch.testing.assert_close(loss(pred, target, mask), expected)


def test_perceptual_gradients_reach_pred_only(vgg19):
    loss = PerceptualLoss(vgg19)
    target, mask = images_and_mask(2)
    pred = torch.rand_like(target, requires_grad=True)
    target.requires_grad_(True)
    mask.requires_grad_(True)
    loss(pred, target, mask).backward()
    assert pred.grad is not None and float(pred.grad.abs().sum()) > 0
    assert target.grad is None and mask.grad is None
    assert all(p.grad is None and not p.requires_grad for p in vgg19.parameters())


def test_perceptual_loss_rejects_layers_that_are_not_relus(vgg19):
    with pytest.raises(ValueError, match="ReLU"):
        PerceptualLoss(vgg19, layers=(0, 6), weights=(1, 1))
    with pytest.raises(ValueError, match="one entry per layer"):
        PerceptualLoss(vgg19, layers=(1, 6), weights=(1,))


def test_perceptual_loss_from_optional_weights(tmp_path, vgg19):
    loss, message = perceptual_loss_from(None)
    assert loss is None and message == "perceptual loss off: no --vgg-weights given"
    path = tmp_path / "vgg19.pth"
    torch.save({f"features.{k}": v for k, v in vgg19.features.state_dict().items()}, path)
    loss, message = perceptual_loss_from(path)
    assert isinstance(loss, PerceptualLoss) and message.startswith("perceptual loss on: VGG19")
    assert "relu5_1" in message
    torch.save(VGGFeatures("vgg16", initialize=False).state_dict(), tmp_path / "vgg16.pth")
    with pytest.raises(WeightsFileError, match="VGG16"):
        perceptual_loss_from(tmp_path / "vgg16.pth")


# ------------------------------------------------------------------------------------------- eq. 10
LOGITS_REAL = [-1.5, 0.0, 2.0]
LOGITS_FAKE = [0.5, -3.0, 1.0, 4.0]


def softplus(x):
    return math.log1p(math.exp(x))


def test_gan_losses_match_their_formulas():
    real, fake = torch.tensor(LOGITS_REAL, dtype=torch.float64), torch.tensor(LOGITS_FAKE, dtype=torch.float64)
    g = sum(softplus(-x) for x in LOGITS_FAKE) / len(LOGITS_FAKE)
    d = sum(softplus(x) for x in LOGITS_FAKE) / len(LOGITS_FAKE) + sum(softplus(-x) for x in LOGITS_REAL) / 3
    assert float(generator_adv_loss(fake)) == pytest.approx(g, rel=1e-12)
    assert float(discriminator_adv_loss(real, fake)) == pytest.approx(d, rel=1e-12)
    # The generator loss is -E[g(D(fake))] with the paper's g(x) = -log(1 + exp(-x)).
    paper_g = [-math.log(1 + math.exp(-x)) for x in LOGITS_FAKE]
    assert float(generator_adv_loss(fake)) == pytest.approx(-sum(paper_g) / len(paper_g), rel=1e-12)
    # Large confident logits stay finite (softplus, not log(sigmoid)).
    assert math.isfinite(float(generator_adv_loss(torch.tensor([-200.0]))))
    with pytest.raises(ValueError, match="scalars"):
        discriminator_adv_loss(real.sum(), fake)


def test_r1_of_a_linear_discriminator_is_the_squared_weight_norm():
    torch.manual_seed(0)
    w = torch.randn(3, 4, 4, requires_grad=True)
    x = torch.randn(5, 3, 4, 4, requires_grad=True)
    logits = (x * w).sum(dim=(1, 2, 3))
    r1 = r1_penalty(logits, x)
    torch.testing.assert_close(r1, (w ** 2).sum())
    r1.backward()  # create_graph=True: the penalty backpropagates into D's parameters, d|w|^2/dw = 2w
    torch.testing.assert_close(w.grad, 2 * w.detach())


def test_r1_quadratic_and_conditional_cases():
    torch.manual_seed(1)
    x = torch.randn(4, 2, 3, 3, requires_grad=True)
    c = torch.randn(4, 1, 3, 3, requires_grad=True)
    v = torch.randn(1, 3, 3)
    patch_logits = 0.5 * (x ** 2).sum(dim=1, keepdim=True)  # (B, 1, 3, 3) per-patch logits
    torch.testing.assert_close(r1_penalty(patch_logits, x), (x.detach() ** 2).sum(dim=(1, 2, 3)).mean())
    logits = 0.5 * (x ** 2).sum(dim=(1, 2, 3)) + (c * v).sum(dim=(1, 2, 3))
    expected = (x.detach() ** 2).sum(dim=(1, 2, 3)).mean() + (v ** 2).sum()
    torch.testing.assert_close(r1_penalty(logits, [x, c]), expected)
    with pytest.raises(ValueError, match="require grad"):
        r1_penalty(logits, x.detach())


# ------------------------------------------------------------------------------------------- eq. 11
def test_weights_schedule_and_validation():
    weights = RefineLossWeights()
    assert (weights.l1, weights.vgg, weights.adv, weights.r1_gamma, weights.r1_every) == (1.0, 1.0, 1.0, 10.0, 16)
    assert weights.r1_due(0) and weights.r1_due(32) and not weights.r1_due(1)
    assert weights.r1_scale == 80.0
    assert weights.without_perceptual().vgg == 0.0
    assert not RefineLossWeights(r1_gamma=0.0).r1_due(0)
    ramp = RefineLossWeights(adv=2.0, adv_warmup=4)
    assert [ramp.adv_at(s) for s in range(6)] == pytest.approx([0.5, 1.0, 1.5, 2.0, 2.0, 2.0])
    assert RefineLossWeights(adv=0.5).adv_at(0) == 0.5
    with pytest.raises(ValueError):
        RefineLossWeights(adv_warmup=-1)
    assert all(RefineLossWeights(r1_every=1).r1_due(s) for s in range(3))
    with pytest.raises(ValueError, match="vgg"):
        RefineLossWeights(vgg=-1.0)
    with pytest.raises(ValueError, match="r1_every"):
        RefineLossWeights(r1_every=0)
    with pytest.raises(ValueError, match="l1"):
        RefineLossWeights(l1=float("nan"))


def test_generator_total_with_and_without_the_perceptual_term():
    weights = RefineLossWeights(l1=2.0, vgg=3.0, adv=0.5)
    l1, adv, vgg = torch.tensor(0.1), torch.tensor(0.7), torch.tensor(0.2)
    on = generator_total(l1=l1, adv=adv, vgg=vgg, weights=weights)
    assert set(on) == {"l1", "adv", "vgg", "total"}
    assert float(on["total"]) == pytest.approx(2.0 * 0.1 + 0.5 * 0.7 + 3.0 * 0.2)
    off = generator_total(l1=l1, adv=adv, vgg=None, weights=weights)
    assert set(off) == {"l1", "adv", "total"} and float(off["total"]) == pytest.approx(2.0 * 0.1 + 0.5 * 0.7)


def test_generator_total_adds_feature_matching_only_at_a_positive_weight():
    l1, adv, fm = torch.tensor(0.1), torch.tensor(0.7), torch.tensor(0.3)
    off = generator_total(l1=l1, adv=adv, vgg=None, weights=RefineLossWeights(l1=2.0, adv=0.5), fm=fm)
    assert float(off["fm"]) == pytest.approx(0.3) and float(off["total"]) == pytest.approx(0.2 + 0.35)
    on = generator_total(l1=l1, adv=adv, vgg=None, weights=RefineLossWeights(l1=2.0, adv=0.5, feature_match=4.0),
                         fm=fm)
    assert float(on["total"]) == pytest.approx(0.2 + 0.35 + 4.0 * 0.3)
    assert "fm" not in generator_total(l1=l1, adv=adv, vgg=None, weights=RefineLossWeights())
    assert RefineLossWeights().feature_match == 0.0  # the paper's recipe: no feature matching
    with pytest.raises(ValueError, match="feature_match"):
        RefineLossWeights(feature_match=-1.0)


def test_generator_total_adds_the_squared_error_only_at_a_positive_weight():
    l1, adv, l2 = torch.tensor(0.1), torch.tensor(0.7), torch.tensor(0.02)
    off = generator_total(l1=l1, adv=adv, vgg=None, weights=RefineLossWeights(l1=2.0, adv=0.5), l2=l2)
    assert float(off["l2"]) == pytest.approx(0.02) and float(off["total"]) == pytest.approx(0.2 + 0.35)
    on = generator_total(l1=l1, adv=adv, vgg=None, weights=RefineLossWeights(l1=2.0, adv=0.5, l2=50.0), l2=l2)
    assert float(on["total"]) == pytest.approx(0.2 + 0.35 + 50.0 * 0.02)
    assert "l2" not in generator_total(l1=l1, adv=adv, vgg=None, weights=RefineLossWeights(l2=50.0))
    assert RefineLossWeights().l2 == 0.0  # the paper's recipe: L1 only
    with pytest.raises(ValueError, match="l2"):
        RefineLossWeights(l2=float("nan"))


# ------------------------------------------------------------------------------ feature matching
@pytest.fixture(scope="module")
def discriminator():
    from refu.nets.discriminator import Discriminator, DiscriminatorConfig

    torch.manual_seed(0)
    return Discriminator(DiscriminatorConfig.test())


def test_forward_with_features_gives_the_logits_and_every_block_output(discriminator):
    cfg = discriminator.config
    g = torch.Generator().manual_seed(1)
    image, condition = torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 3, 64, 64, generator=g)
    logits, features = discriminator.forward_with_features(image, condition)
    assert torch.equal(logits, discriminator(image, condition))
    assert [tuple(f.shape) for f in features] == [(2, cfg.widths[k + 1], 64 >> (k + 1), 64 >> (k + 1))
                                                  for k in range(len(cfg.widths) - 1)]
    names = set(discriminator.state_dict())  # no new parameters or buffers: checkpoints are unchanged
    assert all(n.split(".")[0] in ("from_input", "blocks", "conv", "fc", "out") for n in names)


def test_feature_matching_is_zero_for_identical_images_and_positive_otherwise(discriminator):
    g = torch.Generator().manual_seed(2)
    real, condition = torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 3, 64, 64, generator=g)
    real_features = discriminator.forward_with_features(real, condition)[1]
    same = feature_matching_loss(discriminator.forward_with_features(real.clone(), condition)[1], real_features)
    assert float(same.detach()) == 0.0
    fake = (real + 0.1 * torch.randn(real.shape, generator=g)).clamp(0, 1)
    fake_features = discriminator.forward_with_features(fake, condition)[1]
    loss = feature_matching_loss(fake_features, real_features)
    expected = sum((f - r).abs().mean() for f, r in zip(fake_features, real_features)) / len(fake_features)
    assert float(loss.detach()) > 0
    torch.testing.assert_close(loss, expected)
    weighted = feature_matching_loss(fake_features, real_features, layer_weights=[1.0] + [0.0] * 3)
    torch.testing.assert_close(weighted, (fake_features[0] - real_features[0]).abs().mean())
    with pytest.raises(ValueError, match="same length"):
        feature_matching_loss(fake_features[:2], real_features)
    with pytest.raises(ValueError, match="layer_weights"):
        feature_matching_loss(fake_features, real_features, layer_weights=[1.0])


def test_feature_matching_gradients_reach_the_fake_not_the_discriminator_or_the_real(discriminator):
    g = torch.Generator().manual_seed(3)
    real = torch.rand(1, 3, 64, 64, generator=g).requires_grad_(True)
    fake = torch.rand(1, 3, 64, 64, generator=g).requires_grad_(True)  # the generator's output
    condition = torch.rand(1, 3, 64, 64, generator=g)
    discriminator.requires_grad_(False)  # as the trainer's generator step
    try:
        loss = feature_matching_loss(discriminator.forward_with_features(fake, condition)[1],
                                     discriminator.forward_with_features(real, condition)[1])
        loss.backward()
    finally:
        discriminator.requires_grad_(True)
    assert fake.grad is not None and float(fake.grad.abs().sum()) > 0
    assert real.grad is None  # the real branch is detached
    assert all(p.grad is None for p in discriminator.parameters())
