"""Users' SMPL / SMPL-X parameter files -> ``BodyParams`` for :class:`~refu.body.smpl_backend.SMPLBody`.

Files: ``refu.body/1`` JSON with backend "smpl"/"smplx" (per-joint, as :meth:`BodyParams.to_dict` and
:func:`save_smpl_params` write, or with grouped arrays as ``refu.data.scans`` writes for THUman2.0 fits), and
raw fits as ``.npz``, ``.pkl`` (read by a numpy-only unpickler, never ``pickle.load``) or ``.json`` with the
keys SMPLify-X, PIXIE, THUman2.0 and smplx use: ``betas`` (``shape``), ``expression`` (``exp``),
``global_orient`` (``global_pose``, ``root_orient``), ``body_pose``, ``left_hand_pose`` / ``right_hand_pose``,
``jaw_pose``, ``leye_pose``, ``reye_pose``, ``transl`` (``trans``), or one ``full_pose`` (``pose``: all
joints, global first), and ``gender``. A leading batch axis of 1 is dropped; other keys (cameras,
THUman2.0's ``scale`` and ``translation`` onto its scan...) are ignored and listed in the notes. Rotations
are axis-angle or 3x3 matrices (PIXIE). Hand poses of 45 values are axis-angle, fewer are PCA coefficients;
both get the model's mean hand added unless ``flat_hand_mean=True`` (smplx's default is False; matrices and
``full_pose`` are the rotations themselves). A 32-value ``body_pose`` is a VPoser code: decode it first.

Placement. A ``refu.body/1`` file carries its normalisation into the world box and is used as is. A raw
fit does not: its coordinates are taken to be our world axes, i.e. the source camera's frame with +Y up and
the camera on +Z, the body facing the camera as the person faces it in the image (``global_orient`` near 0
for a person facing the camera). The posed body alone is then normalised into the box with
``refu.body.frames.fit_normalisation`` (height 1.8 units, centred), as a clothed subject is framed by its
mask, so neither ``transl`` nor an alignment ``scale`` matters. Placing the body is the user's
responsibility: a fit made in OpenCV camera coordinates (x right, y down, z away from the camera: SMPLify-X
and most camera-space fits) is upside down in ours; read it with ``axes="opencv"`` to turn it 180 degrees
about X first.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np

from refu.body.frames import Normalisation, fit_normalisation
from refu.body.model import BODY_FORMAT, BodyParams
from refu.body.smpl_backend import (BACKENDS, GENDERS, HAND_JOINTS, Backend, Gender, SMPLBody, restricted_unpickle,
                                    smpl_model_dir)

Axes = Literal["refu", "opencv"]
_ALIASES = {"betas": ("betas", "shape", "shape_params"), "expression": ("expression", "exp", "expression_params"),
            "global_orient": ("global_orient", "global_pose", "root_orient"), "body_pose": ("body_pose", "pose_body"),
            "left_hand_pose": ("left_hand_pose", "lhand_pose"), "right_hand_pose": ("right_hand_pose", "rhand_pose"),
            "jaw_pose": ("jaw_pose",), "leye_pose": ("leye_pose",), "reye_pose": ("reye_pose",),
            "transl": ("transl", "trans"), "full_pose": ("full_pose", "pose")}
_CANONICAL = {alias: name for name, aliases in _ALIASES.items() for alias in aliases}
_SMPLX_ONLY = ("expression", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose")
_FACE = {"jaw_pose": "jaw", "leye_pose": "left_eye", "reye_pose": "right_eye"}
_R_WORLD_OPENCV = np.diag([1.0, -1.0, -1.0])
"""(3, 3) OpenCV camera axes (x right, y down, z forward) -> ours seen from that camera (180 degrees about X)."""
_LABEL = {"smpl": "SMPL", "smplx": "SMPL-X"}


@dataclass(frozen=True, eq=False)
class SMPLFile:
    """What a parameter file says, read without the model; :meth:`to_params` needs the model."""

    source: str
    """Where it came from (for messages)."""
    backend: Backend
    gender: Gender | None
    """The file's gender, None when it does not say."""
    arrays: dict[str, np.ndarray]
    """Raw-fit parameters by canonical name (``betas``, ``global_orient``, ``body_pose``...; batch axis dropped)."""
    body: BodyParams | None = None
    """A per-joint ``refu.body/1`` file as read (then ``arrays`` is empty)."""
    normalisation: Normalisation | None = None
    """The file's normalisation into the world box, None for a raw fit."""
    notes: tuple[str, ...] = ()

    def to_params(self, model: SMPLBody, *, axes: Axes = "refu", flat_hand_mean: bool = False) -> BodyParams:
        """The body as ``BodyParams`` of ``model``, normalised into the world box (the file's normalisation,
        else the posed body alone framed by ``fit_normalisation``; see the module docstring). ``axes`` says a
        raw fit's frame ("opencv": turned 180 degrees about X first); ``flat_hand_mean`` how its hand poses
        were made. Raises ValueError naming the file for parameters this model cannot take."""
        if model.name != self.backend:
            raise ValueError(f"{self.source}: {_LABEL[self.backend]} parameters, but the model is {_LABEL[model.name]}")
        if axes not in ("refu", "opencv"):
            raise ValueError(f"axes must be 'refu' or 'opencv', got {axes!r}")
        if self.body is not None:
            if axes != "refu":
                raise ValueError(f"{self.source}: a refu.body/1 file is in refu's axes already (axes= is for raw fits)")
            params = self.body
        else:
            params = self._from_arrays(model, flat_hand_mean)
            if axes == "opencv":
                params = _from_opencv(params, model)
        try:
            model.shape_tensor([params])
            model.pose_tensor([params])
        except ValueError as err:
            raise ValueError(f"{self.source}: {err}") from None
        if self.normalisation is not None:
            return params.with_normalisation(self.normalisation)
        if params.normalisation is not None:
            return params
        return params.with_normalisation(fit_normalisation(model.pose(params).vertices))

    def _from_arrays(self, model: SMPLBody, flat_hand_mean: bool) -> BodyParams:
        a, names, src = self.arrays, model.joint_names, self.source
        if "full_pose" in a and any(k in a for k in ("global_orient", "body_pose", *_SMPLX_ONLY[1:])):
            raise ValueError(f"{src}: holds both a full pose and per-part poses; keep one")
        if self.backend == "smpl" and (extra := [k for k in _SMPLX_ONLY if k in a]):
            raise ValueError(f"{src}: {', '.join(extra)} belong to SMPL-X, but this is an SMPL fit")
        pose: dict[str, np.ndarray] = {}
        root = np.zeros(3)
        if "full_pose" in a:
            rots = _rotations(a["full_pose"], len(names), "full_pose", src)
            root = rots[0]
            pose.update(zip(names[1:], rots[1:]))
        if "global_orient" in a:
            root = _rotations(a["global_orient"], 1, "global_orient", src)[0]
        if "body_pose" in a:
            n = 23 if self.backend == "smpl" else 21
            if a["body_pose"].size == 32:
                raise ValueError(f"{src}: body_pose has 32 values, a VPoser code: decode it with VPoser into "
                                 f"{3 * n} axis-angle values first")
            pose.update(zip(names[1:1 + n], _rotations(a["body_pose"], n, "body_pose", src)))
        for key, joint in _FACE.items():
            if key in a:
                pose[joint] = _rotations(a[key], 1, key, src)[0]
        for side in ("left", "right"):
            if (key := f"{side}_hand_pose") in a:
                v = a[key]
                try:
                    rots = (_rotations(v, 15, key, src) if v.size == 135 else
                            model.hand_rotations(side, v, flat_hand_mean=flat_hand_mean))
                except ValueError as err:
                    raise ValueError(f"{src}: {err}") from None
                pose.update((names[j], r) for j, r in zip(HAND_JOINTS[side], rots))
        shape = {f"beta{i}": float(b) for i, b in enumerate(a.get("betas", np.zeros(0)).reshape(-1))}
        shape.update({f"expr{i}": float(e) for i, e in enumerate(a.get("expression", np.zeros(0)).reshape(-1))})
        transl = a.get("transl", np.zeros(3)).reshape(-1)
        if transl.size != 3:
            raise ValueError(f"{src}: transl must hold 3 values, got {transl.size}")
        return BodyParams(backend=self.backend, shape=shape, pose={k: tuple(map(float, r)) for k, r in pose.items()},
                          global_rotation=tuple(map(float, root)), translation_m=tuple(map(float, transl)))


def _rotations(values: np.ndarray, n: int, key: str, source: str) -> np.ndarray:
    """(n, 3) axis-angle from 3n axis-angle values or n 3x3 rotation matrices."""
    from scipy.spatial.transform import Rotation  # imported when needed: it costs ~0.4 s

    v = np.asarray(values, dtype=np.float64)
    if v.size == 3 * n:
        return v.reshape(n, 3)
    if v.size == 9 * n:
        m = v.reshape(n, 3, 3)
        if not (np.allclose(m @ m.transpose(0, 2, 1), np.eye(3), atol=1e-4) and np.all(np.linalg.det(m) > 0)):
            raise ValueError(f"{source}: {key} holds 3x3 matrices that are not rotations")
        return Rotation.from_matrix(m).as_rotvec()
    raise ValueError(f"{source}: {key} has {v.size} values; expected {3 * n} (axis-angle for {n} joint"
                     f"{'s' * (n > 1)}) or {9 * n} (rotation matrices); one body per file")


def _from_opencv(params: BodyParams, model: SMPLBody) -> BodyParams:
    """The same posed body turned 180 degrees about X: global rotation and translation change so that every
    point p becomes R p, with the rotation still about the root joint."""
    from scipy.spatial.transform import Rotation

    R = _R_WORLD_OPENCV
    root = model.root_position(params)
    G = R @ Rotation.from_rotvec(params.global_rotation).as_matrix()
    t = R @ (root + np.asarray(params.translation_m)) - root
    return replace(params, global_rotation=tuple(map(float, Rotation.from_matrix(G).as_rotvec())),
                   translation_m=tuple(map(float, t)))


# ------------------------------------------------------------------------------------------ reading
def read_smpl_file(path: str | Path, *, backend: Backend | None = None) -> SMPLFile:
    """Read a parameter file (``.json``, ``.npz``, ``.pkl``; see the module docstring) without the model.
    ``backend`` overrides what the file says or its array sizes imply. Raises ValueError naming the file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such body-parameter file")
    notes: list[str] = []
    if suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") == BODY_FORMAT:
            return _from_refu_dict(data, str(path))
        if "format" in data:
            raise ValueError(f"{path}: format {data['format']!r} is not {BODY_FORMAT!r} nor a raw SMPL/SMPL-X fit")
        mapping = data
    elif suffix == ".npz":
        mapping = {}
        try:
            loaded = np.load(path, allow_pickle=False)
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
            # ValueError: a pickle or a .npy of objects under an .npz name; BadZipFile: a damaged archive.
            raise ValueError(f"{path}: not a readable .npz file ({type(err).__name__}: {err})") from None
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: a single .npy array, not an .npz archive of named arrays")
        try:
            with loaded as z:
                for key in z.files:
                    try:
                        mapping[key] = z[key]
                    except ValueError:
                        notes.append(f"{key} skipped: stored as Python objects, which refu does not unpickle")
        except (OSError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(f"{path}: not a readable .npz file ({type(err).__name__}: {err})") from None
    elif suffix in (".pkl", ".pickle"):
        mapping = restricted_unpickle(path)
        if not isinstance(mapping, dict):
            raise ValueError(f"{path}: expected a pickled dict of named arrays, got {type(mapping).__name__}")
    else:
        raise ValueError(f"{path}: SMPL/SMPL-X parameter files are .json, .npz or .pkl, got {suffix!r}")
    file = smpl_file_from_mapping(mapping, source=str(path), backend=backend)
    return replace(file, notes=tuple(notes) + file.notes)


def smpl_file_from_mapping(mapping: dict, *, source: str = "SMPL parameters",
                           backend: Backend | None = None) -> SMPLFile:
    """A raw fit given as a mapping of names to arrays / lists (and ``gender``, ``backend`` or ``model_type``)."""
    arrays: dict[str, np.ndarray] = {}
    ignored: list[str] = []
    gender, declared = None, None
    for key, value in mapping.items():
        k = str(key)
        if k == "gender":
            gender = _gender(value, source)
        elif k in ("backend", "model_type"):
            declared = str(np.asarray(value).reshape(-1)[0] if isinstance(value, np.ndarray) else value)
        elif k.lower() in _CANONICAL:
            name = _CANONICAL[k.lower()]
            if name in arrays:
                raise ValueError(f"{source}: two entries for {name} ({', '.join(_ALIASES[name])})")
            arrays[name] = _numeric(value, source, k)
        else:
            ignored.append(k)
    backend = backend or _backend(declared, arrays, source)
    if backend not in BACKENDS:
        raise ValueError(f"{source}: backend must be one of {BACKENDS}, got {backend!r}")
    if not arrays:
        raise ValueError(f"{source}: no SMPL/SMPL-X parameters found (keys: {', '.join(map(str, mapping)) or 'none'})")
    notes = (f"ignored {', '.join(ignored)} (not body parameters)",) if ignored else ()
    return SMPLFile(source, backend, gender, arrays, notes=notes)


def _numeric(value, source: str, key: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: {key} is not numeric") from None
    if not np.isfinite(a).all():
        raise ValueError(f"{source}: {key} contains NaN or inf")
    while a.ndim >= 2 and a.shape[0] == 1:
        a = a[0]
    return a


def _gender(value, source: str) -> Gender:
    if isinstance(value, np.ndarray):
        value = value.reshape(-1)[0] if value.size else ""
    if isinstance(value, bytes):
        value = value.decode("latin1")
    g = {"m": "male", "f": "female", "n": "neutral"}.get(str(value).strip().lower(), str(value).strip().lower())
    if g not in GENDERS:
        raise ValueError(f"{source}: gender must be one of {GENDERS}, got {value!r}")
    return g


def _backend(declared: str | None, arrays: dict[str, np.ndarray], source: str) -> Backend:
    if declared is not None:
        name = declared.lower().replace("-", "").replace("_", "")
        if name not in BACKENDS:
            raise ValueError(f"{source}: model type {declared!r} is not SMPL or SMPL-X")
        return name
    size = {k: a.size for k, a in arrays.items()}
    if (any(k in arrays for k in _SMPLX_ONLY) or size.get("body_pose") in (63, 189)
            or size.get("full_pose") in (165, 495)):
        return "smplx"
    if size.get("body_pose") in (69, 207) or size.get("full_pose") in (72, 216):
        return "smpl"
    raise ValueError(f"{source}: cannot tell SMPL from SMPL-X (no body_pose / full_pose of a known size, no hand or "
                     f"face parameters); say which with backend= or a 'model_type' entry")


def _from_refu_dict(d: dict, source: str) -> SMPLFile:
    backend = d.get("backend")
    if backend not in BACKENDS:
        raise ValueError(f"{source}: a body for backend {backend!r}, not SMPL or SMPL-X")
    gender = _gender(d["gender"], source) if "gender" in d else None
    shape, pose = d.get("shape", {}), d.get("pose", {})
    if not isinstance(shape, dict) or not isinstance(pose, dict):
        raise ValueError(f"{source}: 'shape' and 'pose' must be objects")
    if not any(k in _CANONICAL for k in [*shape, *pose]):
        try:
            body = BodyParams.from_dict(d)
        except ValueError as err:
            raise ValueError(f"{source}: {err}") from None
        return SMPLFile(source, backend, gender, {}, body=body, normalisation=body.normalisation)
    # Grouped arrays, as refu.data.scans writes THUman2.0 fits: shape {betas, expression}, pose {body_pose, ...}.
    mapping = {**shape, **pose, "global_orient": d.get("global_rotation", [0.0, 0.0, 0.0]),
               "transl": d.get("translation_m", [0.0, 0.0, 0.0])}
    file = smpl_file_from_mapping(mapping, source=source, backend=backend)
    try:
        norm = Normalisation.from_dict(d["normalisation"]) if d.get("normalisation") is not None else None
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{source}: malformed normalisation ({err!r})") from None
    return replace(file, gender=gender, normalisation=norm)


def save_smpl_params(path: str | Path, params: BodyParams, *, gender: Gender) -> None:
    """Write ``params`` as ``refu.body/1`` JSON with the model's ``gender`` beside them (read back by
    :func:`read_smpl_file`)."""
    if params.backend not in BACKENDS or gender not in GENDERS:
        raise ValueError(f"backend must be one of {BACKENDS} and gender one of {GENDERS}")
    Path(path).write_text(json.dumps({**params.to_dict(), "gender": gender}, indent=1))


def read_smpl_params(path: str | Path, *, model_dir: str | Path | None = None, gender: Gender | None = None,
                     axes: Axes = "refu", flat_hand_mean: bool = False) -> tuple[BodyParams, SMPLBody]:
    """One call: read ``path``, build the model (the file's gender unless ``gender`` is given, else neutral;
    model files under ``model_dir``) and return the normalised ``BodyParams`` with that model."""
    file = read_smpl_file(path)
    model = SMPLBody(file.backend, gender=gender or file.gender or "neutral", model_dir=model_dir)
    return file.to_params(model, axes=axes, flat_hand_mean=flat_hand_mean), model


# ---------------------------------------------------------------------------------- for the pipeline
def is_smpl_body(body) -> bool:
    """Whether ``body`` (``BodyParams``, or a path) is an SMPL / SMPL-X body: a ``BodyParams`` of that backend,
    an ``.npz`` / ``.pkl`` file, or JSON naming that backend or holding raw-fit keys."""
    if isinstance(body, BodyParams):
        return body.backend in BACKENDS
    if not isinstance(body, (str, Path)):
        return False
    path = Path(body)
    if path.suffix.lower() in (".npz", ".pkl", ".pickle"):
        return True
    if path.suffix.lower() != ".json" or not path.is_file():
        return False
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return False
    return isinstance(data, dict) and (data.get("backend") in BACKENDS or
                                       ("format" not in data and any(k in _CANONICAL for k in data)))


def prepare_smpl_body(body: BodyParams | str | Path, *, model_dir: str | Path | None = None,
                      gender: Literal["auto", "neutral", "male", "female"] = "auto",
                      models: dict | None = None) -> tuple[BodyParams, SMPLBody, list[str]]:
    """The normalised body, its model and notes for a reconstruction. ``gender`` "auto" takes the file's,
    else neutral; ``models`` (a dict the caller keeps) reuses models already built."""
    if isinstance(body, BodyParams):
        file = SMPLFile("the given body parameters", body.backend, None, {}, body=body,
                        normalisation=body.normalisation)
    else:
        file = read_smpl_file(body)
    chosen: Gender = (file.gender or "neutral") if gender == "auto" else gender
    key = (file.backend, chosen, str(smpl_model_dir(model_dir)[0]))
    model = None if models is None else models.get(key)
    if model is None:
        model = SMPLBody(file.backend, gender=chosen, model_dir=model_dir)
        if models is not None:
            models[key] = model
    params = file.to_params(model)
    why = ("the file's" if gender == "auto" and file.gender else "the default" if gender == "auto" else "as asked")
    notes = [f"body: {_LABEL[file.backend]}, {chosen} model ({why}; {model.path}), from {file.source}"]
    if gender != "auto" and file.gender not in (None, chosen):
        notes.append(f"body: the file says {file.gender}, the {chosen} model was used as asked")
    notes += [f"body: {n}" for n in file.notes]
    if file.normalisation is None and (file.body is None or file.body.normalisation is None):
        notes.append("body: no normalisation given, so the posed body alone was framed into the box; it must face "
                     "the source camera as the person does in the image")
    return params, model, notes
