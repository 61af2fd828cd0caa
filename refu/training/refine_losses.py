"""Losses of the refinement stage (paper 3.3.1, eq. 8-11) as pure functions, plus the VGG perceptual loss.

Images are sRGB ``(B, 3, H, W)`` in [0, 1]; masks ``(B, 1, H, W)`` in [0, 1] (the ground-truth foreground
M_trg of the target view, soft values allowed). Eq. 8, :func:`masked_l1`, is the L1 distance of the masked
refined and ground-truth images, normalised as a mean over the masked elements (the paper's ``||.||_1``
divided by C * sum(M)), so the term's weight does not depend on how much of the image the person fills
(with a mean over all B*C*H*W elements it was 4-5x weaker on our framing, and the adversarial term
swamped it); an empty mask gives 0, not NaN. Eq. 9,
:class:`PerceptualLoss`, sums w_i * mean|VGG_l_i(I^ M) - VGG_l_i(I M)| over VGG19 Sequential indices
l = [1, 6, 11, 20, 29] (relu1_1 ... relu5_1) with w = [1/32, 1/16, 1/8, 1/4, 1]; it needs user-supplied
ImageNet VGG19 weights, and without them the term is off (:func:`perceptual_loss_from`).

Eq. 10 writes L_adv = E[g(D(G(I, I'_trg, f), I'_trg))] + E[g(-D(I, I'_trg)) + lambda ||grad D(I, I'_trg)||^2]
with g(x) = -log(1 + exp(-x)). Taken literally that mixes the two players and has the wrong sign: with
g = -softplus(-x) the discriminator's objective would be unbounded below. It is StyleGAN2's logistic loss
with g(x) = softplus(x) = log(1 + exp(x)): the discriminator minimises softplus(D(fake)) +
softplus(-D(real)) + (gamma / 2) ||grad_x D(real)||^2 (:func:`discriminator_adv_loss` + :func:`r1_penalty`),
and the generator minimises the non-saturating softplus(-D(fake)) (:func:`generator_adv_loss`), which is
the generator's part of eq. 10 with the paper's g (-E[g(D(fake))]). Eq. 11 (:func:`generator_total`) is
adv * L_adv + vgg * L_vgg + l1 * L_l1 with the weights of
:class:`refu.training.refine_config.RefineLossWeights` (re-exported here), plus our addition,
``feature_match`` * L_fm: pix2pixHD's discriminator feature matching (:func:`feature_matching_loss`), a
perceptual term that needs no downloaded weights (its features are the discriminator's own, trained on the
back views); the paper's recipe has it at 0. And ``l2`` * :func:`masked_l2`, a masked mean squared error
(also ours, at 0 in the paper's recipe): where the back cannot be told from the front, L1 pulls each pixel to
the median of what it could be and a squared error to their mean, the value PSNR scores best.

The paper gives no values for lambda_l1, lambda_vgg and the R1 lambda. Our defaults (l1 = 1, vgg = 1, adv = 1,
R1 gamma = 10 applied lazily every 16 discriminator steps) are those of Pose with Style (AlBahar et al. 2021),
the spatially modulated StyleGAN2 at 512 x 512 whose masked L1 + pix2pixHD VGG loss (the same layers and
weights as eq. 9) + non-saturating loss + R1 the paper's recipe matches; they are our choice, not the
paper's. Its images are in [-1, 1], so its L1 is twice ours on [0, 1] images at the same weight.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from refu.training.refine_config import RefineLossWeights
from refu.nets.vgg import VGGFeatures, layer_names, load_vgg

PAPER_VGG_LAYERS = (1, 6, 11, 20, 29)
"""VGG19 ``features`` indices of eq. 9: relu1_1, relu2_1, relu3_1, relu4_1, relu5_1."""
PAPER_VGG_WEIGHTS = (1 / 32, 1 / 16, 1 / 8, 1 / 4, 1.0)
"""Per-layer weights w of eq. 9."""


def _check_pair(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> None:
    if pred.ndim != 4:
        raise ValueError(f"pred must be (B, C, H, W), got {tuple(pred.shape)}")
    if target.shape != pred.shape:
        raise ValueError(f"target must have pred's shape {tuple(pred.shape)}, got {tuple(target.shape)}")
    b, c, h, w = pred.shape
    if mask.ndim != 4 or mask.shape[0] != b or mask.shape[1] not in (1, c) or mask.shape[2:] != (h, w):
        raise ValueError(f"mask must be ({b}, 1, {h}, {w}) (or ({b}, {c}, {h}, {w})), got {tuple(mask.shape)}")


def _masked_difference(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """``pred * mask - target * mask`` and the masked element count (``C * sum(mask)``, ``sum(mask)`` for a
    per-channel mask; at least 1, so an empty mask gives 0), the shapes checked: what eq. 8 and its squared
    variant share."""
    _check_pair(pred, target, mask)
    count = mask.sum() * (pred.shape[1] if mask.shape[1] == 1 else 1)
    return pred * mask - target * mask, count.clamp_min(1.0)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Eq. 8: ``sum |pred * mask - target * mask|`` divided by the masked element count
    ``C * sum(mask)`` (``sum(mask)`` for a per-channel mask); scalar.

    ``pred``, ``target``: ``(B, C, H, W)``; ``mask``: ``(B, 1, H, W)`` (or ``(B, C, H, W)``) in [0, 1].
    Pixels outside the mask contribute 0; an empty mask gives 0. Gradients reach every input that
    requires them (the caller passes the ground-truth target and mask)."""
    difference, count = _masked_difference(pred, target, mask)
    return torch.abs(difference).sum() / count


def masked_l2(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """:func:`masked_l1` with squared differences: ``sum (pred * mask - target * mask)^2`` over the masked
    element count (our addition, ``RefineLossWeights.l2``); scalar, 0 for an empty mask. With a soft mask a
    pixel's error is weighted by the mask's square, as eq. 8 weights it by the mask."""
    difference, count = _masked_difference(pred, target, mask)
    return torch.square(difference).sum() / count


class PerceptualLoss(nn.Module):
    """Eq. 9: ``sum_i w_i * mean|VGG_l_i(pred * mask) - VGG_l_i(target * mask)|`` (a mean absolute
    difference per layer, over batch, channels and positions), a scalar.

    Holds a frozen :class:`VGGFeatures` (VGG19 for the paper's layers). ``layers`` must be ReLU outputs
    of that network. The target and the mask are constants: the target branch runs without autograd
    (half the memory) and the mask is detached, so gradients flow to ``pred`` only."""

    def __init__(self, vgg: VGGFeatures, *, layers: Sequence[int] = PAPER_VGG_LAYERS,
                 weights: Sequence[float] = PAPER_VGG_WEIGHTS):
        super().__init__()
        layers = vgg.check_layers(layers)
        if len(weights) != len(layers):
            raise ValueError(f"weights must have one entry per layer ({len(layers)}), got {len(weights)}")
        not_relu = [i for i in layers if i not in vgg.relu_indices()]
        if not_relu:
            names = layer_names(vgg.arch)
            raise ValueError(f"layers must be ReLU outputs of {vgg.arch}; {[(i, names[i]) for i in not_relu]} are not")
        vgg.requires_grad_(False)
        self.vgg = vgg
        self.layers = layers
        self.layer_weights = tuple(float(w) for w in weights)

    def forward(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``pred``, ``target``: ``(B, 3, H, W)`` sRGB in [0, 1]; ``mask``: ``(B, 1, H, W)`` in [0, 1]."""
        _check_pair(pred, target, mask)
        mask = mask.detach()
        with torch.no_grad():
            target_features = self.vgg(target * mask, self.layers)
        pred_features = self.vgg(pred * mask, self.layers)
        total = pred.new_zeros(())
        for weight, p, t in zip(self.layer_weights, pred_features, target_features):
            total = total + weight * F.l1_loss(p, t)
        return total


def perceptual_loss_from(vgg_weights: str | os.PathLike | None, *, layers: Sequence[int] = PAPER_VGG_LAYERS,
                         weights: Sequence[float] = PAPER_VGG_WEIGHTS) -> tuple[PerceptualLoss | None, str]:
    """The perceptual loss built on the VGG19 file ``vgg_weights`` (a torchvision ``vgg19()`` state dict,
    see :func:`refu.nets.vgg.load_vgg`) and a message for the trainer to print and record. ``None`` gives
    ``(None, "perceptual loss off: no --vgg-weights given")``: the term is then off (weight treated as 0).
    A path that is given but wrong raises :class:`refu.nets.vgg.WeightsFileError` rather than turning the
    term off silently."""
    if vgg_weights is None:
        return None, "perceptual loss off: no --vgg-weights given"
    loss = PerceptualLoss(load_vgg(vgg_weights, "vgg19"), layers=layers, weights=weights)
    names = layer_names("vgg19")
    return loss, f"perceptual loss on: VGG19 from {vgg_weights}, layers {[names[i] for i in loss.layers]}"


def generator_adv_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """Non-saturating generator loss ``mean(softplus(-D(fake)))`` = -mean(log sigmoid(D(fake))); scalar.
    ``fake_logits``: ``(B,)``, ``(B, 1)`` or per-patch ``(B, 1, h, w)`` raw discriminator outputs."""
    return F.softplus(-fake_logits).mean()


def discriminator_adv_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """Logistic discriminator loss ``mean(softplus(D(fake))) + mean(softplus(-D(real)))``; scalar (each
    mean over its own logits, shapes as in :func:`generator_adv_loss`). Call with the fakes detached."""
    if real_logits.ndim == 0 or fake_logits.ndim == 0:
        raise ValueError("real_logits and fake_logits must be per-sample logits (B, ...), not scalars")
    return F.softplus(fake_logits).mean() + F.softplus(-real_logits).mean()


def r1_penalty(real_logits: torch.Tensor, real_inputs: torch.Tensor | Sequence[torch.Tensor]) -> torch.Tensor:
    """R1 (Mescheder et al. 2018): mean over the batch of ``||grad_x D(x)||^2`` at the real samples; scalar.

    ``real_logits``: D's outputs ``(B, ...)`` on the reals (summed over any patch dimensions before the
    gradient); ``real_inputs``: the tensor(s) ``(B, ...)`` D was applied to, which must require grad; the
    squared norms of all of them add up per sample. Pass the real image only to regularise D on the data
    (Pose with Style and StyleGAN2 do), or the image and the condition for the pair of eq. 10. The graph is
    kept (``create_graph=True``) so the result can be backpropagated into D. The weighting is the caller's:
    ``RefineLossWeights.r1_scale * r1_penalty(...)`` on the steps where ``r1_due`` holds."""
    inputs = [real_inputs] if isinstance(real_inputs, torch.Tensor) else list(real_inputs)
    if not inputs:
        raise ValueError("real_inputs must hold at least one tensor")
    batch = real_logits.shape[0] if real_logits.ndim else None
    for k, x in enumerate(inputs):
        if not x.requires_grad:
            raise ValueError(f"real_inputs[{k}] must require grad (call .requires_grad_(True) before D)")
        if batch is None or x.shape[0] != batch:
            raise ValueError(f"real_inputs[{k}] {tuple(x.shape)} and real_logits {tuple(real_logits.shape)} "
                             "must share the batch dimension")
    grads = torch.autograd.grad(real_logits.sum(), inputs, create_graph=True)
    squared = sum(g.pow(2).reshape(batch, -1).sum(dim=1) for g in grads)
    return squared.mean()


def feature_matching_loss(fake_features: Sequence[torch.Tensor], real_features: Sequence[torch.Tensor], *,
                          layer_weights: Sequence[float] | None = None) -> torch.Tensor:
    """pix2pixHD's discriminator feature matching (Wang et al. 2018, eq. 4): ``sum_i w_i *
    mean|D_i(fake) - D_i(real)|``, a scalar, over the discriminator's intermediate feature maps ``D_i``
    (:meth:`refu.nets.discriminator.Discriminator.forward_with_features`; each mean over batch, channels and
    positions). ``layer_weights`` default to ``1 / len(features)`` each, so the term is the mean over the
    layers; pix2pixHD weighs each of its n_layers + 1 maps by 4 / (n_layers + 1) (1 for its default 4 maps,
    a sum) and each of its num_D discriminators by 1 / num_D, then the whole by lambda_FM = 10. Its images
    are in [-1, 1] as our discriminator's inputs are (it maps [0, 1] itself). The real features are detached:
    gradients reach the fake branch only (and through it the generator; the caller freezes D's parameters
    as for the adversarial term). 0 for identical features."""
    fake_features, real_features = list(fake_features), list(real_features)
    if not fake_features or len(fake_features) != len(real_features):
        raise ValueError(f"fake_features and real_features must be non-empty lists of the same length, got "
                         f"{len(fake_features)} and {len(real_features)}")
    if layer_weights is None:
        layer_weights = [1.0 / len(fake_features)] * len(fake_features)
    if len(layer_weights) != len(fake_features):
        raise ValueError(f"layer_weights must have one entry per feature map ({len(fake_features)}), "
                         f"got {len(layer_weights)}")
    total = fake_features[0].new_zeros((), dtype=torch.float32)
    for k, (weight, fake, real) in enumerate(zip(layer_weights, fake_features, real_features)):
        if fake.shape != real.shape:
            raise ValueError(f"feature map {k}: fake {tuple(fake.shape)} and real {tuple(real.shape)} differ")
        total = total + float(weight) * F.l1_loss(fake.float(), real.detach().float())
    return total


def generator_total(*, l1: torch.Tensor, adv: torch.Tensor, vgg: torch.Tensor | None,
                    weights: RefineLossWeights, adv_weight: float | None = None,
                    fm: torch.Tensor | None = None, l2: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Eq. 11 plus feature matching: the terms by name plus ``total`` = adv * L_adv + vgg * L_vgg + l1 * L_l1
    + feature_match * L_fm (all scalars); ``adv_weight`` replaces ``weights.adv`` (the trainer passes
    :meth:`RefineLossWeights.adv_at` of its step). ``vgg`` is None when the perceptual loss is off; the term is
    then absent and its weight counts as 0. ``fm`` (:func:`feature_matching_loss`) is None when not computed;
    given, it is reported, and it joins the total when ``weights.feature_match`` > 0; ``l2``
    (:func:`masked_l2`) likewise, joining it when ``weights.l2`` > 0."""
    terms = {"l1": l1, "adv": adv}
    total = weights.l1 * l1 + (weights.adv if adv_weight is None else adv_weight) * adv
    if vgg is not None:
        terms["vgg"] = vgg
        total = total + weights.vgg * vgg
    if fm is not None:
        terms["fm"] = fm
        if weights.feature_match > 0:
            total = total + weights.feature_match * fm
    if l2 is not None:
        terms["l2"] = l2
        if weights.l2 > 0:
            total = total + weights.l2 * l2
    return {**terms, "total": total}
