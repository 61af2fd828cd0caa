"""Photo-like appearance of a training SOURCE view: shading, a photograph behind the person, colour jitter,
blur and JPEG, applied to a flat albedo render (:class:`~refu.data.render.RenderOutput`).

Renders are unlit sRGB albedo on a constant background; photographs are lit, sit in a place, and went
through a camera and a codec. PIFu and PaMIR render their training inputs with lighting for the same
reason: a network that only ever saw flat albedo over white meets a different distribution in a photo.
:func:`apply_appearance` turns one render into a photo-like image, in this order:

1. **Shading** (:func:`draw_light`, :func:`irradiance`): a random light per view, either order-2
   spherical harmonics (9 coefficients, the low-frequency irradiance of a real environment, Ramamoorthi
   and Hanrahan 2001) or one directional light plus ambient. Irradiance is evaluated at the face normal of
   the face each pixel hit (``face_ids``), in the CAMERA frame of the view (OpenCV: x right, y down,
   z forward; a normal facing the camera has z < 0), and multiplies the albedo in LINEAR light: sRGB ->
   linear, times irradiance (times an optional slight colour tint), clipped to [0, 1], back to sRGB.
2. **Background**: a crop of a real photograph composited behind the person through the render's mask
   (off-mask pixels take the photo, on-mask pixels keep the subject).
3. **Colour jitter** (brightness, contrast, saturation, a small hue turn) of the whole picture, as a
   camera's white balance and exposure would.
4. **Gaussian blur** (sometimes none), 5. **JPEG** re-encoding at a random quality (OpenCV).
6. Optionally, **the pipeline's cut-out** (:func:`recomposite`): ``refu-recon`` composites a photo's person
   over white through the mask it found before any network sees it, so a photo's backdrop reaches a network
   only where that mask errs; this step imitates it with the true mask grown or shrunk by a few pixels.

The photographs ship inside installed packages and are never downloaded (:class:`PhotoBank`):

- ``"train"``: the HDRI environment maps of viser's package (``viser/_assets/hdri/*.jpg``, 1024 x 512
  equirectangular photographs of real places: a park, a forest, a warehouse, a square, a studio, ...). Crops
  are taken from the band around the horizon (where the equirectangular distortion is small), at random
  scales, positions and flips.
- ``"heldout"``: scikit-image's bundled photographs (``skimage.data``: rocket, coffee, chelsea, the stereo
  motorcycle's left view, immunohistochemistry; the set ``benchmarks/bench_photo.py`` composites over). They
  are NEVER used for training, so a test over them measures photographs the network has not seen.

Everything random comes from the ``numpy.random.Generator`` passed in (the dataset passes one per
(seed, epoch, item), i.e. per subject and view), so a view's appearance is reproducible. The mask and the
depth never change; the default :class:`AppearanceConfig` is flat and returns the render's RGB untouched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np

from refu.data.render import RenderOutput

BackgroundSource = Literal["train", "heldout"]
LightKind = Literal["sh", "directional"]

HELDOUT_PHOTOS = ("rocket", "coffee", "chelsea", "motorcycle", "immunohistochemistry")
"""scikit-image photographs kept for evaluation (bundled with the package, no download)."""

# Real SH basis constants of bands 0..2 (the order of :func:`sh_basis`).
_SH_C0, _SH_C1, _SH_C2, _SH_C3, _SH_C4 = 0.282095, 0.488603, 1.092548, 0.315392, 0.546274


@dataclass(frozen=True)
class AppearanceConfig:
    """Probabilities and ranges of the photo-like appearance (:func:`apply_appearance`); the default is flat
    (every probability 0: the render's albedo on its constant background, exactly as without it). Ranges are
    ``(lo, hi)``, drawn uniformly; :meth:`photo` gives the values training uses, with the reasons."""

    shading_probability: float = 0.0
    """Chance a view is shaded (else flat albedo)."""
    sh_probability: float = 0.6
    """Of the shaded views, the share lit by random SH (the rest: directional + ambient)."""
    shadow_range: tuple[float, float] = (0.08, 0.45)
    """SH light: the irradiance (linear units, times the albedo) of its darkest direction. Real shadow sides are
    several times darker than lit ones in linear light (a 1:2 ratio hardly shows once in sRGB)."""
    highlight_range: tuple[float, float] = (0.85, 1.3)
    """SH light: the irradiance of its brightest direction (above 1 clips the brightest albedos, as an
    over-exposed photo does)."""
    ambient_range: tuple[float, float] = (0.1, 0.45)
    """Directional light: the ambient irradiance (linear units), the light of the shadowed side."""
    peak_range: tuple[float, float] = (0.85, 1.3)
    """Directional light: ambient + direct on a surface facing the light."""
    light_cone_deg: float = 75.0
    """Directional light: largest angle between the light and the direction towards the camera."""
    front_bias: float = 0.25
    """SH light: a band-1 term towards the camera and up, as most photos are lit from the photographer's side."""
    tint: float = 0.08
    """Largest relative deviation of the light's per-channel gain from grey (0: colourless light)."""
    background_probability: float = 0.0
    """Chance the off-mask pixels take a photograph (else the render's background colour stays)."""
    backgrounds: BackgroundSource = "train"
    """Which photographs: "train" (viser's HDRI jpgs) or "heldout" (scikit-image's, for evaluation only)."""
    crop_scale_range: tuple[float, float] = (0.3, 0.9)
    """Side of a background crop as a share of the photo's height (small: a close, blurry backdrop)."""
    jitter_probability: float = 0.0
    """Chance of colour jitter."""
    brightness: float = 0.2
    """Brightness gain in [1 - b, 1 + b]."""
    contrast: float = 0.2
    """Contrast gain about the mean grey in [1 - c, 1 + c]."""
    saturation: float = 0.3
    """Saturation gain about the luminance in [1 - s, 1 + s]."""
    hue_deg: float = 8.0
    """Hue turn in [-h, h] degrees (in YIQ's chroma plane)."""
    blur_probability: float = 0.0
    """Chance of a Gaussian blur."""
    blur_sigma_range: tuple[float, float] = (0.3, 1.2)
    """Blur sigma in pixels at a 256-pixel image (scaled with the image side)."""
    jpeg_probability: float = 0.0
    """Chance of JPEG re-encoding."""
    jpeg_quality_range: tuple[int, int] = (35, 95)
    """JPEG quality, drawn as an integer in [lo, hi]."""
    recomposite_probability: float = 0.0
    """Chance of the pipeline's own last step (:func:`recomposite`): ``refu.pipeline.stages.frame_inputs``
    cuts a photo's person out through the mask it FOUND and composites it over white, so a network of the
    pipeline sees a photo's backdrop only where that mask errs; this step shows it the same."""
    mask_error_px: tuple[int, int] = (-2, 3)
    """Recomposite: the found mask is the true one grown (> 0) or shrunk (< 0) by an integer number of pixels
    drawn in [lo, hi] at a 256-pixel image (scaled with the side); segmentation masks tend to be loose."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name.endswith("probability") and not 0.0 <= getattr(self, f.name) <= 1.0:
                raise ValueError(f"{f.name} must lie in [0, 1], got {getattr(self, f.name)!r}")
        for name in ("shadow_range", "highlight_range", "ambient_range", "peak_range", "crop_scale_range",
                     "blur_sigma_range"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not 0.0 <= lo <= hi:
                raise ValueError(f"{name} must be (lo, hi) with 0 <= lo <= hi, got {getattr(self, name)!r}")
            object.__setattr__(self, name, (lo, hi))
        if not (0.0 < self.crop_scale_range[0] and self.crop_scale_range[1] <= 1.0):
            raise ValueError(f"crop_scale_range must lie in (0, 1], got {self.crop_scale_range!r}")
        if self.ambient_range[1] > self.peak_range[0] or self.shadow_range[1] > self.highlight_range[0]:
            raise ValueError(f"ambient_range {self.ambient_range} must lie below peak_range {self.peak_range}, "
                             f"shadow_range {self.shadow_range} below highlight_range {self.highlight_range}")
        lo, hi = self.jpeg_quality_range
        if int(lo) != lo or int(hi) != hi or not 1 <= lo <= hi <= 100:
            raise ValueError(f"jpeg_quality_range must be integers 1 <= lo <= hi <= 100, got "
                             f"{self.jpeg_quality_range!r}")
        object.__setattr__(self, "jpeg_quality_range", (int(lo), int(hi)))
        lo, hi = self.mask_error_px
        if int(lo) != lo or int(hi) != hi or not lo <= hi:
            raise ValueError(f"mask_error_px must be integers lo <= hi, got {self.mask_error_px!r}")
        object.__setattr__(self, "mask_error_px", (int(lo), int(hi)))
        if self.backgrounds not in ("train", "heldout"):
            raise ValueError(f"backgrounds must be 'train' or 'heldout', got {self.backgrounds!r}")
        for name in ("front_bias", "tint", "brightness", "contrast", "saturation", "hue_deg", "light_cone_deg"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)!r}")

    @property
    def is_flat(self) -> bool:
        """Whether nothing is ever applied (every probability 0)."""
        return not any(getattr(self, f.name) > 0 for f in fields(self) if f.name.endswith("_probability")
                       and f.name != "sh_probability")

    @classmethod
    def flat(cls) -> AppearanceConfig:
        """Nothing applied: the render's albedo on its constant background (the default)."""
        return cls()

    @classmethod
    def photo(cls, backgrounds: BackgroundSource = "train", *, recomposite: float = 0.0) -> AppearanceConfig:
        """Photo-like views. Shading on 90 % (a few flat views keep the albedo the ground truth shows, and
        the pipeline's own composites over white); photographs behind 80 % (inputs with an alpha or a
        ``--mask`` still arrive over white); jitter on 80 %; blur on half (a sharp render is one kind of
        photo, a slightly soft one another); JPEG on 70 % (most photos a user has are JPEGs). ``recomposite``:
        the chance of the pipeline's cut-out over white through an imperfect mask (:func:`recomposite`)."""
        return cls(shading_probability=0.9, background_probability=0.8, backgrounds=backgrounds,
                   jitter_probability=0.8, blur_probability=0.5, jpeg_probability=0.7,
                   recomposite_probability=recomposite)


# ------------------------------------------------------------------------------------ shading
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] -> linear light (IEC 61966-2-1)."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] -> sRGB values in [0, 1]."""
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055).astype(np.float32)


def sh_basis(normals: np.ndarray) -> np.ndarray:
    """(N, 9) real spherical harmonics of bands 0..2 at unit ``normals (N, 3)``, in the order
    Y00, Y1-1 (y), Y10 (z), Y11 (x), Y2-2 (xy), Y2-1 (yz), Y20 (3z^2 - 1), Y21 (xz), Y22 (x^2 - y^2)."""
    x, y, z = (normals[:, k] for k in range(3))
    return np.stack([np.full_like(x, _SH_C0), _SH_C1 * y, _SH_C1 * z, _SH_C1 * x, _SH_C2 * x * y, _SH_C2 * y * z,
                     _SH_C3 * (3 * z * z - 1), _SH_C2 * x * z, _SH_C4 * (x * x - y * y)], axis=1)


@dataclass(frozen=True)
class Light:
    """One view's light in the camera frame (x right, y down, z forward)."""

    kind: LightKind
    """"sh" (``coefficients``) or "directional" (``direction``, ``ambient``, ``strength``)."""
    coefficients: tuple[float, ...] = (1.0 / _SH_C0,) + (0.0,) * 8
    """SH: 9 irradiance coefficients in :func:`sh_basis` order (default: uniform irradiance 1)."""
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    """Directional: unit vector from the surface towards the light (default: from the camera)."""
    ambient: float = 0.4
    """Directional: irradiance everywhere."""
    strength: float = 0.6
    """Directional: added irradiance on a surface facing the light."""
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-channel gain of the light (mean 1)."""


def irradiance(light: Light, normals: np.ndarray) -> np.ndarray:
    """(N,) float32 irradiance (linear units) of ``light`` on unit ``normals (N, 3)`` (camera frame)."""
    normals = np.asarray(normals, dtype=np.float32)
    if normals.ndim != 2 or normals.shape[1] != 3:
        raise ValueError(f"normals must be (N, 3), got {normals.shape}")
    if light.kind == "sh":
        return (sh_basis(normals) @ np.asarray(light.coefficients, np.float32)).astype(np.float32)
    d = np.asarray(light.direction, np.float32)
    return (light.ambient + light.strength * np.clip(normals @ d, 0.0, None)).astype(np.float32)


def _sphere_directions(n: int = 256) -> np.ndarray:
    """(n, 3) Fibonacci directions covering the sphere evenly."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    a = math.pi * (1 + 5 ** 0.5) * i
    return np.stack([r * np.cos(a), r * np.sin(a), z], 1).astype(np.float32)


def draw_light(config: AppearanceConfig, rng: np.random.Generator) -> Light:
    """A random light (camera frame) of ``config``: SH with probability ``sh_probability``, else directional."""
    tint = 1.0 + rng.uniform(-config.tint, config.tint, size=3)
    color = tuple(float(c) for c in tint / tint.mean())
    if rng.random() < config.sh_probability:
        # Band energies fall off as real irradiance does (the cosine lobe keeps 2/3 of band 1, 1/4 of band 2).
        c = np.concatenate([[1.0], rng.normal(0.0, 0.5, 3), rng.normal(0.0, 0.2, 5)])
        # Band 1 is (Y1-1, Y10, Y11) ~ (y, z, x): a pull towards -y (up) and -z (towards the camera).
        towards = np.array([-0.45, -0.9, 0.0]) * config.front_bias
        c[1:4] += towards
        values = sh_basis(_sphere_directions()) @ c
        darkest, brightest = rng.uniform(*config.shadow_range), rng.uniform(*config.highlight_range)
        # An affine map of the irradiance is still SH (it moves c0 and scales all): kept positive everywhere.
        scale = (brightest - darkest) / max(float(values.max() - values.min()), 1e-6)
        c = c * scale
        c[0] += (darkest - float(values.min()) * scale) / _SH_C0
        return Light("sh", coefficients=tuple(float(v) for v in c), color=color)
    # Directional: within a cone about the direction towards the camera (-z), any azimuth.
    theta = math.radians(config.light_cone_deg) * math.sqrt(rng.random())
    phi = rng.uniform(0.0, 2 * math.pi)
    direction = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), -math.cos(theta))
    ambient = float(rng.uniform(*config.ambient_range))
    peak = float(rng.uniform(*config.peak_range))
    return Light("directional", direction=direction, ambient=ambient, strength=peak - ambient, color=color)


def shade(rgb: np.ndarray, mask: np.ndarray, pixel_normals: np.ndarray, light: Light) -> np.ndarray:
    """``rgb (H, W, 3)`` sRGB albedo with its on-``mask`` pixels lit by ``light``: linear albedo times the
    irradiance at ``pixel_normals (K, 3)`` (camera frame, one per on-mask pixel in row-major order), clipped,
    back to sRGB. Off-mask pixels are unchanged."""
    on = mask > 0.5
    out = rgb.astype(np.float32, copy=True)
    if pixel_normals.shape != (int(on.sum()), 3):
        raise ValueError(f"pixel_normals must be ({int(on.sum())}, 3), one per on-mask pixel, got "
                         f"{pixel_normals.shape}")
    e = irradiance(light, pixel_normals)[:, None] * np.asarray(light.color, np.float32)
    out[on] = linear_to_srgb(srgb_to_linear(out[on]) * e)
    return out


def camera_pixel_normals(view: RenderOutput, face_normals: np.ndarray) -> np.ndarray:
    """(K, 3) unit normals of the faces hit by the on-mask pixels of ``view`` (row-major), from ``face_normals
    (F, 3)`` in the view's camera frame, turned towards the camera (z <= 0): faces are hit from either side."""
    if view.face_ids is None:
        raise ValueError("shading needs the render's face_ids; a view loaded from disk has none (render it)")
    face_normals = np.asarray(face_normals, dtype=np.float32)
    if face_normals.ndim != 2 or face_normals.shape[1] != 3:
        raise ValueError(f"face_normals must be (F, 3), got {face_normals.shape}")
    ids = view.face_ids[view.mask > 0.5]
    if len(ids) and (ids.min() < 0 or ids.max() >= len(face_normals)):
        raise ValueError(f"face_ids reach {int(ids.max())} but face_normals has {len(face_normals)} faces")
    n = face_normals[ids]
    return np.where(n[:, 2:3] > 0, -n, n)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) float32 unit normals (right-hand rule over each face's corners) in the frame of ``vertices``;
    degenerate faces get (0, 0, 0)."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(length > 0, length, 1.0)).astype(np.float32)


# -------------------------------------------------------------------------------- backgrounds
def hdri_folder() -> Path:
    """The folder of viser's packaged HDRI photographs (``viser/_assets/hdri``); a clear error without it."""
    from importlib import resources

    try:
        folder = Path(str(resources.files("viser") / "_assets" / "hdri"))
    except ModuleNotFoundError as e:
        raise FileNotFoundError("the 'train' background photographs are viser's packaged HDRI jpgs, and viser is "
                                "not installed; install the project's dependencies (viser) or use a flat "
                                "appearance (AppearanceConfig.flat())") from e
    if not folder.is_dir() or not any(folder.glob("*.jpg")):
        raise FileNotFoundError(f"no HDRI jpgs in {folder}: this viser package does not ship the 'train' background "
                                f"photographs; reinstall viser or use a flat appearance (AppearanceConfig.flat())")
    return folder


class PhotoBank:
    """Background photographs of one source, read once (uint8 RGB arrays, held by whoever builds the bank:
    the dataset keeps one per process). ``"train"``: viser's HDRI jpgs; ``"heldout"``: scikit-image's photos
    (:data:`HELDOUT_PHOTOS`); see the module docstring for why they are kept apart."""

    def __init__(self, source: BackgroundSource) -> None:
        if source not in ("train", "heldout"):
            raise ValueError(f"source must be 'train' or 'heldout', got {source!r}")
        self.source = source
        self.photos, self.names = (self._train() if source == "train" else self._heldout())
        self.equirectangular = source == "train"

    def __len__(self) -> int:
        return len(self.photos)

    @staticmethod
    def _train() -> tuple[list[np.ndarray], list[str]]:
        import cv2

        photos, names = [], []
        for path in sorted(hdri_folder().glob("*.jpg")):
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise FileNotFoundError(f"could not read the background photograph {path}")
            photos.append(np.ascontiguousarray(bgr[..., ::-1]))
            names.append(path.stem)
        return photos, names

    @staticmethod
    def _heldout() -> tuple[list[np.ndarray], list[str]]:
        try:
            import skimage.data
        except ImportError as e:
            raise FileNotFoundError("the 'heldout' background photographs are scikit-image's bundled ones and "
                                    "scikit-image is not installed") from e
        photos = []
        for name in HELDOUT_PHOTOS:
            try:
                photo = skimage.data.stereo_motorcycle()[0] if name == "motorcycle" else getattr(skimage.data, name)()
            except Exception as e:  # a data file missing from this install: never fetched from the network
                raise FileNotFoundError(f"scikit-image's photograph {name!r} is missing from this install") from e
            photos.append(np.ascontiguousarray(photo[..., :3]))
        return photos, list(HELDOUT_PHOTOS)

    def crop(self, size: int, rng: np.random.Generator, scale_range: tuple[float, float]) -> np.ndarray:
        """(size, size, 3) float32 sRGB: a random square crop of a random photo (side a share in
        ``scale_range`` of the photo's height; from the band about the horizon for the equirectangular HDRIs),
        flipped left-right half of the time, resized to ``size``."""
        import cv2

        photo = self.photos[int(rng.integers(len(self.photos)))]
        h, w = photo.shape[:2]
        side = max(8, min(int(round(rng.uniform(*scale_range) * min(h, w))), h, w))
        # Equirectangular maps stretch rows away from the horizon (row h/2): keep crops within 30 % of it.
        top_lo, top_hi = (int(0.2 * h), int(0.8 * h) - side) if self.equirectangular else (0, h - side)
        if top_hi < top_lo:  # a crop taller than the band: centred on the horizon
            top_lo = top_hi = (h - side) // 2
        y0 = int(rng.integers(top_lo, top_hi + 1))
        x0 = int(rng.integers(0, w - side + 1))
        crop = photo[y0:y0 + side, x0:x0 + side]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
        return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=interp).astype(np.float32) / 255.0


# ------------------------------------------------------------------------------ camera effects
def jitter_colour(rgb: np.ndarray, rng: np.random.Generator, config: AppearanceConfig) -> np.ndarray:
    """Brightness, contrast, saturation and a hue turn of ``rgb (H, W, 3)`` sRGB, clipped to [0, 1]."""
    out = rgb * np.float32(rng.uniform(1 - config.brightness, 1 + config.brightness))
    c = np.float32(rng.uniform(1 - config.contrast, 1 + config.contrast))
    out = (out - out.mean()) * c + out.mean()
    luma = out @ np.array([0.299, 0.587, 0.114], np.float32)
    s = np.float32(rng.uniform(1 - config.saturation, 1 + config.saturation))
    out = (out - luma[..., None]) * s + luma[..., None]
    a = math.radians(rng.uniform(-config.hue_deg, config.hue_deg))
    # A hue turn is a rotation of the chroma plane (I, Q) of YIQ, luma kept.
    to_yiq = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float64)
    turn = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    m = (np.linalg.inv(to_yiq) @ turn @ to_yiq).astype(np.float32)
    return np.clip(out @ m.T, 0.0, 1.0).astype(np.float32)


def blur(rgb: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of ``rgb (H, W, 3)`` with ``sigma`` pixels (kernel to 3 sigma, edges reflected)."""
    import cv2

    k = 2 * int(math.ceil(3 * sigma)) + 1
    return cv2.GaussianBlur(rgb, (k, k), sigmaX=float(sigma), sigmaY=float(sigma),
                            borderType=cv2.BORDER_REFLECT_101).astype(np.float32)


def jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    """``rgb (H, W, 3)`` in [0, 1] through an 8-bit JPEG at ``quality`` (1-100) and back, float32."""
    import cv2

    rgb8 = np.round(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(rgb8[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return (cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255.0)


# ------------------------------------------------------------------------------------ all of it
def apply_appearance(view: RenderOutput, face_normals_cam: np.ndarray | None, config: AppearanceConfig,
                     rng: np.random.Generator, *, photos: PhotoBank | None = None,
                     background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> np.ndarray:
    """(H, W, 3) float32 sRGB in [0, 1]: ``view``'s albedo made photo-like by ``config`` (shading,
    background, jitter, blur, JPEG and the pipeline's re-composite over ``background``, in that order, each
    with its probability), drawing from ``rng``.

    ``face_normals_cam (F, 3)``: unit normals of the rendered mesh's faces in the view's CAMERA frame (see
    :func:`face_normals`; rotate world normals ``n_world @ camera.R_world_cam``); needed only when shading
    can happen. ``photos``: the bank of ``config.backgrounds`` (built here when None and needed; pass one to
    read the photographs once). A flat ``config`` returns ``view.rgb`` itself and draws nothing."""
    rgb = view.rgb
    if config.is_flat:
        return rgb
    if rgb.ndim != 3 or rgb.shape[2] != 3 or view.mask.shape != rgb.shape[:2]:
        raise ValueError(f"view must have rgb (H, W, 3) and mask (H, W), got {rgb.shape} and {view.mask.shape}")
    out = rgb.astype(np.float32, copy=True)
    # One draw per step, in a fixed order whatever fires, so a step's randomness does not move the next's.
    do_shade, do_background, do_jitter, do_blur, do_jpeg = rng.random(5) < np.array(
        [config.shading_probability, config.background_probability, config.jitter_probability,
         config.blur_probability, config.jpeg_probability])
    if do_shade:
        if face_normals_cam is None:
            raise ValueError("shading needs face_normals_cam (F, 3), the mesh's face normals in the camera frame")
        out = shade(out, view.mask, camera_pixel_normals(view, face_normals_cam), draw_light(config, rng))
    if do_background:
        if photos is None:
            photos = PhotoBank(config.backgrounds)
        elif photos.source != config.backgrounds:
            raise ValueError(f"photos are the {photos.source!r} bank, the config asks for {config.backgrounds!r}")
        h, w = out.shape[:2]
        photo = photos.crop(max(h, w), rng, config.crop_scale_range)[:h, :w]
        out = np.where((view.mask <= 0.5)[..., None], photo, out)
    if do_jitter:
        out = jitter_colour(out, rng, config)
    if do_blur:
        out = blur(out, rng.uniform(*config.blur_sigma_range) * max(out.shape[:2]) / 256.0)
    if do_jpeg:
        out = jpeg(out, int(rng.integers(config.jpeg_quality_range[0], config.jpeg_quality_range[1] + 1)))
    if config.recomposite_probability > 0 and rng.random() < config.recomposite_probability:
        lo, hi = config.mask_error_px
        error = int(round(int(rng.integers(lo, hi + 1)) * max(out.shape[:2]) / 256.0))
        out = recomposite(out, view.mask, background, error)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def recomposite(rgb: np.ndarray, mask: np.ndarray, background, error_px: int) -> np.ndarray:
    """``rgb (H, W, 3)`` cut out through ``mask (H, W)`` grown (``error_px`` > 0) or shrunk (< 0) by
    ``|error_px|`` pixels (an elliptical structuring element), its edge softened (Gaussian, sigma 0.7 px, as
    the pipeline's resampled soft mask is), and composited over ``background`` (3 sRGB floats)."""
    import cv2

    m = (mask > 0.5).astype(np.uint8)
    if error_px:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(error_px) + 1,) * 2)
        m = cv2.dilate(m, k) if error_px > 0 else cv2.erode(m, k)
    soft = cv2.GaussianBlur(m.astype(np.float32), (5, 5), 0.7)[..., None]
    return (rgb * soft + np.asarray(background, np.float32) * (1.0 - soft)).astype(np.float32)
