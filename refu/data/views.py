"""Pre-rendered source and back views on disk, where that pays.

A 512^2 render costs ~45 ms of a core on our synthetic subjects; reading the same view back from PNG
(RGB + mask) ~3 ms (``benchmarks/bench_loader.py``, ``refu-data prerender``). The source view and the
back view of a training sample sit at integer yaws (theta and theta + 180 of the 360, pitch 0 in the
paper), so one pass over 360 yaws per subject serves both for the whole run: the fusion stage saves two
of its three renders per sample (about a third of a sample's cost), the initial stage one of two, the
refinement stage's cache and the evaluation their source and back views. The ray view (a random yaw in
[0, 360)) is always rendered live, and so is any view at another pitch or a fractional yaw.

Cost: 61 KB of PNGs per 512^2 view of our synthetic subjects (textured scans compress worse), 360 views
per subject: ~22 MB a subject, ~12 GB for 526 of them before the extra of real textures. Views are
stored as 8-bit sRGB (what a photograph gives; 0.5/255 from the live render) and a binary mask, under
``root/<key>/<subject>/yaw_NNN_{rgb,mask}.png``; the key hashes the scan folder, the camera and the
background, and ``manifest.json`` beside it says what they were, so views of another folder or camera are
never mixed in.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from refu.cameras import Camera
from refu.data.render import MeshRenderer, RenderOutput


@dataclass(frozen=True)
class ViewCache:
    """Pre-rendered views of one camera template and background under ``root``."""

    root: Path
    data: str
    """The scan folder, resolved (subject ids repeat across folders: refu-synth's train and test)."""
    camera: Camera
    """The template at yaw 0, pitch 0, with the views' resolution."""
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @classmethod
    def for_folder(cls, root: Path, data: Path, camera: Camera, background) -> ViewCache:
        return cls(Path(root), str(Path(data).resolve()), camera, tuple(float(c) for c in background))

    def describe(self) -> dict:
        return {"data": self.data, "camera": dataclasses.asdict(self.camera), "background": list(self.background)}

    @property
    def folder(self) -> Path:
        text = json.dumps(self.describe(), sort_keys=True, default=str)
        return Path(self.root) / hashlib.sha1(text.encode()).hexdigest()[:12]

    def path(self, subject_id: str, yaw: int, kind: str) -> Path:
        return self.folder / subject_id / f"yaw_{int(yaw) % 360:03d}_{kind}.png"

    def holds(self, yaw: float, pitch: float) -> bool:
        """Whether a view at ``yaw``, ``pitch`` (degrees) is one this cache can hold."""
        return pitch == 0.0 and float(yaw).is_integer()

    def load(self, subject_id: str, yaw: float, pitch: float = 0.0) -> RenderOutput | None:
        """The stored view, or None when it is not one a cache holds or was not rendered."""
        import cv2

        if not self.holds(yaw, pitch):
            return None
        rgb_path = self.path(subject_id, int(yaw), "rgb")
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        mask = cv2.imread(str(self.path(subject_id, int(yaw), "mask")), cv2.IMREAD_GRAYSCALE)
        if bgr is None or mask is None:
            return None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        m = (mask > 127).astype(np.float32)
        return RenderOutput(rgb=rgb, mask=m, depth=np.zeros_like(m))

    def write(self, subject_id: str, yaw: int, view: RenderOutput) -> None:
        """Store ``view`` atomically (rgb first, mask last: a view counts as present once its mask is)."""
        import cv2

        folder = self.path(subject_id, yaw, "rgb").parent
        folder.mkdir(parents=True, exist_ok=True)
        manifest = self.folder / "manifest.json"
        if not manifest.is_file():
            _atomic(manifest, lambda p: p.write_text(json.dumps(self.describe(), default=str, indent=1)))
        rgb8 = np.clip(np.round(view.rgb * 255.0), 0, 255).astype(np.uint8)
        for kind, image in (("rgb", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR)),
                            ("mask", np.where(view.mask > 0.5, 255, 0).astype(np.uint8))):
            _atomic(self.path(subject_id, yaw, kind), lambda p, im=image: cv2.imwrite(str(p), im) or _no(p))

    def render_subject(self, subject_id: str, renderer: MeshRenderer, yaws=range(360)) -> int:
        """Render and store the missing views of one subject; returns how many were rendered."""
        done = 0
        for yaw in yaws:
            if self.path(subject_id, yaw, "mask").is_file():
                continue
            self.write(subject_id, yaw, renderer.render(self.camera.with_yaw(float(yaw)), background=self.background))
            done += 1
        return done


def _no(path: Path) -> None:
    raise OSError(f"could not write {path}")


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    write(tmp)
    os.replace(tmp, path)


def prerender(subjects, cache: ViewCache, *, workers: int = 1, progress: bool = True) -> int:
    """Render every missing view (360 yaws, pitch 0) of ``subjects`` (``ScanInfo`` s) into ``cache``, with
    ``workers`` processes; returns the number of views rendered."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    jobs = list(subjects)
    if workers <= 1:
        results = (_prerender_one((info, cache)) for info in jobs)
        return sum(tqdm(results, total=len(jobs), desc="pre-rendering", unit="subject", disable=not progress))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = pool.map(_prerender_one, [(info, cache) for info in jobs])
        return sum(tqdm(results, total=len(jobs), desc="pre-rendering", unit="subject", disable=not progress))


def _prerender_one(job) -> int:
    from refu.data.scans import load_scan

    info, cache = job
    scan = load_scan(info, with_body=False)
    return cache.render_subject(info.id, MeshRenderer(scan.mesh))
