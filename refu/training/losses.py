"""Losses of the initial stage (paper eq. 4 and 6), as pure functions of field and renderer outputs.

L_R = mean |alpha - alpha*|^2 over occupancy points + mean |c - c*|_1 over colour points, the colour term
applied to the predicted colour c and to the gamma-composited c'. L_vol = mean |c_r - c*_r|_1 over rays
volume-rendered with alpha as the occupancy (eq. 5), again on c and c'. The L1 "norm" is averaged over
the three channels (a per-pixel mean absolute error), which only rescales the paper's sum by 1/3.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from refu.fields import FieldOutputs


TERMS = ("occupancy", "color", "color_composited", "volume", "volume_composited")
"""Names of the initial stage's loss terms (the keys of the weights mapping)."""


def occupancy_loss(alpha: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error between predicted and labelled occupancy, both ``(B, N)``."""
    return torch.mean((alpha - target) ** 2)


def l1_color_loss(rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over points/rays and channels, ``(..., 3)`` each."""
    return torch.mean(torch.abs(rgb - target))


def initial_losses(occupancy: FieldOutputs, occupancy_target: torch.Tensor, color: FieldOutputs,
                   color_target: torch.Tensor, rendered: dict[str, torch.Tensor] | None,
                   ray_target: torch.Tensor | None, weights: Mapping[str, float]) -> dict[str, torch.Tensor]:
    """All terms by name plus ``total`` (the weighted sum). ``weights`` maps each name of TERMS to its
    weight; ``rendered`` maps "rgb"/"rgb_composited" to ``(B, R, 3)`` volume-rendered colours (None
    when the volume loss is off)."""
    terms = {
        "occupancy": occupancy_loss(occupancy.alpha, occupancy_target),
        "color": l1_color_loss(color.rgb, color_target),
        "color_composited": l1_color_loss(color.rgb_composited, color_target),
    }
    if rendered is not None and ray_target is not None:
        terms["volume"] = l1_color_loss(rendered["rgb"], ray_target)
        terms["volume_composited"] = l1_color_loss(rendered["rgb_composited"], ray_target)
    total = sum(weights[name] * value for name, value in terms.items())
    return {**terms, "total": total}
