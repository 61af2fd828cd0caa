"""Folders of textured human scans: list the subjects cheaply, then load one normalised into the box.

One subject per sub-folder of ``root``. Three layouts, chosen by ``layout=`` or detected (``"auto"``)
by the first rule that matches, in this order; the rule that fired is reported in
``ScanListing.reason``:

* ``"refu"`` (what ``refu-synth`` writes; chosen when a sub-folder holds ``mesh.ply`` + ``meta.json``,
  or ``root/index.json`` exists beside no THUman2.0 sub-folder): ``<id>/mesh.ply`` (vertex colours,
  ALREADY in the world box, kept as is), ``<id>/meta.json`` (``id``, ``height_cm``, ``cm_per_unit``,
  ``normalisation`` {scale, translation}, ``garments``, ``seed``, ``source``), ``<id>/body.json``
  (optional, format below), and optionally ``root/index.json`` = {"subjects": [ids], "splits": {"train": [...], ...}};
  when the index lists subjects, only those are read.
* ``"thuman2"`` (chosen when a sub-folder ``NNNN`` holds ``NNNN.obj`` and none holds ``mesh.ply`` +
  ``meta.json``; an ``index.json`` there only gives splits): THUman2.0's
  ``NNNN/NNNN.obj`` + ``material0.mtl`` + ``material0.jpeg``, with SMPL-X fits in a separate folder
  (``body_root=``, or found beside ``root`` as ``THuman2.0_smplx``/``smplx``), as
  ``<body_root>/NNNN/smplx_param.pkl`` or ``<body_root>/NNNN.pkl`` (a ``NNNN/body.json`` wins).
  Pickles are read by an unpickler that admits numpy arrays and plain containers only.
* ``"generic"`` (otherwise): ``<id>/<one mesh>.obj|.ply`` (OBJ with ``mtllib``/``map_Kd`` texture,
  Kd colours, or ``v x y z r g b`` vertex colours; PLY with vertex colours), optional
  ``<id>/body.json``. A folder with several meshes uses ``<id>.*`` or ``mesh.*``, else is skipped.

For ``generic`` and ``thuman2`` the file's frame is given by ``units`` (m/cm/mm), ``up_axis`` and
``facing`` (the direction the subject faces in the file); the defaults are THUman2.0's as we assume
them: metres, Y up, facing +Z (for ``up_axis="z"`` facing defaults to -Y, Blender's and Anny's).
Vertices are converted to metres in our axes (+Y up, facing +Z, see ``refu.cameras``) and
normalised with ``fit_normalisation``. Skipped sub-folders are never fatal: they
are listed with their reason in ``ScanListing.skipped`` (``read_scan_folder`` also warns once).

Body parameters ("refu.body/1"): {"format", "backend": anny|smplx|smpl, "shape": {name: number or
list}, "pose": {name: [numbers]}, "global_rotation": [3] axis-angle in our axes, "translation_m": [3],
"normalisation": {scale, translation}}. The reader validates the structure and that numbers are
finite, never interprets the pose, and sets ``normalisation`` to the similarity that takes the body
model's output (metres, our axes) into the subject's box. In a generic ``body.json`` a given
``normalisation`` is read as body -> scan metres (our axes) and composed with the scan's.
"""

from __future__ import annotations

import copy
import json
import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from refu.body.frames import Normalisation, fit_normalisation
from refu.data.mesh import TexturedMesh
from refu.data.meshio import load_mesh_file, load_ply_checked

Layout = Literal["refu", "generic", "thuman2"]
Units = Literal["m", "cm", "mm"]
UpAxis = Literal["y", "z"]
Facing = Literal["+x", "-x", "+y", "-y", "+z", "-z"]

BODY_FORMAT = "refu.body/1"
BODY_BACKENDS = ("anny", "smplx", "smpl")
_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
_MESH_SUFFIXES = (".obj", ".ply")
_SMPLX_DIR_NAMES = ("thuman2.0_smplx", "thuman2_smplx", "smplx")


@dataclass(frozen=True)
class ScanFrame:
    """Units and axes of a scan file (generic / THUman2.0 layouts)."""

    units: Units = "m"
    """Length unit of the file's coordinates."""
    up_axis: UpAxis = "y"
    """File axis pointing up (+)."""
    facing: Facing = "+z"
    """File direction the subject faces."""

    def __post_init__(self) -> None:
        if self.units not in _METRES:
            raise ValueError(f"units must be one of {tuple(_METRES)}, got {self.units!r}")
        if self.up_axis not in ("y", "z"):
            raise ValueError(f"up_axis must be 'y' or 'z', got {self.up_axis!r}")
        if self.facing not in _AXES or self.facing[1] == self.up_axis:
            raise ValueError(f"facing must be one of {tuple(_AXES)} and not along up_axis {self.up_axis!r}, "
                             f"got {self.facing!r}")

    @property
    def R_world_file(self) -> np.ndarray:
        """(3, 3) rotation from the file's axes to ours: rows are our +X (left), +Y (up), +Z (front)."""
        up = np.array(_AXES["+" + self.up_axis], dtype=np.float64)
        front = np.array(_AXES[self.facing], dtype=np.float64)
        return np.stack([np.cross(up, front), up, front])

    def to_metric(self, points: np.ndarray) -> np.ndarray:
        """File points ``(N, 3)`` -> metres in our axes."""
        return (np.asarray(points, dtype=np.float64) * _METRES[self.units]) @ self.R_world_file.T


@dataclass(frozen=True)
class ScanInfo:
    """One subject found by :func:`list_scan_folder` (paths only; nothing loaded)."""

    id: str
    layout: Layout
    mesh_path: Path
    body_path: Path | None = None
    """body.json (ours) or a THUman2.0 SMPL-X ``.pkl``; None when the subject has none."""
    meta_path: Path | None = None
    """meta.json (refu layout only)."""
    frame: ScanFrame | None = None
    """File units/axes (None for the refu layout, which is already normalised)."""
    split: str | None = None
    """Split named in index.json (refu layout), else None."""


@dataclass(frozen=True)
class SkippedSubject:
    """A sub-folder (or index entry) that is not a usable subject, and why."""

    path: Path
    reason: str


@dataclass(frozen=True)
class ScanListing:
    """What :func:`list_scan_folder` found under ``root``."""

    root: Path
    layout: Layout
    reason: str
    """Why this layout (the detection rule that fired, or 'given')."""
    subjects: tuple[ScanInfo, ...]
    skipped: tuple[SkippedSubject, ...]
    splits: dict[str, tuple[str, ...]] = field(default_factory=dict)
    body_root: Path | None = None
    """Folder of THUman2.0 SMPL-X fits used, if any."""
    notes: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class ScanSubject:
    """A loaded subject: mesh in the world box, its normalisation and body parameters."""

    id: str
    mesh: TexturedMesh
    """Normalised into the world box [-1, 1]^3 (our axes)."""
    normalisation: Normalisation
    """Metres in our axes -> world box, for the scan."""
    cm_per_unit: float
    body: dict | None
    """Validated "refu.body/1" parameters with ``normalisation`` for the body, or None."""
    meta: dict
    source_path: Path


# ----------------------------------------------------------------------------------- listing
def list_scan_folder(root: str | Path, *, layout: Literal["auto", "refu", "generic", "thuman2"] = "auto",
                     units: Units = "m", up_axis: UpAxis = "y", facing: Facing | None = None,
                     body_root: str | Path | None = None) -> ScanListing:
    """List the subjects of ``root`` without loading meshes. ``facing`` defaults to "+z" for Y-up
    files and "-y" for Z-up files (Blender/Anny). Raises FileNotFoundError if ``root`` is missing and
    ValueError if no sub-folder is a usable subject (the message lists why each was skipped)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"scan folder {root} does not exist or is not a folder")
    frame = ScanFrame(units, up_axis, facing if facing is not None else ("+z" if up_axis == "y" else "-y"))
    dirs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if layout == "auto":
        layout, reason = _detect_layout(root, dirs)
    elif layout in ("refu", "generic", "thuman2"):
        reason = f"layout={layout!r} given"
    else:
        raise ValueError(f"layout must be 'auto', 'refu', 'generic' or 'thuman2', got {layout!r}")
    notes: list[str] = []
    splits: dict[str, tuple[str, ...]] = {}
    found_body_root = _find_body_root(root, body_root) if layout == "thuman2" else None
    dirs = [d for d in dirs if d != found_body_root]
    if body_root is not None and layout != "thuman2":
        notes.append(f"body_root ignored: it is only used for the THUman2.0 layout, not {layout!r}")
    if layout == "refu":
        if frame != ScanFrame():
            notes.append("units/up_axis/facing ignored: refu-layout meshes are already normalised")
        subjects, skipped, splits = _list_refu(root, dirs)
    else:
        subjects, skipped = [], []
        for d in dirs:
            item = _list_mesh_folder(d, layout, frame, found_body_root)
            (subjects if isinstance(item, ScanInfo) else skipped).append(item)
        if (root / "index.json").is_file():  # splits only: the subjects are the sub-folders
            splits = _index_splits(root / "index.json")
        if layout == "thuman2":
            notes.append(f"SMPL-X fits from {found_body_root}" if found_body_root else
                         "no SMPL-X fits folder found (looked beside the root for THuman2.0_smplx or "
                         "smplx); pass body_root= to use one")
            notes.append("SMPL-X fits are returned as parameters only: the body mesh needs the licensed "
                         "SMPL-X model files")
    if not subjects:
        why = "; ".join(f"{s.path.name}: {s.reason}" for s in skipped[:10]) or "it has no sub-folders"
        raise ValueError(f"no subjects in {root} ({reason}): {why}. Point root at the folder whose "
                         f"sub-folders hold one scan each")
    return ScanListing(root, layout, reason, tuple(subjects), tuple(skipped), splits, found_body_root,
                       tuple(notes))


def read_scan_folder(root: str | Path, *, layout: Literal["auto", "refu", "generic", "thuman2"] = "auto",
                     units: Units = "m", up_axis: UpAxis = "y", facing: Facing | None = None,
                     body_root: str | Path | None = None) -> list[ScanInfo]:
    """The subjects of :func:`list_scan_folder`; skipped sub-folders are reported in one warning (use
    :func:`list_scan_folder` for the full report: layout reason, skipped entries, notes)."""
    listing = list_scan_folder(root, layout=layout, units=units, up_axis=up_axis, facing=facing,
                               body_root=body_root)
    if listing.skipped:
        shown = "; ".join(f"{s.path}: {s.reason}" for s in listing.skipped[:10])
        more = f" (and {len(listing.skipped) - 10} more)" if len(listing.skipped) > 10 else ""
        warnings.warn(f"{len(listing.skipped)} entries of {listing.root} skipped: {shown}{more}", stacklevel=2)
    return list(listing.subjects)


def _detect_layout(root: Path, dirs: list[Path]) -> tuple[Layout, str]:
    refu = [d for d in dirs if (d / "mesh.ply").is_file() and (d / "meta.json").is_file()]
    thuman = [d for d in dirs if d.name.isdigit() and (d / f"{d.name}.obj").is_file()]
    if (root / "index.json").is_file() and (refu or not thuman):  # an index beside THUman2.0 scans gives splits
        return "refu", "auto: refu layout (index.json present)"
    if refu:
        return "refu", f"auto: refu layout ({len(refu)} of {len(dirs)} sub-folders hold mesh.ply + meta.json)"
    if thuman:
        return "thuman2", f"auto: THUman2.0 layout ({len(thuman)} of {len(dirs)} sub-folders NNNN hold NNNN.obj)"
    return "generic", "auto: generic layout (no index.json, no mesh.ply + meta.json, no NNNN/NNNN.obj)"


def _find_body_root(root: Path, body_root: str | Path | None) -> Path | None:
    if body_root is not None:
        if not Path(body_root).is_dir():
            raise FileNotFoundError(f"body_root {body_root} does not exist or is not a folder")
        return Path(body_root)
    for parent in (root.parent, root):
        for p in sorted(parent.iterdir()):
            if p.is_dir() and p.name.lower() in _SMPLX_DIR_NAMES and p != root:
                return p
    return None


def _index_splits(index_path: Path) -> dict[str, tuple[str, ...]]:
    index = _read_json(index_path)
    if not isinstance(index.get("subjects", []), list) or not isinstance(index.get("splits", {}), dict):
        raise ValueError(f"{index_path}: expected {{'subjects': [ids], 'splits': {{name: [ids]}}}}")
    return {str(k): tuple(str(i) for i in v) for k, v in index.get("splits", {}).items()}


def _list_refu(root: Path, dirs: list[Path]):
    ids, splits = [d.name for d in dirs], {}
    index_path = root / "index.json"
    skipped = []
    if index_path.is_file():
        index = _read_json(index_path)
        splits = _index_splits(index_path)
        if "subjects" in index:
            listed = [str(i) for i in index["subjects"]]
            skipped += [SkippedSubject(d, "not listed in index.json") for d in dirs if d.name not in listed]
            ids = listed
    split_of: dict[str, str] = {}
    for name, members in splits.items():
        for i in members:
            if i in split_of:
                raise ValueError(f"{index_path}: subject {i!r} is in splits {split_of[i]!r} and {name!r}")
            split_of[i] = name
    subjects = []
    for i in ids:
        d = root / i
        if not (d / "mesh.ply").is_file():
            skipped.append(SkippedSubject(d, "no mesh.ply (refu layout)"))
        elif not (d / "meta.json").is_file():
            skipped.append(SkippedSubject(d, "no meta.json (refu layout needs it for the normalisation)"))
        else:
            body = d / "body.json"
            subjects.append(ScanInfo(i, "refu", d / "mesh.ply", body if body.is_file() else None,
                                     d / "meta.json", None, split_of.get(i)))
    return subjects, skipped, splits


def _list_mesh_folder(d: Path, layout: Layout, frame: ScanFrame, body_root: Path | None):
    meshes = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in _MESH_SUFFIXES)
    if layout == "thuman2":
        if not (d / f"{d.name}.obj").is_file():
            return SkippedSubject(d, f"not a THUman2.0 subject (expected {d.name}/{d.name}.obj)")
        meshes = [d / f"{d.name}.obj"]
    if not meshes:
        return SkippedSubject(d, "no .obj or .ply mesh in this folder")
    if len(meshes) > 1:
        preferred = [p for p in meshes if p.stem in (d.name, "mesh")]
        if len(preferred) != 1:
            return SkippedSubject(d, f"several meshes ({', '.join(p.name for p in meshes)}): keep one, or name "
                                     f"the scan {d.name}.obj or mesh.obj")
        meshes = preferred
    if meshes[0].stat().st_size == 0:
        return SkippedSubject(meshes[0], "empty mesh file")
    body = d / "body.json" if (d / "body.json").is_file() else None
    if body is None and layout == "thuman2" and body_root is not None:
        body = next((p for p in (body_root / d.name / "smplx_param.pkl", body_root / f"{d.name}.pkl")
                     if p.is_file()), None)
    return ScanInfo(d.name, layout, meshes[0], body, None, frame, None)


# ----------------------------------------------------------------------------------- loading
def load_scan(info: ScanInfo, *, with_body: bool = True) -> ScanSubject:
    """Load ``info``'s mesh normalised into the box, with its body parameters when ``with_body``."""
    if info.layout == "refu":
        return _load_refu(info, with_body)
    raw, colour, notes = load_mesh_file(info.mesh_path)
    frame = info.frame or ScanFrame()
    metric = frame.to_metric(raw.vertices)
    norm = fit_normalisation(metric)
    mesh = replace(raw, vertices=norm.apply(metric))
    body = None
    if with_body and info.body_path is not None:
        if info.body_path.suffix.lower() == ".pkl":
            body = _smplx_fit_to_body(load_smplx_pickle(info.body_path), info.body_path, frame, norm)
            notes.append("body: SMPL-X parameters only; the body mesh needs the licensed SMPL-X model files")
        else:
            body = read_body_params(info.body_path)
            given = Normalisation.from_dict(body.get("normalisation", {"scale": 1.0, "translation": [0, 0, 0]}))
            body["normalisation"] = _compose(norm, given).to_dict()
    elif info.layout == "thuman2" and info.body_path is None:
        notes.append("no SMPL-X fit found for this subject")
    extent = metric.max(0) - metric.min(0)
    meta = {"id": info.id, "layout": info.layout, "source": str(info.mesh_path), "units": frame.units,
            "up_axis": frame.up_axis, "facing": frame.facing, "height_cm": float(extent[1] * 100.0),
            "cm_per_unit": norm.cm_per_unit, "normalisation": norm.to_dict(), "colour": colour,
            "body_source": str(info.body_path) if body is not None else None, "notes": notes}
    return ScanSubject(info.id, mesh, norm, norm.cm_per_unit, body, meta, info.mesh_path)


def _load_refu(info: ScanInfo, with_body: bool) -> ScanSubject:
    mesh = load_ply_checked(info.mesh_path)
    meta = _read_json(info.meta_path)
    try:
        norm = Normalisation.from_dict(meta["normalisation"])
        cm_per_unit = float(meta["cm_per_unit"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{info.meta_path}: needs 'normalisation' {{scale, translation[3]}} and 'cm_per_unit' "
                         f"({e!r})") from None
    if not (norm.scale > 0 and math.isclose(cm_per_unit, norm.cm_per_unit, rel_tol=1e-5)):
        raise ValueError(f"{info.meta_path}: cm_per_unit {cm_per_unit} disagrees with normalisation scale "
                         f"{norm.scale} (expected {norm.cm_per_unit}); rewrite it with refu-synth")
    if str(meta.get("id", info.id)) != info.id:
        raise ValueError(f"{info.meta_path}: id {meta['id']!r} differs from its folder name {info.id!r}")
    if np.abs(mesh.vertices).max() > 1.0 + 1e-4:
        raise ValueError(f"{info.mesh_path}: vertices leave the box [-1, 1]^3; a refu-layout mesh.ply must be "
                         f"normalised (use layout='generic' for raw scans)")
    body = None
    if with_body and info.body_path is not None:
        body = read_body_params(info.body_path)
        body.setdefault("normalisation", norm.to_dict())
    return ScanSubject(info.id, mesh, norm, cm_per_unit, body, meta, info.mesh_path)


def _compose(outer: Normalisation, inner: Normalisation) -> Normalisation:
    """``outer(inner(p))`` as one similarity."""
    t = outer.scale * np.asarray(inner.translation) + np.asarray(outer.translation)
    return Normalisation(outer.scale * inner.scale, tuple(float(x) for x in t))


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e}); the file looks truncated or corrupt") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


# ----------------------------------------------------------------------------- body parameters
def read_body_params(path: str | Path) -> dict:
    """Read and validate a "refu.body/1" JSON file (see :func:`validate_body_params`)."""
    return validate_body_params(_read_json(Path(path)), source=str(path))


def validate_body_params(params: dict, *, source: str = "body parameters") -> dict:
    """A validated deep copy of ``params``: format and backend present, shape/pose sections map names to
    numbers or lists of numbers, rotation/translation have 3 entries, every number finite."""
    if not isinstance(params, dict):
        raise ValueError(f"{source}: body parameters must be a JSON object")
    if params.get("format") != BODY_FORMAT:
        raise ValueError(f"{source}: 'format' must be {BODY_FORMAT!r}, got {params.get('format')!r}")
    if params.get("backend") not in BODY_BACKENDS:
        raise ValueError(f"{source}: 'backend' must be one of {BODY_BACKENDS}, got {params.get('backend')!r}")
    out = copy.deepcopy(params)
    _check_finite(out, source, "")
    for section in ("shape", "pose"):
        values = out.get(section, {})
        if not isinstance(values, dict) or not all(isinstance(k, str) for k in values):
            raise ValueError(f"{source}: {section!r} must map names to numbers or lists of numbers")
        for name, value in values.items():
            if not _is_numeric(value, allow_scalar=section == "shape"):
                raise ValueError(f"{source}: {section}.{name} must be {'a number or ' * (section == 'shape')}"
                                 f"a list of numbers, got {value!r:.80}")
    for key in ("global_rotation", "translation_m"):
        if key in out and not (_is_numeric(out[key], allow_scalar=False) and np.size(out[key]) == 3):
            raise ValueError(f"{source}: {key!r} must be 3 numbers, got {out[key]!r:.80}")
    if "normalisation" in out:
        n = out["normalisation"]
        ok = (isinstance(n, dict) and _is_numeric(n.get("scale"), allow_scalar=True) and np.ndim(n["scale"]) == 0
              and n["scale"] > 0 and _is_numeric(n.get("translation"), allow_scalar=False)
              and np.size(n["translation"]) == 3)
        if not ok:
            raise ValueError(f"{source}: 'normalisation' must be {{'scale': positive number, 'translation': [3]}}")
    return out


def _is_numeric(value, *, allow_scalar: bool) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return allow_scalar
    return isinstance(value, list) and len(value) > 0 and all(_is_numeric(v, allow_scalar=True) or
                                                              _is_numeric(v, allow_scalar=False) for v in value)


def _check_finite(value, source: str, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{source}: {where.lstrip('.') or 'value'} is {value} (numbers must be finite)")
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, source, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_finite(v, source, f"{where}[{i}]")


def _smplx_fit_to_body(fit: dict, path: Path, frame: ScanFrame, norm: Normalisation) -> dict:
    # Convention assumed (ICON/ECON, lib/dataset/mesh_util.py `load_fit_body`; SiTH's THUman2.0 alignment
    # script inverts the same): scan = SMPLX(betas, pose..., transl) * fit["scale"] + fit["translation"],
    # in the scan file's frame, which for THUman2.0 is SMPL-X's own (Y up, facing +Z, metres).
    if not np.allclose(frame.R_world_file, np.eye(3)):
        raise ValueError(f"{path}: an SMPL-X fit can only be carried over for Y-up, +Z-facing scans (its "
                         f"global_orient turns about the model's root joint, unknown without the model "
                         f"files); load with up_axis='y', facing='+z' or with_body=False")
    arrays = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in fit.items() if not isinstance(v, str)}
    scale = float(arrays.pop("scale", np.ones(1))[0]) * _METRES[frame.units]
    offset = arrays.pop("translation", np.zeros(3)) * _METRES[frame.units]
    if not (scale > 0 and offset.shape == (3,)):
        raise ValueError(f"{path}: 'scale' must be positive and 'translation' 3 numbers")
    body = {"format": BODY_FORMAT, "backend": "smplx",
            "shape": {k: arrays.pop(k).tolist() for k in ("betas", "expression") if k in arrays},
            "global_rotation": arrays.pop("global_orient", np.zeros(3)).tolist(),
            "translation_m": arrays.pop("transl", np.zeros(3)).tolist()}
    body["pose"] = {k: v.tolist() for k, v in arrays.items()}
    if isinstance(fit.get("gender"), str):
        body["gender"] = fit["gender"]
    body["normalisation"] = _compose(norm, Normalisation(scale, tuple(float(x) for x in offset))).to_dict()
    return validate_body_params(body, source=str(path))


def load_smplx_pickle(path: str | Path) -> dict[str, np.ndarray | str]:
    """A pickled dict of numpy arrays (e.g. THUman2.0 ``smplx_param.pkl``), read with the SMPL backend's
    restricted unpickler (numpy arrays, numbers and plain containers only). Values are float64 arrays."""
    from refu.body.smpl_backend import restricted_unpickle

    path = Path(path)
    data = restricted_unpickle(path)  # ValueError naming the file for refused objects or a broken pickle
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise ValueError(f"{path}: expected a dict of named arrays, got {type(data).__name__}")
    out: dict[str, np.ndarray | str] = {}
    for k, v in data.items():
        if isinstance(v, str):
            out[k] = v
            continue
        a = np.asarray(v)
        if a.dtype.kind not in "biuf":
            raise ValueError(f"{path}: {k!r} is not numeric (dtype {a.dtype})")
        if not np.isfinite(a).all():
            raise ValueError(f"{path}: {k!r} contains NaN or inf")
        out[k] = a.astype(np.float64)
    return out
