"""Per-stage training samples: a torch ``Dataset`` over a scan folder that renders, samples and
voxelises one subject per item, everything expressed in the SOURCE-CANONICAL frame.

The networks always see the source camera at yaw 0. A sample whose source view is at yaw theta is
therefore expressed in the frame where the subject has been turned by ``R_y(-theta)``: there its
source camera is ``Camera(yaw=0, pitch)``, the back camera ``Camera(yaw=180, pitch)`` and the ray view
``Camera(yaw=phi)``. The subject's mesh itself is never moved (its Embree scene costs 0.2-0.4 s to
build, so one is kept per subject in a small per-process LRU cache): the views are rendered in the
world frame with cameras at yaws theta (source), theta + 180 (back) and theta + phi (random ray view,
phi uniform in [0, 360)); a render does not change when camera and subject turn together, so these
ARE the canonical views. Every 3D quantity is then rotated into the canonical frame by
``R_canon_world = R_y(-theta)`` (:func:`source_canonical_rotation`): occupancy and colour points, ray
origins and directions, and the posed body's vertices before voxelisation. Ray intervals are
recomputed against the canonical box, and the uniform share of occupancy points is drawn in the
canonical box (and labelled after rotating it back), so the field's box [-1, 1]^3 is the canonical
one, which the body volume and the volume encoder cover. ``tests/data/test_dataset.py`` proves the
frames agree (projections onto the source mask, renders of the rotated mesh, the body volume).

Determinism: sample ``index`` of epoch ``e`` draws all its randomness from
``np.random.default_rng([seed, e, index])``, so it does not depend on the worker that builds it, the
order of access or the cache (the source image's photo-like appearance, ``SampleConfig.appearance``,
draws from its own generator, :meth:`RefuDataset.appearance_rng`, so it never moves the other draws).
Call :meth:`RefuDataset.set_epoch` before iterating a DataLoader each epoch (with
``persistent_workers=False``, the default, so each epoch's workers copy the new epoch).
Embree scenes and the body model cannot be pickled: they are built lazily inside each process, and
dropped when the dataset is pickled or forked.

Real scans (``scans=``, :class:`refu.data.thuman.ScanOptions`): splits from a list file, SMPL-X fits
posed by the model their backend needs (:attr:`RefuDataset.conditioning` says which), and source/back
views read from a pre-rendered view cache when one is given (:mod:`refu.data.views`).
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
import torch

from refu.body.model import BodyModel
from refu.body.voxelize import voxelize
from refu.cameras import Camera, rotation_y
from refu.data.appearance import AppearanceConfig, PhotoBank, apply_appearance, face_normals
from refu.data.inside import InsideMethod, inside
from refu.data.points import DEFAULT_POINTS, sample_color_points, sample_occupancy_points
from refu.data.rays import DEFAULT_RAYS, sample_rays
from refu.data.render import MeshRenderer
from refu.data.scans import ScanInfo, ScanSubject, list_scan_folder, load_scan
from refu.data.thuman import ScanOptions, body_params, conditioning
from refu.data.thuman import body_model_factory as factory_for_subjects
from refu.data.views import ViewCache

if TYPE_CHECKING:
    from refu.configs import Preset

Stage = Literal["initial", "refine", "fusion"]
_STAGES = ("initial", "refine", "fusion")


def source_canonical_rotation(source_yaw: float) -> np.ndarray:
    """(3, 3) ``R_canon_world = R_y(-source_yaw)``: world points ``p`` map to ``R @ p`` in the frame
    where the camera at ``source_yaw`` (degrees) becomes the yaw-0 source camera."""
    return rotation_y(-float(source_yaw))


def to_source_canonical(points: np.ndarray, source_yaw: float) -> np.ndarray:
    """World points or directions ``(..., 3)`` -> the source-canonical frame of ``source_yaw``."""
    return np.asarray(points) @ source_canonical_rotation(source_yaw).T


@dataclass(frozen=True)
class SampleConfig:
    """What one training sample holds and how it is drawn (paper section 4.1)."""

    stage: Stage = "initial"
    """initial: source view, points, rays, body volume; fusion: initial + GT back view and camera;
    refine: source view, GT back view and body volume (to run the initial field), no points or rays."""
    image_size: int = 512
    """Side of the square rendered views in pixels (paper 512)."""
    camera: Camera = Camera()
    """Camera template (model, distance, half_extent) at yaw 0 and pitch 0; resolution set to image_size."""
    source_yaws: tuple[float, ...] | None = None
    """Source yaws (degrees) to draw from uniformly; None = any of the 360 integer yaws (paper)."""
    pitch_range: tuple[float, float] = (0.0, 0.0)
    """Uniform range of camera pitch (degrees) for the source/back views and, drawn again, the ray view."""
    n_occupancy: int = DEFAULT_POINTS
    """Occupancy points per sample (paper 5000)."""
    n_color: int = DEFAULT_POINTS
    """Colour points per sample (paper 5000)."""
    n_rays: int = DEFAULT_RAYS
    """Rays from the random view per sample (paper 1000)."""
    foreground_fraction: float = 0.5
    """Share of rays through foreground pixels of the ray view (the rest through background)."""
    occupancy_sigmas: tuple[float, ...] = (0.05, 0.015)
    """Gaussian offsets (world units) of near-surface occupancy points, each drawn with equal probability."""
    uniform_fraction: float = 1 / 16
    """Share of occupancy points uniform in the canonical box [-1, 1]^3."""
    color_sigma: float = 0.01
    """Normal offset (world units) of colour points off the surface."""
    inside_method: InsideMethod = "parity"
    """Occupancy labels: Embree parity (reuses the cached scene, indifferent to face orientation) or winding."""
    body_resolution: int = 128
    """Side of the body occupancy volume V_O (paper 128)."""
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """sRGB colour of empty pixels in the rendered views."""
    appearance: AppearanceConfig = AppearanceConfig()
    """Photo-like appearance of the SOURCE image only (``refu.data.appearance``: shading, photo background,
    jitter, blur, JPEG); the default is flat (the albedo render as it is). Targets (back view, colour points, ray
    colours) and the mask always stay albedo / exact."""

    def __post_init__(self) -> None:
        if self.stage not in _STAGES:
            raise ValueError(f"stage must be one of {_STAGES}, got {self.stage!r}")
        if not isinstance(self.camera, Camera):
            raise TypeError(f"camera must be a refu.cameras.Camera, got {type(self.camera).__name__}")
        if self.camera.yaw != 0.0 or self.camera.pitch != 0.0:
            raise ValueError(f"camera must be a template at yaw 0 and pitch 0 (got yaw {self.camera.yaw}, pitch "
                             f"{self.camera.pitch}); sample yaws come from source_yaws, pitch from pitch_range")
        for name, least in (("image_size", 1), ("body_resolution", 1), ("n_occupancy", 0), ("n_color", 0),
                            ("n_rays", 0)):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {getattr(self, name)!r}")
        if self.source_yaws is not None:
            yaws = tuple(float(y) for y in self.source_yaws)
            if not yaws or not all(np.isfinite(yaws)):
                raise ValueError(f"source_yaws must be None or a non-empty tuple of finite degrees, got "
                                 f"{self.source_yaws!r}")
            object.__setattr__(self, "source_yaws", yaws)
        lo, hi = (float(p) for p in self.pitch_range)
        if not -90.0 < lo <= hi < 90.0:
            raise ValueError(f"pitch_range must be (lo, hi) with -90 < lo <= hi < 90, got {self.pitch_range!r}")
        if not 0.0 <= self.foreground_fraction <= 1.0 or not 0.0 <= self.uniform_fraction <= 1.0:
            raise ValueError("foreground_fraction and uniform_fraction must lie in [0, 1]")
        if not self.occupancy_sigmas or min(self.occupancy_sigmas) <= 0 or self.color_sigma < 0:
            raise ValueError("occupancy_sigmas must be positive (non-empty) and color_sigma non-negative")
        if self.inside_method not in ("parity", "winding"):
            raise ValueError(f"inside_method must be 'parity' or 'winding', got {self.inside_method!r}")
        if len(self.background) != 3 or not all(0.0 <= c <= 1.0 for c in self.background):
            raise ValueError(f"background must be 3 sRGB values in [0, 1], got {self.background!r}")
        if not isinstance(self.appearance, AppearanceConfig):
            raise TypeError(f"appearance must be a refu.data.appearance.AppearanceConfig, got "
                            f"{type(self.appearance).__name__}")
        object.__setattr__(self, "camera", self.camera.with_resolution(int(self.image_size)))

    @property
    def has_points(self) -> bool:
        """Whether samples carry occupancy/colour points and rays (initial and fusion stages)."""
        return self.stage != "refine"

    @property
    def has_back(self) -> bool:
        """Whether samples carry the ground-truth back view (refine and fusion stages)."""
        return self.stage != "initial"

    def source_camera(self, pitch: float = 0.0) -> Camera:
        """The source camera in the source-canonical frame: yaw 0, ``pitch`` degrees."""
        return replace(self.camera, pitch=float(pitch))

    def back_camera(self, pitch: float = 0.0) -> Camera:
        """The back camera in the source-canonical frame: yaw 180, ``pitch`` degrees."""
        return replace(self.camera, yaw=180.0, pitch=float(pitch))

    @classmethod
    def paper(cls, *, stage: Stage = "initial") -> SampleConfig:
        """Paper 4.1: 512^2 views from 360 yaws, 5000 + 5000 points, 1000 rays, 128^3 body volume."""
        return cls(stage=stage)

    @classmethod
    def demo(cls, *, stage: Stage = "initial") -> SampleConfig:
        """CPU demo: 256^2 views and a 64^3 body volume (the demo networks' inputs), paper point/ray counts."""
        return cls(stage=stage, image_size=256, body_resolution=64)

    @classmethod
    def test(cls, *, stage: Stage = "initial") -> SampleConfig:
        """Tests: 64^2 views, 512 + 256 points, 128 rays, 32^3 body volume."""
        return cls(stage=stage, image_size=64, n_occupancy=512, n_color=256, n_rays=128, body_resolution=32)


class PointCounts(Protocol):
    """Per-sample point and ray counts of a training recipe (``refu.training.field_config.FieldTrainingConfig``)."""

    n_occupancy: int
    n_color: int
    n_rays: int


def sample_config(preset: Preset, stage: Stage = "refine", counts: PointCounts | None = None) -> SampleConfig:
    """The per-sample configuration matching ``preset``'s architecture (image size, camera, body volume) for
    ``stage``, with the point and ray counts of the stage's training recipe ``counts``; the ``refine`` stage
    draws no points or rays and takes ``counts`` when given (else the defaults, unused)."""
    if counts is None and stage != "refine":
        raise ValueError(f"the {stage} stage draws points and rays: pass the stage's training recipe as counts")
    points = {} if counts is None else dict(n_occupancy=counts.n_occupancy, n_color=counts.n_color,
                                            n_rays=counts.n_rays)
    return SampleConfig(stage=stage, image_size=preset.image_size, camera=preset.camera,
                        body_resolution=preset.body_resolution, **points)


@dataclass(frozen=True, eq=False)
class TrainingSample:
    """One subject seen from one source yaw; 3D values in the source-canonical frame (world box units).
    Fields a stage does not use are None (see :class:`SampleConfig`)."""

    subject_index: torch.Tensor
    """() int64 index of the subject in the dataset's split."""
    subject_id: str
    """The subject's folder name."""
    cm_per_unit: torch.Tensor
    """() float32 centimetres per world unit (for metrics in cm)."""
    source_yaw: torch.Tensor
    """() float32 world yaw (degrees, [0, 360)) of the source view: provenance; the networks see yaw 0."""
    pitch: torch.Tensor
    """() float32 pitch (degrees) of the source and back cameras."""
    source_camera: Camera
    """Canonical source camera (yaw 0)."""
    image: torch.Tensor
    """(3, H, W) float32 source view, sRGB in [0, 1], row 0 at the top."""
    mask: torch.Tensor
    """(1, H, W) float32 source silhouette, 1 on the subject."""
    body_volume: torch.Tensor
    """(1, D, H, W) float32 body occupancy V_O, (z, y, x) index order over the canonical box."""
    back_camera: Camera | None = None
    """Canonical back camera (yaw 180); refine and fusion."""
    back_image: torch.Tensor | None = None
    """(3, H, W) float32 ground-truth back view; refine and fusion."""
    back_mask: torch.Tensor | None = None
    """(1, H, W) float32 back silhouette; refine and fusion."""
    occ_points: torch.Tensor | None = None
    """(N, 3) float32 occupancy query points, near-surface first, uniform last."""
    occ_alpha: torch.Tensor | None = None
    """(N,) float32 ground-truth occupancy, 1 inside."""
    color_points: torch.Tensor | None = None
    """(M, 3) float32 near-surface colour query points."""
    color_rgb: torch.Tensor | None = None
    """(M, 3) float32 sRGB of the surface point each colour point came from."""
    ray_camera: Camera | None = None
    """Canonical camera of the ray view (yaw phi in [0, 360), pitch drawn from pitch_range)."""
    ray_origins: torch.Tensor | None = None
    """(R, 3) float32 ray origins."""
    ray_directions: torch.Tensor | None = None
    """(R, 3) float32 unit ray directions."""
    ray_near: torch.Tensor | None = None
    """(R,) float32 ray parameter where a ray enters the canonical box [-1, 1]^3."""
    ray_far: torch.Tensor | None = None
    """(R,) float32 ray parameter where it leaves (= near for a ray missing the box)."""
    ray_rgb: torch.Tensor | None = None
    """(R, 3) float32 ground-truth pixel colour (the background colour off the subject)."""
    ray_mask: torch.Tensor | None = None
    """(R,) float32 ground-truth silhouette of the ray's pixel."""

    def __post_init__(self) -> None:
        h, w = self.image.shape[-2:]
        d = self.body_volume.shape[-1]
        n = -1 if self.occ_points is None else self.occ_points.shape[0]
        m = -1 if self.color_points is None else self.color_points.shape[0]
        r = -1 if self.ray_origins is None else self.ray_origins.shape[0]
        expected = {"subject_index": (), "cm_per_unit": (), "source_yaw": (), "pitch": (), "image": (3, h, w),
                    "mask": (1, h, w), "body_volume": (1, d, d, d), "back_image": (3, h, w), "back_mask": (1, h, w),
                    "occ_points": (n, 3), "occ_alpha": (n,), "color_points": (m, 3), "color_rgb": (m, 3),
                    "ray_origins": (r, 3), "ray_directions": (r, 3), "ray_near": (r,), "ray_far": (r,),
                    "ray_rgb": (r, 3), "ray_mask": (r,)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is not None and tuple(value.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")


@dataclass(frozen=True, eq=False)
class TrainingBatch:
    """``B`` stacked :class:`TrainingSample` s: every tensor gains a leading ``B`` (e.g. image (B, 3, H, W),
    occ_points (B, N, 3), body_volume (B, 1, D, H, W)); ids and cameras become length-B tuples."""

    subject_index: torch.Tensor
    subject_id: tuple[str, ...]
    cm_per_unit: torch.Tensor
    source_yaw: torch.Tensor
    pitch: torch.Tensor
    source_camera: tuple[Camera, ...]
    image: torch.Tensor
    mask: torch.Tensor
    body_volume: torch.Tensor
    back_camera: tuple[Camera, ...] | None = None
    back_image: torch.Tensor | None = None
    back_mask: torch.Tensor | None = None
    occ_points: torch.Tensor | None = None
    occ_alpha: torch.Tensor | None = None
    color_points: torch.Tensor | None = None
    color_rgb: torch.Tensor | None = None
    ray_camera: tuple[Camera, ...] | None = None
    ray_origins: torch.Tensor | None = None
    ray_directions: torch.Tensor | None = None
    ray_near: torch.Tensor | None = None
    ray_far: torch.Tensor | None = None
    ray_rgb: torch.Tensor | None = None
    ray_mask: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.subject_id)

    def to(self, device: torch.device | str) -> TrainingBatch:
        """A copy with every tensor on ``device``."""
        return self._map(lambda t: t.to(device, non_blocking=True))

    def pin_memory(self) -> TrainingBatch:
        """A copy in pinned memory (DataLoader calls this when ``pin_memory=True``)."""
        return self._map(lambda t: t.pin_memory())

    def _map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> TrainingBatch:
        return replace(self, **{f.name: fn(getattr(self, f.name)) for f in dataclasses.fields(self)
                                if isinstance(getattr(self, f.name), torch.Tensor)})


def collate(samples: Sequence[TrainingSample]) -> TrainingBatch:
    """Stack samples of one stage into a :class:`TrainingBatch` (``DataLoader(collate_fn=collate)``)."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    if not all(isinstance(s, TrainingSample) for s in samples):
        raise TypeError("collate takes TrainingSample objects (from RefuDataset)")
    out = {}
    for f in dataclasses.fields(TrainingSample):
        values = [getattr(s, f.name) for s in samples]
        present = [v is not None for v in values]
        if not any(present):
            out[f.name] = None
        elif not all(present):
            raise ValueError(f"samples disagree on {f.name!r} (some None): they come from different stages")
        elif isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise ValueError(f"samples disagree on the shape of {f.name!r}: {sorted(shapes)}")
            out[f.name] = torch.stack(values)
        else:
            out[f.name] = tuple(values)
    return TrainingBatch(**out)


@dataclass(eq=False)
class _CachedSubject:
    """What one process keeps per recently used subject: the loaded scan, its Embree scene, its posed body."""

    scan: ScanSubject
    renderer: MeshRenderer
    body_vertices: np.ndarray | None = None
    """(V, 3) posed body in the world box, filled on first use."""
    body_faces: np.ndarray | None = None
    face_normals: np.ndarray | None = None
    """(F, 3) float32 unit face normals of the mesh in the WORLD frame, filled on first use (shading)."""


BodyModelFactory = Callable[[], BodyModel]


class RefuDataset(torch.utils.data.Dataset):
    """Training samples of one split of a scan folder (refu layout, or any layout ``list_scan_folder`` reads).

    Item ``i`` is subject ``i // views_per_subject`` from a source yaw drawn with the generator of
    :meth:`rng`; ``len`` is ``subjects x views_per_subject``."""

    def __init__(self, root: str | Path, *, split: str | None = "train", config: SampleConfig | None = None,
                 seed: int = 0, views_per_subject: int = 1, cache_size: int = 8,
                 body_model_factory: BodyModelFactory | None = None,
                 layout: Literal["auto", "refu", "generic", "thuman2"] = "auto",
                 scans: ScanOptions | None = None) -> None:
        """``split``: a split named in ``root/index.json`` or in ``scans.split_file``, or None for every
        subject. ``cache_size``: subjects (mesh + Embree scene + posed body) kept per process.
        ``body_model_factory()`` builds the body model once per process (default: what the subjects' fits
        need, :func:`refu.data.thuman.body_model_factory`: Anny (~2 s) or SMPL-X from ``scans.smpl_dir``); it
        travels to DataLoader workers with the dataset, so under ``spawn`` it must be picklable (not a
        lambda). ``scans`` (layout, split file, fits folder, SMPL-X files) replaces ``layout`` when given."""
        self.config = SampleConfig() if config is None else config
        if not isinstance(self.config, SampleConfig):
            raise TypeError(f"config must be a SampleConfig, got {type(self.config).__name__}")
        if views_per_subject < 1 or cache_size < 1:
            raise ValueError(f"views_per_subject and cache_size must be >= 1, got {views_per_subject}, {cache_size}")
        scans = ScanOptions(layout=layout) if scans is None else scans
        listing = list_scan_folder(root, layout=scans.layout, body_root=scans.body_root)
        self.root = Path(root)
        self.split = split
        self.scans = scans
        self.subjects: tuple[ScanInfo, ...] = _select_split(listing, split, scans.splits())
        missing = [s.id for s in self.subjects if s.body_path is None]
        if missing:
            shown = ", ".join(missing[:10]) + (f" (and {len(missing) - 10} more)" if len(missing) > 10 else "")
            raise ValueError(f"{len(missing)} subject(s) of {self.root} (split {split!r}) have no body parameters: "
                             f"{shown}. Every stage needs the body occupancy volume V_O: add <subject>/body.json "
                             f"in the refu.body/1 format (refu-synth writes it; for real scans fit a body model), "
                             f"or leave these subjects out of the split")
        self.seed = int(seed)
        self.views_per_subject = int(views_per_subject)
        self.cache_size = int(cache_size)
        if body_model_factory is None:
            body_model_factory = factory_for_subjects(self.subjects, scans)
        self.body_model_factory = body_model_factory
        self.views = None if scans.view_cache is None else ViewCache.for_folder(
            scans.view_cache, self.root, self.config.camera, self.config.background)
        """Pre-rendered source/back views (``refu.data.views``), or None."""
        self.conditioning = conditioning(body_model_factory)
        """The body model behind V_O, as checkpoints record it: "anny", "smplx (neutral)", ..."""
        self._epoch = 0
        self._reset_process_state()

    # ------------------------------------------------------------------------------ protocol
    def __len__(self) -> int:
        return len(self.subjects) * self.views_per_subject

    def __getitem__(self, index: int) -> TrainingSample:
        return self.assemble(index)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.update(_cache=OrderedDict(), _body_model=None, _pid=None,  # Embree scenes cannot be pickled
                     _photos=None)  # the photographs are read again in each process
        return state

    @property
    def epoch(self) -> int:
        return self._epoch

    def set_epoch(self, epoch: int) -> None:
        """Draw the next samples from epoch ``epoch``'s generators (call before each epoch's DataLoader loop)."""
        if int(epoch) != epoch or epoch < 0:
            raise ValueError(f"epoch must be a non-negative integer, got {epoch!r}")
        self._epoch = int(epoch)

    def rng(self, index: int) -> np.random.Generator:
        """The generator of item ``index`` in the current epoch: ``default_rng([seed, epoch, index])``."""
        return np.random.default_rng([self.seed, self._epoch, int(index)])

    # ------------------------------------------------------------------------------ sampling
    def assemble(self, index: int, *, timings: dict[str, float] | None = None) -> TrainingSample:
        """Item ``index``; when ``timings`` is given, seconds spent per part are added to it (keys: load,
        renders, appearance, occupancy, color, rays, body, tensors)."""
        if int(index) != index or not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for a dataset of {len(self)} items")
        index = int(index)
        clock = _Clock(timings)
        cfg = self.config
        subject_index = index // self.views_per_subject
        entry = self._subject(subject_index)
        clock.lap("load")
        mesh, renderer = entry.scan.mesh, entry.renderer
        rng = self.rng(index)
        theta = float(rng.integers(0, 360)) if cfg.source_yaws is None else float(rng.choice(cfg.source_yaws)) % 360
        pitch = float(rng.uniform(*cfg.pitch_range))
        phi = float(rng.uniform(0.0, 360.0))
        ray_pitch = float(rng.uniform(*cfg.pitch_range))
        R = source_canonical_rotation(theta)
        bg = cfg.background
        source = self._view(entry, theta, pitch)
        back = self._view(entry, theta + 180.0, pitch) if cfg.has_back else None
        ray_world = replace(cfg.camera, yaw=theta + phi, pitch=ray_pitch)
        ray_view = renderer.render(ray_world, background=bg) if cfg.has_points else None
        clock.lap("renders")
        source_rgb = self._source_image(entry, source, theta, pitch, index)
        clock.lap("appearance")
        fields: dict = {}
        if cfg.has_points:
            n_uniform = int(round(cfg.n_occupancy * cfg.uniform_fraction))
            near = sample_occupancy_points(mesh, cfg.n_occupancy - n_uniform, rng, sigma=cfg.occupancy_sigmas,
                                           uniform_fraction=0.0, method=cfg.inside_method, caster=renderer.caster)
            uniform = rng.uniform(-1.0, 1.0, size=(n_uniform, 3))  # canonical box; labelled in the world frame
            uniform_alpha = inside(mesh, uniform @ R, method=cfg.inside_method, caster=renderer.caster)
            fields["occ_points"] = np.concatenate([near.points @ R.T, uniform])
            fields["occ_alpha"] = np.concatenate([near.alpha, uniform_alpha])
            clock.lap("occupancy")
            color = sample_color_points(mesh, cfg.n_color, rng, sigma_normal=cfg.color_sigma)
            fields["color_points"], fields["color_rgb"] = color.points @ R.T, color.colors
            clock.lap("color")
            rays = sample_rays(ray_world, ray_view, cfg.n_rays, rng, foreground_fraction=cfg.foreground_fraction)
            origins, directions = rays.origins @ R.T, rays.directions @ R.T
            near_t, far_t = cfg.camera.box_interval(origins, directions)  # the canonical box, not the world one
            fields.update(ray_origins=origins, ray_directions=directions, ray_near=near_t, ray_far=far_t,
                          ray_rgb=rays.colors, ray_mask=rays.mask)
            clock.lap("rays")
        body_vertices, body_faces = self._posed_body(entry)
        volume = voxelize(body_vertices @ R.T, body_faces, resolution=cfg.body_resolution)
        clock.lap("body")
        extra = {k: _tensor(v) for k, v in fields.items()}
        if back is not None:
            extra.update(back_camera=cfg.back_camera(pitch), back_image=_image(back.rgb),
                         back_mask=_tensor(back.mask[None]))
        if cfg.has_points:
            extra["ray_camera"] = replace(cfg.camera, yaw=phi, pitch=ray_pitch)
        sample = TrainingSample(
            subject_index=torch.tensor(subject_index, dtype=torch.int64), subject_id=entry.scan.id,
            cm_per_unit=torch.tensor(entry.scan.cm_per_unit, dtype=torch.float32),
            source_yaw=torch.tensor(theta, dtype=torch.float32), pitch=torch.tensor(pitch, dtype=torch.float32),
            source_camera=cfg.source_camera(pitch), image=_image(source_rgb), mask=_tensor(source.mask[None]),
            body_volume=_tensor(volume[None]), **extra)
        clock.lap("tensors")
        return sample

    def _view(self, entry: _CachedSubject, yaw: float, pitch: float):
        """The source-type view at ``yaw``, ``pitch``: pre-rendered when the view cache holds it, else rendered."""
        if self.views is not None:
            view = self.views.load(entry.scan.id, yaw, pitch)
            if view is not None:
                return view
        return entry.renderer.render(replace(self.config.camera, pitch=pitch).with_yaw(yaw),
                                     background=self.config.background)

    def appearance_rng(self, index: int) -> np.random.Generator:
        """The generator of item ``index``'s source-image appearance in the current epoch:
        ``default_rng([seed, epoch, index, 1])``, apart from :meth:`rng` so that a photo-like appearance never
        moves the item's other draws (yaws, points, rays are the flat ones)."""
        return np.random.default_rng([self.seed, self._epoch, int(index), 1])

    def _source_image(self, entry: _CachedSubject, source, yaw: float, pitch: float, index: int) -> np.ndarray:
        """(H, W, 3) float32 source image: ``source.rgb`` under a flat appearance, else the photo-like image
        (:func:`refu.data.appearance.apply_appearance`; light in the world-yaw source camera's frame, which is
        the canonical source camera's: camera and subject turn together)."""
        appearance = self.config.appearance
        if appearance.is_flat:
            return source.rgb
        camera = replace(self.config.camera, pitch=pitch).with_yaw(yaw)
        if source.face_ids is None and appearance.shading_probability > 0:  # a cached PNG view: render for its faces
            source = entry.renderer.render(camera, background=self.config.background)
        if entry.face_normals is None:
            entry.face_normals = face_normals(entry.scan.mesh.vertices, entry.scan.mesh.faces)
        if appearance.background_probability > 0 and self._photos is None:
            self._photos = PhotoBank(appearance.backgrounds)
        normals_cam = entry.face_normals @ camera.R_world_cam.astype(np.float32)  # rows: R_cam_world @ n
        return apply_appearance(source, normals_cam, appearance, self.appearance_rng(index), photos=self._photos,
                                background=self.config.background)

    # ------------------------------------------------------------------------ per-process state
    def _reset_process_state(self) -> None:
        self._cache: OrderedDict[int, _CachedSubject] = OrderedDict()
        self._photos: PhotoBank | None = None
        self._body_model: BodyModel | None = None
        self._pid: int | None = os.getpid()

    def _subject(self, subject_index: int) -> _CachedSubject:
        if self._pid != os.getpid():  # a forked DataLoader worker: never reuse the parent's Embree scenes
            self._reset_process_state()
        entry = self._cache.get(subject_index)
        if entry is not None:
            self._cache.move_to_end(subject_index)
            return entry
        scan = load_scan(self.subjects[subject_index], with_body=True)
        if scan.body is None:
            raise ValueError(f"subject {scan.id} ({scan.source_path}): its body parameters could not be read; "
                             f"the body volume V_O needs them")
        mesh = scan.mesh
        reach = float(np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 2]).max())
        if reach > 1.0:
            warnings.warn(f"subject {scan.id} reaches {reach:.2f} units from the vertical axis: turned to some source "
                          f"yaws, parts of it leave the canonical box [-1, 1]^3 (cut from V_O, outside the field)",
                          stacklevel=3)
        if self.config.inside_method == "winding":
            mesh = _outward(mesh, scan.id)
            scan = replace(scan, mesh=mesh)
        entry = _CachedSubject(scan=scan, renderer=MeshRenderer(mesh))
        self._cache[subject_index] = entry
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return entry

    def _posed_body(self, entry: _CachedSubject) -> tuple[np.ndarray, np.ndarray]:
        if entry.body_vertices is None:
            model = self._get_body_model()
            backend = entry.scan.body.get("backend")
            if model.name != backend:
                raise ValueError(f"subject {entry.scan.id}: body parameters are for backend {backend!r} but "
                                 f"the body model is {model.name!r}; pass body_model_factory= building a "
                                 f"{backend!r} model")
            params = body_params(entry.scan.body, model, source=f"subject {entry.scan.id}")
            if params.normalisation is None:
                raise ValueError(f"subject {entry.scan.id}: body parameters lack the normalisation into the box")
            posed = model.pose(params)
            entry.body_vertices, entry.body_faces = np.asarray(posed.vertices), np.asarray(posed.faces)
        return entry.body_vertices, entry.body_faces

    def body_model(self) -> BodyModel:
        """This process's body model (built on first use), the one that poses the subjects' fits."""
        return self._get_body_model()

    def _get_body_model(self) -> BodyModel:
        if self._body_model is None:
            if self.body_model_factory is not None:
                self._body_model = self.body_model_factory()
            else:
                from refu.body.anny_backend import AnnyBody

                self._body_model = AnnyBody()
        return self._body_model


# ------------------------------------------------------------------------------------ helpers
def _select_split(listing, split: str | None, given: dict[str, tuple[str, ...]] | None = None
                  ) -> tuple[ScanInfo, ...]:
    """The subjects of ``split``, by id, from ``given`` (a split file) or else the folder's index.json."""
    if split is None:
        return tuple(listing.subjects)
    splits, source = (listing.splits, listing.root / "index.json") if given is None else (given, "the split file")
    if not splits:
        raise ValueError(f"{listing.root} defines no splits (no index.json with 'splits'): give a split file "
                         f"(--splits FILE, see refu.data.thuman; refu-data split writes one), or pass split=None "
                         f"to use all {len(listing.subjects)} subjects")
    if split not in splits:
        raise ValueError(f"split {split!r} is not in {source}; its splits are {sorted(splits)}")
    members = set(splits[split])
    chosen = tuple(s for s in listing.subjects if s.id in members)
    if not chosen:
        sizes = ", ".join(f"{k} ({sum(s.id in set(v) for s in listing.subjects)})" for k, v in sorted(splits.items()))
        raise ValueError(f"split {split!r} of {listing.root} has no usable subjects ({source} lists "
                         f"{len(splits[split])}); splits with their subjects found: {sizes}")
    return chosen


def _outward(mesh, subject_id: str):
    """``mesh`` with outward faces: flipped (with a warning) when its signed volume is negative."""
    tri = mesh.vertices[mesh.faces]
    signed_volume = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
    if signed_volume >= 0:
        return mesh
    warnings.warn(f"subject {subject_id}: mesh is inside out (signed volume {signed_volume:.4f}); faces flipped "
                  f"for winding-number labels", stacklevel=3)
    uvs = None if mesh.face_uvs is None else mesh.face_uvs[:, ::-1]
    return replace(mesh, faces=mesh.faces[:, ::-1], face_uvs=uvs)


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def _image(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) -> (3, H, W) float32."""
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32))


class _Clock:
    """Adds the seconds since the previous lap to ``timings[name]`` (no-op when timings is None)."""

    def __init__(self, timings: dict[str, float] | None) -> None:
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, name: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[name] = self.timings.get(name, 0.0) + now - self.last
            self.last = now
