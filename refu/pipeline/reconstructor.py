"""The Reconstructor: a checkpoint's networks, composing the stages of ``refu.pipeline.stages`` and
``refu.pipeline.body`` into one :class:`refu.pipeline.records.Reconstruction`.

``reconstruct`` frames the inputs and hands them to ``rerun``, which runs every stage after them; a caller
that kept a reconstruction's ``inputs`` re-runs from an edited body with ``rerun(rec.inputs, body)`` without
decoding and segmenting again. The body model is passed in (``body_model=``; Anny, built on first use, when
none is).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import torch

from refu.body.model import BodyMesh, BodyModel, BodyParams
from refu.body.smpl_params import is_smpl_body, prepare_smpl_body
from refu.cameras import Camera
from refu.checkpoint import Checkpoint, CheckpointError, build_checked, config_from_dict, load_checkpoint
from refu.configs import Preset
from refu.extraction.grid import DEFAULT_BAND
from refu.fields import FieldConfig, ImplicitField
from refu.pipeline.body import BodyStageSettings, checked_params, estimated_body, keypoints_for, posed_body
from refu.pipeline.records import FramedInputs, PosedBody, Reconstruction, ReconstructionError, TargetViewRecord
from refu.pipeline.stages import (MESH_KEYS, GridSettings, build_surfaces, encode_fusion, encode_initial, frame_inputs,
                                  initial_grid, reconstruction_meshes, refine_back, render_back)
from refu.refine.generator import RefineConfig, RefineGenerator
from refu.refine.warp import TARGET_VIEWS, target_names

STAGES = ("inputs", "body", "initial", "back view", "refine", "fusion", "meshes")
Progress = Callable[[str, float], None]


class Cancelled(RuntimeError):
    """``reconstruct`` stopped because its ``cancel`` callback said so."""


@dataclass(frozen=True)
class ReconstructOptions:
    """How ``reconstruct`` runs (defaults: the paper's threshold, 256^3 grids)."""

    resolution: int = 256
    """Final occupancy-grid resolution (cells per side; up to 512)."""
    threshold: float = 0.5
    """Occupancy threshold of the meshes (paper 4.2)."""
    band: tuple[float, float] = DEFAULT_BAND
    """Thresholds the kept grids re-extract without new queries (widened to hold ``threshold``)."""
    body_fit_steps: int = 50
    """Steps of body reference optimisation after the estimator (0 = none)."""
    refit_body: bool = False
    """Also run ``body_fit_steps`` of body reference optimisation from a given refu body (``BodyParams`` or
    ``refu.body/1`` JSON), as from an estimate: the viewer's hand-corrected body as the fit's start."""
    remove_floaters: bool = False
    """Drop small disconnected components of the meshes (off: artefacts stay visible)."""
    segmentation: Literal["auto", "mediapipe", "colour"] = "auto"
    """How the mask is found when none is given and the image has no usable alpha: ``mediapipe`` (the
    ``photo`` extra), ``colour`` (plain-background model / grabCut, no person check), or ``auto`` (MediaPipe
    checks there is a person, a :class:`ReconstructionError` when there is none, and its mask is used unless
    the border is a clean backdrop, where the colour model's is; without the extra, the colour model,
    unchecked; see ``refu.inputs.mask``)."""
    keypoints: Literal["auto", "off"] = "auto"
    """``auto``: when the body is estimated and the ``photo`` extra is installed, MediaPipe's keypoints (from
    the segmentation's detection, else a detection run for them) join body reference optimisation;
    ``off``: never."""
    body_start: Literal["landmarks", "lifter", "estimator"] = "landmarks"
    """Where an estimated body starts (``refu.pipeline.body.BodyStageSettings.start``): MediaPipe's 3D
    landmarks, the same with their depth from the learned lifter (opt-in: better on held-out synthetic views,
    worse on the README's photograph), or the checkpoint's estimator."""
    smpl_dir: str | Path | None = None
    """Folder of the licensed SMPL / SMPL-X model files for SMPL bodies (None: ``$REFU_SMPL_DIR``, else
    ``~/.cache/refu/smpl``; see ``refu.body.smpl_backend``)."""
    smpl_gender: Literal["auto", "neutral", "male", "female"] = "auto"
    """Which SMPL / SMPL-X model poses an SMPL body: ``auto`` = the file's gender, else neutral."""
    back_view: Literal["guided", "exact"] = "guided"
    """``guided``: the initial field's occupancy grid is built first and the back view queries the field only
    near the surface it finds (``refu.rendering.guided``; the "back view" stage then includes that grid);
    ``exact``: the exact renderer over the box interval of each ray (the reference twin, ~4-15x slower)."""
    mesh_colours: Literal["grid", "query"] = "grid"
    """``grid``: the grids record c' and gamma at the vertices they query and each mesh vertex takes them
    interpolated along its lattice edge (no query; ``refu.extraction.recorded``); ``query``: the field is
    queried at every mesh vertex (the reference twin)."""
    mirror_average: bool = True
    """Refine every target view twice, as seen and mirrored left-right, and average the two
    (``refu.pipeline.stages.refine_back``; a test-time self-ensemble, not in the paper); False: once, as the
    paper."""
    views: Literal[2, 4] | None = None
    """Views the reconstruction fuses: None, what the checkpoint's fusion field takes (2: source and back, the
    paper's default; 4: source, back, left and right, its supplementary C.2 variant); 2 or 4 asks for that
    one and is a :class:`ReconstructionError` when the fusion field takes the other. Without a fusion stage, 4
    still refines the side views and colours the refined mesh from them."""

    def __post_init__(self) -> None:
        if self.views not in (None, 2, 4) or isinstance(self.views, bool):
            raise ValueError(f"views must be None, 2 or 4, got {self.views!r}")
        if self.body_start not in ("landmarks", "lifter", "estimator"):
            raise ValueError(f"body_start must be 'landmarks', 'lifter' or 'estimator', got {self.body_start!r}")
        if self.segmentation not in ("auto", "mediapipe", "colour"):
            raise ValueError(f"segmentation must be 'auto', 'mediapipe' or 'colour', got {self.segmentation!r}")
        if self.keypoints not in ("auto", "off"):
            raise ValueError(f"keypoints must be 'auto' or 'off', got {self.keypoints!r}")
        if self.mesh_colours not in ("grid", "query"):
            raise ValueError(f"mesh_colours must be 'grid' or 'query', got {self.mesh_colours!r}")
        if self.back_view not in ("guided", "exact"):
            raise ValueError(f"back_view must be 'guided' or 'exact', got {self.back_view!r}")
        if self.smpl_gender not in ("auto", "neutral", "male", "female"):
            raise ValueError(f"smpl_gender must be 'auto', 'neutral', 'male' or 'female', got {self.smpl_gender!r}")


class Reconstructor:
    """Holds a checkpoint's networks; :meth:`reconstruct` turns an image into a :class:`Reconstruction`."""

    def __init__(self, checkpoint: Checkpoint, *, device: str | torch.device = "cpu",
                 body_model: BodyModel | None = None) -> None:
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
        self._body_model = body_model
        self._smpl_models: dict = {}
        self.estimator = None
        if checkpoint.has("body"):
            from refu.inputs.body_estimator import BodyEstimator, BodyEstimatorConfig

            body_config = _stage_config(BodyEstimatorConfig, checkpoint, "body", self.preset.body)
            self.estimator = build_checked(lambda: BodyEstimator(body_config), checkpoint.stages["body"],
                                           name=f"{checkpoint.path} body stage")
            self.estimator.to(self.device).eval()

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str | torch.device = "cpu",
                        body_model: BodyModel | None = None) -> Reconstructor:
        """Load ``path`` (any subset of the stages; see :attr:`missing_stages`)."""
        return cls(load_checkpoint(path), device=device, body_model=body_model)

    def _field(self, stage: str) -> ImplicitField:
        config = _stage_config(FieldConfig, self.checkpoint, stage, self.preset.field_config(stage))
        net = build_checked(lambda: ImplicitField(config), self.checkpoint.stages[stage],
                            name=f"{self.checkpoint.path} {stage} stage")
        return net.to(self.device).eval()

    def target_views(self, options: ReconstructOptions = ReconstructOptions()) -> int:
        """T, the target views a reconstruction with ``options`` renders and refines: the fusion field's
        (1 or 3), else 3 when ``options.views`` is 4, else 1. A :class:`ReconstructionError` (one line, for
        ``refu-recon``) when ``options.views`` asks for what the fusion field does not take."""
        if self.fusion is None:
            return 3 if options.views == 4 else 1
        T = self.fusion.config.target_views
        if options.views is not None and options.views != T + 1:
            raise ReconstructionError(f"{options.views} views asked for, but the fusion field of "
                                      f"{self.checkpoint.path} takes {T + 1} (source and {T} target view"
                                      f"{'s' * (T > 1)}); train a {options.views}-view one with refu-train fusion "
                                      f"--views {options.views}, or leave out --views")
        return T

    @property
    def missing_stages(self) -> list[str]:
        """Stages of the full pipeline the checkpoint lacks."""
        return self.checkpoint.missing(("initial", "refine", "fusion"))

    @property
    def camera(self) -> Camera:
        """The source camera the checkpoint was trained with (yaw 0)."""
        return self.preset.camera

    def body_model(self) -> BodyModel:
        """The body model: the one passed in, else Anny (built once, on first use)."""
        if self._body_model is None:
            from refu.body.anny_backend import AnnyBody

            # On the reconstructor's device: the estimator and body reference optimisation pose it there.
            self._body_model = AnnyBody(verbose=False).to(self.device)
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
        clock = _Clock(progress, cancel)
        clock.start("inputs")
        background = tuple(self.preset.renderer.background or (1.0, 1.0, 1.0))
        inputs = frame_inputs(image, mask, camera=self.camera.with_resolution(self.preset.image_size),
                              background=background, segmentation=options.segmentation)
        return self._run(inputs, body, options, clock)

    @torch.no_grad()
    def rerun(self, inputs: FramedInputs, body: BodyParams | BodyMesh | str | Path | None = None, *,
              options: ReconstructOptions = ReconstructOptions(), progress: Progress | None = None,
              cancel: Callable[[], bool] | None = None) -> Reconstruction:
        """Every stage after the inputs again, from kept ``inputs`` (``rec.inputs``) and a (new) ``body``, as
        :meth:`reconstruct` would run them; ``timings`` then has no ``inputs`` entry."""
        return self._run(inputs, body, options, _Clock(progress, cancel))

    def _run(self, inputs: FramedInputs, body: Any, options: ReconstructOptions, clock: _Clock) -> Reconstruction:
        missing, notes = [], list(inputs.notes)
        sides = target_names(self.target_views(options))[1:]  # refused before any work when it cannot be
        clock.start("body")
        posed = self.pose(body, inputs, options)
        notes += posed.notes
        clock.start("initial")
        initial = encode_initial(self.initial, inputs, posed)
        clock.start("back view")
        # The exact band always holds the threshold, so any tau in (0, 1) is extracted from one grid pass.
        band = (min(options.band[0], options.threshold), max(options.band[1], options.threshold))
        grid = GridSettings(resolution=options.resolution, band=band,
                            record=MESH_KEYS if options.mesh_colours == "grid" else ())
        grids = {"initial": initial_grid(initial, grid)} if options.back_view == "guided" else {}
        back = render_back(initial, inputs.camera, self.preset.renderer, grid=grids.get("initial"))
        coarse_sides = [render_back(initial, inputs.camera, self.preset.renderer, grid=grids.get("initial"),
                                    target=TARGET_VIEWS[name]) for name in sides]
        clock.start("refine")
        refine = ((lambda view: refine_back(self.generator, inputs, view, mirror_average=options.mirror_average))
                  if self.generator is not None else None)
        refined = refine(back) if refine is not None else None
        side_views = tuple(TargetViewRecord(name=name, coarse=view, refined=refine(view) if refine else None)
                           for name, view in zip(sides, coarse_sides))
        if refined is None:
            missing.append("refined back view: the checkpoint has no refine stage")
        clock.start("fusion")
        fusion = (encode_fusion(self.fusion, inputs, posed, back, refined, sides=side_views)
                  if self.fusion is not None else None)
        if fusion is None:
            missing.append("fused mesh: the checkpoint has no fusion stage")
        elif refined is None:
            notes.append("fusion used the coarse back view (no refine stage in the checkpoint)")
        clock.start("meshes")
        surfaces = build_surfaces(initial, fusion, inputs, back, refined, grid=grid,
                                  remove_floaters=options.remove_floaters, progress=clock.fraction, grids=grids,
                                  sides=side_views)
        meshes = reconstruction_meshes(surfaces, options.threshold)
        notes += [f"the {name} mesh is empty at threshold {options.threshold}: the field never reaches it"
                  for name, mesh in meshes.items() if mesh.is_empty]
        clock.stop()
        return Reconstruction(inputs=inputs, posed=posed, initial_field=initial, back_view=back, refined=refined,
                              fusion_field=fusion, surfaces=surfaces, meshes=meshes, threshold=options.threshold,
                              timings=clock.timings, missing=tuple(missing), notes=tuple(notes),
                              side_views=side_views)

    def pose(self, body: Any, inputs: FramedInputs, options: ReconstructOptions) -> PosedBody:
        """Stage 2: ``body`` (see :meth:`reconstruct`) posed and voxelised; None: estimated and fitted."""
        resolution = self.preset.body_resolution
        if isinstance(body, BodyMesh):
            return posed_body(body, resolution)
        if is_smpl_body(body):
            try:
                params, model, said = prepare_smpl_body(body, model_dir=options.smpl_dir, gender=options.smpl_gender,
                                                        models=self._smpl_models)
            except (ImportError, OSError, ValueError) as err:
                raise ReconstructionError(str(err)) from err
            return posed_body(model.pose(params), resolution, params=params, notes=tuple(said))
        if body is not None:
            params = checked_params(body, self.body_model())
            if options.refit_body and options.body_fit_steps > 0:
                return self._refit(params, inputs, options)
            return posed_body(self.body_model().pose(params), resolution, params=params)
        # MediaPipe's landmarks start the body (and join its fit) even without fit steps or an estimator.
        keypoints, said = keypoints_for(inputs, enabled=options.keypoints != "off")
        if self.estimator is None and (keypoints is None or keypoints.world is None):
            raise ReconstructionError("no body parameters: pass body= (a refu.body/1 JSON file); this checkpoint "
                                      "has no body estimator (train one with refu-train body) and MediaPipe gave no "
                                      "3D landmarks to start a body from")
        posed = estimated_body(self.estimator, self.body_model(), self.initial, inputs, steps=options.body_fit_steps,
                               resolution=resolution, keypoints=keypoints,
                               settings=BodyStageSettings(start=options.body_start))
        return replace(posed, notes=said + posed.notes)

    def _refit(self, params: BodyParams, inputs: FramedInputs, options: ReconstructOptions) -> PosedBody:
        """``params`` refined by body reference optimisation against the initial field conditioned on it and
        the mask (and MediaPipe's keypoints), with the settings an estimate's fit uses; ``estimated`` keeps
        ``params``."""
        from refu.inputs.body_fit import BodyFitSettings, BodyFitWeights, optimise_body

        model, resolution, steps = self.body_model(), self.preset.body_resolution, options.body_fit_steps
        keypoints, said = keypoints_for(inputs, enabled=options.keypoints != "off")
        occupancy = encode_initial(self.initial, inputs, posed_body(model.pose(params), resolution, params=params))
        stage = BodyStageSettings()
        fit_settings = BodyFitSettings(lr=stage.lr, occupancy_vertices=stage.occupancy_vertices,
                                       coverage_pixels=stage.coverage_pixels)
        with torch.enable_grad():
            fit = optimise_body(model, params, occupancy=occupancy, mask=inputs.mask[0].to(self.device),
                                camera=inputs.camera, steps=steps, keypoints=keypoints, settings=fit_settings,
                                weights=stage.weights or BodyFitWeights())
        energy = fit.losses[fit.best_step]
        note = f"body: given, then {steps} steps of body reference optimisation from it (energy {energy['total']:.4g})"
        return posed_body(model.pose(fit.after), resolution, params=fit.after, estimated=params, keypoints=keypoints,
                          notes=(*said, note), fit_energy=energy)


def _stage_config(cls, checkpoint: Checkpoint, stage: str, default):
    """The architecture ``stage`` recorded in its checkpoint entry, else ``default`` (older files); an invalid
    one is a :class:`CheckpointError` naming the file."""
    recorded = checkpoint.stages[stage].config
    try:
        return config_from_dict(cls, recorded) if recorded or default is None else default
    except ValueError as e:
        raise CheckpointError(f"{checkpoint.path}: invalid {stage} stage configuration ({e}); the file is damaged "
                              "or was edited") from e


class _Clock:
    """Times the stages, reports progress and polls cancellation between stages."""

    def __init__(self, progress: Progress | None, cancel: Callable[[], bool] | None):
        self.timings: dict[str, float] = {}
        self.progress, self.cancel = progress, cancel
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
