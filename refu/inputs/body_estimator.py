"""Body estimation from one framed image: a residual CNN that predicts an Anny body (shape phenotypes,
the rotations of the joints the synthetic data poses, a global rotation and the placement in the box)
in the source-canonical frame, the frame the implicit fields use (source camera at yaw 0).

It stands in for the paper's GCMR (section 4.1.2), which is SMPL-based and not obtainable offline; it
is trained from scratch on synthetic subjects with a per-vertex loss (``refu.training.body``), so it
never has to regress parameters in awkward frames. Rotations use the continuous 6D representation
(two columns of the matrix, Gram-Schmidt); joints start at Anny's rest A-pose. A body may face any way
and a regressed rotation averages front and back while unsure, so the global rotation's yaw is
classified into ``yaw_bins`` sectors and refined by a 6D residual (multi-bin orientation); training
forces the true sector for the geometry, inference takes the most likely one (or the ``k`` most likely,
for a body fit to choose from). Placement mirrors the data's normalisation (``refu.body.frames``): a
subject is scaled so its vertical extent is ``TARGET_HEIGHT`` units (less if it would be wider than the
box) and centred on the box, so the network predicts only a log-scale correction and a small offset of
the posed body's bounding-box centre (clothing, hair and shoes make the clothed box a little larger and
off-centre). The rotation maths (``refu.body.rotations``) and the lean posing of Anny
(``refu.body.posing``: ``posed_vertices``, ``box_placement``, ``canonical_params``) live in ``refu.body`` and
are re-exported here for older imports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from refu.body.anny_backend import PHENOTYPES, AnnyBody
from refu.body.frames import Normalisation
from refu.body.model import BodyParams
# Re-exported from their owner in refu.body, where they moved (training and benchmarks import them from here).
from refu.body.posing import POSED_JOINTS, box_placement, canonical_params, posed_vertices
from refu.body.rotations import matrix_to_rotvec, rotation_6d_to_matrix, rotation_y, yaw_bin, yaw_of

__all__ = ["POSED_JOINTS", "STAGE_NAME", "BodyEstimator", "BodyEstimatorConfig", "BodyPrediction", "box_placement",
           "canonical_params", "matrix_to_rotvec", "posed_vertices", "rotation_6d_to_matrix", "rotation_y", "yaw_bin",
           "yaw_of"]

STAGE_NAME = "body"
"""Checkpoint stage name of the estimator."""


@dataclass(frozen=True)
class BodyEstimatorConfig:
    """Architecture of :class:`BodyEstimator`."""

    image_size: int = 512
    """Side of the square input (the preset's image size)."""
    input_downsample: int = 2
    """The image and mask are average-pooled by this factor first (the body needs no fine detail)."""
    stem_channels: int = 32
    """Channels of the stride-2 stem convolution."""
    stage_channels: tuple[int, ...] = (64, 128, 256, 512)
    """Channels of each residual stage; every stage halves the resolution."""
    blocks_per_stage: int = 2
    """Residual blocks per stage (the first one strides)."""
    pooled_size: int = 4
    """The last feature map is average-pooled to ``pooled_size^2`` cells (keeps where things are)."""
    hidden: int = 1024
    """Width of the fully connected layer before the output heads."""
    joints: tuple[str, ...] = POSED_JOINTS
    """Anny bones whose rotations are predicted (the rest stay at rest)."""
    yaw_bins: int = 8
    """Sectors the global rotation's yaw is classified into (centres ``k * 360 / yaw_bins`` degrees)."""
    delta_scale: float = 0.1
    """Initial weight scale of the output layer (small: start at the mean body, rest pose, facing +Z)."""

    def __post_init__(self) -> None:
        for name in ("image_size", "input_downsample", "stem_channels", "yaw_bins", "blocks_per_stage",
                     "pooled_size", "hidden"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if not self.stage_channels or min(self.stage_channels) < 1:
            raise ValueError(f"stage_channels must be non-empty positive widths, got {self.stage_channels!r}")
        object.__setattr__(self, "stage_channels", tuple(int(c) for c in self.stage_channels))
        object.__setattr__(self, "joints", tuple(str(j) for j in self.joints))
        if len(set(self.joints)) != len(self.joints):
            raise ValueError(f"joints must be distinct, got {self.joints!r}")
        if self.image_size % self.input_downsample:
            raise ValueError(f"image_size {self.image_size} must be a multiple of input_downsample "
                             f"{self.input_downsample}")
        if self.feature_size < self.pooled_size:
            raise ValueError(f"image_size {self.image_size} after downsampling by {self.input_downsample} and "
                             f"{1 + len(self.stage_channels)} halvings is {self.feature_size}, smaller than "
                             f"pooled_size {self.pooled_size}")
        if self.delta_scale <= 0:
            raise ValueError(f"delta_scale must be positive, got {self.delta_scale}")

    @property
    def feature_size(self) -> int:
        """Side of the last feature map."""
        return self.image_size // self.input_downsample // 2 ** (1 + len(self.stage_channels))

    @property
    def num_outputs(self) -> int:
        """Shape logits, 6D per joint, yaw-sector logits, 6D global residual, log-scale, offset."""
        return len(PHENOTYPES) + 6 * len(self.joints) + self.yaw_bins + 6 + 1 + 3

    @classmethod
    def paper(cls) -> BodyEstimatorConfig:
        """GPU setting at the paper's 512^2 inputs, read at 256^2: a ResNet-18-like trunk."""
        return cls()

    @classmethod
    def demo(cls) -> BodyEstimatorConfig:
        """2-core CPU setting at 256^2 inputs, read at 128^2."""
        return cls(image_size=256, input_downsample=2, stem_channels=16, stage_channels=(32, 64, 96, 160),
                   blocks_per_stage=1, hidden=256)

    @classmethod
    def test(cls) -> BodyEstimatorConfig:
        """Tiny, for tests, at 64^2 inputs."""
        return cls(image_size=64, stem_channels=8, stage_channels=(8, 16, 16), blocks_per_stage=1,
                   pooled_size=2, hidden=32)


@dataclass(frozen=True, eq=False)
class BodyPrediction:
    """Raw outputs of :meth:`BodyEstimator.forward` for ``B`` images (source-canonical frame)."""

    shape: torch.Tensor
    """(B, 6) phenotypes in [0, 1], ``PHENOTYPES`` order."""
    joint_rotations: torch.Tensor
    """(B, J, 3, 3) Anny local-ref rotations of ``joints``."""
    global_rotation: torch.Tensor
    """(B, 3, 3) rotation in our axes about the root (in the most likely yaw sector)."""
    log_scale: torch.Tensor
    """(B,) correction of the box normalisation's scale (see :func:`box_placement`)."""
    offset: torch.Tensor
    """(B, 3) world-unit offset of the posed body's bounding-box centre from the box centre."""
    joints: tuple[str, ...]
    """Names of the J bones."""
    yaw_logits: torch.Tensor
    """(B, K) scores of the K yaw sectors."""
    global_residual: torch.Tensor
    """(B, 3, 3) rotation applied before turning to the sector's centre yaw."""

    def with_yaw_bins(self, bins: torch.Tensor) -> BodyPrediction:
        """The same prediction with the global rotation taken in the sectors ``bins (B,)`` (training
        forces the true sector)."""
        centre = bins.to(self.global_residual.dtype) * (360.0 / self.yaw_logits.shape[-1])
        return replace(self, global_rotation=rotation_y(centre) @ self.global_residual)

    def metric_vertices(self, body: AnnyBody) -> torch.Tensor:
        """(B, V, 3) posed bodies in metres, our axes (differentiable)."""
        return posed_vertices(body, self.shape, self.joint_rotations, self.joints, self.global_rotation)

    def vertices(self, body: AnnyBody) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Differentiable world-box vertices ``(B, V, 3)`` in the source-canonical frame, with the
        placement's scale ``(B,)`` and translation ``(B, 3)``."""
        metric = self.metric_vertices(body)
        scale, translation = box_placement(metric, self.log_scale, self.offset)
        return metric * scale[:, None, None] + translation[:, None], scale, translation

    def to_params(self, body: AnnyBody) -> list[BodyParams]:
        """One :class:`BodyParams` per image, normalised into the source-canonical box."""
        with torch.no_grad():
            _, scale, translation = self.vertices(body)
            pose = matrix_to_rotvec(self.joint_rotations).double().cpu()
            rot = matrix_to_rotvec(self.global_rotation).double().cpu()
            shape = self.shape.double().cpu()
        out = []
        for b in range(self.shape.shape[0]):
            out.append(BodyParams(
                backend=body.name, shape={k: float(shape[b, i]) for i, k in enumerate(PHENOTYPES)},
                pose={j: tuple(float(a) for a in pose[b, i]) for i, j in enumerate(self.joints)},
                global_rotation=tuple(float(a) for a in rot[b]), translation_m=(0.0, 0.0, 0.0),
                normalisation=Normalisation(scale=float(scale[b]),
                                            translation=tuple(float(a) for a in translation[b]))))
        return out


# ---------------------------------------------------------------------------------- network
def _norm(channels: int) -> nn.GroupNorm:
    # GroupNorm: batch-independent (training batches are small, inference sees one image).
    return nn.GroupNorm(math.gcd(8, channels), channels)


class ResidualBlock(nn.Module):
    """conv3x3-norm-ReLU-conv3x3-norm plus a (strided 1x1 when needed) shortcut, then ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.norm2 = _norm(c_out)
        self.shortcut = None
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), _norm(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + (x if self.shortcut is None else self.shortcut(x)))


class BodyEstimator(nn.Module):
    """Framed image + mask -> :class:`BodyPrediction` in the source-canonical frame."""

    def __init__(self, config: BodyEstimatorConfig) -> None:
        super().__init__()
        self.config = config
        # Input: RGB - 0.5, mask - 0.5 and two coordinate channels (where a pixel is matters for placement).
        self.stem = nn.Sequential(nn.Conv2d(6, config.stem_channels, 5, stride=2, padding=2, bias=False),
                                  _norm(config.stem_channels), nn.ReLU())
        blocks, c = [], config.stem_channels
        for width in config.stage_channels:
            for k in range(config.blocks_per_stage):
                blocks.append(ResidualBlock(c, width, stride=2 if k == 0 else 1))
                c = width
        self.trunk = nn.Sequential(*blocks)
        self.fc = nn.Sequential(nn.Linear(c * config.pooled_size ** 2, config.hidden), nn.ReLU())
        self.head = nn.Linear(config.hidden, config.num_outputs)
        with torch.no_grad():
            self.head.weight.mul_(config.delta_scale)
            self.head.bias.zero_()
        identity6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        self.register_buffer("identity6", identity6, persistent=False)

    def forward(self, image: torch.Tensor, mask: torch.Tensor) -> BodyPrediction:
        """image ``(B, 3, H, W)`` sRGB in [0, 1] (the framed source view), mask ``(B, 1, H, W)`` in [0, 1],
        H = W = ``config.image_size``."""
        size = self.config.image_size
        if image.ndim != 4 or image.shape[1:] != (3, size, size):
            raise ValueError(f"image must be (B, 3, {size}, {size}), got {tuple(image.shape)}")
        if mask.shape != (image.shape[0], 1, size, size):
            raise ValueError(f"mask must be ({image.shape[0]}, 1, {size}, {size}), got {tuple(mask.shape)}")
        B = image.shape[0]
        if self.config.input_downsample > 1:
            image = F.avg_pool2d(image, self.config.input_downsample)
            mask = F.avg_pool2d(mask.to(image.dtype), self.config.input_downsample)
            size = size // self.config.input_downsample
        c = (2.0 * torch.arange(size, dtype=image.dtype, device=image.device) + 1.0) / size - 1.0
        coords = torch.stack(torch.meshgrid(c, c, indexing="xy"))[None].expand(B, 2, size, size)
        x = torch.cat([image - 0.5, mask.to(image.dtype) - 0.5, coords], dim=1)
        features = self.trunk(self.stem(x))
        pooled = F.adaptive_avg_pool2d(features, self.config.pooled_size).flatten(1)
        out = self.head(self.fc(pooled))
        J = len(self.config.joints)
        n_shape = len(PHENOTYPES)
        shape = torch.sigmoid(out[:, :n_shape])
        joints6 = out[:, n_shape:n_shape + 6 * J].reshape(B, J, 6) + self.identity6
        K = self.config.yaw_bins
        start = n_shape + 6 * J
        yaw_logits = out[:, start:start + K]
        global6 = out[:, start + K:start + K + 6] + self.identity6
        rest = out[:, start + K + 6:]
        residual = rotation_6d_to_matrix(global6)
        prediction = BodyPrediction(shape=shape, joint_rotations=rotation_6d_to_matrix(joints6),
                                    global_rotation=residual, log_scale=rest[:, 0], offset=rest[:, 1:4],
                                    joints=self.config.joints, yaw_logits=yaw_logits, global_residual=residual)
        return prediction.with_yaw_bins(yaw_logits.argmax(-1))

    @torch.no_grad()
    def predict(self, image: torch.Tensor, mask: torch.Tensor, *, body: AnnyBody) -> list[BodyParams]:
        """Bodies for framed images ``(3, H, W)`` or ``(B, 3, H, W)`` with masks ``(1, H, W)`` /
        ``(B, 1, H, W)`` (or ``(H, W)`` for one image): one :class:`BodyParams` each, in the
        source-canonical frame, normalised into the box (the frame the fields use)."""
        return [c[0] for c in self.predict_sectors(image, mask, body=body, k=1)]

    @torch.no_grad()
    def predict_sectors(self, image: torch.Tensor, mask: torch.Tensor, *, body: AnnyBody, k: int = 2
                        ) -> list[list[BodyParams]]:
        """Per image, the bodies in its ``k`` most likely yaw sectors, most likely first (a body fit can
        keep the one that agrees best with the field: front and back are the estimator's usual confusion).
        Inputs as :meth:`predict`."""
        if image.ndim == 3:
            image = image[None]
            mask = mask[None] if mask.ndim == 3 else mask[None, None]
        if not 1 <= k <= self.config.yaw_bins:
            raise ValueError(f"k must be in [1, {self.config.yaw_bins}], got {k}")
        was_training = self.training
        self.train(False)
        try:
            prediction = self(image, mask)
        finally:
            self.train(was_training)
        top = prediction.yaw_logits.topk(k, dim=-1).indices  # (B, k)
        per_sector = [prediction.with_yaw_bins(top[:, j]).to_params(body) for j in range(k)]
        return [[per_sector[j][b] for j in range(k)] for b in range(image.shape[0])]

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> BodyEstimator:
        """The estimator stored as stage ``body`` of a refu checkpoint (config and weights)."""
        from refu.checkpoint import CheckpointError, build_checked, load_checkpoint
        from refu.serialization import config_from_dict

        ckpt = load_checkpoint(path, stages=(STAGE_NAME,))
        if not ckpt.has(STAGE_NAME):
            raise CheckpointError(f"{path} holds no '{STAGE_NAME}' stage (it has {', '.join(ckpt.available)})")
        stage = ckpt.stages[STAGE_NAME]
        try:
            config = config_from_dict(BodyEstimatorConfig, stage.config)
        except ValueError as e:
            raise CheckpointError(f"{path}: invalid '{STAGE_NAME}' stage configuration ({e})") from e
        # Built on the meta device first: a config sized beyond the stored tensors allocates nothing.
        return build_checked(lambda: cls(config), stage, name=f"{path} stage '{STAGE_NAME}'")
