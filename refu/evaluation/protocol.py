"""The paper's evaluation protocol (section 4.1.1, 4.2) on a refu data folder, sharded for clusters.

Each subject of the split is rendered from ``views`` source yaws at equal steps (4: 0, 90, 180, 270, as the
paper) and reconstructed; the ground truth is brought into the same source-canonical frame (the world
turned so the source camera sits at yaw 0). Per stage (initial, refined, fused):

- geometry (:mod:`refu.evaluation.geometry`): P2S, Chamfer and normal consistency of the stage's mesh
  against the ground-truth mesh in cm (the subject's recorded cm scale), 10,000 samples, seed 0;
  ``refined`` has the initial stage's geometry, so its geometry equals ``initial``'s;
- texture, the paper's way: colours predicted **on the ground-truth vertices** (the field's c' for
  initial and fused; for refined, the source image or the refined back view where the source or the
  back camera sees the vertex (and the refined side views of a 4-view checkpoint), c' elsewhere), the
  ground-truth mesh rendered unlit with them from the reversed source view (yaw 180), compared with the
  ground-truth back render over its mask: PSNR, SSIM, and LPIPS / ReID when their weights are given
  (else "not computed").

``body="gt"`` reconstructs with the ground-truth body (Anny, or SMPL-X for THUman2.0 fits: the data's
body model, which must be the checkpoint's) posed in that frame; ``"estimated"`` lets the
checkpoint's body estimator and body reference optimisation provide it. Results go to a CSV per shard
(one row per subject, view and stage), a sheet of renders (front, side and back of each stage's mesh), and
after :func:`merge_results`, ``results.csv`` and ``summary.md`` (means per stage, tables shaped like the
paper's Tables 1 and 2).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from refu.body.model import BodyMesh, BodyParams
from refu.data.dataset import RefuDataset, sample_config, source_canonical_rotation
from refu.data.thuman import ScanOptions, body_params
from refu.evaluation.geometry import geometry_metrics
from refu.evaluation.texture import psnr, ssim
from refu.extraction.views import colours_from_views, render_vertex_colours

STAGE_NAMES = ("initial", "refined", "fused")
COLUMNS = ("subject", "yaw", "stage", "p2s_cm", "chamfer_cm", "gt_to_pred_cm", "nc", "psnr", "ssim", "lpips", "reid",
           "seconds")


@dataclass(frozen=True)
class EvalConfig:
    """What one evaluation run does."""

    split: str = "test"
    """Split of the data folder's index.json to evaluate."""
    views: int = 4
    """Source yaws per subject, at 360 / views degree steps from 0 (paper: 4)."""
    body: Literal["gt", "estimated"] = "gt"
    """Ground-truth body, or the checkpoint's estimator + body reference optimisation."""
    resolution: int = 256
    """Occupancy-grid resolution of the reconstructions."""
    threshold: float = 0.5
    """Mesh threshold (paper: 0.5)."""
    n_samples: int = 10_000
    """Surface samples per mesh for the geometry metrics."""
    seed: int = 0
    """Seed of the geometry sampling."""
    sheet_rows: int = 8
    """Subject/view rows in each shard's render sheet (0 = no sheet)."""
    mirror_average: bool = True
    """Refine the back view as seen and mirrored and average the two (``ReconstructOptions.mirror_average``)."""


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` (0-based i < n) -> (i, n)."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError as err:
        raise ValueError(f"--shard must look like i/n (e.g. 0/4), got {text!r}") from err
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard i/n needs 0 <= i < n, got {text!r}")
    return i, n


def canonical_body(body_model, params: BodyParams, yaw: float) -> BodyMesh:
    """The ground-truth body posed in the world and turned into the source-canonical frame of ``yaw``."""
    posed = body_model.pose(params)
    R = source_canonical_rotation(yaw)
    return dataclasses.replace(posed, vertices=posed.vertices @ R.T, joints=posed.joints @ R.T,
                               keypoints=posed.keypoints @ R.T)


@torch.no_grad()
def field_colours(query, vertices: np.ndarray) -> np.ndarray:
    """(V, 3) c' of a field at ``vertices`` (world, (V, 3))."""
    if query is None or len(vertices) == 0:
        return np.zeros((len(vertices), 3), np.float32)
    pts = torch.as_tensor(vertices, dtype=torch.float32, device=query.device)[None]  # the field's device
    out = [query(pts[:, i:i + 65536]).rgb_composited[0] for i in range(0, pts.shape[1], 65536)]
    return torch.cat(out).clamp(0, 1).cpu().numpy()


def evaluate_view(rec, sample, gt_vertices: np.ndarray, gt_faces: np.ndarray, config: EvalConfig, *,
                  lpips=None, reid=None) -> tuple[list[dict], list[np.ndarray]]:
    """Rows (one per stage present) and the stage renders of one reconstruction ``rec`` of ``sample``."""
    cm = float(sample.cm_per_unit)
    back_cam = sample.back_camera
    gt_back, gt_mask = sample.back_image, sample.back_mask
    initial_c = field_colours(rec.initial_field, gt_vertices)
    colours = {"initial": initial_c}
    if rec.refined is not None:
        views = [(rec.inputs.image, rec.inputs.camera), (rec.refined.image, back_cam)]
        # The 4-view variant's refined side views colour what they see too (the 2-view default has none).
        views += [(v.refined.image, v.camera) for v in rec.side_views if v.refined is not None]
        colours["refined"] = colours_from_views(gt_vertices, gt_faces, views, initial_c, method="raycast").colors
    if rec.fusion_field is not None:
        colours["fused"] = field_colours(rec.fusion_field, gt_vertices)
    rows, renders = [], []
    for stage in STAGE_NAMES:
        mesh = rec.meshes.get(stage)
        if stage not in colours or mesh is None:
            continue
        row = {"subject": sample.subject_id, "yaw": float(sample.source_yaw), "stage": stage}
        if mesh.is_empty:
            row.update(p2s_cm=math.nan, chamfer_cm=math.nan, gt_to_pred_cm=math.nan, nc=math.nan)
        else:
            g = geometry_metrics((mesh.vertices, mesh.faces), (gt_vertices, gt_faces), n_samples=config.n_samples,
                                 seed=config.seed, cm_per_unit=cm)
            row.update(p2s_cm=g.p2s_cm, chamfer_cm=g.chamfer_cm, gt_to_pred_cm=g.gt_to_pred_cm,
                       nc=g.normal_consistency)
        pred = torch.from_numpy(render_vertex_colours(gt_vertices, gt_faces, colours[stage], back_cam)).permute(2, 0, 1)
        row.update(psnr=float(psnr(pred, gt_back, mask=gt_mask)), ssim=float(ssim(pred, gt_back, mask=gt_mask)))
        row["lpips"] = "" if lpips is None else float(lpips(pred[None] * gt_mask, (gt_back * gt_mask)[None])[0])
        row["reid"] = "" if reid is None else float(reid(pred, sample.image))
        rows.append(row)
        if not mesh.is_empty:
            cols = mesh.vertex_colors if mesh.vertex_colors is not None else np.full((len(mesh.vertices), 3), 0.7)
            renders.append(np.concatenate([render_vertex_colours(mesh.vertices, mesh.faces, cols,
                                                                 rec.inputs.camera.with_yaw(y)) for y in (0, 90, 180)],
                                          axis=1))
    return rows, renders


def run_protocol(ckpt: Path, data: Path, out: Path, config: EvalConfig = EvalConfig(), *,
                 shard: tuple[int, int] = (0, 1), device: str = "cpu", lpips=None, reid=None,
                 progress: bool = True, scans: ScanOptions | None = None) -> Path:
    """Evaluate this shard's (subject, view) items; returns the shard's CSV path (rewritten whole).
    ``scans`` says how ``data`` is read (a THUman2.0 folder: split file, SMPL-X fits and model files)."""
    from tqdm import tqdm

    from refu.data.scans import load_scan
    from refu.pipeline import Reconstructor, ReconstructOptions

    rec_model = Reconstructor.from_checkpoint(ckpt, device=device)
    preset = rec_model.preset
    yaws = [360.0 * k / config.views for k in range(config.views)]
    base = RefuDataset(data, split=config.split, config=sample_config(preset), seed=config.seed,
                       scans=scans)
    _check_conditioning(rec_model.checkpoint, base.conditioning, config.body)
    items = [(s, y) for s in range(len(base.subjects)) for y in yaws][shard[0]::shard[1]]
    options = ReconstructOptions(resolution=config.resolution, threshold=config.threshold,
                                 mirror_average=config.mirror_average)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"results_shard{shard[0]}of{shard[1]}.csv"
    settings = {"checkpoint": str(Path(ckpt).resolve()), "data": str(Path(data).resolve()),
                **dataclasses.asdict(config)}
    (out / f"settings_shard{shard[0]}of{shard[1]}.json").write_text(json.dumps(settings, indent=1) + "\n")
    rows: list[dict] = []
    sheet: list[np.ndarray] = []
    datasets = {y: RefuDataset(data, split=config.split, seed=config.seed, scans=scans,
                               config=dataclasses.replace(sample_config(preset), source_yaws=(y,)))
                for y in yaws}
    for subject, yaw in tqdm(items, desc=f"evaluate shard {shard[0]}/{shard[1]}", disable=not progress):
        t0 = time.perf_counter()
        sample = datasets[yaw].assemble(subject)
        info = base.subjects[subject]
        scan = load_scan(info)
        R = source_canonical_rotation(yaw)
        gt_v, gt_f = scan.mesh.vertices @ R.T, scan.mesh.faces
        body = None
        if config.body == "gt":
            model = base.body_model()  # Anny, or SMPL-X for THUman2.0 fits
            body = canonical_body(model, body_params(scan.body, model, source=str(info.body_path)), yaw)
        rec = rec_model.reconstruct(sample.image, sample.mask, body, options=options)
        view_rows, renders = evaluate_view(rec, sample, gt_v, gt_f, config, lpips=lpips, reid=reid)
        seconds = time.perf_counter() - t0
        rows += [{**r, "seconds": round(seconds, 2)} for r in view_rows]
        if renders and len(sheet) < config.sheet_rows:
            sheet.append(np.concatenate(renders, axis=1))
        _write_csv(path, rows)
    if sheet:
        _write_sheet(out / f"sheet_shard{shard[0]}of{shard[1]}.png", sheet)
    return path


def _check_conditioning(checkpoint, data_body: str, body: str) -> None:
    """Refuse data whose fits come from another body model than the one the checkpoint was trained with
    (its V_O would be another body's); checkpoints from before this was recorded count as Anny."""
    trained = str(checkpoint.stages["initial"].info.get("body_model", "anny"))
    wanted = data_body if body == "gt" else "anny"  # the body estimator predicts Anny bodies
    if trained.split()[0] != wanted.split()[0]:
        raise ValueError(f"the checkpoint's initial stage was trained on {trained} bodies, but this evaluation "
                         f"poses {wanted} bodies" + (" (the body estimator is Anny's)" if body != "gt" else ""))


def _write_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    tmp.replace(path)


def _write_sheet(path: Path, rows: list[np.ndarray]) -> None:
    import cv2

    width = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=1.0) for r in rows]
    img = (np.concatenate(padded, axis=0).clip(0, 1) * 255).round().astype(np.uint8)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def read_results(paths: Iterable[Path]) -> list[dict]:
    """Rows of shard CSVs (numbers as floats, empty cells as None)."""
    rows = []
    for p in paths:
        with open(p, newline="") as f:
            for r in csv.DictReader(f):
                rows.append({k: (r[k] if k in ("subject", "stage") else (None if r[k] == "" else float(r[k])))
                             for k in COLUMNS})
    return rows


def summarise(rows: list[dict]) -> str:
    """Markdown tables (geometry as the paper's Table 1, texture as Table 2): means per stage."""
    def mean(stage: str, key: str) -> str:
        vals = [r[key] for r in rows if r["stage"] == stage and r[key] is not None and math.isfinite(r[key])]
        if not vals:
            return "not computed" if key in ("lpips", "reid") else "n/a"
        return f"{np.mean(vals):.3f}" if key != "ssim" else f"{np.mean(vals):.4f}"

    stages = [s for s in STAGE_NAMES if any(r["stage"] == s for r in rows)]
    subjects = sorted({r["subject"] for r in rows})
    views = sorted({r["yaw"] for r in rows})
    lines = [f"{len(subjects)} subjects x {len(views)} views ({', '.join(f'{v:g}' for v in views)} degrees).", "",
             "| stage | P2S (cm) | Chamfer (cm) | NC |", "|---|---|---|---|"]
    lines += [f"| {s} | {mean(s, 'p2s_cm')} | {mean(s, 'chamfer_cm')} | {mean(s, 'nc')} |" for s in stages]
    lines += ["", "| stage | PSNR (dB) | SSIM | LPIPS | ReID dist |", "|---|---|---|---|---|"]
    lines += [f"| {s} | {mean(s, 'psnr')} | {mean(s, 'ssim')} | {mean(s, 'lpips')} | {mean(s, 'reid')} |"
              for s in stages]
    return "\n".join(lines) + "\n"


def merge_results(out: Path) -> Path:
    """Merge ``out/results_shard*.csv`` into ``out/results.csv`` and write ``out/summary.md``."""
    shards = sorted(out.glob("results_shard*of*.csv"))
    if not shards:
        raise FileNotFoundError(f"no results_shard*of*.csv in {out}; run refu-eval first")
    settings = merged_settings(out, shards)
    rows = read_results(shards)
    _write_csv(out / "results.csv", [{k: ("" if v is None else v) for k, v in r.items()} for r in rows])
    summary = out / "summary.md"
    summary.write_text("# refu-eval summary\n\n" + settings_line(settings) + "\n\n" + summarise(rows))
    return summary


def merged_settings(out: Path, shards: list[Path]) -> dict | None:
    """The settings every shard CSV was made with (its ``settings_shard*.json``), the shard itself left out;
    None when a shard has none (made before refu-eval recorded them). Shards run with different settings
    (another checkpoint, body, back-view pass...) are refused: their rows would not be one table."""
    found = {}
    for csv_path in shards:
        path = out / csv_path.name.replace("results_", "settings_").replace(".csv", ".json")
        if not path.is_file():
            return None
        found[csv_path.name] = json.loads(path.read_text())
    first_name, first = next(iter(found.items()))
    for name, other in found.items():
        differ = sorted(k for k in {**first, **other} if first.get(k) != other.get(k))
        if differ:
            raise ValueError(f"{out}: {first_name} and {name} were run with different settings "
                             f"({', '.join(differ)}); evaluate them into separate folders")
    return first


def settings_line(settings: dict | None) -> str:
    """One markdown line saying what the table measured."""
    if settings is None:
        return "Settings: not recorded (shards made before refu-eval recorded them)."
    back = "mirror-averaged" if settings.get("mirror_average", True) else "single pass"
    return (f"Settings: checkpoint `{settings['checkpoint']}`, data `{settings['data']}` ({settings['split']}), "
            f"{settings['body']} bodies, {settings['resolution']}^3 grids, threshold {settings['threshold']:g}, "
            f"back view {back}.")
