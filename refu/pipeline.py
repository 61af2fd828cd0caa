"""The Reconstructor: one image in, every intermediate of ReFu out (paper 3, 4.2), for ``refu-recon``, the
evaluation protocol and the viewer alike.

``Reconstructor.from_checkpoint(path)`` loads whichever stages the checkpoint holds (``initial``,
``refine``, ``fusion``, ``body``); ``reconstruct(image, mask=None, body=None)`` runs, in order:

1. inputs: decode and check the image, find the mask (file, alpha channel, or segmentation: MediaPipe's
   person segmentation with the ``photo`` extra, the colour models otherwise; ``ReconstructOptions.
   segmentation``) and frame the person as the training renders are framed (``refu.inputs``);
2. body: the given body parameters, or the checkpoint's estimator followed by body reference
   optimisation against the initial field and the mask, and, with the ``photo`` extra, MediaPipe's 2D
   keypoints and 3D limb directions (``ReconstructOptions.keypoints``); posed, voxelised into V_O;
3. initial: encode E_I and E_V; the initial field is then queryable;
4. back view: volume-render the initial field from the back (coarse I'_trg, mask, warp f) on the
   footprint of a quarter-resolution render;
5. refine: the generator's refined back view (noise fixed, so the result is deterministic);
6. fusion: encode the fusion field with the source image and the refined back view (the coarse view if
   the checkpoint has no refinement stage; said in ``notes``);
7. meshes: coarse-to-fine occupancy grids of both fields (kept, so another threshold re-extracts with no
   query), marching cubes at tau, vertex colours and gammas from the fields: **initial** (initial
   geometry and colour), **refined** (initial geometry, coloured from the source image where the source
   camera sees it and from the refined back view where the back camera sees it), **fused**.

Everything happens in the world box of ``refu.cameras`` with the checkpoint's camera; the ``Framing`` maps
results back to the input image. Per-vertex gammas: initial (gamma, 1 - gamma) as (source, predicted),
fused (gamma_1, gamma_2, gamma_3) as (source, back, predicted); :func:`gamma_rgb` colour-codes them as the
paper's Fig. C (red = predicted colour, green = source image, blue = back view).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from refu.body.model import BodyMesh, BodyParams
from refu.body.smpl_params import is_smpl_body, prepare_smpl_body
from refu.body.voxelize import voxelize
from refu.cameras import Camera
from refu.checkpoint import Checkpoint, CheckpointError, build_checked, config_from_dict, load_checkpoint
from refu.configs import Preset
from refu.extraction.grid import DEFAULT_BAND, OccupancyGrid, evaluate_coarse_to_fine
from refu.extraction.mesh import ExtractedMesh, extract_mesh
from refu.extraction.views import colours_from_views
from refu.fields import FieldConfig, FieldQuery, ImplicitField
from refu.refine.generator import RefineConfig, RefineGenerator, composite_refined
from refu.refine.warp import BackView, estimate_footprint, render_back_view

MESH_NAMES = ("initial", "refined", "fused")
STAGES = ("inputs", "body", "initial", "back view", "refine", "fusion", "meshes")
Progress = Callable[[str, float], None]


class ReconstructionError(ValueError):
    """A reconstruction could not run on these inputs (the message says what to change)."""


class Cancelled(RuntimeError):
    """``reconstruct`` stopped because its ``cancel`` callback said so."""


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """Every intermediate of one reconstruction (absent stages are None and named in ``missing``)."""

    image: torch.Tensor
    """(3, S, S) the source image as the networks saw it (framed), sRGB [0, 1]."""
    mask: torch.Tensor
    """(1, S, S) its foreground mask."""
    source_camera: Camera
    """The source camera (yaw 0) at resolution S."""
    body: BodyParams | None
    """The body used (after optimisation when it was estimated); None when a posed mesh was given."""
    body_mesh: BodyMesh
    """``body`` posed, in the world box."""
    body_volume: torch.Tensor
    """(1, D, D, D) V_O of ``body_mesh``."""
    initial_field: FieldQuery
    """The initial field, queryable at world points ``(1, N, 3)``."""
    timings: dict[str, float]
    """Seconds per stage."""
    body_estimated: BodyParams | None = None
    """The estimator's body before optimisation (None when the body was given)."""
    back_view: BackView | None = None
    """Coarse back view, its alpha and mask, the warp f, depth (batch of 1)."""
    refined_back: torch.Tensor | None = None
    """(3, S, S) the refined back view over the background (rendered mask), or None."""
    fusion_field: FieldQuery | None = None
    """The fusion field, or None."""
    grids: dict[str, OccupancyGrid] = field(default_factory=dict)
    """Occupancy grids by field name ("initial", "fusion")."""
    meshes: dict[str, ExtractedMesh] = field(default_factory=dict)
    """Meshes by name ("initial", "refined", "fused") at ``threshold``."""
    threshold: float = 0.5
    """The occupancy threshold the meshes were extracted at."""
    missing: tuple[str, ...] = ()
    """What could not be produced, each with its reason."""
    notes: tuple[str, ...] = ()
    """What the reconstruction did that a user should know (mask source, substitutions...)."""
    framing: Any = None
    """The ``refu.inputs.framing.FramedInput`` mapping the input image to ``image`` and back (its
    ``to_original``, ``unframe_image``); None for inputs given already framed."""
    mask_source: str = ""
    """Where the mask came from: ``file``, ``array``, ``alpha``, ``segmentation:mediapipe``,
    ``segmentation:plain``, ``segmentation:grabcut``, or ``given`` (a framed tensor's mask)."""
    keypoints: Any = None
    """The ``refu.inputs.body_fit.KeypointTargets`` (MediaPipe's, in the framed source view) the body fit
    used, or None when it used none."""

    @property
    def keypoints_used(self) -> bool:
        """Whether detected keypoints entered body reference optimisation."""
        return self.keypoints is not None

    def field_for(self, mesh_name: str) -> FieldQuery | None:
        """The field whose geometry the mesh ``mesh_name`` has."""
        return self.fusion_field if mesh_name == "fused" else self.initial_field

    def extract(self, mesh_name: str, threshold: float) -> ExtractedMesh:
        """The mesh ``mesh_name`` at another threshold: from the kept grid (no field query for the grid;
        colours are queried at the new vertices), refining the grid first when ``threshold`` leaves its
        band."""
        grid_name = "fusion" if mesh_name == "fused" else "initial"
        if grid_name not in self.grids:
            raise ReconstructionError(f"no {grid_name} grid in this reconstruction ({'; '.join(self.missing)})")
        grid = self.grids[grid_name]
        query = self.field_for(mesh_name)
        if not grid.covers(threshold):
            grid = grid.refine(query, (min(threshold, grid.band[0]), max(threshold, grid.band[1])))
            self.grids[grid_name] = grid
        mesh = extract_mesh(grid, threshold, query=query, attributes=("gamma",))
        if mesh_name == "refined" and self.refined_back is not None and not mesh.is_empty:
            mesh = _colour_refined(mesh, self)
        return mesh


def gamma_rgb(mesh_name: str, gamma: np.ndarray) -> np.ndarray:
    """Per-vertex gammas as the paper's Fig. C colours (V, 3): red = predicted colour, green = source
    image, blue = back view. ``gamma`` is (V, 1) (initial: the source weight) or (V, 3) (fused)."""
    g = np.asarray(gamma, dtype=np.float32)
    if g.ndim != 2 or g.shape[1] not in (1, 3):
        raise ValueError(f"gamma must be (V, 1) or (V, 3), got {g.shape}")
    if g.shape[1] == 1:
        return np.concatenate([1.0 - g, g, np.zeros_like(g)], axis=1)
    return np.stack([g[:, 2], g[:, 0], g[:, 1]], axis=1)


def _colour_refined(mesh: ExtractedMesh, rec: Reconstruction) -> ExtractedMesh:
    back_cam = rec.back_view.camera[0]
    views = [(rec.image, rec.source_camera), (rec.refined_back, back_cam)]
    coloured = colours_from_views(mesh.vertices, mesh.faces, views, mesh.vertex_colors)
    return replace(mesh, vertex_colors=coloured.colors)


@dataclass(frozen=True)
class ReconstructOptions:
    """How ``reconstruct`` runs (defaults: the paper's threshold, 256^3 grids)."""

    resolution: int = 256
    """Final occupancy-grid resolution (cells per side; up to 512)."""
    threshold: float = 0.5
    """Occupancy threshold of the meshes (paper 4.2)."""
    band: tuple[float, float] = DEFAULT_BAND
    """Thresholds the kept grids re-extract without new queries."""
    body_fit_steps: int = 50
    """Steps of body reference optimisation after the estimator (0 = none)."""
    remove_floaters: bool = False
    """Drop small disconnected components of the meshes (off: artefacts stay visible)."""
    segmentation: Literal["auto", "mediapipe", "colour"] = "auto"
    """How the mask is found when none is given and the image has no usable alpha: ``mediapipe`` (the
    ``photo`` extra), ``colour`` (plain-background model / grabCut), or ``auto`` (the colour model on a clean
    backdrop or without the extra, MediaPipe otherwise, the colour model when MediaPipe finds nobody; see
    ``refu.inputs.mask``)."""
    keypoints: Literal["auto", "off"] = "auto"
    """``auto``: when the body is estimated and the ``photo`` extra is installed, MediaPipe's keypoints (from
    the segmentation's detection, else a detection run for them) join body reference optimisation;
    ``off``: never."""
    smpl_dir: str | Path | None = None
    """Folder of the licensed SMPL / SMPL-X model files for SMPL bodies (None: ``$REFU_SMPL_DIR``, else
    ``~/.cache/refu/smpl``; see ``refu.body.smpl_backend``)."""
    smpl_gender: Literal["auto", "neutral", "male", "female"] = "auto"
    """Which SMPL / SMPL-X model poses an SMPL body: ``auto`` = the file's gender, else neutral."""

    def __post_init__(self) -> None:
        if self.segmentation not in ("auto", "mediapipe", "colour"):
            raise ValueError(f"segmentation must be 'auto', 'mediapipe' or 'colour', got {self.segmentation!r}")
        if self.keypoints not in ("auto", "off"):
            raise ValueError(f"keypoints must be 'auto' or 'off', got {self.keypoints!r}")
        if self.smpl_gender not in ("auto", "neutral", "male", "female"):
            raise ValueError(f"smpl_gender must be 'auto', 'neutral', 'male' or 'female', got {self.smpl_gender!r}")


@dataclass(frozen=True, eq=False)
class _Inputs:
    """The framed inputs and what the photo path needs later (keypoints for the body fit)."""

    image: torch.Tensor
    mask: torch.Tensor
    framing: Any
    notes: list[str]
    mask_source: str
    person: Any = None
    """The ``PhotoPerson`` MediaPipe found for the mask, if it did."""
    mediapipe_tried: bool = False
    detect_rgb: Callable[[], np.ndarray] | None = None
    """Makes the (H, W, 3) float sRGB image a keypoint detection would run on (pixels that ``to_uv`` maps);
    called only when a detection runs (compositing a large RGBA input costs)."""
    to_uv: Callable[[np.ndarray], np.ndarray] | None = None
    """(N, 2) pixels of ``detect_rgb`` -> (N, 2) normalised coordinates of the framed source view."""


class Reconstructor:
    """Holds a checkpoint's networks; :meth:`reconstruct` turns an image into a :class:`Reconstruction`."""

    def __init__(self, checkpoint: Checkpoint, *, device: str | torch.device = "cpu") -> None:
        self.checkpoint = checkpoint
        self.device = torch.device(device)
        if "preset_config" not in checkpoint.meta:
            raise ReconstructionError(f"{checkpoint.path} has no preset configuration; is it a refu checkpoint?")
        try:
            self.preset = Preset.from_dict(checkpoint.meta["preset_config"])
        except ValueError as e:
            raise CheckpointError(f"{checkpoint.path}: invalid preset configuration ({e}); the file is damaged "
                                  "or was edited") from e
        if not checkpoint.has("initial"):
            raise ReconstructionError(f"{checkpoint.path} holds no initial stage (it has: "
                                      f"{', '.join(checkpoint.available) or 'nothing'}); nothing can be reconstructed")
        self.initial = self._field("initial")
        self.fusion = self._field("fusion") if checkpoint.has("fusion") else None
        self.generator = None
        if checkpoint.has("refine"):
            # Each stage's own recorded architecture (an ablation run may differ from the preset's default).
            config = _stage_config(RefineConfig, checkpoint, "refine", self.preset.refine)
            self.generator = build_checked(lambda: RefineGenerator(config), checkpoint.stages["refine"],
                                           name=f"{checkpoint.path} refine stage")
            self.generator.to(self.device).eval()
        self._body_model = None
        self._smpl_models: dict = {}
        self.estimator = None
        if checkpoint.has("body"):
            from refu.inputs.body_estimator import BodyEstimator, BodyEstimatorConfig

            body_config = _stage_config(BodyEstimatorConfig, checkpoint, "body", None)
            self.estimator = build_checked(lambda: BodyEstimator(body_config), checkpoint.stages["body"],
                                           name=f"{checkpoint.path} body stage")
            self.estimator.to(self.device).eval()

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str | torch.device = "cpu") -> Reconstructor:
        """Load ``path`` (any subset of the stages; see :attr:`missing_stages`)."""
        return cls(load_checkpoint(path), device=device)

    def _field(self, stage: str) -> ImplicitField:
        config = _stage_config(FieldConfig, self.checkpoint, stage, self.preset.field_config(stage))
        net = build_checked(lambda: ImplicitField(config), self.checkpoint.stages[stage],
                            name=f"{self.checkpoint.path} {stage} stage")
        return net.to(self.device).eval()

    @property
    def missing_stages(self) -> list[str]:
        """Stages of the full pipeline the checkpoint lacks."""
        return self.checkpoint.missing(("initial", "refine", "fusion"))

    @property
    def camera(self) -> Camera:
        """The source camera the checkpoint was trained with (yaw 0)."""
        return self.preset.camera

    def body_model(self):
        """The body model (built once, on first use)."""
        if self._body_model is None:
            from refu.body.anny_backend import AnnyBody

            self._body_model = AnnyBody(verbose=False)
        return self._body_model

    # ------------------------------------------------------------------------------ main entry
    @torch.no_grad()
    def reconstruct(self, image: Any, mask: Any = None, body: BodyParams | BodyMesh | str | Path | None = None, *,
                    options: ReconstructOptions = ReconstructOptions(), progress: Progress | None = None,
                    cancel: Callable[[], bool] | None = None) -> Reconstruction:
        """Reconstruct one person.

        Args:
            image: a path, encoded bytes, an ``(H, W, 3|4)`` array, or a ``(3, S, S)`` tensor already framed
                at the checkpoint's size S (then ``mask`` must be given as ``(1, S, S)`` or ``(S, S)``).
            mask: a path, bytes or array (optional: the alpha channel or segmentation otherwise).
            body: body parameters (``BodyParams`` or a ``refu.body/1`` JSON path) in the framed world, an SMPL /
                SMPL-X body (``BodyParams`` of that backend or a parameter file, see ``refu.body.smpl_params``;
                needs the smplx package and the licensed model files), or an already posed ``BodyMesh`` there
                (evaluation with ground-truth bodies); None estimates them with the checkpoint's body estimator.
            options: grid resolution, threshold, body-fit steps (:class:`ReconstructOptions`).
            progress: called with (stage name, fraction of the stage done), stage names in ``STAGES``.
            cancel: polled between stages; returning True raises :class:`Cancelled`.

        Raises :class:`ReconstructionError` (or ``refu.inputs`` ``InputError``) with a message for the user.
        """
        timings: dict[str, float] = {}
        notes: list[str] = []
        missing: list[str] = []
        clock = _Stages(timings, progress, cancel)

        clock.start("inputs")
        inputs = self._prepare_inputs(image, mask, options)
        img, msk, framing = inputs.image, inputs.mask, inputs.framing
        notes += inputs.notes
        S = self.preset.image_size
        cam = self.camera.with_resolution(S)
        clock.start("body")
        keypoints = None
        if isinstance(body, BodyMesh):
            body_params, estimated, posed = None, None, body
        elif is_smpl_body(body):
            (body_params, posed), estimated = self._smpl_body(body, options, notes), None
        else:
            body_params, estimated, keypoints = self._body(body, inputs, notes, cam, options)
            posed = self.body_model().pose(body_params)
        volume = torch.from_numpy(np.ascontiguousarray(
            voxelize(posed.vertices, posed.faces, resolution=self.preset.body_resolution), dtype=np.float32))[None]
        clock.start("initial")
        dev = self.device
        cond = self.initial.encode(img[None].to(dev), volume[None].to(dev), [cam])
        initial_query = self.initial.query_fn(cond)
        clock.start("back view")
        renderer = self.preset.renderer.deterministic()
        footprint = estimate_footprint(initial_query, cam, resolution=S, config=renderer)
        back = render_back_view(initial_query, cam, config=renderer, footprint=footprint)
        refined = None
        clock.start("refine")
        if self.generator is not None:
            gen = torch.Generator(device=dev).manual_seed(0)
            out = self.generator(img[None].to(dev), back.coarse_back.clamp(0, 1), back.warp, back.mask,
                                 noise_mode="const", generator=gen)[0].clamp(0, 1)
            refined = composite_refined(out, back.coarse_back[0].clamp(0, 1), back.mask[0])
        else:
            missing.append("refined back view: the checkpoint has no refine stage")
        clock.start("fusion")
        fusion_query = None
        if self.fusion is not None:
            back_input = refined if refined is not None else back.coarse_back[0].clamp(0, 1)
            if refined is None:
                notes.append("fusion used the coarse back view (no refine stage in the checkpoint)")
            fcond = self.fusion.encode(img[None].to(dev), volume[None].to(dev), [cam], back_image=back_input[None],
                                       back_camera=[back.camera[0].with_resolution(S)])
            fusion_query = self.fusion.query_fn(fcond)
        else:
            missing.append("fused mesh: the checkpoint has no fusion stage")
        clock.start("meshes")
        grids: dict[str, OccupancyGrid] = {}
        meshes: dict[str, ExtractedMesh] = {}
        rec = Reconstruction(image=img, mask=msk, source_camera=cam, body=body_params, body_mesh=posed,
                             body_volume=volume, initial_field=initial_query, timings=timings,
                             body_estimated=estimated, back_view=back, refined_back=refined,
                             fusion_field=fusion_query, grids=grids, meshes=meshes, threshold=options.threshold,
                             missing=tuple(missing), notes=tuple(notes), framing=framing,
                             mask_source=inputs.mask_source, keypoints=keypoints)
        fields = [("initial", initial_query)] + ([("fusion", fusion_query)] if fusion_query is not None else [])
        for i, (name, query) in enumerate(fields):
            grids[name] = evaluate_coarse_to_fine(query, resolution=options.resolution, band=options.band)
            clock.fraction((i + 0.5) / len(fields))
        meshes["initial"] = extract_mesh(grids["initial"], options.threshold, query=initial_query,
                                         attributes=("gamma",), remove_floaters=options.remove_floaters)
        if refined is not None and not meshes["initial"].is_empty:
            meshes["refined"] = _colour_refined(meshes["initial"], rec)
        if fusion_query is not None:
            meshes["fused"] = extract_mesh(grids["fusion"], options.threshold, query=fusion_query,
                                           attributes=("gamma",), remove_floaters=options.remove_floaters)
        for name, mesh in meshes.items():
            if mesh.is_empty:
                notes.append(f"the {name} mesh is empty at threshold {options.threshold}: the field never "
                             f"reaches it")
        clock.stop()
        return replace(rec, notes=tuple(notes))

    # ------------------------------------------------------------------------------------ inputs
    def _prepare_inputs(self, image: Any, mask: Any, options: ReconstructOptions) -> _Inputs:
        from refu.inputs.framing import frame_person, pixels_to_uv, training_framing

        S = self.preset.image_size
        if isinstance(image, torch.Tensor):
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
            return _Inputs(image=img, mask=(m > 0.5).float(), framing=None, notes=[], mask_source="given",
                           detect_rgb=lambda: img.permute(1, 2, 0).cpu().numpy(), to_uv=lambda px: pixels_to_uv(px, S))
        from refu.inputs.image import from_array, load_image
        from refu.inputs.mask import foreground_mask

        loaded = from_array(image) if isinstance(image, np.ndarray) else load_image(image)
        found = foreground_mask(loaded, mask=mask, segmentation=options.segmentation)
        bg = tuple(self.preset.renderer.background or (1.0, 1.0, 1.0))
        framed = frame_person(loaded.rgb, found.mask, framing=training_framing(self.camera.with_resolution(S)),
                              background=bg, composite=True)
        img = torch.from_numpy(np.ascontiguousarray(framed.rgb.transpose(2, 0, 1), dtype=np.float32))
        msk = torch.from_numpy(np.ascontiguousarray(framed.mask, dtype=np.float32))[None]
        notes = [f"mask: {found.source}" + (f" ({found.note})" if found.note else "")]
        if loaded.downscaled_from is not None:
            notes.append(f"image downscaled from {loaded.downscaled_from[1]}x{loaded.downscaled_from[0]} first")
        return _Inputs(image=img, mask=msk, framing=framed, notes=notes, mask_source=found.source,
                       person=found.person, mediapipe_tried=found.mediapipe_tried, detect_rgb=loaded.composited,
                       to_uv=lambda px: pixels_to_uv(framed.to_framed(px), S))

    def _keypoints(self, inputs: _Inputs, options: ReconstructOptions, notes: list[str]):
        """MediaPipe's keypoints in the framed source view for the body fit, or None (extra not installed,
        ``keypoints="off"``, nobody found, nothing visible); says which in ``notes``."""
        from refu.inputs.photo import detect_person, keypoint_targets, mediapipe_available

        if options.keypoints == "off" or inputs.to_uv is None:
            return None
        person = inputs.person
        if person is None:
            if inputs.mediapipe_tried or not mediapipe_available():
                return None
            person = detect_person(inputs.detect_rgb())
            if person is None:
                notes.append("keypoints: MediaPipe found no person, the body fit used none")
                return None
        targets = keypoint_targets(person, to_uv=inputs.to_uv)
        if targets.count == 0:
            notes.append("keypoints: MediaPipe saw no landmark clearly enough, the body fit used none")
            return None
        notes.append(f"keypoints: {targets.count} of MediaPipe's landmarks (and its 3D limb directions) joined the "
                     f"body fit ({person.note})")
        return targets

    def _body(self, body, inputs: _Inputs, notes: list[str], cam: Camera,
              options: ReconstructOptions) -> tuple[BodyParams, BodyParams | None, Any]:
        if body is not None:
            params = body if isinstance(body, BodyParams) else BodyParams.load(body)
            if params.normalisation is None:
                raise ReconstructionError("the body parameters carry no normalisation into the world box; "
                                          "write them with refu-synth's format (refu.body/1 with 'normalisation')")
            if params.backend != self.body_model().name:
                raise ReconstructionError(f"the body parameters are for {params.backend!r}, this installation "
                                          f"poses {self.body_model().name!r}")
            return params, None, None
        if self.estimator is None:
            raise ReconstructionError("no body parameters: pass body= (a refu.body/1 JSON file); this checkpoint "
                                      "has no body estimator (train one with refu-train body)")
        keypoints = self._keypoints(inputs, options, notes) if options.body_fit_steps > 0 else None
        fitted, estimated = self._estimate_body(inputs.image, inputs.mask, notes, cam, options, keypoints)
        return fitted, estimated, keypoints

    def _smpl_body(self, body, options: ReconstructOptions, notes: list[str]) -> tuple[BodyParams, BodyMesh]:
        """An SMPL / SMPL-X body posed by its model (built once per backend, gender and model folder)."""
        try:
            params, model, said = prepare_smpl_body(body, model_dir=options.smpl_dir, gender=options.smpl_gender,
                                                    models=self._smpl_models)
        except (ImportError, OSError, ValueError) as err:
            raise ReconstructionError(str(err)) from err
        notes += said
        return params, model.pose(params)

    def _estimate_body(self, img: torch.Tensor, msk: torch.Tensor, notes: list[str], cam: Camera,
                       options: ReconstructOptions, keypoints=None) -> tuple[BodyParams, BodyParams]:
        """The estimator's two most likely facing directions, each refined by body reference optimisation
        against the initial field conditioned on that body and against the mask; the fit with the lower
        energy wins (front/back confusion is the estimator's usual failure)."""
        from refu.inputs.body_fit import optimise_body

        dev = self.device
        candidates = self.estimator.predict_sectors(img.to(dev), msk.to(dev), body=self.body_model(), k=2)[0]
        if options.body_fit_steps <= 0:
            notes.append("body: estimated, no body reference optimisation (body_fit_steps = 0)")
            return candidates[0], candidates[0]
        best = None
        for rank, candidate in enumerate(candidates):
            posed = self.body_model().pose(candidate)
            volume = torch.from_numpy(np.ascontiguousarray(
                voxelize(posed.vertices, posed.faces, resolution=self.preset.body_resolution), dtype=np.float32))
            cond = self.initial.encode(img[None].to(dev), volume[None, None].to(dev), [cam])
            with torch.enable_grad():
                fit = optimise_body(self.body_model(), candidate, occupancy=self.initial.query_fn(cond),
                                    mask=msk[0].to(dev), camera=cam, steps=options.body_fit_steps,
                                    keypoints=keypoints)
            energy = float(fit.losses[fit.best_step]["total"])
            if best is None or energy < best[0]:
                best = (energy, fit, rank)
        energy, fit, rank = best
        notes.append(f"body: estimated ({'most likely' if rank == 0 else 'second most likely'} facing direction), "
                     f"{options.body_fit_steps} steps of body reference optimisation (energy {energy:.4g})")
        return fit.after, fit.before


def _stage_config(cls, checkpoint: Checkpoint, stage: str, default):
    """The architecture ``stage`` recorded in its checkpoint entry, else ``default`` (older files); an invalid
    one is a :class:`CheckpointError` naming the file."""
    recorded = checkpoint.stages[stage].config
    try:
        return config_from_dict(cls, recorded) if recorded or default is None else default
    except ValueError as e:
        raise CheckpointError(f"{checkpoint.path}: invalid {stage} stage configuration ({e}); the file is damaged "
                              "or was edited") from e


class _Stages:
    """Times the stages, reports progress and polls cancellation between stages."""

    def __init__(self, timings: dict[str, float], progress: Progress | None, cancel: Callable[[], bool] | None):
        self.timings, self.progress, self.cancel = timings, progress, cancel
        self.name: str | None = None
        self.t0 = 0.0

    def start(self, name: str) -> None:
        self.stop()
        if self.cancel is not None and self.cancel():
            raise Cancelled(f"reconstruction cancelled before {name}")
        self.name, self.t0 = name, time.perf_counter()
        if self.progress is not None:
            self.progress(name, 0.0)

    def fraction(self, done: float) -> None:
        if self.progress is not None and self.name is not None:
            self.progress(self.name, float(done))

    def stop(self) -> None:
        if self.name is not None:
            self.timings[self.name] = time.perf_counter() - self.t0
            if self.progress is not None:
                self.progress(self.name, 1.0)
        self.name = None
