"""Training rays of the occupancy-based volume-rendering loss (paper eq. 5-6).

Per iteration the paper puts a camera at a random yaw around the subject and casts 1,000 rays
through pixels of its ground-truth view (rendered on the fly by :mod:`refu.data.render`, or loaded
from pre-rendered files). Rays are drawn as a controlled mix of foreground pixels (they teach colour
and where the surface is) and background pixels (they teach that space the silhouette leaves empty
must stay empty, which is what removes the "diffused occupancy" floaters). Each ray carries its
interval inside the box from :meth:`refu.cameras.Camera.box_interval`, where the ray sampler of
:mod:`refu.rendering` places its points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from refu.cameras import Camera
from refu.data.render import RenderOutput

DEFAULT_RAYS = 1000
"""Rays per sampled view (paper, section 4): the ``n`` to pass."""


@dataclass(frozen=True, eq=False)
class RaySamples:
    """``n`` pixel rays of one view with their ground truth, in the world frame."""

    origins: np.ndarray
    """(n, 3) float32 ray origins (world)."""
    directions: np.ndarray
    """(n, 3) float32 unit ray directions (world)."""
    near: np.ndarray
    """(n,) float32 ray parameter where the ray enters the box [-1, 1]^3."""
    far: np.ndarray
    """(n,) float32 ray parameter where it leaves (``far = near`` for a ray that misses the box)."""
    colors: np.ndarray
    """(n, 3) float32 sRGB of the pixel (the background colour on background pixels)."""
    mask: np.ndarray
    """(n,) float32 silhouette value of the pixel, 1 on the subject, 0 on the background."""
    uv: np.ndarray
    """(n, 2) float32 normalised image coordinates of the pixel centre (x right, y down)."""


def sample_rays(camera: Camera, view: RenderOutput, n: int, rng: np.random.Generator, *,
                foreground_fraction: float = 0.5) -> RaySamples:
    """``n`` rays through distinct pixel centres of ``view`` (seen by ``camera``).

    ``round(n * foreground_fraction)`` rays go through foreground pixels (mask > 0.5) and the rest
    through background pixels, each set drawn uniformly without replacement; when one set has too
    few pixels the other makes up the difference (with replacement only if the image itself has
    fewer than ``n`` pixels). The default half-and-half keeps empty space well represented even for
    a subject that fills a small part of the frame."""
    if not isinstance(view, RenderOutput):
        raise TypeError(f"view must be a RenderOutput, got {type(view).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be an np.random.Generator, got {type(rng).__name__}")
    r = camera.resolution
    if view.rgb.shape != (r, r, 3) or view.mask.shape != (r, r):
        raise ValueError(f"view must be {r}x{r} like camera.resolution, got rgb {view.rgb.shape} "
                         f"and mask {view.mask.shape}")
    if int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n}")
    if not 0.0 <= foreground_fraction <= 1.0:
        raise ValueError(f"foreground_fraction must lie in [0, 1], got {foreground_fraction}")

    flat_mask = view.mask.reshape(-1)
    foreground = np.flatnonzero(flat_mask > 0.5)
    background = np.flatnonzero(flat_mask <= 0.5)
    n_fg = min(int(round(n * foreground_fraction)), len(foreground))
    n_bg = min(n - n_fg, len(background))
    n_fg = min(n - n_bg, len(foreground))  # background too small: give the rest to the foreground
    pixels = np.concatenate([rng.choice(foreground, n_fg, replace=False),
                             rng.choice(background, n_bg, replace=False)])
    if len(pixels) < n:  # fewer pixels than rays: repeat some
        pixels = np.concatenate([pixels, rng.integers(0, r * r, n - len(pixels))])
    pixels = rng.permutation(pixels)

    uv = camera.pixel_centres().reshape(-1, 2)[pixels]  # row-major, like the view's arrays
    origins, directions = camera.rays(uv)
    near, far = camera.box_interval(origins, directions)
    return RaySamples(origins=origins.astype(np.float32), directions=directions.astype(np.float32),
                      near=near.astype(np.float32), far=far.astype(np.float32),
                      colors=view.rgb.reshape(-1, 3)[pixels].astype(np.float32),
                      mask=flat_mask[pixels].astype(np.float32), uv=uv.astype(np.float32))


def random_view_camera(base: Camera, rng: np.random.Generator) -> Camera:
    """``base`` moved to a yaw drawn uniformly in [0, 360) degrees (pitch, model, resolution kept)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be an np.random.Generator, got {type(rng).__name__}")
    return base.with_yaw(float(rng.uniform(0.0, 360.0)))
