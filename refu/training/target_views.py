"""Ground-truth target views beyond the back view, for the 4-view variant (supplementary C.2): the fusion
stage trained on the back, left and right views, and the refiner trained on side views as well as backs.

A :class:`TargetViewDataset` is a :class:`~refu.data.dataset.RefuDataset` (same items, same draws: the item's
source view, points, rays and back view are the parent's, bit for bit) whose items also carry ground-truth
target views, rendered as the dataset renders its back view: in the world frame at the source yaw theta plus
the target's yaw (``refu.refine.warp.TARGET_VIEWS``: back + 180, left + 90, right + 270), the same pitch,
camera model, distance and resolution, so in the source-canonical frame each is ``Camera(yaw=+180 | +90 |
+270, pitch)``. Two modes: every item carries the same list of targets (``draw=False``, the 4-view fusion
stage: back, left, right), or each item carries ONE target drawn from the list (``draw=True``, the refiner:
:meth:`TargetViewDataset.target_names_for`, from ``default_rng([seed, epoch, index, 2])``, apart from the
item's other generators so the draw never moves them). The back view is the parent's own render.

:class:`TargetSample` / :class:`TargetBatch` extend the training sample and batch with the target views;
:func:`collate_targets` stacks them and :func:`make_target_loader` is the DataLoader the trainers use then
(``refu.training.loader.make_loader`` with this collate function). :func:`preset_with_views` gives a preset
whose fusion field takes 2 or 4 views (what ``--views`` selects).

:func:`expand_fusion_state` turns a 2-view fusion field's weights into a 4-view field's that answers as the
2-view one does (the side views' features enter with zero weight, their gammas start at ~e^-30 of the
others'): a 4-view run started ``--from`` a checkpoint with a trained 2-view fusion stage starts from that
field's answers (the shared target encoder is already trained on back views), and
``benchmarks/bench_fourview.py`` times the 4-view pipeline on the trained 2-view surface.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from refu.cameras import Camera
from refu.configs import Preset
from refu.fields import FieldConfig
from refu.data.dataset import RefuDataset, TrainingBatch, TrainingSample, collate
from refu.refine.warp import TARGET_NAMES, TARGET_VIEWS

DRAW_SALT = 2
"""Last entry of the generator seed of an item's target draw (the appearance generator uses 1)."""


def preset_with_views(preset: Preset, views: int) -> Preset:
    """``preset`` with a fusion field fusing ``views`` views: 2 (source and back, the default) or 4 (source,
    back, left, right): ``field.target_views`` = ``views - 1``, saved with the preset like its other fields."""
    if views not in (2, 4) or isinstance(views, bool):
        raise ValueError(f"views must be 2 (source and back) or 4 (source, back, left, right), got {views!r}")
    if preset.field.target_views == views - 1:
        return preset
    return replace(preset, field=replace(preset.field, target_views=views - 1))


SIDE_GAMMA_LOGIT = -30.0
"""Bias of the side views' gamma logits in :func:`expand_fusion_state` (their softmax weight ~1e-13 of the others')."""


def expand_fusion_state(state: Mapping[str, torch.Tensor], two: FieldConfig, four: FieldConfig
                        ) -> dict[str, torch.Tensor]:
    """The weights of fusion field ``four`` (T target views) that answer as the 1-target fusion field ``two``
    with weights ``state``: encoders copied (the target encoder is shared), G's input columns of the added
    views' features zero (in every layer the input is fed to), G's output rows of their gammas zero with
    bias :data:`SIDE_GAMMA_LOGIT`. ``alpha``, ``rgb`` and c' are then the 2-view field's up to float rounding
    (measured ~1e-7 in float32; the side views' gammas ~1e-14). ``two`` and ``four`` must be the same
    architecture but for ``target_views``."""
    if two.stage != "fusion" or four.stage != "fusion" or two.num_targets != 1:
        raise ValueError("expand_fusion_state takes a 1-target (2-view) fusion config and a fusion config")
    if replace(four, target_views=1) != two:
        raise ValueError("the two fusion configs differ in more than target_views")
    C, T, hidden = two.hourglass.out_channels, four.num_targets, two.mlp_hidden
    x_old = list(range(two.mlp.in_features))
    x_map = x_old[:2 * C] + [-1] * ((T - 1) * C) + x_old[2 * C:]  # new input column -> old one (-1: none)
    out = {k: v.clone() for k, v in state.items() if not k.startswith("mlp.")}

    def columns(old: torch.Tensor, mapping: list[int]) -> torch.Tensor:
        new = old.new_zeros(old.shape[0], len(mapping))
        keep = [i for i, j in enumerate(mapping) if j >= 0]
        new[:, keep] = old[:, [mapping[i] for i in keep]]
        return new

    for k in range(len(hidden)):
        mapping = x_map if k == 0 else list(range(hidden[k - 1])) + [j + hidden[k - 1] if j >= 0 else -1 for j in x_map]
        out[f"mlp.hidden.{k}.weight"] = columns(state[f"mlp.hidden.{k}.weight"], mapping)
        out[f"mlp.hidden.{k}.bias"] = state[f"mlp.hidden.{k}.bias"].clone()
    rows = list(range(6)) + [-1] * (T - 1) + [6]  # [alpha, rgb, g_source, g_back, (g_sides), g_predicted]
    weight, bias = state["mlp.head.weight"], state["mlp.head.bias"]
    out["mlp.head.weight"] = torch.stack([weight[j] if j >= 0 else torch.zeros_like(weight[0]) for j in rows])
    out["mlp.head.bias"] = torch.stack([bias[j] if j >= 0 else bias.new_tensor(SIDE_GAMMA_LOGIT) for j in rows])
    return out


@dataclass(frozen=True, eq=False)
class TargetSample(TrainingSample):
    """A training sample with T ground-truth target views (canonical cameras, see the module docstring)."""

    target_names: tuple[str, ...] = ()
    """The targets, in order (``back``, ``left``, ``right``)."""
    target_cameras: tuple[Camera, ...] = ()
    """Canonical camera of each target (T)."""
    target_images: torch.Tensor | None = None
    """(T, 3, H, W) float32 ground-truth target views, sRGB [0, 1]."""
    target_masks: torch.Tensor | None = None
    """(T, 1, H, W) float32 their silhouettes."""

    def __post_init__(self) -> None:
        super().__post_init__()
        T, (h, w) = len(self.target_names), self.image.shape[-2:]
        if len(self.target_cameras) != T:
            raise ValueError(f"target_cameras must hold {T} cameras (one per target), got {len(self.target_cameras)}")
        for name, value, channels in (("target_images", self.target_images, 3), ("target_masks", self.target_masks, 1)):
            if value is None or tuple(value.shape) != (T, channels, h, w):
                shape = None if value is None else tuple(value.shape)
                raise ValueError(f"{name} must have shape {(T, channels, h, w)}, got {shape}")


@dataclass(frozen=True, eq=False)
class TargetBatch(TrainingBatch):
    """B stacked :class:`TargetSample` s: the training batch plus ``target_images (B, T, 3, H, W)``,
    ``target_masks (B, T, 1, H, W)`` and the cameras per target view, each per subject (what
    ``ImplicitField.encode`` takes as ``back_camera`` for T views)."""

    target_names: tuple[tuple[str, ...], ...] = ()
    """Per subject, its targets in order."""
    target_cameras: tuple[tuple[Camera, ...], ...] = ()
    """Per target view (T), the camera of each subject (B)."""
    target_images: torch.Tensor | None = None
    target_masks: torch.Tensor | None = None


def collate_targets(samples: Sequence[TargetSample]) -> TargetBatch:
    """Stack :class:`TargetSample` s (equal target counts) into a :class:`TargetBatch`."""
    if not all(isinstance(s, TargetSample) for s in samples):
        raise TypeError("collate_targets takes TargetSample objects (from TargetViewDataset)")
    counts = {len(s.target_names) for s in samples}
    if len(counts) != 1:
        raise ValueError(f"samples disagree on the number of target views: {sorted(counts)}")
    base = collate(samples)
    T = counts.pop()
    return TargetBatch(**{f.name: getattr(base, f.name) for f in dataclasses.fields(TrainingBatch)},
                       target_names=tuple(s.target_names for s in samples),
                       target_cameras=tuple(tuple(s.target_cameras[t] for s in samples) for t in range(T)),
                       target_images=torch.stack([s.target_images for s in samples]),
                       target_masks=torch.stack([s.target_masks for s in samples]))


def _one_thread(worker_id: int) -> None:
    """One torch thread per worker, as ``refu.training.loader``'s workers."""
    torch.set_num_threads(1)


def make_target_loader(dataset: TargetViewDataset, batches: Sequence[Sequence[int]], *, workers: int,
                       device: torch.device | str) -> torch.utils.data.DataLoader:
    """``refu.training.loader.make_loader`` for a :class:`TargetViewDataset` (batches collated with the
    target views)."""
    pin = torch.device(device).type == "cuda" and torch.cuda.is_available()
    extra = {"prefetch_factor": 4} if workers > 0 else {}
    return torch.utils.data.DataLoader(dataset, batch_sampler=[list(b) for b in batches], collate_fn=collate_targets,
                                       num_workers=int(workers), pin_memory=pin, worker_init_fn=_one_thread, **extra)


class TargetViewDataset(RefuDataset):
    """A :class:`RefuDataset` of a stage with back views (refine, fusion) whose items also carry target views.

    ``targets``: names among ``back``, ``left``, ``right`` (``refu.refine.warp.TARGET_NAMES``); ``draw``: one
    of them per item instead of all of them. Other arguments as :class:`RefuDataset`."""

    def __init__(self, root, *, targets: Sequence[str] = TARGET_NAMES, draw: bool = False, **kwargs) -> None:
        super().__init__(root, **kwargs)
        targets = tuple(targets)
        unknown = [t for t in targets if t not in TARGET_VIEWS]
        if not targets or unknown or len(set(targets)) != len(targets):
            raise ValueError(f"targets must be distinct names among {', '.join(TARGET_NAMES)}, got {targets}")
        if not self.config.has_back:
            raise ValueError(f"target views need a stage with back views (refine or fusion), got "
                             f"{self.config.stage!r}")
        self.targets = targets
        self.draw = bool(draw)

    def target_names_for(self, index: int) -> tuple[str, ...]:
        """The targets of item ``index`` in the current epoch: all of ``targets``, or one drawn from them."""
        if not self.draw:
            return self.targets
        rng = np.random.default_rng([self.seed, self.epoch, int(index), DRAW_SALT])
        return (self.targets[int(rng.integers(0, len(self.targets)))],)

    def assemble(self, index: int, *, timings: dict[str, float] | None = None) -> TargetSample:
        """The parent's item ``index`` with its target views (back: the parent's own back view)."""
        sample = super().assemble(index, timings=timings)
        theta, pitch = float(sample.source_yaw), float(sample.pitch)
        entry = self._subject(int(sample.subject_index))
        names = self.target_names_for(index)
        cameras, images, masks = [], [], []
        for name in names:
            if name == "back":
                cameras.append(sample.back_camera)
                images.append(sample.back_image)
                masks.append(sample.back_mask)
                continue
            yaw = TARGET_VIEWS[name].yaw
            view = self._view(entry, theta + yaw, pitch)
            cameras.append(replace(self.config.camera, yaw=yaw, pitch=pitch))
            images.append(torch.from_numpy(np.ascontiguousarray(view.rgb.transpose(2, 0, 1), dtype=np.float32)))
            masks.append(torch.from_numpy(np.ascontiguousarray(view.mask[None], dtype=np.float32)))
        fields = {f.name: getattr(sample, f.name) for f in dataclasses.fields(TrainingSample)}
        return TargetSample(**fields, target_names=names, target_cameras=tuple(cameras),
                            target_images=torch.stack(images), target_masks=torch.stack(masks))
