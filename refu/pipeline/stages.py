"""The pipeline's stages as functions from the records before them to their own (``refu.pipeline.records``),
so any stage re-runs from kept results (inference only: those that run networks do so under
``torch.no_grad``). The body stage, which has several sources, is
``refu.pipeline.body``; ``Reconstructor`` (``refu.pipeline.reconstructor``) composes them.

    frame_inputs    image, mask                        -> FramedInputs
    (body)          FramedInputs, body                 -> PosedBody
    encode_initial  FramedInputs, PosedBody            -> FieldQuery (initial)
    initial_grid    FieldQuery (initial), GridSettings -> OccupancyGrid (guides the back view, kept by the surfaces)
    render_back     FieldQuery (initial), OccupancyGrid -> BackView
    refine_back     FramedInputs, BackView             -> RefinedBack
    encode_fusion   FramedInputs, PosedBody, BackView, RefinedBack | None -> FieldQuery (fusion)
    build_surfaces  the fields, FramedInputs, BackView, RefinedBack | None -> Surfaces

The 4-view variant (supplementary C.2) runs ``render_back`` and ``refine_back`` once more per side view
(``target=`` the left or right camera, ``refu.refine.warp.TARGET_VIEWS``) and passes the side views'
:class:`TargetViewRecord` s to ``encode_fusion`` and ``build_surfaces`` (``sides=``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from refu.cameras import Camera
from refu.extraction.grid import DEFAULT_BAND, OccupancyGrid, evaluate_coarse_to_fine
from refu.extraction.mesh import ExtractedMesh
from refu.extraction.surfaces import Surfaces, reconstruction_rules
from refu.fields import FieldQuery, ImplicitField
from refu.pipeline.records import FramedInputs, PosedBody, ReconstructionError, RefinedBack, TargetViewRecord
from refu.refine.generator import RefineGenerator, composite_refined, refine_mirror_averaged
from refu.refine.warp import BACK, BackView, TargetView, estimate_footprint, render_back_view
from refu.rendering.guided import guide_from_grid
from refu.rendering.volume import VolumeRendererConfig


def frame_inputs(image: Any, mask: Any, *, camera: Camera, background: tuple[float, float, float],
                 segmentation: Literal["auto", "mediapipe", "colour"] = "auto") -> FramedInputs:
    """Stage 1: decode and check ``image`` (a file, an array, or an already framed ``(3, S, S)`` tensor with its
    mask), find the mask (``refu.inputs.mask``) and frame the person as the training renders are framed, on
    ``background``, for ``camera`` (the source camera at resolution S). A partial body is a note; an image with no
    mask and no transparency in which MediaPipe finds no one is a :class:`ReconstructionError`."""
    from refu.inputs.framing import frame_person, pixels_to_uv, training_framing

    S = camera.resolution
    if isinstance(image, torch.Tensor):
        return _framed_tensor(image, mask, camera)
    from refu.inputs.image import from_array, load_image
    from refu.inputs.mask import NoPersonError, foreground_mask, partial_body

    loaded = from_array(image) if isinstance(image, np.ndarray) else load_image(image)
    try:
        found = foreground_mask(loaded, mask=mask, segmentation=segmentation)
    except NoPersonError as err:  # the pipeline's own refusal: callers (refu-recon, the viewer) show its message
        raise ReconstructionError(str(err)) from err
    framed = frame_person(loaded.rgb, found.mask, framing=training_framing(camera), background=background,
                          composite=True)
    img = torch.from_numpy(np.ascontiguousarray(framed.rgb.transpose(2, 0, 1), dtype=np.float32))
    msk = torch.from_numpy(np.ascontiguousarray(framed.mask, dtype=np.float32))[None]
    notes = [f"mask: {found.source}" + (f" ({found.note})" if found.note else "")]
    if loaded.downscaled_from is not None:
        notes.append(f"image downscaled from {loaded.downscaled_from[1]}x{loaded.downscaled_from[0]} first")
    if (partial := partial_body(found)) is not None:
        notes.append(partial)
    return FramedInputs(image=img, mask=msk, camera=camera, mask_source=found.source, notes=tuple(notes),
                        framing=framed, person=found.person, mediapipe_tried=found.mediapipe_tried,
                        detect_rgb=loaded.composited, to_uv=lambda px: pixels_to_uv(framed.to_framed(px), S))


def _framed_tensor(image: torch.Tensor, mask: Any, camera: Camera) -> FramedInputs:
    from refu.inputs.framing import pixels_to_uv

    S = camera.resolution
    if image.shape != (3, S, S):
        raise ReconstructionError(f"a tensor image must be the framed (3, {S}, {S}) view this checkpoint "
                                  f"takes, got {tuple(image.shape)}; pass a file or array to have it framed")
    if mask is None:
        raise ReconstructionError("a framed tensor image needs its mask (1, S, S) or (S, S)")
    m = torch.as_tensor(mask, dtype=torch.float32).reshape(1, S, S)
    img = image.float()
    if not torch.isfinite(img).all() or not torch.isfinite(m).all():
        raise ReconstructionError("the image or mask contains NaN or inf")
    if float(m.sum()) < 1e-3 * S * S:
        raise ReconstructionError("the mask is empty: no person to reconstruct")
    img = img.clamp(0, 1)
    return FramedInputs(image=img, mask=(m > 0.5).float(), camera=camera, mask_source="given",
                        detect_rgb=lambda: img.permute(1, 2, 0).cpu().numpy(), to_uv=lambda px: pixels_to_uv(px, S))


@torch.no_grad()
def encode_initial(field: ImplicitField, inputs: FramedInputs, body: PosedBody) -> FieldQuery:
    """Stage 3: E_I and E_V of the initial field on the source view and V_O; the field is then queryable."""
    dev = _device(field)
    cond = field.encode(inputs.image[None].to(dev), body.volume[None].to(dev), [inputs.camera])
    return field.query_fn(cond)


MESH_KEYS = ("rgb_composited", "gamma")
"""The outputs a mesh carries per vertex (colour c' and gamma): recorded by the grids when meshes are coloured
from them (``ReconstructOptions(mesh_colours="grid")``)."""


@dataclass(frozen=True)
class GridSettings:
    """How the reconstruction's occupancy grids are evaluated."""

    resolution: int = 256
    """Cells per side of the finest level."""
    band: tuple[float, float] = DEFAULT_BAND
    """Thresholds the grids serve exactly (re-extraction without a query)."""
    record: tuple[str, ...] = ()
    """Outputs recorded at the queried vertices (:data:`MESH_KEYS` to colour meshes from them)."""


@torch.no_grad()
def initial_grid(initial: FieldQuery, settings: GridSettings = GridSettings()) -> OccupancyGrid:
    """The initial field's coarse-to-fine occupancy grid (built before the back view, which it guides, and
    kept by the surfaces)."""
    return evaluate_coarse_to_fine(initial, resolution=settings.resolution, band=settings.band,
                                   record=settings.record)


@torch.no_grad()
def render_back(initial: FieldQuery, camera: Camera, renderer: VolumeRendererConfig, *,
                grid: OccupancyGrid | None = None, target: TargetView = BACK) -> BackView:
    """Stage 4: the initial field volume-rendered from the back (coarse I'_trg, mask, warp f), noise-free;
    ``camera`` is the source camera at resolution S, ``target`` the view relative to it (the back; a side
    view of the 4-view variant). With the initial field's ``grid``: guided by it (the field queried only near
    its surface, :mod:`refu.rendering.guided`); without: the exact renderer on the footprint of a
    quarter-resolution render (the reference twin)."""
    config = renderer.deterministic()
    if grid is not None:
        guide = guide_from_grid(grid)
        return render_back_view(initial, camera, target=target, config=config, guide=guide)
    footprint = estimate_footprint(initial, camera, resolution=camera.resolution, config=config, target=target)
    return render_back_view(initial, camera, target=target, config=config, footprint=footprint)


@torch.no_grad()
def refine_back(generator: RefineGenerator, inputs: FramedInputs, back: BackView, *,
                mirror_average: bool = True) -> RefinedBack:
    """Stage 5: the generator's refined back view, noise fixed (deterministic), over the rendered mask. With
    ``mirror_average`` (the default) the generator's output is averaged with its output for the mirrored
    subject, mirrored back (``refu.refine.generator.refine_mirror_averaged``; a deviation from the paper,
    README *Deviations*): twice the generator's cost, +0.17 dB on held-out back views."""
    dev = _device(generator)
    gen = torch.Generator(device=dev).manual_seed(0)
    run = refine_mirror_averaged if mirror_average else (lambda g, *args, **kwargs: g(*args, **kwargs))
    out = run(generator, inputs.image[None].to(dev), back.coarse_back.clamp(0, 1), back.warp, back.mask,
              noise_mode="const", generator=gen)[0].clamp(0, 1)
    return RefinedBack(image=composite_refined(out, back.coarse_back[0].clamp(0, 1), back.mask[0]))


@torch.no_grad()
def encode_fusion(field: ImplicitField, inputs: FramedInputs, body: PosedBody, back: BackView,
                  refined: RefinedBack | None, *, sides: tuple[TargetViewRecord, ...] = ()) -> FieldQuery:
    """Stage 6: the fusion field conditioned on the source view, V_O and the refined back view (the coarse
    one when ``refined`` is None); a 4-view field also on the ``sides`` (left, right), each refined or coarse
    alike. The number of target views must be the field's ``config.target_views``."""
    T = field.config.target_views
    if 1 + len(sides) != T:
        raise ReconstructionError(f"the fusion field takes {T} target view(s), the pipeline rendered "
                                  f"{1 + len(sides)}")
    S = inputs.camera.resolution
    views = [TargetViewRecord(name="back", coarse=back, refined=refined), *sides]
    images = [(v.refined.image if v.refined is not None else v.coarse.coarse_back[0].clamp(0, 1)) for v in views]
    cameras = [v.camera.with_resolution(S) for v in views]
    dev = _device(field)
    if T == 1:  # the 2-view call, as before the 4-view variant
        back_image, back_camera = images[0][None], [cameras[0]]
    else:
        back_image, back_camera = torch.stack(images)[None], cameras
    cond = field.encode(inputs.image[None].to(dev), body.volume[None].to(dev), [inputs.camera],
                        back_image=back_image.to(dev), back_camera=back_camera)
    return field.query_fn(cond)


@torch.no_grad()
def build_surfaces(initial: FieldQuery, fusion: FieldQuery | None, inputs: FramedInputs, back: BackView,
                   refined: RefinedBack | None, *, grid: GridSettings = GridSettings(), remove_floaters: bool = False,
                   progress: Callable[[float], None] | None = None,
                   grids: Mapping[str, OccupancyGrid] | None = None,
                   sides: tuple[TargetViewRecord, ...] = ()) -> Surfaces:
    """Stage 7: the surfaces' owner: coarse-to-fine grids of both fields (as ``grid`` says) and ReFu's three
    mesh rules (the refined mesh coloured from the source and the refined back view, and the refined ``sides``
    of the 4-view variant); ``grids`` already built (the initial one, from :func:`initial_grid`) are kept, not
    rebuilt."""
    fields = {"initial": initial} | ({"fusion": fusion} if fusion is not None else {})
    views = None if refined is None else [(inputs.image, inputs.camera), (refined.image, back.camera[0]),
                                          *((v.refined.image, v.camera) for v in sides if v.refined is not None)]
    rules = reconstruction_rules(fusion=fusion is not None, views=views)
    return Surfaces.build(fields, rules, resolution=grid.resolution, band=grid.band,
                          remove_floaters=remove_floaters, progress=progress, grids=grids, record=grid.record)


def reconstruction_meshes(surfaces: Surfaces, threshold: float) -> dict[str, ExtractedMesh]:
    """The meshes a reconstruction keeps at ``threshold`` (the refined mesh only when the initial one has
    faces)."""
    meshes = surfaces.meshes(threshold)
    if "initial" in meshes and meshes["initial"].is_empty:
        meshes.pop("refined", None)
    return meshes


def _device(module: torch.nn.Module) -> torch.device:
    """Where ``module``'s parameters are (inputs are moved there)."""
    return next(module.parameters()).device
