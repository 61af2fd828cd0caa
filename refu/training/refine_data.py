"""The refinement stage's training inputs (paper 3.3.1): :class:`RefineInputs`, the typed views the
refiner learns from (source, ground-truth back view and mask, and the initial field's coarse back view,
warp and rendered mask), :func:`render_inputs` that renders one view's, :class:`BackViewCache` that keeps
them on disk (one float16 safetensors file per view, written atomically), :class:`ConcatViews` that joins
several data folders' views, and :func:`mirror_views`, the left-right mirror augmentation."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from refu.checkpoint import CheckpointError
from refu.configs import Preset
from refu.data.dataset import RefuDataset
from refu.extraction.grid import DEFAULT_BAND, evaluate_coarse_to_fine
from refu.fields import ImplicitField
from refu.refine.warp import BACK, TARGET_VIEWS, render_back_view
from refu.rendering.guided import GUIDE_RESOLUTION, guide_from_grid

CacheRenderer = Literal["guided", "exact"]
"""How the cache's coarse views are rendered: ``guided`` (per view, the initial field's coarse-to-fine
occupancy grid at the guide's resolution, then :func:`refu.rendering.guided.render_rays_guided`, as inference
renders its back view) or ``exact`` (the exact volume renderer on the dilated ground-truth back mask)."""
CACHE_RENDERERS: tuple[str, ...] = ("guided", "exact")
RefineTargets = Literal["back", "back+sides"]
"""The refiner's training targets: the back view alone, or each view's target drawn among back, left, right."""


@dataclass(frozen=True, eq=False)
class RefineInputs:
    """One view's refinement inputs, each ``(C, H, W)``, or a batch's, each ``(B, C, H, W)``, in [0, 1]
    (the warp in grid-sample coordinates)."""

    source: torch.Tensor
    """Source image I_src, 3 channels."""
    target: torch.Tensor
    """Ground-truth back view I_trg, 3 channels."""
    target_mask: torch.Tensor
    """Ground-truth back mask M_trg, 1 channel."""
    coarse: torch.Tensor
    """Coarse back view I'_trg volume-rendered by the initial field, 3 channels."""
    warp: torch.Tensor
    """Warp f from back-view pixels to source-image coordinates, 2 channels (x, y)."""
    rendered_mask: torch.Tensor
    """The initial field's rendered back mask, 1 channel."""

    @classmethod
    def stack(cls, items: Sequence[RefineInputs]) -> RefineInputs:
        """A batch of the views ``items`` (stacked along a new first axis)."""
        return cls(**{k: torch.stack([getattr(it, k) for it in items]) for k in INPUT_KEYS})

    def map(self, fn) -> RefineInputs:
        """These inputs with ``fn`` applied to every tensor."""
        return RefineInputs(**{k: fn(getattr(self, k)) for k in INPUT_KEYS})

    def to(self, device: torch.device | str) -> RefineInputs:
        return self.map(lambda t: t.to(device))

    def __len__(self) -> int:
        """Views in a batch."""
        return int(self.source.shape[0])


INPUT_KEYS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(RefineInputs))
"""The fields of :class:`RefineInputs` (the tensor names of a cache file)."""


@torch.no_grad()
def render_inputs(field: ImplicitField, sample, *, preset: Preset, dilation: int, device: torch.device,
                  renderer: CacheRenderer = "exact") -> RefineInputs:
    """One view's refinement inputs (each ``(C, H, W)`` float32 on the CPU) from a ``refine``-stage
    :class:`~refu.data.dataset.TrainingSample`: the initial field renders I'_trg, the warp and its mask
    from the sample's source view (noise-free). ``renderer="exact"``: the exact volume renderer on the
    ground-truth back mask dilated by ``dilation`` px; ``"guided"``: the field's occupancy grid at
    :data:`~refu.rendering.guided.GUIDE_RESOLUTION`^3 (coarse-to-fine) guides the render of the whole view,
    as inference does (``dilation`` is then unused). A sample with one target view
    (``refu.training.target_views.TargetSample``, e.g. a side view) is rendered from that view, its ground truth
    the target's; any other from the back."""
    if renderer not in CACHE_RENDERERS:
        raise ValueError(f"renderer must be one of {', '.join(CACHE_RENDERERS)}, got {renderer!r}")
    target, truth, truth_mask = BACK, sample.back_image, sample.back_mask
    names = getattr(sample, "target_names", ())
    if len(names) > 1:
        raise ValueError(f"a refinement view has one target, this sample has {len(names)} ({', '.join(names)})")
    if names:
        target, truth, truth_mask = TARGET_VIEWS[names[0]], sample.target_images[0], sample.target_masks[0]
    image, volume = sample.image[None].to(device), sample.body_volume[None].to(device)
    query = field.query_fn(field.encode(image, volume, [sample.source_camera]))
    config = preset.renderer.deterministic()
    if renderer == "guided":
        grid = evaluate_coarse_to_fine(query, resolution=GUIDE_RESOLUTION, band=DEFAULT_BAND)
        view = render_back_view(query, sample.source_camera, target=target, config=config,
                                guide=guide_from_grid(grid))
    else:
        mask = truth_mask[None].to(device)
        footprint = (F.max_pool2d(mask, 2 * dilation + 1, stride=1, padding=dilation) if dilation else mask) > 0.5
        view = render_back_view(query, sample.source_camera, target=target, config=config, footprint=footprint)
    return RefineInputs(source=sample.image, target=truth, target_mask=truth_mask,
                        coarse=view.coarse_back[0].clamp(0, 1).cpu(), warp=view.warp[0].cpu(),
                        rendered_mask=view.mask[0].cpu())


class BackViewCache:
    """``folder/<index>.safetensors``: the refinement inputs of dataset item ``index`` (float16)."""

    def __init__(self, folder: Path, size: int) -> None:
        self.folder = Path(folder)
        self.size = int(size)

    def path(self, index: int) -> Path:
        return self.folder / f"{index:06d}.safetensors"

    def missing(self, indices) -> list[int]:
        return [i for i in indices if not self.path(i).is_file()]

    def write(self, index: int, inputs: RefineInputs) -> None:
        from safetensors.torch import save_file

        self.folder.mkdir(parents=True, exist_ok=True)
        final = self.path(index)
        tmp = final.with_suffix(f".tmp{os.getpid()}")
        save_file({k: getattr(inputs, k).to(torch.float16).contiguous() for k in INPUT_KEYS}, str(tmp))
        os.replace(tmp, final)

    def read(self, index: int) -> RefineInputs:
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            data = load_file(str(self.path(index)))
        except (SafetensorError, OSError) as err:
            raise CheckpointError(f"cached refinement input {self.path(index)} is unreadable ({err}); delete it and "
                                  "rerun with --resume to render it again") from err
        return RefineInputs(**{k: data[k].float() for k in INPUT_KEYS})


class ConcatViews:
    """Several :class:`~refu.data.dataset.RefuDataset` as one list of views: index ``i`` runs through the
    first part's views, then the next part's (so a cache of the first part alone keeps its indices)."""

    def __init__(self, parts: list[RefuDataset]) -> None:
        if not parts:
            raise ValueError("ConcatViews needs at least one dataset")
        self.parts = tuple(parts)
        self.starts = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self) -> int:
        return int(self.starts[-1])

    @property
    def subjects(self) -> tuple:
        return tuple(s for p in self.parts for s in p.subjects)

    def set_epoch(self, epoch: int) -> None:
        for part in self.parts:
            part.set_epoch(epoch)

    def assemble(self, index: int):
        if not 0 <= index < len(self):
            raise IndexError(f"view {index} out of range for {len(self)} views")
        k = int(np.searchsorted(self.starts, index, side="right")) - 1
        return self.parts[k].assemble(index - int(self.starts[k]))


def mirror_views(batch: RefineInputs, flips: torch.Tensor) -> RefineInputs:
    """The views of ``batch`` where ``flips`` ``(B,)`` is True mirrored left-right: every image and mask
    flipped along x, and the warp flipped with its x coordinate negated, so it still points at the same
    (mirrored) source pixel. That is the same subject mirrored through the plane x = 0 seen by mirrored
    cameras, a valid training view (off-mask warp values stay outside [-1, 1]). Returns new inputs
    (``batch`` itself when nothing flips)."""
    if flips.shape != (len(batch),):
        raise ValueError(f"flips must be ({len(batch)},), got {tuple(flips.shape)}")
    if not bool(flips.any()):
        return batch
    out = {}
    pick = flips.view(-1, 1, 1, 1)
    for key in INPUT_KEYS:
        value = getattr(batch, key)
        mirrored = value.flip(-1)
        if key == "warp":
            mirrored = torch.cat([-mirrored[:, :1], mirrored[:, 1:]], dim=1)
        out[key] = torch.where(pick, mirrored, value)
    return RefineInputs(**out)
