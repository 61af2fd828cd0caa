"""ImplicitField: ReFu's occupancy and texture field G(p, C(p)) = (alpha, c, gamma) of the initial stage
(paper 3.2) and the fusion stage (3.3.2), as one object that encodes its condition once and then answers
point queries in chunks, so training, volume rendering, mesh extraction and the viewer all use it alike.

``encode`` runs the encoders once per subject: E_I (stacked hourglass) on the source image, E_V (3D CNN)
on the body occupancy V_O, and, in the fusion stage, a second hourglass on the back view; the result is
a frozen :class:`FieldCondition`. ``query`` then evaluates any number of world points: it projects them
with the source camera, pi(p) (``Camera.project``, image coordinates x right, y down), samples
S(F_I, pi(p)), S(F_V, p) and the positional encoding of p, runs the MLP G and decodes and composites its
outputs (``refu.nets.implicit_mlp``) into a frozen :class:`FieldOutputs`. ``query_fn`` wraps a condition
into the ``PointQuery`` callable of ``refu.rendering.volume``. Everything is in the world frame of
``refu.cameras`` (box [-1, 1]^3, +Y up, the source camera on +Z); images are sRGB in [0, 1] and are
normalised inside the field (``FieldConfig.image_mean``/``image_std``), so callers never do it.

The query contract, written once here: a query (:class:`PointQuery`) returns a :data:`QueryResult`, a
:class:`FieldOutputs` (or, for analytic test fields, a mapping with the same keys), and every reader (the
volume renderer, grid and mesh extraction, the cached renderer) reads it through :func:`read_output`, which
names what is missing or mis-shaped; :func:`query_like` says what dtype and device query points take. A new
per-point output is a field of :class:`FieldOutputs` filled in ``_query_chunk``, in this file alone.

Fusion stage, one encoder or two: the back view gets its OWN hourglass (same architecture, separate
weights, ``ImplicitField.back_image_encoder``). The paper's condition (eq. 12) names a feature map
F_{I_trg} beside F_I and says the fusion network is otherwise that of the initial stage; it does not say
the two share weights, and the inputs differ in kind: at inference I_trg is the refinement generator's
output (trained against ground-truth back renders) while I is a photograph, and the back features must
describe the surface facing away from the source camera. Separate weights let each encoder specialise
(and let the back encoder start from the initial stage's E_I); they cost parameters (14.4 M more in the
``paper`` preset, 0.29 M in ``demo``), not compute, since each image goes through one hourglass either
way. The back view is sampled at its own camera's projection pi_trg(p) (eq. 12 and 13 write pi(p) for
both views, which can only mean each image's own camera).

Target views, one or three (``FieldConfig.target_views``, T): the paper's default conditions the fusion
field on the back view alone (T = 1); its 4-view variant (supplementary C.2) on the back, left and right
views (T = 3; source yaw + 180, + 90, + 270 degrees, in that order). C(p) then holds the source feature and
one target feature per view, each sampled at its own camera's projection, and the gammas are a softmax over
T + 2 channels (source, each target view in order, predicted colour). The T target views share ONE encoder
(``back_image_encoder``): they are the same kind of image (the same refinement generator's output, trained
against ground-truth renders of the unseen side), the camera that tells them apart enters through pi_t(p) and
the MLP, which sees the views' features in a fixed order, and one encoder keeps the parameter count of the
2-view field (the 4-view field's encoders load from a 2-view fusion checkpoint), where T encoders would
triple the target encoder's parameters for inputs of one kind. The T images go through it as one batch.
Per-view outputs are stacked along the channel axis: ``back_rgb (B, N, 3T)`` and ``uv_back (B, N, 2T)`` (view t
at channels ``3t:3t+3`` and ``2t:2t+2``); T = 1 is exactly the 2-view field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, Union

import torch
from torch import nn

from refu.cameras import Camera
from refu.nets.encoding import PositionalEncodingConfig, positional_encoding
from refu.nets.hourglass import HourglassConfig, StackedHourglass
from refu.nets.implicit_mlp import (Activation, DecodedOutputs, ImplicitMLP, ImplicitMLPConfig, composite_fusion,
                                    composite_initial, condition_features, decode_fusion, decode_initial,
                                    num_outputs)
from refu.nets.sampling import sample_image, sample_volume
from refu.nets.volume_encoder import VolumeEncoder, VolumeEncoderConfig

Stage = Literal["initial", "fusion"]

TARGET_VIEW_COUNTS = (1, 3)
"""Target views a fusion field may take: 1 (the back view, the paper's default) or 3 (back, left, right: the
4-view variant of supplementary C.2)."""

BOX_BOUND = 1.0
"""Half-size of the world box [-1, 1]^3 that V_O and F_V cover (``refu.cameras``)."""


@dataclass(frozen=True)
class FieldConfig:
    """Architecture and query options of :class:`ImplicitField` (encoders, MLP, chunking, normalisation)."""

    stage: Stage = "initial"
    """``initial`` (source image + body, 5 outputs) or ``fusion`` (adds the back view, 7 outputs; with
    ``target_views`` 3, the back, left and right views, 9 outputs)."""
    hourglass: HourglassConfig = HourglassConfig()
    """Image encoder E_I (and the fusion stage's back-view encoder); ``in_channels`` must be 3."""
    volume: VolumeEncoderConfig = VolumeEncoderConfig()
    """Body-volume encoder E_V; ``in_channels`` must be 1 (V_O)."""
    encoding: PositionalEncodingConfig = PositionalEncodingConfig()
    """Positional encoding of the query point appended to the condition."""
    mlp_hidden: tuple[int, ...] = (1024, 512, 256, 128)
    """Hidden widths of G (the condition is fed to every hidden layer)."""
    mlp_activation: Activation = "leaky_relu"
    """Hidden non-linearity of G."""
    chunk: int = 16384
    """Query points per MLP call, summed over the batch (N is sliced into pieces of max(1, chunk // B))."""
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    """Per-channel mean subtracted from the sRGB [0, 1] images before E_I."""
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    """Per-channel divisor applied after the mean (0.5 and 0.5 map [0, 1] to [-1, 1], as PIFu)."""
    target_views: int = 1
    """Target views T the fusion field is conditioned on: 1 (the back view) or 3 (back, left, right: the 4-view
    variant); the initial stage ignores it. Checkpoints written before it existed mean 1."""

    def __post_init__(self) -> None:
        if self.stage not in ("initial", "fusion"):
            raise ValueError(f"stage must be 'initial' or 'fusion', got {self.stage!r}")
        if self.target_views not in TARGET_VIEW_COUNTS or isinstance(self.target_views, bool):
            raise ValueError(f"target_views must be 1 (the back view) or 3 (back, left, right), got "
                             f"{self.target_views!r}")
        if self.hourglass.in_channels != 3:
            raise ValueError(f"hourglass.in_channels must be 3 (RGB), got {self.hourglass.in_channels}")
        if self.volume.in_channels != 1:
            raise ValueError(f"volume.in_channels must be 1 (the body occupancy), got {self.volume.in_channels}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be positive, got {self.chunk}")
        if len(self.image_mean) != 3 or len(self.image_std) != 3 or min(self.image_std) <= 0:
            raise ValueError(f"image_mean and image_std need 3 entries, std positive; got "
                             f"{self.image_mean}, {self.image_std}")
        object.__setattr__(self, "mlp_hidden", tuple(int(w) for w in self.mlp_hidden))
        _ = self.mlp  # builds G's config now, so bad widths or activations fail here

    @property
    def num_targets(self) -> int:
        """Target views in C(p): 0 (initial) or ``target_views`` (fusion)."""
        return 0 if self.stage == "initial" else int(self.target_views)

    @property
    def num_images(self) -> int:
        """Images whose pixel-aligned features enter C(p): 1 (initial) or 1 + T (fusion: source and targets)."""
        return 1 + self.num_targets

    @property
    def num_gammas(self) -> int:
        """Gamma channels: 1 (initial) or T + 2 (fusion: source, each target view, predicted colour)."""
        return 1 if self.stage == "initial" else self.num_targets + 2

    @property
    def mlp(self) -> ImplicitMLPConfig:
        """Configuration of G, with ``in_features`` the width of the condition this field assembles."""
        width = condition_features(image_channels=self.hourglass.out_channels,
                                   volume_channels=self.volume.out_channels, encoding=self.encoding,
                                   num_images=self.num_images)
        out = num_outputs(self.stage) + (self.num_targets - 1 if self.stage == "fusion" else 0)
        return ImplicitMLPConfig(in_features=width, hidden=self.mlp_hidden, out_features=out,
                                 activation=self.mlp_activation)

    def with_stage(self, stage: Stage) -> FieldConfig:
        """The same architecture for another stage (the fusion field of an initial-stage preset)."""
        return dataclasses.replace(self, stage=stage)

    @classmethod
    def paper(cls, *, stage: Stage = "initial") -> FieldConfig:
        """Paper sizes: 512^2 -> 256 x 128^2, 128^3 -> 32 x 32^3, PE F = 10, MLP (1024, 512, 256, 128)."""
        return cls(stage=stage, hourglass=HourglassConfig.paper(), volume=VolumeEncoderConfig.paper(),
                   encoding=PositionalEncodingConfig.paper(), mlp_hidden=(1024, 512, 256, 128))

    @classmethod
    def demo(cls, *, stage: Stage = "initial") -> FieldConfig:
        """CPU demo: 256^2 -> 64 x 64^2 (one stack), 64^3 -> 16 x 16^3, PE F = 6, MLP (256, 128, 64, 32)."""
        return cls(stage=stage, hourglass=HourglassConfig.demo(), volume=VolumeEncoderConfig.demo(),
                   encoding=PositionalEncodingConfig.demo(), mlp_hidden=(256, 128, 64, 32))

    @classmethod
    def test(cls, *, stage: Stage = "initial") -> FieldConfig:
        """Tests: 64^2 -> 8 x 16^2 (two stacks), 32^3 -> 8 x 8^3, PE F = 2, MLP (16, 8), 256-point chunks."""
        return cls(stage=stage, hourglass=dataclasses.replace(HourglassConfig.test(), input_size=64),
                   volume=dataclasses.replace(VolumeEncoderConfig.test(), input_size=32),
                   encoding=PositionalEncodingConfig.test(), mlp_hidden=(16, 8), chunk=256)


# ------------------------------------------------------------------------------------ pure helpers
def normalise_image(image: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """``(B, 3, H, W)`` sRGB [0, 1] -> ``(image - mean) / std`` per channel (same dtype/device)."""
    m = image.new_tensor(tuple(mean))[:, None, None]
    s = image.new_tensor(tuple(std))[:, None, None]
    return (image - m) / s


def project_points(cameras: Sequence[Camera], points: torch.Tensor) -> torch.Tensor:
    """pi(p) per subject: ``points (B, N, 3)`` world, one camera per subject -> ``(B, N, 2)`` normalised
    image coordinates (x right, y down; [-1, 1] inside the image). One batched projection when all the
    cameras are equal."""
    if len(cameras) != points.shape[0]:
        raise ValueError(f"need one camera per subject ({points.shape[0]}), got {len(cameras)}")
    if all(c == cameras[0] for c in cameras):
        return cameras[0].project(points)[0]
    return torch.stack([cam.project(points[b])[0] for b, cam in enumerate(cameras)])


def _pixel_major(features: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """Feature maps in channels-last memory order (same values and shape): ``grid_sample`` then reads a
    pixel's channels contiguously, measured ~4x faster forward and ~1.5x forward + backward for the paper's
    256 x 128^2 map on this CPU (F_V, 32 x 32^3, gains little and stays as it is)."""
    return tuple(f.contiguous(memory_format=torch.channels_last) for f in features)


def _as_cameras(name: str, camera: Camera | Sequence[Camera], batch: int) -> tuple[Camera, ...]:
    if isinstance(camera, Camera):
        return (camera,) * batch
    cams = tuple(camera) if isinstance(camera, Sequence) else ()
    if len(cams) != batch or not all(isinstance(c, Camera) for c in cams):
        raise ValueError(f"{name} must be a Camera or a sequence of {batch} Cameras (one per subject), got "
                         f"{len(cams)} item(s) of types {sorted({type(c).__name__ for c in cams})}")
    return cams


def _check_image(name: str, image: torch.Tensor, config: HourglassConfig, batch: int | None = None) -> None:
    if not isinstance(image, torch.Tensor) or image.ndim != 4 or image.shape[1] != 3:
        shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
        raise ValueError(f"{name} must be a (B, 3, H, W) sRGB tensor, got {shape}")
    if not image.is_floating_point():
        raise ValueError(f"{name} must be floating point sRGB in [0, 1], got {image.dtype}")
    m = config.size_multiple
    if image.shape[2] % m or image.shape[3] % m:
        raise ValueError(f"{name} height and width must be multiples of {m} (the hourglass), got "
                         f"{tuple(image.shape[2:])}")
    if batch is not None and image.shape[0] != batch:
        raise ValueError(f"{name} must have batch size {batch} (the source image's), got {image.shape[0]}")


def _target_views(back_image: torch.Tensor, back_camera, config: FieldConfig, batch: int
                  ) -> tuple[torch.Tensor, tuple[Camera, ...]]:
    """The target views and cameras of :meth:`ImplicitField.encode`, checked, as view-major rows:
    ``(T * B, 3, H, W)`` and ``T * B`` cameras."""
    T = config.num_targets
    if isinstance(back_image, torch.Tensor) and back_image.ndim == 5:
        if back_image.shape[1] != T:
            raise ValueError(f"back_image holds {back_image.shape[1]} target views (B, T, 3, H, W), this fusion "
                             f"field takes target_views = {T}")
        images = back_image.transpose(0, 1).reshape(-1, *back_image.shape[2:])  # view-major
        _check_image("back_image", back_image[:, 0], config.hourglass, batch=batch)
    elif T == 1:
        _check_image("back_image", back_image, config.hourglass, batch=batch)
        return back_image, _as_cameras("back_camera", back_camera, batch)
    else:
        shape = tuple(back_image.shape) if isinstance(back_image, torch.Tensor) else type(back_image).__name__
        raise ValueError(f"this fusion field takes {T} target views: back_image must be (B, {T}, 3, H, W), got {shape}")
    if T == 1 and (isinstance(back_camera, Camera) or len(back_camera) != 1):
        back_camera = (back_camera,)
    cams = tuple(back_camera) if isinstance(back_camera, Sequence) and not isinstance(back_camera, Camera) else ()
    if len(cams) != T:
        raise ValueError(f"back_camera must hold {T} entries (one per target view, each a Camera or {batch} "
                         f"Cameras), got {len(cams) if cams else type(back_camera).__name__}")
    per_view = [_as_cameras(f"back_camera[{t}]", c, batch) for t, c in enumerate(cams)]
    return images, tuple(c for view in per_view for c in view)


def decode_views(raw: torch.Tensor, targets: int) -> DecodedOutputs:
    """Fusion stage with T target views: raw ``(..., 6 + T)`` = [alpha, r, g, b, gamma_1..T+2] -> sigmoids and a
    softmax over the T + 2 gammas, ordered (source, target view 1..T, predicted). T = 1 is ``decode_fusion``."""
    if raw.ndim < 1 or raw.shape[-1] != 6 + targets:
        raise ValueError(f"raw must be (..., {6 + targets}) for {targets} target views, got {tuple(raw.shape)}")
    return DecodedOutputs(alpha=torch.sigmoid(raw[..., 0]), rgb=torch.sigmoid(raw[..., 1:4]),
                          gamma=torch.softmax(raw[..., 4:], dim=-1))


def composite_views(gamma: torch.Tensor, source_rgb: torch.Tensor, target_rgb: Sequence[torch.Tensor],
                    rgb: torch.Tensor) -> torch.Tensor:
    """c' = gamma_1 S(I, pi(p)) + sum_t gamma_(t+1) S(I_t, pi_t(p)) + gamma_(T+2) c, eq. 13 over T target views.

    ``gamma (..., T + 2)``, ``source_rgb``, each of the T ``target_rgb`` and ``rgb`` ``(..., 3)`` -> ``(..., 3)``."""
    T = len(target_rgb)
    if gamma.shape[-1:] != (T + 2,):
        raise ValueError(f"gamma must be (..., {T + 2}) for {T} target views, got {tuple(gamma.shape)}")
    named = [("source_rgb", source_rgb), ("rgb", rgb), *((f"target_rgb[{i}]", x) for i, x in enumerate(target_rgb))]
    for name, t in named:
        if t.shape != gamma.shape[:-1] + (3,):
            raise ValueError(f"{name} must be {tuple(gamma.shape[:-1]) + (3,)}, got {tuple(t.shape)}")
    out = gamma[..., 0:1] * source_rgb + gamma[..., T + 1:T + 2] * rgb
    for i, x in enumerate(target_rgb):
        out = out + gamma[..., i + 1:i + 2] * x
    return out


# ----------------------------------------------------------------------------------- boundaries
@dataclass(frozen=True, eq=False)
class FieldCondition:
    """The encoded condition of ``B`` subjects (what ``encode`` computes once and ``query`` reuses)."""

    image_features: tuple[torch.Tensor, ...]
    """F_I per hourglass stack, each ``(B, C_I, H / 4, W / 4)`` (channels-last memory order); the last one
    is used for inference, all of them for intermediate supervision."""
    volume_features: torch.Tensor
    """F_V ``(B, C_V, D / 4, H / 4, W / 4)`` over the box [-1, 1]^3 (``sample_volume`` order)."""
    image: torch.Tensor
    """``(B, 3, H, W)`` the source image I itself, sRGB [0, 1], for S(I, pi(p)) in c'."""
    camera: tuple[Camera, ...]
    """Source camera of each subject (length B): pi."""
    back_features: tuple[torch.Tensor, ...] | None = None
    """Fusion stage: F_{I_trg} of the T target views per stack, each ``(T * B, C_I, H / 4, W / 4)`` view-major
    (view t of subject b at row ``t * B + b``; T = 1: shaped as ``image_features``); None in the initial stage."""
    back_image: torch.Tensor | None = None
    """Fusion stage: ``(T * B, 3, H, W)`` the target views I_trg (refined or ground truth), view-major, sRGB [0, 1]."""
    back_camera: tuple[Camera, ...] | None = None
    """Fusion stage: the target cameras pi_trg (length T * B, view-major like ``back_image``)."""

    def __post_init__(self) -> None:
        B = self.image.shape[0]
        if not self.image_features:
            raise ValueError("image_features must hold at least one stack")
        back = (self.back_features, self.back_image, self.back_camera)
        if any(v is None for v in back) and not all(v is None for v in back):
            raise ValueError("back_features, back_image and back_camera come together (fusion) or not at all")
        rows = B if self.back_image is None else self.back_image.shape[0]
        if rows % max(B, 1) or rows < B:
            raise ValueError(f"back_image has {rows} rows, not a multiple T * B of the batch size {B}")
        tensors = [("volume_features", self.volume_features, B),
                   *((f"image_features[{i}]", f, B) for i, f in enumerate(self.image_features))]
        if self.back_features is not None:
            tensors += [(f"back_features[{i}]", f, rows) for i, f in enumerate(self.back_features)]
        for name, t, want in tensors:
            if t.shape[0] != want:
                raise ValueError(f"{name} has batch size {t.shape[0]}, expected {want} (the image has {B})")
        if len(self.camera) != B:
            raise ValueError(f"camera must hold {B} cameras (one per subject), got {len(self.camera)}")
        if self.back_features is not None:
            if len(self.back_features) != len(self.image_features):
                raise ValueError(f"back_features has {len(self.back_features)} stacks, image_features "
                                 f"{len(self.image_features)}")
            if len(self.back_camera) != rows:
                raise ValueError(f"back_camera must hold {rows} cameras (T * B, view-major), got "
                                 f"{len(self.back_camera)}")

    @property
    def stage(self) -> Stage:
        """``fusion`` when the back view is part of the condition, else ``initial``."""
        return "initial" if self.back_features is None else "fusion"

    @property
    def batch_size(self) -> int:
        """B, the number of subjects."""
        return self.image.shape[0]

    @property
    def num_targets(self) -> int:
        """T, the target views per subject (0 in the initial stage)."""
        return 0 if self.back_image is None else self.back_image.shape[0] // self.batch_size

    @property
    def num_stacks(self) -> int:
        """Hourglass stacks whose features are held."""
        return len(self.image_features)

    @property
    def dtype(self) -> torch.dtype:
        """dtype of the features (query points are cast to it)."""
        return self.volume_features.dtype

    @property
    def device(self) -> torch.device:
        """Device of the features."""
        return self.volume_features.device

    def select(self, index: int) -> FieldCondition:
        """The condition of subject ``index`` alone (B = 1), e.g. to render one image."""
        if not -self.batch_size <= index < self.batch_size:
            raise IndexError(f"index {index} out of range for {self.batch_size} subject(s)")
        B = self.batch_size
        i = index % B
        sl = slice(i, i + 1)
        rows = [t * B + i for t in range(self.num_targets)]

        def pick(maps: tuple[torch.Tensor, ...] | None) -> tuple[torch.Tensor, ...] | None:
            return None if maps is None else tuple(f[rows] if len(rows) > 1 else f[rows[0]:rows[0] + 1]
                                                   for f in maps)

        return FieldCondition(
            image_features=tuple(f[sl] for f in self.image_features), volume_features=self.volume_features[sl],
            image=self.image[sl], camera=(self.camera[i],), back_features=pick(self.back_features),
            back_image=None if self.back_image is None else pick((self.back_image,))[0],
            back_camera=None if self.back_camera is None else tuple(self.back_camera[r] for r in rows))


@dataclass(frozen=True, eq=False)
class FieldOutputs:
    """The field at ``N`` query points of each of ``B`` subjects; colours sRGB in [0, 1]."""

    alpha: torch.Tensor
    """``(B, N)`` occupancy probability, inside = 1 (also the volume-rendering alpha)."""
    rgb: torch.Tensor
    """``(B, N, 3)`` predicted colour c."""
    gamma: torch.Tensor
    """``(B, N, 1)`` initial stage: weight of S(I, pi(p)); ``(B, N, T + 2)`` fusion stage: softmax weights of
    (source image, each target view in order (T = 1: the back view), predicted colour)."""
    rgb_composited: torch.Tensor
    """``(B, N, 3)`` final colour c' (gamma-composited)."""
    source_rgb: torch.Tensor
    """``(B, N, 3)`` S(I, pi(p)): the source image at the point's projection."""
    uv_source: torch.Tensor
    """``(B, N, 2)`` pi(p): normalised source-image coordinates (x right, y down), the warp's per-point value."""
    back_rgb: torch.Tensor | None = None
    """Fusion stage: ``(B, N, 3T)`` S(I_trg, pi_trg(p)) of each target view (view t at channels 3t:3t+3); None in
    the initial stage."""
    uv_back: torch.Tensor | None = None
    """Fusion stage: ``(B, N, 2T)`` pi_trg(p) of each target view, normalised image coordinates (view t at
    channels 2t:2t+2); None in the initial stage."""


QUERY_CHUNK = 8192
"""Default points per field query of the grids, meshes, caches and guided renders: the paper-size MLP
answered 60k points/s in 8192-point chunks against 43k in 65536-point ones on this 2-core CPU (its GEMMs
then fit the caches; ``benchmarks/bench_speed.py``)."""


QueryResult = Union[FieldOutputs, Mapping[str, torch.Tensor]]
"""What a point query returns: :class:`FieldOutputs`, or a mapping with its keys (analytic fields in tests)."""


class PointQuery(Protocol):
    """A field answering world-point queries: ``points (B, N, 3)`` -> a :data:`QueryResult` holding
    ``alpha (B, N)`` (or ``(B, N, 1)``) in [0, 1] and per-point values ``(B, N, C)``."""

    def __call__(self, points: torch.Tensor) -> QueryResult: ...


def read_output(outputs: QueryResult, key: str, *, batch: int, points: int) -> torch.Tensor:
    """``key`` of a query's result for ``batch`` subjects and ``points`` points, as ``(B, N, C)``: ``alpha``
    may be ``(B, N)`` or ``(B, N, 1)`` (returned ``(B, N, 1)``), every other key must be ``(B, N, C)``.
    Raises KeyError listing the keys there are, ValueError naming the shape that was expected."""
    if isinstance(outputs, Mapping):
        value, have = outputs.get(key), sorted(map(str, outputs))
    else:
        value = getattr(outputs, key, None)
        have = ([f.name for f in dataclasses.fields(outputs)] if dataclasses.is_dataclass(outputs)
                else sorted(k for k in dir(outputs) if not k.startswith("_")))
    if value is None:
        raise KeyError(f"query outputs ({type(outputs).__name__}) have no {key!r} (available: {have})")
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"query's {key!r} must be a tensor, got {type(value).__name__}")
    if key == "alpha" and value.ndim == 2 and tuple(value.shape) == (batch, points):
        return value[..., None]
    if value.ndim == 3 and tuple(value.shape[:2]) == (batch, points) and (key != "alpha" or value.shape[2] == 1):
        return value
    want = "(B, N) or (B, N, 1)" if key == "alpha" else "(B, N, C)"
    hint = "; for a batched condition use condition.select(i)" if value.ndim > 1 and value.shape[0] != batch else ""
    raise ValueError(f"query's {key!r} must be {want} with (B, N) = {(batch, points)}, got "
                     f"{tuple(value.shape)}{hint}")


def query_like(query: PointQuery) -> torch.Tensor:
    """An empty tensor of the dtype/device query points take: the query's ``dtype``/``device`` attributes
    (``FieldQuery``), else a module's first floating parameter or buffer, else float32 on the CPU."""
    dtype, device = getattr(query, "dtype", None), getattr(query, "device", None)
    if isinstance(dtype, torch.dtype) and dtype.is_floating_point:
        return torch.empty(0, dtype=dtype, device=device)
    if isinstance(query, nn.Module):
        for tensor in (*query.parameters(), *query.buffers()):
            if tensor.is_floating_point():
                return torch.empty(0, dtype=tensor.dtype, device=tensor.device)
    return torch.empty(0, dtype=torch.float32)


def _cat_outputs(parts: Sequence[FieldOutputs]) -> FieldOutputs:
    if len(parts) == 1:
        return parts[0]
    values = {}
    for f in dataclasses.fields(FieldOutputs):
        items = [getattr(p, f.name) for p in parts]
        values[f.name] = None if items[0] is None else torch.cat(items, dim=1)
    return FieldOutputs(**values)


# ----------------------------------------------------------------------------------------- field
class ImplicitField(nn.Module):
    """E_I, E_V (and the fusion stage's back-view E_I) and G; ``encode`` once, ``query`` in chunks."""

    def __init__(self, config: FieldConfig) -> None:
        super().__init__()
        self.config = config
        self.image_encoder = StackedHourglass(config.hourglass)
        self.back_image_encoder = StackedHourglass(config.hourglass) if config.stage == "fusion" else None
        self.volume_encoder = VolumeEncoder(config.volume)
        self.mlp = ImplicitMLP(config.mlp)

    def encode(self, image: torch.Tensor, body_volume: torch.Tensor, camera: Camera | Sequence[Camera], *,
               back_image: torch.Tensor | None = None,
               back_camera: Camera | Sequence[Camera] | Sequence[Camera | Sequence[Camera]] | None = None
               ) -> FieldCondition:
        """Run the encoders once.

        Args:
            image: ``(B, 3, H, W)`` source view, sRGB [0, 1], row 0 at the top; H, W multiples of
                ``config.hourglass.size_multiple``.
            body_volume: ``(B, 1, D, H, W)`` body occupancy V_O over the box (``sample_volume`` order);
                cast to the image's dtype.
            camera: the source camera, shared, or one per subject.
            back_image: fusion stage only (required there): the target views I_trg, ``(B, 3, H, W)`` when
                ``config.target_views`` is 1 (the back view), ``(B, T, 3, H, W)`` for T target views (in the
                order back, left, right; T = 1 may be given this way too).
            back_camera: fusion stage only (required there): T = 1: the back camera, shared or one per subject;
                T > 1: a sequence of T entries (view order), each a camera shared by the subjects or one per
                subject.

        Returns the :class:`FieldCondition` (features keep the image's dtype and device).
        """
        cfg = self.config
        _check_image("image", image, cfg.hourglass)
        B = image.shape[0]
        if not isinstance(body_volume, torch.Tensor) or body_volume.ndim != 5 or body_volume.shape[1] != 1:
            shape = tuple(body_volume.shape) if isinstance(body_volume, torch.Tensor) else type(body_volume).__name__
            raise ValueError(f"body_volume must be a (B, 1, D, H, W) occupancy tensor, got {shape}")
        if body_volume.shape[0] != B:
            raise ValueError(f"body_volume must have batch size {B} (the image's), got {body_volume.shape[0]}")
        if any(s % 4 for s in body_volume.shape[2:]):
            raise ValueError(f"body_volume D, H, W must be multiples of 4, got {tuple(body_volume.shape[2:])}")
        cameras = _as_cameras("camera", camera, B)
        if cfg.stage == "initial":
            if back_image is not None or back_camera is not None:
                raise ValueError("back_image and back_camera belong to the fusion stage; this field is 'initial'")
        elif back_image is None or back_camera is None:
            raise ValueError("the fusion stage needs back_image and back_camera")
        else:
            back_image, back_cameras = _target_views(back_image, back_camera, cfg, B)
        image_features = _pixel_major(self.image_encoder(normalise_image(image, cfg.image_mean, cfg.image_std)))
        volume_features = self.volume_encoder(body_volume.to(image.dtype))
        if cfg.stage == "initial":
            return FieldCondition(image_features=image_features, volume_features=volume_features, image=image,
                                  camera=cameras)
        # One shared encoder, all T views in one batch (view-major rows; module docstring).
        back_features = _pixel_major(self.back_image_encoder(normalise_image(back_image, cfg.image_mean,
                                                                             cfg.image_std)))
        return FieldCondition(image_features=image_features, volume_features=volume_features, image=image,
                              camera=cameras, back_features=back_features, back_image=back_image,
                              back_camera=back_cameras)

    def query(self, condition: FieldCondition, points: torch.Tensor, *, stack: int = -1) -> FieldOutputs:
        """Evaluate the field at world points.

        Args:
            condition: from :meth:`encode` (same stage as this field).
            points: ``(B, N, 3)`` world points (box [-1, 1]^3; outside it the features repeat the border),
                on the condition's device; cast to its dtype (float32 at least).
            stack: which hourglass stack's features to use (-1, the last, for inference).

        Returns :class:`FieldOutputs` ``(B, N, ...)``. The MLP sees at most ``config.chunk`` points per
        call; the result does not depend on the chunk size. Works under autograd and ``torch.no_grad``.
        """
        if not isinstance(condition, FieldCondition):
            raise TypeError(f"condition must be a FieldCondition (from encode), got {type(condition).__name__}")
        if condition.stage != self.config.stage:
            raise ValueError(f"condition is for the {condition.stage!r} stage, this field is {self.config.stage!r}")
        B = condition.batch_size
        if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != B:
            shape = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
            raise ValueError(f"points must be (B, N, 3) with B = {B} (the condition's), got {shape}")
        if not -condition.num_stacks <= stack < condition.num_stacks:
            raise ValueError(f"stack must index one of {condition.num_stacks} stacks, got {stack}")
        if points.device != condition.device:  # named here, not deep inside grid_sample
            raise ValueError(f"points are on {points.device}, the condition on {condition.device}; make them "
                             f"there (device=condition.device)")
        # Half-precision features (autocast) keep float32 points: bf16 would put them ~1 % of the box off.
        points = points.to(torch.promote_types(condition.dtype, torch.float32))
        N = points.shape[1]
        step = max(1, self.config.chunk // B)
        parts = [self._query_chunk(condition, points[:, s:s + step], stack) for s in range(0, max(N, 1), step)]
        return _cat_outputs(parts)

    def _query_chunk(self, condition: FieldCondition, points: torch.Tensor, stack: int) -> FieldOutputs:
        enc = self.config.encoding
        B, T = condition.batch_size, condition.num_targets
        uv = project_points(condition.camera, points)
        features = [sample_image(condition.image_features[stack], uv)]
        uv_back = []
        for t in range(T):
            rows = slice(t * B, (t + 1) * B)
            uv_back.append(project_points(condition.back_camera[rows], points))
            features.append(sample_image(condition.back_features[stack][rows], uv_back[t]))
        features.append(sample_volume(condition.volume_features, points, bound=BOX_BOUND))
        features.append(positional_encoding(points, num_frequencies=enc.num_frequencies,
                                            include_input=enc.include_input))
        raw = self.mlp(torch.cat(features, dim=-1))
        source_rgb = sample_image(condition.image, uv)
        if T == 0:
            decoded = decode_initial(raw)
            return FieldOutputs(alpha=decoded.alpha, rgb=decoded.rgb, gamma=decoded.gamma,
                                rgb_composited=composite_initial(decoded.gamma, source_rgb, decoded.rgb),
                                source_rgb=source_rgb, uv_source=uv)
        back_rgb = [sample_image(condition.back_image[t * B:(t + 1) * B], uv_back[t]) for t in range(T)]
        if T == 1:  # the paper's 2-view field, exactly as before the 4-view variant
            decoded = decode_fusion(raw)
            return FieldOutputs(alpha=decoded.alpha, rgb=decoded.rgb, gamma=decoded.gamma,
                                rgb_composited=composite_fusion(decoded.gamma, source_rgb, back_rgb[0], decoded.rgb),
                                source_rgb=source_rgb, uv_source=uv, back_rgb=back_rgb[0], uv_back=uv_back[0])
        decoded = decode_views(raw, T)
        return FieldOutputs(alpha=decoded.alpha, rgb=decoded.rgb, gamma=decoded.gamma,
                            rgb_composited=composite_views(decoded.gamma, source_rgb, back_rgb, decoded.rgb),
                            source_rgb=source_rgb, uv_source=uv, back_rgb=torch.cat(back_rgb, dim=-1),
                            uv_back=torch.cat(uv_back, dim=-1))

    def query_fn(self, condition: FieldCondition, *, stack: int = -1) -> FieldQuery:
        """``condition`` bound into a :class:`PointQuery`: points ``(B, N, 3)`` -> :class:`FieldOutputs` (read
        through :func:`read_output`: ``alpha``, ``rgb``, ``rgb_composited``, ``uv_source``, ...)."""
        if not -condition.num_stacks <= stack < condition.num_stacks:
            raise ValueError(f"stack must index one of {condition.num_stacks} stacks, got {stack}")
        return FieldQuery(field=self, condition=condition, stack=stack)


@dataclass(frozen=True, eq=False)
class FieldQuery:
    """A field bound to its condition: the callable the volume renderer, mesh extraction and the viewer take.
    ``dtype``/``device`` tell ``render_image`` what its rays should be."""

    field: ImplicitField
    """The field."""
    condition: FieldCondition
    """Its encoded condition (B subjects; the renderer's rays need the same B, or use ``select``)."""
    stack: int = -1
    """Hourglass stack whose features are read."""

    def __call__(self, points: torch.Tensor) -> FieldOutputs:
        """``points (B, N, 3)`` world -> :class:`FieldOutputs`."""
        return self.field.query(self.condition, points, stack=self.stack)

    @property
    def dtype(self) -> torch.dtype:
        """dtype of the condition."""
        return self.condition.dtype

    @property
    def device(self) -> torch.device:
        """Device of the condition."""
        return self.condition.device
