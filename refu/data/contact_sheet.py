"""Contact sheets: front and back renders of a set of subjects on one image, so a person can look.

Used by ``refu-synth`` (written beside the data) and usable on any scan folder. Each subject gets a
front (yaw 0) and a back (yaw 180) unlit render with its id underneath.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from refu.cameras import Camera
from refu.data.mesh import TexturedMesh
from refu.data.render import MeshRenderer


def subject_tile(mesh: TexturedMesh, label: str, *, size: int = 256, camera: Camera | None = None) -> np.ndarray:
    """(H, 2 * size, 3) uint8 RGB: front and back views with ``label`` under them."""
    camera = (camera or Camera()).with_resolution(size)
    renderer = MeshRenderer(mesh)
    views = [renderer.render(camera.with_yaw(yaw)).rgb for yaw in (0.0, 180.0)]
    tile = (np.clip(np.concatenate(views, axis=1), 0, 1) * 255).astype(np.uint8)
    strip = np.full((22, tile.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, label[:48], (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (40, 40, 40), 1, cv2.LINE_AA)
    return np.concatenate([tile, strip], axis=0)


def contact_sheet(tiles: Sequence[np.ndarray], *, columns: int = 4) -> np.ndarray:
    """Tiles (all the same size) on a grid, row-major, white where the last row is short."""
    if not tiles:
        raise ValueError("a contact sheet needs at least one tile")
    h, w = tiles[0].shape[:2]
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * h, columns * w, 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    return sheet


def save_rgb(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB uint8 image (PNG/JPEG by extension) atomically."""
    path = Path(path)
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"{path}: give a .png or .jpg file name (the extension picks the format)")
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not cv2.imwrite(str(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    tmp.replace(path)
