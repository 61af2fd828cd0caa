"""Turntable export: a 360-degree orbit of one mesh of the reconstruction on screen, or of its live
(volume-rendered) view, rendered offscreen on the server and written as an MP4 (OpenCV's bundled FFmpeg,
MPEG-4 part 2 ``mp4v``: imageio-ffmpeg is not installed) or a GIF (Pillow), then offered to the browser that
asked as a download.

The orbit turns the source camera about +Y (yaw 0, the source view, through 360 degrees in ``frames`` equal
steps) at the chosen size. A mesh is ray cast with Embree (:class:`refu.data.render.RayCaster`, built once
for the whole orbit; each frame's rays are the first frame's turned about +Y) and coloured by barycentric
interpolation of its vertex colours in the panel's colour mode: the same picture as
:func:`refu.extraction.views.render_vertex_colours`, its slow twin (a test compares them). The live view
comes from the field's cached grids (:func:`refu.rendering.cached.render_cached`, built first if needed),
in the live view's render mode.

Files go to a folder of the viewer's own under the system temporary folder (one new file per export, created
exclusively: nothing there is ever overwritten). The export runs on one
:class:`refu_viewer.worker.LatestWorker` and reports its progress in the panel's progress bar and in a
notification of the browser that asked. The frames are kept in memory until encoded (512^2 x 60: 47 MB; the
panel's largest, 1024^2 x 240: 755 MB).
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from refu.cameras import Camera, rotation_y
from refu_viewer.worker import LatestWorker

Source = Literal["mesh", "live"]
VideoFormat = Literal["mp4", "gif"]
SIZES = ("256", "512", "768", "1024")
FORMATS: tuple[str, ...] = ("mp4", "gif")


@dataclass(frozen=True)
class TurntableOptions:
    """What one turntable export renders."""

    source: Source = "mesh"
    """A mesh of the reconstruction (``mesh``) or the live volume-rendered view (``live``)."""
    mesh: str = "fused"
    """Which mesh (initial, refined, fused) for ``source="mesh"``."""
    frames: int = 60
    """Frames in the 360-degree orbit."""
    size: int = 512
    """Frame side in pixels (square)."""
    fps: int = 30
    """Frames per second of the video."""
    format: VideoFormat = "mp4"
    """``mp4`` (MPEG-4 part 2) or ``gif``."""

    def __post_init__(self) -> None:
        if self.source not in ("mesh", "live") or self.format not in FORMATS:
            raise ValueError(f"source must be mesh or live and format one of {FORMATS}, got {self.source!r}, "
                             f"{self.format!r}")
        if self.frames < 1 or self.size < 16 or self.fps < 1:
            raise ValueError(f"frames >= 1, size >= 16 and fps >= 1 needed, got {self.frames}, {self.size}, {self.fps}")


def orbit_cameras(camera: Camera, *, frames: int, size: int) -> list[Camera]:
    """``frames`` cameras at ``size`` turning ``camera`` about +Y through 360 degrees (the first is ``camera``'s
    yaw)."""
    base = camera.with_resolution(int(size))
    return [base.with_yaw(base.yaw + 360.0 * k / frames) for k in range(frames)]


def mesh_orbit(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray, camera: Camera, *, frames: int,
               size: int, background: Sequence[float] = (1.0, 1.0, 1.0)) -> Iterator[np.ndarray]:
    """The orbit's frames of a mesh ``(V, 3)``, ``(F, 3)`` with vertex colours ``(V, 3)`` in [0, 1]: ``frames``
    ``(size, size, 3)`` uint8 pictures, unlit (as :func:`refu.extraction.views.render_vertex_colours`)."""
    from refu.data.render import RayCaster

    base = camera.with_resolution(int(size))
    bg = np.asarray(background, np.float32)
    colours = np.asarray(colours, np.float32)
    if len(faces) == 0:
        for _ in range(frames):
            yield np.broadcast_to((bg * 255 + 0.5).astype(np.uint8), (size, size, 3)).copy()
        return
    caster = RayCaster(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))  # once for the orbit
    o0, d0 = base.rays()
    o0, d0 = np.asarray(o0, np.float64).reshape(-1, 3), np.asarray(d0, np.float64).reshape(-1, 3)
    for k in range(frames):
        # with_yaw turns the camera about +Y: its rays are the first frame's turned by the same rotation.
        R = rotation_y(360.0 * k / frames)
        hits = caster.cast(o0 @ R.T, d0 @ R.T)
        image = np.broadcast_to(bg, (size * size, 3)).copy()
        hit = hits.hit
        corners = colours[faces[hits.face_ids[hit]]]  # (n, 3 corners, 3)
        image[hit] = (hits.barycentrics[hit][..., None] * corners).sum(1)
        yield (np.clip(image, 0.0, 1.0) * 255 + 0.5).astype(np.uint8).reshape(size, size, 3)


def live_orbit(volume: Any, camera: Camera, *, frames: int, size: int, mode: str = "c'") -> Iterator[np.ndarray]:
    """The orbit's frames of a field's cached grids (``refu.rendering.cached.CachedVolume``) in the live
    view's render ``mode`` (:data:`refu_viewer.frames.RENDER_MODES`): ``(size, size, 3)`` uint8 each."""
    from refu.rendering.cached import render_cached
    from refu_viewer.frames import _KEYS, colour

    keys = tuple(k for k in _KEYS[mode] if k in volume.keys) if mode in _KEYS else ()
    if mode not in _KEYS or len(keys) != len(_KEYS[mode]):
        raise ValueError(f"the cached volume cannot render mode {mode!r} (it holds {volume.keys})")
    bg = np.ones(3, np.float32)
    for cam in orbit_cameras(camera, frames=frames, size=size):
        out = render_cached(volume, cam, values=keys, background=(1.0, 1.0, 1.0))
        vals = {k: out.values[k].reshape(out.values[k].shape[0], -1).T.float().numpy() for k in keys}
        d = cam.distance
        rgb = colour(mode, vals, out.acc.reshape(-1).float().numpy(), out.depth.reshape(-1).float().numpy(),
                     background=bg, depth_range=(max(d - 1.8, 1e-3), d + 1.8))
        yield (np.clip(rgb, 0.0, 1.0) * 255 + 0.5).astype(np.uint8).reshape(size, size, 3)


def new_file(folder: str | Path, stem: str, suffix: str) -> Path:
    """A new empty file ``folder/<stem>_NNN<suffix>`` created exclusively (never an existing one)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in stem) or "turntable"
    for n in range(1, 10_000):
        path = folder / f"{safe}_{n:03d}{suffix}"
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return path
        except FileExistsError:
            continue
    raise OSError(f"no free file name for {safe}*{suffix} in {folder}")


def write_video(frames: Sequence[np.ndarray], path: str | Path, *, fps: int, format: VideoFormat) -> Path:
    """Write ``frames`` ``(H, W, 3)`` uint8 RGB to ``path`` as ``mp4`` or ``gif``; returns ``path``."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to write")
    H, W = frames[0].shape[:2]
    if format == "mp4":
        import cv2

        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
        if not writer.isOpened():
            raise RuntimeError("OpenCV cannot write MP4 here (no FFmpeg in its build); choose gif")
        try:
            for frame in frames:
                writer.write(np.ascontiguousarray(frame[..., ::-1]))
        finally:
            writer.release()
    elif format == "gif":
        from PIL import Image

        # Pillow's default quantiser (median cut) took 12.7 s for 60 frames of 512^2; fast octree ~1 s.
        images = [Image.fromarray(f).quantize(colors=256, method=Image.Quantize.FASTOCTREE) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0)
    else:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
    return path


def video_info(path: str | Path) -> tuple[int, int, int]:
    """(frames, width, height) of an MP4 or GIF written by :func:`write_video` (frames counted by decoding)."""
    path = Path(path)
    if path.suffix == ".gif":
        from PIL import Image

        with Image.open(path) as im:
            return int(im.n_frames), int(im.width), int(im.height)
    import cv2

    cap = cv2.VideoCapture(str(path))
    count, W, H = 0, int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    while cap.read()[0]:
        count += 1
    cap.release()
    return count, W, H


@dataclass(frozen=True, eq=False)
class TurntablePanel:
    """The "Turntable" folder's controls (Viser GUI handles)."""

    source: Any
    mesh: Any
    size: Any
    frames: Any
    format: Any
    export: Any
    progress: Any
    status: Any


def build_turntable_panel(gui: Any, *, mesh_names: Sequence[str]) -> TurntablePanel:
    """Add the "Turntable" folder to ``gui``."""
    with gui.add_folder("Turntable", expand_by_default=False):
        source = gui.add_dropdown("Of", ["mesh", "live"], initial_value="mesh",
                                  hint="mesh: the chosen mesh in the colour mode; live: the volume-rendered view")
        mesh = gui.add_dropdown("Mesh", list(mesh_names), initial_value=list(mesh_names)[-1])
        size = gui.add_dropdown("Size", list(SIZES), initial_value="512", hint="Frame side (pixels)")
        frames = gui.add_slider("Frames", min=12, max=240, step=12, initial_value=60)
        fmt = gui.add_dropdown("Format", list(FORMATS), initial_value="mp4",
                               hint="mp4: MPEG-4 part 2 (OpenCV); gif: Pillow")
        export = gui.add_button("Export turntable", icon="movie")
        progress = gui.add_progress_bar(0.0, animated=False)
        status = gui.add_markdown("")
    return TurntablePanel(source=source, mesh=mesh, size=size, frames=frames, format=fmt, export=export,
                          progress=progress, status=status)


@dataclass(frozen=True, eq=False)
class TurntableRequest:
    """One export: the record to film, how, and who gets the file."""

    current: Any
    """The app's ``Current`` record when the export was asked for."""
    options: TurntableOptions
    colours: Callable[[Any], np.ndarray] | None = None
    """``mesh -> (V, 3)`` colours in the panel's colour mode (None: the mesh's vertex colours)."""
    live_mode: str = "c'"
    client: Any = None
    """The browser that asked (None: no download, the file is only written)."""


class TurntableExporter:
    """Renders turntables in the background, one at a time (a newer request replaces a waiting one)."""

    def __init__(self, panel: TurntablePanel | None = None, *, out_dir: str | Path | None = None,
                 cache_resolution: int = 128) -> None:
        self.panel = panel
        self.out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.gettempdir()) / "refu-view-turntables"
        self.cache_resolution = int(cache_resolution)
        self.last_path: Path | None = None
        self.last_seconds: float | None = None
        self._worker: LatestWorker[TurntableRequest] = LatestWorker(self._export, on_error=self._failed,
                                                                    name="turntable")

    def options_from_panel(self) -> TurntableOptions:
        p = self.panel
        return TurntableOptions(source=str(p.source.value), mesh=str(p.mesh.value), frames=int(p.frames.value),
                                size=int(p.size.value), format=str(p.format.value))

    def submit(self, request: TurntableRequest) -> int:
        """Export in the background; returns the request's generation (see :meth:`wait`)."""
        return self._worker.submit(request)

    def wait(self, generation: int, timeout: float) -> bool:
        return self._worker.wait(generation, timeout)

    def render(self, request: TurntableRequest, *, should_stop: Callable[[], bool] = lambda: False,
               progress: Callable[[float], None] | None = None) -> list[np.ndarray] | None:
        """The orbit's frames of ``request`` (None when stopped by a newer request)."""
        cur, o = request.current, request.options
        camera = cur.rec.inputs.camera
        if o.source == "mesh":
            mesh = cur.meshes.get(o.mesh)
            if mesh is None or mesh.is_empty:
                raise ValueError(f"the reconstruction has no {o.mesh} mesh to film")
            colours = (request.colours(mesh) if request.colours is not None else
                       mesh.vertex_colors if mesh.vertex_colors is not None else
                       np.full(mesh.vertices.shape, 0.7, np.float32))
            frames = mesh_orbit(mesh.vertices, mesh.faces, colours, camera, frames=o.frames, size=o.size)
        else:
            name = "fusion" if "fusion" in cur.exact else "initial"
            volume = cur.rec.surfaces.cached(name)
            if volume is None:
                cur.rec.surfaces.build_cache(name, resolution=self.cache_resolution)
                volume = cur.rec.surfaces.cached(name)
            frames = live_orbit(volume, camera, frames=o.frames, size=o.size, mode=request.live_mode)
        out = []
        for frame in frames:
            if should_stop():
                return None
            out.append(frame)
            if progress is not None:
                progress(len(out) / o.frames)
        return out

    def _export(self, request: TurntableRequest, should_stop: Any) -> None:
        t0 = time.perf_counter()
        o = request.options
        note = None
        if request.client is not None:
            note = request.client.add_notification("Turntable", f"rendering 0 / {o.frames} frames", loading=True,
                                                   with_close_button=False)
        last = [0.0]

        def progress(fraction: float) -> None:
            if fraction - last[0] < 0.05 and fraction < 1.0:
                return  # a GUI update per 5%: each one is a message to every browser
            last[0] = fraction
            if self.panel is not None:
                self.panel.progress.value = 100.0 * fraction
            if note is not None:
                note.body = f"rendering {round(fraction * o.frames)} / {o.frames} frames"

        try:
            frames = self.render(request, should_stop=should_stop, progress=progress)
            if frames is None:
                return
            stem = f"{request.current.name}_{o.mesh if o.source == 'mesh' else 'live'}_{o.size}"
            path = new_file(self.out_dir, stem, f".{o.format}")
            write_video(frames, path, fps=o.fps, format=o.format)
        finally:
            if note is not None:
                note.remove()
        seconds = time.perf_counter() - t0
        self.last_path, self.last_seconds = path, seconds
        if self.panel is not None:
            self.panel.status.content = (f"{len(frames)} frames at {o.size}x{o.size} in {seconds:.1f} s: "
                                         f"`{path}`")
        if request.client is not None:
            request.client.send_file_download(path.name, path.read_bytes())

    def _failed(self, request: TurntableRequest, err: BaseException) -> None:
        from refu_viewer.jobs import describe_error

        if self.panel is not None:
            self.panel.status.content = f"Turntable failed: {describe_error(err)}"
            self.panel.progress.value = 0.0
        if request.client is not None:
            request.client.add_notification("Turntable failed", describe_error(err), color="red",
                                            auto_close_seconds=10.0)

    def close(self) -> None:
        self._worker.close()
