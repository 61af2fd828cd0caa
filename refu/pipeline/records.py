"""The records of the pipeline's stages: each stage's typed, immutable result, and the
:class:`Reconstruction` that keeps them all.

Chain (``refu.pipeline.stages`` computes each record from the ones before it)::

    FramedInputs -> PosedBody -> initial FieldQuery -> BackView -> RefinedBack -> fusion FieldQuery -> Surfaces

The 4-view variant (supplementary C.2) adds a :class:`TargetViewRecord` (coarse view and refinement) per side
view (``Reconstruction.side_views``); ``Reconstruction.target_views`` lists every target view, back first.

``BackView`` is ``refu.refine.warp``'s record and a field stage's record is the ``refu.fields.FieldQuery`` (the
field bound to its encoded condition); the surfaces' owner is ``refu.extraction.surfaces.Surfaces``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np
import torch

from refu.body.model import BodyMesh, BodyParams
from refu.cameras import Camera
from refu.extraction.mesh import ExtractedMesh
from refu.extraction.surfaces import Surfaces
from refu.fields import FieldQuery
from refu.refine.warp import BackView

if TYPE_CHECKING:  # the inputs package (OpenCV, MediaPipe) loads only when a file or array is framed
    from refu.inputs.body_fit import KeypointTargets
    from refu.inputs.framing import FramedInput
    from refu.inputs.photo import PhotoPerson


class ReconstructionError(ValueError):
    """A reconstruction could not run on these inputs (the message says what to change)."""


@dataclass(frozen=True, eq=False)
class FramedInputs:
    """Stage 1: the source view as the networks see it, and what the body fit needs of the photo later."""

    image: torch.Tensor
    """(3, S, S) the framed source image, sRGB [0, 1]."""
    mask: torch.Tensor
    """(1, S, S) its foreground mask in {0, 1}."""
    camera: Camera
    """The source camera (yaw 0) at resolution S."""
    mask_source: str
    """Where the mask came from: ``file``, ``array``, ``alpha``, ``segmentation:mediapipe``,
    ``segmentation:plain``, ``segmentation:grabcut``, or ``given`` (a framed tensor's mask)."""
    notes: tuple[str, ...] = ()
    """What framing did that a user should know (mask source, downscaling)."""
    framing: FramedInput | None = None
    """Maps the input image to ``image`` and back; None for inputs given already framed."""
    person: PhotoPerson | None = None
    """The person MediaPipe found for the mask, if it did."""
    mediapipe_tried: bool = False
    """Whether MediaPipe already ran on this image (found nobody when ``person`` is None)."""
    detect_rgb: Callable[[], np.ndarray] | None = None
    """Makes the (H, W, 3) float sRGB image a keypoint detection would run on (pixels ``to_uv`` maps); called
    only when a detection runs (compositing a large RGBA input costs)."""
    to_uv: Callable[[np.ndarray], np.ndarray] | None = None
    """(N, 2) pixels of ``detect_rgb`` -> (N, 2) normalised coordinates of the framed source view."""


@dataclass(frozen=True, eq=False)
class PosedBody:
    """Stage 2: the body prior, posed and voxelised in the world box."""

    params: BodyParams | None
    """The body used (after optimisation when it was estimated); None when a posed mesh was given."""
    mesh: BodyMesh
    """``params`` posed, in the world box."""
    volume: torch.Tensor
    """(1, D, D, D) V_O of ``mesh``."""
    estimated: BodyParams | None = None
    """The body before optimisation: the estimator's, or the given one when ``ReconstructOptions.refit_body``
    fitted from it (None when no fit started from an estimate or a refit)."""
    keypoints: KeypointTargets | None = None
    """MediaPipe's keypoints (framed source view) the body fit used, or None."""
    notes: tuple[str, ...] = ()
    """What the body stage did that a user should know (estimate, fit, SMPL model)."""
    fit_energy: Mapping[str, float] | None = None
    """The body fit's energy terms (unweighted, named as in ``refu.inputs.body_fit``) and their weighted
    ``total`` at the step it kept; None when no fit ran."""

    def __post_init__(self) -> None:
        if self.fit_energy is not None:  # read-only: the record is shared by threads (the viewer)
            object.__setattr__(self, "fit_energy", MappingProxyType({str(k): float(v)
                                                                      for k, v in self.fit_energy.items()}))


@dataclass(frozen=True, eq=False)
class RefinedBack:
    """Stage 5: the refinement generator's back view I^_trg over the background (rendered mask)."""

    image: torch.Tensor
    """(3, S, S) sRGB [0, 1]."""


@dataclass(frozen=True, eq=False)
class TargetViewRecord:
    """One target view of a reconstruction: the initial field rendered from it and its refinement (the 4-view
    variant, supplementary C.2, has three: back, left and right)."""

    name: str
    """``back``, ``left`` or ``right`` (``refu.refine.warp.TARGET_NAMES``)."""
    coarse: BackView
    """The coarse view I'_trg, its alpha and mask, the warp f and depth, from this view's camera (batch of 1)."""
    refined: RefinedBack | None
    """The refinement generator's view, or None (no refine stage in the checkpoint)."""

    @property
    def camera(self) -> Camera:
        """This view's camera at the rendered resolution."""
        return self.coarse.camera[0]


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """Every stage's record of one reconstruction (absent stages are None and named in ``missing``).

    Read the records: the framed image is ``inputs.image``, the body ``posed.params``, the refined back view
    ``refined.image``, the grids ``surfaces.grids``; a mesh at another threshold is :meth:`mesh`."""

    inputs: FramedInputs
    """Stage 1: framed image, mask, source camera."""
    posed: PosedBody
    """Stage 2: the body, posed and voxelised."""
    initial_field: FieldQuery
    """Stage 3: the initial field, queryable at world points ``(1, N, 3)``."""
    back_view: BackView
    """Stage 4: coarse back view, its alpha and mask, the warp f, depth (batch of 1)."""
    refined: RefinedBack | None
    """Stage 5: the refined back view, or None (no refine stage in the checkpoint)."""
    fusion_field: FieldQuery | None
    """Stage 6: the fusion field, or None."""
    surfaces: Surfaces
    """Stage 7: the owner of grids and meshes; ``surfaces.mesh(name, tau)`` gives any mesh at any tau."""
    meshes: Mapping[str, ExtractedMesh]
    """Meshes by name ("initial", "refined", "fused") at ``threshold``, as the reconstruction made them."""
    threshold: float = 0.5
    """The occupancy threshold of ``meshes``."""
    timings: Mapping[str, float] = field(default_factory=dict)
    """Seconds per stage run."""
    missing: tuple[str, ...] = ()
    """What could not be produced, each with its reason."""
    notes: tuple[str, ...] = ()
    """What the reconstruction did that a user should know (mask source, substitutions...)."""
    side_views: tuple[TargetViewRecord, ...] = ()
    """The 4-view variant's side views (left, right), each coarse and refined; empty in the 2-view default (the
    back view is ``back_view`` and ``refined``)."""

    def __post_init__(self) -> None:
        # Read-only views: the record is a stage result, not a cache (``surfaces`` answers other thresholds).
        object.__setattr__(self, "meshes", MappingProxyType(dict(self.meshes)))
        object.__setattr__(self, "timings", MappingProxyType(dict(self.timings)))

    @property
    def target_views(self) -> tuple[TargetViewRecord, ...]:
        """Every target view in the fusion field's order: the back view, then the side views (if any)."""
        return (TargetViewRecord(name="back", coarse=self.back_view, refined=self.refined), *self.side_views)

    def mesh(self, name: str, threshold: float) -> ExtractedMesh:
        """The mesh ``name`` at ``threshold``: ``surfaces.mesh`` (by the field-query route unless a cached volume
        was attached there), whose error for a mesh this reconstruction lacks also says why it is missing."""
        try:
            return self.surfaces.mesh(name, threshold)
        except KeyError as err:
            raise ReconstructionError(f"{err.args[0]} ({'; '.join(self.missing) or 'nothing missing'})") from err


def gamma_rgb(mesh_name: str, gamma: np.ndarray) -> np.ndarray:
    """Per-vertex gammas as the paper's Fig. C colours (V, 3): red = predicted colour, green = source
    image, blue = back view. ``gamma`` is (V, 1) (initial: the source weight), (V, 3) (fused) or, for the
    4-view variant, (V, T + 2) (source, T target views, predicted): blue is then the target views' summed
    weight."""
    g = np.asarray(gamma, dtype=np.float32)
    if g.ndim != 2 or not (g.shape[1] == 1 or g.shape[1] >= 3):
        raise ValueError(f"gamma must be (V, 1), (V, 3) or (V, T + 2), got {g.shape}")
    if g.shape[1] == 1:
        return np.concatenate([1.0 - g, g, np.zeros_like(g)], axis=1)
    if g.shape[1] == 3:
        return np.stack([g[:, 2], g[:, 0], g[:, 1]], axis=1)
    return np.stack([g[:, -1], g[:, 0], g[:, 1:-1].sum(1)], axis=1)
