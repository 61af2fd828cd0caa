"""Ground truth in the viewer, where a subject has it (``--data`` subjects): each reconstructed mesh coloured by
its distance to the true surface (cm, with a scale bar in the panel), and the paper's metrics of the
reconstruction on screen as ``refu-eval`` computes them.

A :class:`GroundTruth` is what a data subject carries beside its input: the true mesh in the world box (the
source-canonical frame of its source yaw, as :mod:`refu.evaluation.protocol` turns it), its centimetres per
unit, and the true back view with its camera and mask. :func:`truth_metrics` hands the record to
``refu.evaluation.protocol.evaluate_view``, the function ``refu-eval`` runs per subject and view, so P2S,
Chamfer (cm, 10,000 samples, seed 0) and PSNR / SSIM (the true mesh rendered from the back with colours
predicted on its vertices) are the same numbers. The distance colouring is the per-vertex form of P2S's
direction (reconstructed surface -> true surface): the exact distance from each vertex to the union of the
true triangles (libigl's AABB tree, the primitive of :mod:`refu.evaluation.geometry`).

A :class:`TruthView` keeps the truths by the ``FramedInputs`` record they belong to, so a reconstruction re-run
from a kept record (a body edit, ``Reconstructor.rerun``) keeps its ground truth, and memoises distances per
mesh object (a threshold change makes new mesh objects). Metrics run on one
:class:`refu_viewer.worker.LatestWorker`: never inside a callback.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from refu.cameras import Camera
from refu.extraction.mesh import ExtractedMesh
from refu_viewer.worker import LatestWorker

DISTANCE_MODE = "distance"
"""The colour mode of the panel's colour dropdown that colours meshes by their distance to the truth."""
DISTANCE_LABEL = "distance to the true surface (cm; data subjects)"
NO_TRUTH_GREY = 0.55
"""Grey of meshes in the distance mode when the input has no ground truth."""


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """A data subject's true surface and back view, in the world frame of its reconstruction (attribute names
    are those ``refu.evaluation.protocol.evaluate_view`` reads of a dataset sample)."""

    subject_id: str
    vertices: np.ndarray
    """(V, 3) float64 true mesh vertices, world box units (source-canonical frame)."""
    faces: np.ndarray
    """(F, 3) int64 triangles."""
    cm_per_unit: float
    """Centimetres per world unit (the subject's recorded scale)."""
    image: torch.Tensor
    """(3, S, S) the source view the reconstruction saw."""
    back_camera: Camera
    """The back camera (yaw 180) at the checkpoint's size S."""
    back_image: torch.Tensor
    """(3, S, S) the true back view, unlit sRGB in [0, 1]."""
    back_mask: torch.Tensor
    """(1, S, S) its silhouette."""
    source_yaw: float = 0.0
    """World yaw of the source view (degrees; provenance)."""

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
            raise ValueError(f"the true mesh must be (V, 3) vertices and (F, 3) faces, got {v.shape}, {f.shape}")
        S = self.back_camera.resolution
        if tuple(self.back_image.shape) != (3, S, S) or tuple(self.back_mask.shape) != (1, S, S):
            raise ValueError(f"back_image / back_mask must be (3, {S}, {S}) / (1, {S}, {S}) (the back camera's "
                             f"size), got {tuple(self.back_image.shape)} / {tuple(self.back_mask.shape)}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "cm_per_unit", float(self.cm_per_unit))


def dataset_truth(dataset: Any, index: int, sample: Any) -> GroundTruth:
    """The ground truth of item ``index`` of a ``refu.data.dataset.RefuDataset`` whose assembled item is
    ``sample`` (a refine/fusion-stage ``TrainingSample``: it carries the true back view)."""
    from refu.data.dataset import source_canonical_rotation
    from refu.data.scans import load_scan

    if sample.back_image is None or sample.back_camera is None:
        raise ValueError("the dataset sample has no back view: assemble it with a refine or fusion SampleConfig")
    scan = load_scan(dataset.subjects[index // dataset.views_per_subject], with_body=False)
    R = source_canonical_rotation(float(sample.source_yaw))
    return GroundTruth(subject_id=str(sample.subject_id), vertices=np.asarray(scan.mesh.vertices) @ R.T,
                       faces=np.asarray(scan.mesh.faces), cm_per_unit=float(sample.cm_per_unit),
                       image=sample.image, back_camera=sample.back_camera, back_image=sample.back_image,
                       back_mask=sample.back_mask, source_yaw=float(sample.source_yaw))


def surface_distances(points: np.ndarray, truth: GroundTruth) -> np.ndarray:
    """(N,) float32 distance in cm from each of ``points (N, 3)`` (world) to the true surface."""
    import igl

    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(p):
        return np.zeros(0, np.float32)
    sq, _, _ = igl.point_mesh_squared_distance(p, truth.vertices, truth.faces)
    return (np.sqrt(np.maximum(sq, 0.0)) * truth.cm_per_unit).astype(np.float32)


def distance_colours(distance_cm: np.ndarray, *, scale_cm: float) -> np.ndarray:
    """``(N, 3)`` float32 colours in [0, 1] of distances ``(N,)`` in cm on the turbo map: 0 cm dark blue,
    ``scale_cm`` and beyond dark red (the scale bar's map)."""
    import cv2

    if not scale_cm > 0:
        raise ValueError(f"scale_cm must be positive, got {scale_cm!r}")
    level = np.clip(np.asarray(distance_cm, np.float32).reshape(-1) / float(scale_cm), 0.0, 1.0)
    mapped = cv2.applyColorMap(np.round(level * 255).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)
    return mapped[:, 0, ::-1].astype(np.float32) / 255.0


def scale_bar(scale_cm: float, *, width: int = 240, height: int = 44) -> np.ndarray:
    """``(height, width, 3)`` uint8 picture of the colour scale from 0 to ``scale_cm`` cm, with ticks."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    margin = 12
    bar = distance_colours(np.linspace(0.0, scale_cm, width - 2 * margin), scale_cm=scale_cm)
    img[4:22, margin:width - margin] = (bar[None] * 255 + 0.5).astype(np.uint8)
    for frac in (0.0, 0.5, 1.0):
        x = margin + int(round(frac * (width - 2 * margin - 1)))
        img[22:27, x] = 40
        text = f"{frac * scale_cm:g}" + (" cm+" if frac == 1.0 else "")
        size = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.38, 1)[0][0]
        left = int(np.clip(x - size // 2, 0, width - size))
        cv2.putText(img, text, (left, 39), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (40, 40, 40), 1, cv2.LINE_AA)
    return img


def truth_metrics(rec: Any, truth: GroundTruth, *, n_samples: int = 10_000, seed: int = 0) -> list[dict]:
    """One row per stage present (``stage``, ``p2s_cm``, ``chamfer_cm``, ``gt_to_pred_cm``, ``nc``, ``psnr``,
    ``ssim``): ``refu-eval``'s own ``evaluate_view`` on ``rec`` (a ``Reconstruction`` with the meshes to
    score) against ``truth``."""
    from refu.evaluation.protocol import EvalConfig, evaluate_view

    config = EvalConfig(n_samples=n_samples, seed=seed, threshold=float(rec.threshold))
    rows, _renders = evaluate_view(rec, truth, truth.vertices, truth.faces, config)
    return rows


def metrics_markdown(tables: Mapping[str, list[dict]]) -> str:
    """Label ("A", "B") -> metric rows as one markdown table per label."""
    lines = []
    for label, rows in tables.items():
        lines += [f"**{label}**", "", "| mesh | P2S cm | Chamfer cm | PSNR dB |", "|---|---|---|---|"]
        lines += [f"| {r['stage']} | {r['p2s_cm']:.3f} | {r['chamfer_cm']:.3f} | {r['psnr']:.2f} |" for r in rows]
        lines.append("")
    return "\n".join(lines) or "No ground truth for this input (only --data subjects have one)."


@dataclass(frozen=True, eq=False)
class TruthPanel:
    """The "Ground truth" folder's controls (Viser GUI handles)."""

    scale: Any
    scale_bar: Any
    metrics: Any


def build_truth_panel(gui: Any, *, scale_cm: float = 3.0) -> TruthPanel:
    """Add the "Ground truth" folder to ``gui``: the distance scale (slider and bar) and the metrics."""
    with gui.add_folder("Ground truth", expand_by_default=False):
        scale = gui.add_slider("Distance scale (cm)", min=0.5, max=20.0, step=0.5, initial_value=scale_cm,
                               hint="Distance shown dark red in the 'distance' colour mode")
        bar = gui.add_image(scale_bar(scale_cm), label="distance to the true surface", format="png")
        metrics = gui.add_markdown("No ground truth for this input (only --data subjects have one).")
    return TruthPanel(scale=scale, scale_bar=bar, metrics=metrics)


class TruthView:
    """Ground truths of the inputs on screen, distances per mesh, and the metrics of the shown records."""

    def __init__(self, panel: TruthPanel, *, on_error: Callable[[BaseException], None] | None = None,
                 keep: int = 8) -> None:
        self.panel = panel
        self._lock = threading.Lock()
        self._truths: list[tuple[Any, GroundTruth]] = []  # (FramedInputs record, its truth), newest last
        self._distances: dict[int, tuple[ExtractedMesh, np.ndarray]] = {}  # id(mesh) -> (mesh kept alive, cm)
        self._keep = int(keep)
        self.last_tables: dict[str, list[dict]] = {}
        report = None if on_error is None else (lambda _request, err: on_error(err))
        self._worker: LatestWorker[tuple] = LatestWorker(self._score, on_error=report, name="truth")

    # ------------------------------------------------------------------------------ truths
    def attach(self, inputs: Any, truth: GroundTruth | None) -> None:
        """Record that the reconstructions of ``inputs`` (a ``FramedInputs``) have ``truth`` (None: nothing)."""
        if truth is None:
            return
        with self._lock:
            self._truths = [(i, t) for i, t in self._truths if i is not inputs][-(self._keep - 1):]
            self._truths.append((inputs, truth))

    def truth_for(self, rec: Any) -> GroundTruth | None:
        """The ground truth of a ``Reconstruction`` (by its inputs record), or None."""
        with self._lock:
            return next((t for i, t in reversed(self._truths) if i is rec.inputs), None)

    # ------------------------------------------------------------------------------ colouring
    @property
    def scale_cm(self) -> float:
        return float(self.panel.scale.value)

    def distances(self, mesh: ExtractedMesh, truth: GroundTruth) -> np.ndarray:
        """(V,) cm from ``mesh``'s vertices to ``truth`` (memoised per mesh object)."""
        with self._lock:
            hit = self._distances.get(id(mesh))
        if hit is not None and hit[0] is mesh:
            return hit[1]
        d = surface_distances(mesh.vertices, truth)
        with self._lock:
            if len(self._distances) > 32:
                self._distances.clear()  # meshes of old thresholds and reconstructions
            self._distances[id(mesh)] = (mesh, d)
        return d

    def recolour(self, meshes: Mapping[str, ExtractedMesh], rec: Any) -> dict[str, ExtractedMesh]:
        """``meshes`` of ``rec`` with vertex colours by distance to its truth (grey when it has none)."""
        truth = self.truth_for(rec)
        out = {}
        for name, mesh in meshes.items():
            if mesh.is_empty:
                out[name] = mesh
                continue
            if truth is None:
                colours = np.full(mesh.vertices.shape, NO_TRUTH_GREY, np.float32)
            else:
                colours = distance_colours(self.distances(mesh, truth), scale_cm=self.scale_cm)
            out[name] = dataclasses.replace(mesh, vertex_colors=colours)
        return out

    # ------------------------------------------------------------------------------ metrics
    def score(self, records: Mapping[str, Any]) -> int:
        """Compute the metrics of ``records`` (label -> ``Reconstruction`` with the meshes to score) in the
        background and show them in the panel; returns the request's generation (see :meth:`wait`)."""
        return self._worker.submit(tuple(records.items()))

    def wait(self, generation: int, timeout: float) -> bool:
        """Block until the scoring request ``generation`` (or a newer one) is done."""
        return self._worker.wait(generation, timeout)

    def wait_idle(self, timeout: float) -> bool:
        """Block until the newest scoring request is done (the panel shows the newest metrics)."""
        return self._worker.wait(self._worker.generation, timeout)

    def _score(self, records: tuple, should_stop: Any) -> None:
        tables = {}
        for label, rec in records:
            truth = self.truth_for(rec)
            if truth is None or should_stop():
                continue
            for mesh in rec.meshes.values():  # warm the memo: the distance mode then recolours at once
                if not mesh.is_empty:
                    self.distances(mesh, truth)
            tables[label] = truth_metrics(rec, truth)
        if should_stop():
            return
        self.last_tables = tables
        self.panel.metrics.content = metrics_markdown(tables)

    def update_scale_bar(self) -> None:
        """Redraw the scale bar at the slider's scale."""
        self.panel.scale_bar.image = scale_bar(self.scale_cm)

    def close(self) -> None:
        self._worker.close()
