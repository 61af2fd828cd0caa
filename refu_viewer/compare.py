"""Compare two reconstructions from the same camera: A is the one on screen, B a second frozen
:class:`refu_viewer.state.Current` record held here.

B comes from one of three places: the "pin as B" button (the reconstruction on screen is kept as B, so a later
change to A, a body edit, another threshold, another sample, is seen against it), :meth:`CompareView.set_b`
(the way in for code that makes reconstructions itself, e.g. a body edit handing over the record it
replaces), or a second checkpoint (``refu-view --ckpt A --ckpt-b B``): each reconstruction A lands is then
reconstructed again by B's ``Reconstructor`` from the same input and options, on this module's own
:class:`refu_viewer.worker.LatestWorker` (the newest wins), and pinned as B.

Two ways of looking, chosen in the "Compare" folder:

- **split**: each browser's live background is rendered twice through its camera, from A's field and from B's,
  and composed at the slider's column (A left of the red line, B right; :func:`split_frame`). The depth is
  composed the same way, so meshes still occlude it; hide the meshes to see the fields alone.
- **side by side**: B's shown meshes are added to the scene beside A's, offset along +x so they do not overlap,
  with a label.

The warp folder's coarse | refined slider composes the coarse back view I'_trg and the refined one I^_trg of
the reconstruction on screen the same way (:func:`back_split_image`).
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from refu.extraction.mesh import ExtractedMesh
from refu_viewer.frames import Frame, still_renderer
from refu_viewer.state import Current
from refu_viewer.worker import LatestWorker

CompareMode = Literal["off", "split", "side by side"]
COMPARE_MODES: tuple[str, ...] = ("off", "split", "side by side")
SPLIT_LINE = (230, 40, 40)
"""Colour of the column marking the split."""
SIDE_GAP = 0.25
"""World units between A's meshes and B's in the side-by-side view."""


def split_image(a: np.ndarray, b: np.ndarray, split: float, *, line: tuple[int, int, int] | None = SPLIT_LINE
                ) -> np.ndarray:
    """``a`` left of column ``round(split * W)``, ``b`` right of it: ``(H, W, ...)`` arrays of one shape
    (``b`` is resized to ``a``'s when they differ); ``line``: the colour of the split column (colour images
    only; None: none drawn)."""
    import cv2

    if b.shape[:2] != a.shape[:2]:
        b = cv2.resize(b, (a.shape[1], a.shape[0]), interpolation=cv2.INTER_NEAREST)
    W = a.shape[1]
    x = int(round(float(np.clip(split, 0.0, 1.0)) * W))
    out = np.array(a, copy=True)
    out[:, x:] = b[:, x:]
    if line is not None and a.ndim == 3 and 0 < x < W:
        out[:, x - 1:x + 1] = line
    return out


def split_frame(a: Frame, b: Frame, split: float) -> Frame:
    """One frame of ``a`` left of the split and ``b`` right of it (colour with the split line, and depth)."""
    return dataclasses.replace(a, rgb=split_image(a.rgb, b.rgb, split),
                               depth=split_image(a.depth, b.depth, split, line=None),
                               renderer=f"{a.renderer} | {b.renderer}", seconds=a.seconds + b.seconds)


def back_split_image(rec: Any, split: float, *, size: int = 256) -> np.ndarray:
    """``(size, size, 3)`` uint8: the coarse back view I'_trg left of the split, the refined I^_trg right
    (the coarse one alone when the checkpoint has no refine stage)."""
    import cv2

    from refu_viewer.scene import image_hwc

    coarse = cv2.resize(image_hwc(rec.back_view.coarse_back[0]), (size, size), interpolation=cv2.INTER_AREA)
    if rec.refined is None:
        return coarse
    refined = cv2.resize(image_hwc(rec.refined.image), (size, size), interpolation=cv2.INTER_AREA)
    return split_image(coarse, refined, split)


def current_for(reconstructor: Any, rec: Any, *, number: int, name: str) -> Current:
    """A :class:`Current` record of ``rec`` made by ``reconstructor`` (its still-frame renderers), as the
    app makes for the reconstruction it shows."""
    renderer = dataclasses.replace(reconstructor.preset.renderer, background=(1.0, 1.0, 1.0))
    exact = {"initial": still_renderer(rec.initial_field, rec.surfaces.grids.get("initial"), renderer)}
    if rec.fusion_field is not None:
        exact["fusion"] = still_renderer(rec.fusion_field, rec.surfaces.grids.get("fusion"), renderer)
    return Current(number=number, rec=rec, name=name, meshes=rec.meshes, exact=exact)


@dataclass(frozen=True, eq=False)
class ComparePanel:
    """The "Compare" folder's controls (Viser GUI handles)."""

    mode: Any
    split: Any
    pin: Any
    clear: Any
    status: Any


def build_compare_panel(gui: Any, *, has_b_checkpoint: bool = False) -> ComparePanel:
    """Add the "Compare" folder to ``gui``."""
    with gui.add_folder("Compare", expand_by_default=has_b_checkpoint):
        mode = gui.add_dropdown("A | B view", list(COMPARE_MODES), initial_value="off",
                                hint="split: live view A | B at the slider (hide meshes to see it); "
                                     "side by side: B's meshes beside A's")
        split = gui.add_slider("Split", min=0.0, max=1.0, step=0.01, initial_value=0.5,
                               hint="Column of the split view: A on the left, B on the right")
        pin = gui.add_button("Pin as B", icon="pin", hint="Keep the reconstruction on screen as B")
        clear = gui.add_button("Clear B", icon="x")
        status = gui.add_markdown("B: none." + (" Each reconstruction is redone with --ckpt-b." if has_b_checkpoint
                                                else " Pin the reconstruction on screen as B."))
    return ComparePanel(mode=mode, split=split, pin=pin, clear=clear, status=status)


class CompareView:
    """The B side of the comparison: one frozen record, swapped whole under a lock, and B's scene nodes."""

    def __init__(self, panel: ComparePanel, *, on_change: Callable[[], None], reconstructor_b: Any = None,
                 attach_truth: Callable[[Any, Any], None] | None = None,
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        """``on_change()``: B or the mode changed (the app re-renders and redraws);
        ``reconstructor_b``: the ``--ckpt-b`` reconstructor, or None;
        ``attach_truth(inputs, truth)``: told the inputs record of each B reconstruction and its sample's truth."""
        self.panel = panel
        self.reconstructor_b = reconstructor_b
        self._on_change, self._attach_truth = on_change, attach_truth
        self._lock = threading.RLock()
        self._b: Current | None = None
        self._label = "B"
        self._handles: list[Any] = []
        self._worker: LatestWorker[tuple] | None = None
        if reconstructor_b is not None:
            report = None if on_error is None else (lambda _request, err: on_error(err))
            self._worker = LatestWorker(self._reconstruct_b, on_error=report, name="reconstruct-b")

    # ------------------------------------------------------------------------------ B
    @property
    def b(self) -> Current | None:
        """The B record (None: nothing to compare with)."""
        with self._lock:
            return self._b

    @property
    def label(self) -> str:
        with self._lock:
            return self._label

    @property
    def mode(self) -> str:
        return str(self.panel.mode.value)

    @property
    def split(self) -> float:
        return float(self.panel.split.value)

    def set_b(self, current: Current | None, *, label: str = "B") -> None:
        """Compare with ``current`` (a frozen record: later changes of A never reach it); None clears B."""
        with self._lock:
            self._b, self._label = current, label
        self.panel.status.content = ("B: none." if current is None else
                                     f"B: **{label}** ({current.name}, meshes at tau = "
                                     f"{_thresholds(current.meshes)}).")
        self._on_change()

    def split_b(self) -> Current | None:
        """B when the split view is on, else None (the live view renders A alone)."""
        return self.b if self.mode == "split" else None

    def reconstruct_like(self, sample: Any, options: Any, *, number: int) -> int | None:
        """With ``--ckpt-b``: reconstruct ``sample`` with ``options`` by B's checkpoint in the background and
        pin it as B (A's job ``number``); returns the request's generation, None without a B checkpoint."""
        if self._worker is None:
            return None
        self.panel.status.content = f"B: reconstructing **{sample.name}** with --ckpt-b..."
        return self._worker.submit((sample, options, number))

    def wait(self, generation: int, timeout: float) -> bool:
        """Block until B's reconstruction request ``generation`` (or a newer one) is done."""
        return self._worker is not None and self._worker.wait(generation, timeout)

    def _reconstruct_b(self, request: tuple, should_stop: Any) -> None:
        sample, options, number = request
        rec = self.reconstructor_b.reconstruct(sample.image, sample.mask, sample.body, options=options,
                                               cancel=should_stop)
        if should_stop():
            return
        if self._attach_truth is not None:
            self._attach_truth(rec.inputs, getattr(sample, "truth", None))
        self.set_b(current_for(self.reconstructor_b, rec, number=number, name=sample.name), label="--ckpt-b")
        for name in ("fusion", "initial"):  # previews of the split view from the cached grids
            if name in self.b.exact and not should_stop():
                rec.surfaces.build_cache(name, resolution=128)

    # ------------------------------------------------------------------------------ scene
    def show_b_meshes(self, server: Any, meshes_a: Mapping[str, ExtractedMesh], shown: Mapping[str, bool],
                      colour: Callable[[Mapping[str, ExtractedMesh], Any], tuple[Mapping[str, ExtractedMesh], str]]
                      ) -> list[str]:
        """(Re)draw B's meshes beside A's in the side-by-side mode (else remove them): the names ``shown`` maps
        to True, coloured by ``colour(meshes, rec) -> (meshes, mode)`` (the app's colour mode); returns the
        scene names drawn."""
        from refu_viewer.scene import mesh_colours, to_trimesh

        b = self.b
        names: list[str] = []
        with self._lock, server.atomic():
            for handle in self._handles:
                handle.remove()
            self._handles = []
            if b is None or self.mode != "side by side":
                return names
            wanted = {n: m for n, m in b.meshes.items() if shown.get(n) and not m.is_empty}
            if not wanted:
                return names
            meshes, mode = colour(wanted, b.rec)
            offset = side_offset(meshes_a.values(), meshes.values())
            for name, mesh in meshes.items():
                path = f"/compare/b/{name}"
                self._handles.append(server.scene.add_mesh_trimesh(
                    path, to_trimesh(mesh, mesh_colours(mesh, name, mode)), position=(offset, 0.0, 0.0)))
                names.append(path)
            top = max(float(m.vertices[:, 1].max()) for m in meshes.values())
            self._handles.append(server.scene.add_label("/compare/b/label", f"B: {self.label}",
                                                        position=(offset, top + 0.1, 0.0)))
            self._handles.append(server.scene.add_label("/compare/a_label", "A", position=(0.0, top + 0.1, 0.0)))
        return names

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()


def side_offset(meshes_a: Any, meshes_b: Any, *, gap: float = SIDE_GAP) -> float:
    """The +x shift (world units) putting B's meshes ``gap`` to the right of A's (2 + gap without A)."""
    a = [m.vertices[:, 0].max() for m in meshes_a if not m.is_empty]
    b = [m.vertices[:, 0].min() for m in meshes_b if not m.is_empty]
    if not a or not b:
        return 2.0 + gap
    return float(max(a) - min(b) + gap)


def _thresholds(meshes: Mapping[str, ExtractedMesh]) -> str:
    values = sorted({round(m.threshold, 3) for m in meshes.values()})
    return ", ".join(f"{v:g}" for v in values) or "-"
