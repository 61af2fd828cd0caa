"""The viewer's side panel: every GUI control, built once in a fixed order, plus the small pictures it
shows (the occupancy histogram beside the threshold slider, placeholders before a reconstruction).

:func:`build_panels` adds the controls to a Viser server's GUI (shared by every browser) and returns them
as one frozen :class:`Panels`; the app attaches the callbacks. Folders, top to bottom: checkpoint (presets,
stages present and missing, provenance), input (samples dropdown, reconstruct button, uploads, progress,
the input image, mask and notes), meshes (toggles, wireframes, body meshes, source camera, colour mode,
camera buttons, threshold slider and histogram), live view (volume-rendered background, field, render
mode, frame times), warp (warp image, source warped to the back view, coarse and refined back views, 3D
segments and their density, the coarse | refined A/B slider) and export.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from refu.pipeline import MESH_NAMES
from refu_viewer.frames import RENDER_MODES
from refu_viewer.scene import COLOUR_MODES
from refu_viewer.truth import DISTANCE_LABEL, DISTANCE_MODE

PLACEHOLDER = np.full((64, 64, 3), 235, dtype=np.uint8)
"""Grey square shown where an image will appear after a reconstruction."""
HISTOGRAM_RANGE = (0.02, 0.98)
"""Occupancy values counted by the histogram: the grid's vertices near the surface (not the empty or full bulk)."""


@dataclass(frozen=True, eq=False)
class Panels:
    """Every control of the panel (Viser GUI handles)."""

    checkpoint_info: Any
    samples: Any
    reconstruct: Any
    resolution: Any
    upload_image: Any
    upload_mask: Any
    upload_body: Any
    upload_state: Any
    progress: Any
    status: Any
    input_image: Any
    input_mask: Any
    notes: Any
    show_mesh: dict[str, Any]
    show_wire: dict[str, Any]
    show_body_optimised: Any
    show_body_estimated: Any
    show_source_camera: Any
    colour_mode: Any
    camera_buttons: Any
    threshold: Any
    histogram: Any
    threshold_status: Any
    live: Any
    live_field: Any
    live_mode: Any
    frame_status: Any
    warp_image: Any
    back_views: Any
    target_views: Any
    show_warp_lines: Any
    warp_density: Any
    back_split: Any
    back_compare: Any
    export_glb: Any
    export_ply: Any
    export_view: Any


def build_panels(gui: Any, *, checkpoint_text: str, sample_names: list[str],
                 resolutions: tuple[str, ...] = ("64", "128", "256"), resolution: str = "128") -> Panels:
    """Add the panel to ``gui`` (``server.gui``); ``resolutions``: the grid sizes offered."""
    with gui.add_folder("Checkpoint", expand_by_default=False):
        checkpoint_info = gui.add_markdown(checkpoint_text)
    with gui.add_folder("Input"):
        options = sample_names or ["(no sample: upload an image)"]
        samples = gui.add_dropdown("Sample", options, initial_value=options[0],
                                   hint="Bundled samples, --image and --data subjects")
        resolution = gui.add_dropdown("Grid", list(resolutions), initial_value=resolution,
                                      hint="Occupancy-grid resolution of the meshes (cells per side)")
        reconstruct = gui.add_button("Reconstruct sample", disabled=not sample_names, icon="player-play")
        upload_mask = gui.add_upload_button("Upload mask (optional, first)", mime_type="image/*", icon="upload")
        upload_body = gui.add_upload_button("Upload body: JSON, SMPL(-X) .npz/.pkl (optional, first)",
                                            mime_type="application/json,.json,.npz,.pkl", icon="upload")
        upload_image = gui.add_upload_button("Upload image (starts)", mime_type="image/png,image/jpeg,image/webp",
                                             icon="upload")
        upload_state = gui.add_markdown("No upload yet.")
        progress = gui.add_progress_bar(0.0, animated=False)
        status = gui.add_markdown("Idle.")
        input_image = gui.add_image(PLACEHOLDER, label="input (framed)", format="png")
        input_mask = gui.add_image(PLACEHOLDER, label="mask", format="png")
        notes = gui.add_markdown("")
    with gui.add_folder("Meshes"):
        show_mesh, show_wire = {}, {}
        for name in MESH_NAMES:
            show_mesh[name] = gui.add_checkbox(f"{name} mesh", name == "fused", disabled=True)
            show_wire[name] = gui.add_checkbox(f"{name} wireframe", False, disabled=True)
        show_body_optimised = gui.add_checkbox("body (used)", False, disabled=True)
        show_body_estimated = gui.add_checkbox("body (estimated)", False, disabled=True)
        show_source_camera = gui.add_checkbox("source camera", True)
        modes = {**COLOUR_MODES, DISTANCE_MODE: DISTANCE_LABEL}
        colour_mode = gui.add_dropdown("Colour", list(modes), initial_value="colour",
                                       hint="; ".join(f"{k}: {v}" for k, v in modes.items()))
        camera_buttons = gui.add_button_group("Camera", ["front", "side", "back"])
        threshold = gui.add_slider("Threshold", min=0.05, max=0.95, step=0.01, initial_value=0.5,
                                   hint="Occupancy level tau of the meshes (re-extracted from the kept grids)")
        histogram = gui.add_image(occupancy_histogram(None, 0.5), label="occupancy near the surface", format="png")
        threshold_status = gui.add_markdown("")
    with gui.add_folder("Live view"):
        live = gui.add_checkbox("volume-rendered background", True)
        live_field = gui.add_dropdown("Field", ["initial", "fusion"], initial_value="fusion")
        live_mode = gui.add_dropdown("Render", list(RENDER_MODES), initial_value="c'",
                                     hint="; ".join(f"{k}: {v}" for k, v in RENDER_MODES.items()))
        frame_status = gui.add_markdown("")
    with gui.add_folder("Warp", expand_by_default=False):
        warp_image = gui.add_image(PLACEHOLDER, label="warp f (R = x, G = y; black: off the mask)", format="png")
        back_views = gui.add_image(back_view_strip([None, None, None]), format="png",
                                   label="source warped to the back | coarse back | refined back")
        # The 4-view variant (supplementary C.2) refines right, back and left views; shown only when the
        # reconstruction has side views (a 4-view checkpoint).
        target_views = gui.add_image(target_view_grid([]), format="png", visible=False,
                                     label="target views, coarse (top) and refined (bottom): right | back | left")
        show_warp_lines = gui.add_checkbox("3D warp segments", False)
        warp_density = gui.add_slider("Segments", min=10, max=2000, step=10, initial_value=200)
        back_split = gui.add_slider("coarse | refined", min=0.0, max=1.0, step=0.01, initial_value=0.5,
                                    hint="Split of the picture below: coarse back view left, refined right")
        back_compare = gui.add_image(PLACEHOLDER, label="coarse back I'_trg | refined back I^_trg", format="png")
    with gui.add_folder("Export", expand_by_default=False):
        export_glb = gui.add_button("Meshes (GLB)", icon="download")
        export_ply = gui.add_button("Meshes (PLY, zip)", icon="download")
        export_view = gui.add_button("Current view (PNG)", icon="camera")
    return Panels(checkpoint_info=checkpoint_info, samples=samples, reconstruct=reconstruct, resolution=resolution,
                  upload_image=upload_image, upload_mask=upload_mask, upload_body=upload_body,
                  upload_state=upload_state, progress=progress, status=status, input_image=input_image,
                  input_mask=input_mask, notes=notes, show_mesh=show_mesh, show_wire=show_wire,
                  show_body_optimised=show_body_optimised, show_body_estimated=show_body_estimated,
                  show_source_camera=show_source_camera, colour_mode=colour_mode, camera_buttons=camera_buttons,
                  threshold=threshold, histogram=histogram, threshold_status=threshold_status, live=live,
                  live_field=live_field, live_mode=live_mode, frame_status=frame_status, warp_image=warp_image,
                  back_views=back_views, target_views=target_views, show_warp_lines=show_warp_lines,
                  warp_density=warp_density, back_split=back_split, back_compare=back_compare, export_glb=export_glb,
                  export_ply=export_ply, export_view=export_view)


def checkpoint_markdown(description: str, missing: list[str]) -> str:
    """The checkpoint's ``describe()`` text as panel markdown, with what its missing stages cost."""
    lines = ["```", description, "```"]
    if missing:
        lines.append(f"Missing stages: **{', '.join(missing)}** - the viewer shows what the others give.")
    return "\n".join(lines)


def histogram_counts(alpha: np.ndarray | None, *, bins: int = 48) -> np.ndarray:
    """Counts of ``alpha`` values inside :data:`HISTOGRAM_RANGE` in ``bins`` equal bins over [0, 1]."""
    if alpha is None:
        return np.zeros(bins, dtype=np.int64)
    a = np.asarray(alpha, dtype=np.float32).reshape(-1)
    a = a[(a >= HISTOGRAM_RANGE[0]) & (a <= HISTOGRAM_RANGE[1])]
    counts, _ = np.histogram(a, bins=bins, range=(0.0, 1.0))
    return counts


def occupancy_histogram(counts: np.ndarray | None, threshold: float, *, size: tuple[int, int] = (72, 240)
                        ) -> np.ndarray:
    """A bar chart ``(H, W, 3)`` uint8 of ``counts`` (log scale) with a red line at ``threshold``."""
    H, W = size
    img = np.full((H, W, 3), 250, dtype=np.uint8)
    if counts is not None and len(counts) and counts.max() > 0:
        level = np.log1p(counts.astype(np.float64)) / np.log1p(counts.max())
        edges = np.linspace(0, W, len(counts) + 1).astype(int)
        for i, h in enumerate(level):
            top = H - int(round(h * (H - 4)))
            img[top:, edges[i]:max(edges[i] + 1, edges[i + 1] - 1)] = (70, 110, 170)
    x = int(round(np.clip(threshold, 0.0, 1.0) * (W - 1)))
    img[:, max(0, x - 1):x + 1] = (220, 40, 40)
    return img


STRIP_LABELS = ("source warped", "coarse back", "refined back")


def back_view_strip(images: list[np.ndarray | None], *, tile: int = 160,
                    labels: tuple[str, ...] = STRIP_LABELS) -> np.ndarray:
    """The pictures side by side, ``(tile + 14, len(labels) * tile, 3)`` uint8, each ``(H, W, 3)`` uint8
    image resized to ``tile`` and captioned with its label; a missing one (None) is a grey tile captioned
    "absent"."""
    import cv2

    if len(images) != len(labels):
        raise ValueError(f"{len(labels)} labels for {len(images)} pictures")
    row = []
    for label, img in zip(labels, images):
        cell = np.full((tile, tile, 3), 235, np.uint8) if img is None else cv2.resize(
            img, (tile, tile), interpolation=cv2.INTER_AREA)
        caption = np.full((14, tile, 3), 255, np.uint8)
        cv2.putText(caption, label if img is not None else f"{label}: absent", (3, 11), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, (40, 40, 40), 1, cv2.LINE_AA)
        row.append(np.concatenate([caption, cell], axis=0))
    return np.concatenate(row, axis=1)


TARGET_ORDER = ("right", "back", "left")
"""Column order of :func:`target_view_grid`: the paper's Fig. (4-view variant) order, as the camera orbits."""


def target_view_grid(views: Any, *, tile: int = 128) -> np.ndarray:
    """The target views of a reconstruction (``Reconstruction.target_views``: records with ``name``, ``coarse``
    and ``refined``) as a 2-row picture uint8: coarse views on top, refined below, columns in
    :data:`TARGET_ORDER` (views a reconstruction lacks are grey "absent" tiles)."""
    from refu_viewer.scene import image_hwc

    by_name = {v.name: v for v in views}
    coarse = [None if n not in by_name else image_hwc(by_name[n].coarse.coarse_back[0]) for n in TARGET_ORDER]
    refined = [None if n not in by_name or by_name[n].refined is None else image_hwc(by_name[n].refined.image)
               for n in TARGET_ORDER]
    top = back_view_strip(coarse, tile=tile, labels=tuple(f"coarse {n}" for n in TARGET_ORDER))
    bottom = back_view_strip(refined, tile=tile, labels=tuple(f"refined {n}" for n in TARGET_ORDER))
    return np.concatenate([top, bottom], axis=0)


def show_reconstruction(p: Panels, rec: Any, *, histogram: np.ndarray | None, has_estimated_body: bool,
                        has_fusion: bool) -> None:
    """Fill the panel from a landed ``Reconstruction`` (input, notes, mesh toggles, warp pictures, histogram):
    meshes it lacks are disabled, and one mesh is shown if none would be."""
    from refu.refine.warp import warp, warp_to_image
    from refu_viewer.scene import image_hwc

    p.input_image.image = image_hwc(rec.inputs.image)
    p.input_mask.image = image_hwc(rec.inputs.mask)
    p.notes.content = "\n".join(f"- {n}" for n in (*rec.notes, *(f"missing: {m}" for m in rec.missing)))
    for name in MESH_NAMES:
        present = name in rec.meshes and not rec.meshes[name].is_empty
        p.show_mesh[name].disabled = not present
        p.show_wire[name].disabled = not present
    p.show_body_optimised.disabled = False
    p.show_body_estimated.disabled = not has_estimated_body
    if not any(p.show_mesh[n].value for n in MESH_NAMES if not p.show_mesh[n].disabled):
        best = [n for n in MESH_NAMES if not p.show_mesh[n].disabled]
        if best:
            p.show_mesh[best[-1]].value = True
    if not has_fusion:
        p.live_field.value = "initial"
    back = rec.back_view
    strip: list[np.ndarray | None] = [None, None, None]
    if back is not None:
        p.warp_image.image = image_hwc(warp_to_image(back.warp, mask=back.mask)[0])
        warped = warp(rec.inputs.image[None].to(back.warp.dtype), back.warp, mask=back.mask)[0]
        strip[0] = image_hwc(warped + (1.0 - back.mask[0]))
        strip[1] = image_hwc(back.coarse_back[0])
    if rec.refined is not None:
        strip[2] = image_hwc(rec.refined.image)
    p.back_views.image = back_view_strip(strip)
    p.target_views.visible = bool(rec.side_views) and back is not None
    if p.target_views.visible:
        p.target_views.image = target_view_grid(rec.target_views)
    if back is not None:
        from refu_viewer.compare import back_split_image

        p.back_compare.image = back_split_image(rec, float(p.back_split.value))
    p.histogram.image = occupancy_histogram(histogram, float(p.threshold.value))
