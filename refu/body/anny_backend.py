"""Anny backend of the body-model interface (PyPI ``anny``, Apache-2.0; MakeHuman assets CC0).

Anny is free, offline and differentiable. Its first model build takes 1-3 minutes (70 s on a quiet machine) and writes ~790 MB
to its cache, of which only the compact model file (~51 MB) is read afterwards: `ensure_anny_cache`
does that build once, says so on stderr, and prunes the rest. `refu-setup` calls it explicitly;
everything else calls it implicitly (and is then fast).

Anny's frame is Z-up, metres, facing -Y, +X its left. This module converts to ours (Y-up, facing +Z)
at its boundary and nowhere else. Pose parameters are Anny's ``local-ref`` convention: per-bone
axis-angle rotations about the bone head, in Anny's world-aligned axes (X = the body's left, Y = its
back, Z = up). Linear blend skinning (``skinning_method="lbs"``) keeps warp-lang out of the way.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from refu.body.frames import R_world_anny
from refu.body.model import BodyMesh, BodyParams

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
"""Anny's shape phenotypes, each in [0, 1] (0.5 = average; gender 0 = male, 1 = female)."""

COCO_NAMES = ("nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
              "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip",
              "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle")


def anny_cache_dir() -> Path:
    """Where Anny's model data is cached: ``$REFU_ANNY_CACHE``, else ``$ANNY_CACHE_DIR``, else
    ``~/.cache/refu/anny``."""
    env = os.environ.get("REFU_ANNY_CACHE") or os.environ.get("ANNY_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "refu" / "anny"


def _compact_files(cache: Path) -> list[Path]:
    return sorted(cache.glob("v*/build_compact_model_data_*.safetensors"))


def ensure_anny_cache(*, verbose: bool = True) -> Path:
    """Build Anny's model data once if it is not cached, then prune what is never read again.

    Returns the cache directory. Safe to call often: with the cache present it only checks a file."""
    import anny.paths

    cache = anny_cache_dir()
    anny.paths.set_anny_cache_path(cache)
    if _compact_files(cache):
        return cache
    if verbose:
        print(f"refu: building the Anny body model once (1-3 minutes, 1.5 GB of RAM) into {cache}; "
              "later runs load a ~51 MB file from there.", file=sys.stderr, flush=True)
    start = time.perf_counter()
    _load_anny()
    freed = 0
    for path in cache.glob("v*/*.safetensors"):
        if not path.name.startswith("build_compact_model_data_"):
            freed += path.stat().st_size
            path.unlink()
    if verbose:
        print(f"refu: Anny body model ready in {time.perf_counter() - start:.0f} s "
              f"(pruned {freed / 2**20:.0f} MB of build intermediates).", file=sys.stderr, flush=True)
    return cache


def _load_anny():
    import logging

    import anny

    logging.getLogger("anny").setLevel(logging.WARNING)
    return anny.Anny(rig="anny", topology="anny", skinning_method="lbs").to(torch.float32)


@dataclass(frozen=True, eq=False)
class PosedTensors:
    """Differentiable outputs of :meth:`AnnyBody.forward` (metres, our axes)."""

    vertices: torch.Tensor
    """(B, V, 3) posed vertices."""
    joints: torch.Tensor
    """(B, J, 3) bone heads."""
    keypoints: torch.Tensor
    """(B, K, 3) COCO keypoints (+ toes and heels)."""
    rest_vertices: torch.Tensor
    """(B, V, 3) the same bodies in the rest pose, root at the origin."""
    vertex_transforms: torch.Tensor
    """(B, V, 4, 4) per-vertex blended skinning transforms (rest -> posed), our axes."""
    bone_transforms: torch.Tensor
    """(B, J, 4, 4) per-bone rigid transforms (rest -> posed), our axes."""


class AnnyBody:
    """The Anny body model behind the :class:`~refu.body.model.BodyModel` protocol."""

    name = "anny"

    def __init__(self, *, verbose: bool = True) -> None:
        ensure_anny_cache(verbose=verbose)
        import anny

        self.model = _load_anny()
        self._keypoints = anny.KeypointsRegressor.coco(self.model)
        self._faces = self.model.get_triangular_faces().cpu().numpy().astype(np.int64)
        self._joint_names = tuple(self.model.bone_labels)
        self._R = torch.tensor(R_world_anny, dtype=torch.float32)

    def to(self, device: str | torch.device) -> AnnyBody:
        """Move the model (and its keypoint regressor) to ``device``, in place; returns ``self``. Parameter
        records are posed there too (:meth:`forward_params`); meshes come back as numpy arrays."""
        self.model.to(device)
        self._keypoints.to(device)
        return self

    @property
    def device(self) -> torch.device:
        """Where the model's tensors live (posing runs there)."""
        return self.model.vertex_bone_weights.device

    # ---------------------------------------------------------------------------- protocol
    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    @property
    def keypoint_names(self) -> tuple[str, ...]:
        labels = tuple(self._keypoints.labels)
        return COCO_NAMES + labels[len(COCO_NAMES):] if len(labels) >= len(COCO_NAMES) else labels

    @property
    def vertex_bone_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Skinning weights as (bone indices (V, K), weights (V, K))."""
        return (self.model.vertex_bone_indices.cpu().numpy(), self.model.vertex_bone_weights.cpu().numpy())

    def default_shape(self) -> dict[str, float]:
        return {name: 0.5 for name in PHENOTYPES}

    def pose(self, params: BodyParams) -> BodyMesh:
        return self._mesh(params, rest=False)

    def rest(self, params: BodyParams) -> BodyMesh:
        return self._mesh(params, rest=True)

    # ----------------------------------------------------------------------------- tensors
    def shape_tensor(self, params: list[BodyParams]) -> torch.Tensor:
        """(B, 6) phenotypes in PHENOTYPES order (defaults 0.5)."""
        for p in params:
            if p.backend != self.name:
                raise ValueError(f"body parameters are for backend {p.backend!r}, not 'anny'")
            unknown = set(p.shape) - set(PHENOTYPES)
            if unknown:
                raise ValueError(f"unknown Anny phenotypes {sorted(unknown)}; known: {PHENOTYPES}")
        return torch.tensor([[p.shape.get(k, 0.5) for k in PHENOTYPES] for p in params], dtype=torch.float32)

    def pose_tensor(self, params: list[BodyParams]) -> torch.Tensor:
        """(B, J, 3) axis-angle per bone (zeros at rest)."""
        out = torch.zeros(len(params), len(self._joint_names), 3)
        for b, p in enumerate(params):
            for name, rot in p.pose.items():
                if name not in self._joint_names:
                    raise ValueError(f"unknown Anny bone {name!r} in pose")
                out[b, self._joint_names.index(name)] = torch.tensor(rot)
        return out

    def forward(self, shape: torch.Tensor, pose: torch.Tensor, global_rotation: torch.Tensor,
                translation: torch.Tensor) -> PosedTensors:
        """Differentiable bodies in metres, our axes.

        shape (B, 6) phenotypes; pose (B, J, 3) Anny local-ref axis-angle; global_rotation (B, 3)
        axis-angle in our axes about the root; translation (B, 3) metres."""
        import roma

        B = shape.shape[0]
        if shape.shape != (B, len(PHENOTYPES)):
            raise ValueError(f"shape must be (B, {len(PHENOTYPES)}), got {tuple(shape.shape)}")
        if pose.shape != (B, len(self._joint_names), 3):
            raise ValueError(f"pose must be (B, {len(self._joint_names)}, 3), got {tuple(pose.shape)}")
        rot = roma.rotvec_to_rotmat(pose.reshape(-1, 3)).reshape(B, -1, 3, 3)
        T = torch.eye(4, dtype=shape.dtype, device=shape.device).repeat(B, rot.shape[1], 1, 1)
        T[..., :3, :3] = rot
        phen = {k: shape[:, i] for i, k in enumerate(PHENOTYPES)}
        out = self.model(pose_parameters=T, phenotype_kwargs=phen)
        kp = self._keypoints(out)
        R = self._R.to(shape)
        G = roma.rotvec_to_rotmat(global_rotation) @ R  # Anny axes -> ours, then the global rotation
        place = lambda x: x @ G.transpose(-1, -2) + translation[:, None]  # noqa: E731
        # Per-vertex blended transforms rest -> posed (Anny axes), then conjugated into ours.
        bone_T = out["bone_poses"] @ torch.linalg.inv(out["rest_bone_poses"])
        idx, w = self.model.vertex_bone_indices, self.model.vertex_bone_weights.to(shape)
        A = (bone_T[:, idx] * w[None, ..., None, None]).sum(2)  # (B, V, 4, 4)
        G4 = torch.eye(4, dtype=shape.dtype, device=shape.device).repeat(B, 1, 1)
        G4[:, :3, :3] = G
        G4[:, :3, 3] = translation
        R4 = torch.eye(4, dtype=shape.dtype, device=shape.device)
        R4[:3, :3] = R
        A_world = G4[:, None] @ A @ R4.T[None, None]
        bone_world = G4[:, None] @ bone_T @ R4.T[None, None]
        return PosedTensors(vertices=place(out["vertices"]), joints=place(out["bone_poses"][..., :3, 3]),
                            keypoints=place(kp), rest_vertices=out["rest_vertices"] @ R.T,
                            vertex_transforms=A_world, bone_transforms=bone_world)

    def forward_params(self, params: list[BodyParams]) -> PosedTensors:
        """:meth:`forward` on parameter records (no normalisation applied)."""
        dev = self.device  # records are plain numbers: their tensors are made where the model is
        return self.forward(self.shape_tensor(params).to(dev), self.pose_tensor(params).to(dev),
                            torch.tensor([p.global_rotation for p in params], dtype=torch.float32).to(dev),
                            torch.tensor([p.translation_m for p in params], dtype=torch.float32).to(dev))

    def _mesh(self, params: BodyParams, *, rest: bool) -> BodyMesh:
        if rest:
            params = BodyParams(backend=params.backend, shape=params.shape)
        with torch.no_grad():
            t = self.forward_params([params])
        v, j, k = (x[0].double().cpu().numpy() for x in (t.vertices, t.joints, t.keypoints))
        if params.normalisation is not None and not rest:
            v, j, k = (params.normalisation.apply(x) for x in (v, j, k))
        return BodyMesh(vertices=v, faces=self._faces, joints=j, joint_names=self._joint_names,
                        keypoints=k, keypoint_names=self.keypoint_names)
