"""SMPL / SMPL-X backend of the body-model interface, on the ``smplx`` package, for users who hold the licensed
model files (they are not bundled and cannot be downloaded by refu: https://smpl.is.tue.mpg.de and
https://smpl-x.is.tue.mpg.de, registration and a non-commercial research licence).

Frame: SMPL's and SMPL-X's native frame is metres, +Y up, the body facing +Z, +X the body's own left, and the
template stands with its pelvis near (not at) the origin; that is our world frame (``refu.cameras``), so no
axis conversion happens here. (The licensed templates are not on the development machine, so this is the
models' documented convention, checked on synthetic files in the official layout; a fit that looks upside
down is in a camera's frame: see ``refu.body.smpl_params``.) Posing uses smplx's functional core
(``smplx.lbs.lbs``) on arrays read by this module, never smplx's own file loaders: those call
``pickle.load`` / ``np.load(allow_pickle=True)`` on user files. Model files are read by :func:`load_model_arrays`:
``.npz`` without pickles, ``.pkl`` through a restricted unpickler that turns chumpy arrays (official SMPL
files) into numpy arrays and scipy sparse matrices into dense ones without importing either package.

Parameters (``BodyParams`` with backend "smpl" or "smplx"): ``pose`` maps the joint names of
:data:`SMPL_JOINT_NAMES` / :data:`SMPLX_JOINT_NAMES` to axis-angle rotations in the parent's frame, exactly
smplx's ``full_pose`` entries (hand joints are the actual rotations: no PCA, no hidden hand mean);
``shape`` holds ``beta0``, ``beta1``... and, for SMPL-X, ``expr0``... (missing ones are 0).
``global_rotation`` (our axes = SMPL's) is smplx's ``global_orient``, turning the body about its root joint
(the pelvis, whose rest position depends on the shape), composed over any ``pose["pelvis"]``;
``translation_m`` is smplx's ``transl``. Keypoints: COCO-17 first (shoulders, elbows, wrists, hips, knees,
ankles from the model's own joints; nose, eyes and ears from smplx's standard vertex ids, the ones its
``VertexJointSelector`` adds for OpenPose, since neither model has joints there and SMPL has no face
landmarks), then toes, heels and fingertips from the same vertex-id table.
"""

from __future__ import annotations

import io
import os
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from refu.body.anny_backend import COCO_NAMES
from refu.body.model import BodyMesh, BodyParams

Backend = Literal["smpl", "smplx"]
Gender = Literal["neutral", "male", "female"]
BACKENDS: tuple[Backend, ...] = ("smpl", "smplx")
GENDERS: tuple[Gender, ...] = ("neutral", "male", "female")
MODEL_DIR_ENV = "REFU_SMPL_DIR"
INSTALL_HINT = "install the smpl extra: pip install 'refu[smpl]' (the smplx package, without chumpy)"

_BODY = ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
         "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
         "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist")
_FINGERS = tuple(f"{f}{i}" for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3))
SMPL_JOINT_NAMES: tuple[str, ...] = _BODY + ("left_hand", "right_hand")
"""SMPL's 24 joints in model order (``body_pose`` holds joints 1-23)."""
SMPLX_JOINT_NAMES: tuple[str, ...] = (_BODY + ("jaw", "left_eye", "right_eye")
                                      + tuple(f"left_{f}" for f in _FINGERS) + tuple(f"right_{f}" for f in _FINGERS))
"""SMPL-X's 55 joints in model order: body 0-21 (``body_pose`` = 1-21), jaw, eyes, left then right hand (MANO
order: index, middle, pinky, ring, thumb; 15 joints each)."""
HAND_JOINTS = {side: tuple(SMPLX_JOINT_NAMES.index(f"{side}_{f}") for f in _FINGERS) for side in ("left", "right")}
"""SMPL-X joint indices of each hand's 15 joints, in ``left_hand_pose`` / ``right_hand_pose`` order."""

_COCO_JOINTS = COCO_NAMES[5:]
"""COCO keypoints that are model joints of the same name (shoulders, elbows, wrists, hips, knees, ankles)."""
_VERTEX_KEYPOINTS = {"nose": "nose", "left_eye": "leye", "right_eye": "reye", "left_ear": "lear", "right_ear": "rear",
                     "left_big_toe": "LBigToe", "left_small_toe": "LSmallToe", "left_heel": "LHeel",
                     "right_big_toe": "RBigToe", "right_small_toe": "RSmallToe", "right_heel": "RHeel",
                     **{f"{s}_{f}_tip": f"{s[0]}{f}" for s in ("left", "right")
                        for f in ("thumb", "index", "middle", "ring", "pinky")}}
"""Keypoint name -> key of ``smplx.vertex_ids.vertex_ids[...]`` (the vertex that marks it)."""
KEYPOINT_NAMES: tuple[str, ...] = COCO_NAMES + tuple(k for k in _VERTEX_KEYPOINTS if k not in COCO_NAMES)

_TOPOLOGY = {"smpl": (6890, SMPL_JOINT_NAMES, "smplh"), "smplx": (10475, SMPLX_JOINT_NAMES, "smplx")}
_LABEL = {"smpl": "SMPL", "smplx": "SMPL-X"}
_WEBSITE = {"smpl": "https://smpl.is.tue.mpg.de", "smplx": "https://smpl-x.is.tue.mpg.de"}


class SMPLModelFilesMissing(FileNotFoundError):
    """The licensed SMPL / SMPL-X model file is not where refu looked (the message says where and why)."""


class SMPLPackageMissing(ImportError):
    """The ``smplx`` package is not installed."""


def _import_smplx():
    try:
        import smplx.lbs
        import smplx.vertex_ids
    except ImportError as err:
        raise SMPLPackageMissing(f"the SMPL/SMPL-X body backend needs the smplx package ({err}); {INSTALL_HINT}") \
            from None
    return smplx


# ------------------------------------------------------------------------------------- model files
def smpl_model_dir(explicit: str | Path | None = None) -> tuple[Path, str]:
    """The folder searched for model files and how it was chosen: ``explicit``, else ``$REFU_SMPL_DIR``,
    else ``~/.cache/refu/smpl``."""
    if explicit is not None:
        return Path(explicit).expanduser(), "given"
    if os.environ.get(MODEL_DIR_ENV):
        return Path(os.environ[MODEL_DIR_ENV]).expanduser(), f"from ${MODEL_DIR_ENV}"
    return Path.home() / ".cache" / "refu" / "smpl", f"the default; set ${MODEL_DIR_ENV} or pass a folder to change it"


def model_file_names(backend: Backend, gender: Gender) -> tuple[str, ...]:
    """File names accepted for one model, in order of preference (matched case-insensitively)."""
    G = gender.upper()
    if backend == "smplx":  # SMPLX_NEUTRAL_2020.npz: the 300 + 100-component neutral model PIXIE and ICON use
        return (f"SMPLX_{G}.npz", f"SMPLX_{G}.pkl") + (("SMPLX_NEUTRAL_2020.npz",) if gender == "neutral" else ())
    g = {"neutral": "neutral", "male": "m", "female": "f"}[gender]
    return (f"SMPL_{G}.pkl", f"SMPL_{G}.npz", f"basicmodel_{g}_lbs_10_207_0_v1.1.0.pkl",
            f"basicmodel_{g}_lbs_10_207_0_v1.0.0.pkl")


def find_model_file(backend: Backend, gender: Gender = "neutral", *, directory: str | Path | None = None) -> Path:
    """The model file for ``backend`` / ``gender`` under the model folder (:func:`smpl_model_dir`), in any of the
    official layouts: the folder itself, ``<folder>/<backend>/``, ``<folder>/models/<backend>/`` or
    ``<folder>/<backend>/models/`` (the SMPL zip). Raises :class:`SMPLModelFilesMissing` saying which file,
    where it looked and where to get it."""
    _check_choice(backend, gender)
    root, how = smpl_model_dir(directory)
    folders = [root, root / backend, root / "models" / backend, root / backend / "models"]
    names = model_file_names(backend, gender)
    for folder in folders:
        if folder.is_dir():
            present = {p.name.lower(): p for p in folder.iterdir() if p.is_file()}
            for name in names:
                if name.lower() in present:
                    return present[name.lower()]
    label = _LABEL[backend]
    raise SMPLModelFilesMissing(
        f"the {label} model file for gender {gender!r} is not installed: looked for {' or '.join(names)} in "
        f"{', '.join(str(f) for f in folders)} (model folder {root}, {how}). The {label} model files are "
        f"licensed and not bundled with refu: register at {_WEBSITE[backend]}, accept its licence (non-commercial "
        f"research use), download the model files and put them in {root / backend} (or pass the folder: "
        f"--smpl-dir / model_dir= / ${MODEL_DIR_ENV})")


def _check_choice(backend: str, gender: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if gender not in GENDERS:
        raise ValueError(f"gender must be one of {GENDERS}, got {gender!r}")


# ----------------------------------------------------------------------------- restricted unpickling
class _StandIn:
    """Built by the unpickler in place of a class it never imports; keeps only the pickled state."""

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __setstate__(self, state) -> None:
        object.__setattr__(self, "state", state)


class _ChumpyArray(_StandIn):
    """A ``chumpy.ch.Ch`` leaf: its value is ``state["x"]``."""


class _SparseCSC(_StandIn):
    """A scipy CSC matrix: ``data``, ``indices``, ``indptr``, ``_shape``."""


class _SparseCSR(_StandIn):
    """A scipy CSR matrix."""


def _reconstructor(cls, base, state):
    """``copyreg._reconstructor`` (protocol 0/1 pickles), for the stand-ins only."""
    if not (isinstance(cls, type) and issubclass(cls, _StandIn) and base is object and state is None):
        raise pickle.UnpicklingError(f"refusing copyreg._reconstructor for {cls!r}")
    return cls()


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    """The only use of ``_codecs.encode`` in numpy pickles written by Python 2 (array buffers)."""
    if encoding.replace("-", "").lower() != "latin1":
        raise pickle.UnpicklingError(f"_codecs.encode with encoding {encoding!r} refused")
    return text.encode("latin1")


_NUMPY = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
          ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
          ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
          ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"),
          *(("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "float", "int", "complex"))}
_MODEL_OBJECTS = {("chumpy.ch", "Ch"): _ChumpyArray, ("copyreg", "_reconstructor"): _reconstructor,
                  ("builtins", "object"): object,
                  **{(f"scipy.sparse.{m}", f"{k}_{t}"): cls for k, cls in (("csc", _SparseCSC), ("csr", _SparseCSR))
                     for m in (k, f"_{k}") for t in ("matrix", "array")}}
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}


class _RestrictedUnpickler(pickle.Unpickler):
    """Admits numpy arrays, numbers and plain containers, plus (``model_objects``) chumpy leaves and scipy
    sparse matrices as inert stand-ins; refuses every other class or function."""

    def __init__(self, file, *, model_objects: bool) -> None:
        super().__init__(file, encoding="latin1")
        self.model_objects = model_objects

    def find_class(self, module: str, name: str):
        key = (_PY2_MODULES.get(module, module), name)
        if key == ("_codecs", "encode"):
            return _latin1_encode
        if key in _NUMPY:
            return super().find_class(*key)
        if self.model_objects and key in _MODEL_OBJECTS:
            return _MODEL_OBJECTS[key]
        allowed = ("numpy arrays, numbers, plain containers, chumpy arrays and sparse matrices" if self.model_objects
                   else "numpy arrays, numbers and plain containers")
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: these pickles may hold only {allowed}")


def restricted_unpickle(path: str | Path, *, model_objects: bool = False):
    """Unpickle ``path`` with :class:`_RestrictedUnpickler` (never ``pickle.load``); chumpy leaves become numpy
    arrays and sparse matrices dense arrays. Raises ValueError naming the file for refused or broken pickles."""
    path = Path(path)
    try:
        data = _RestrictedUnpickler(io.BytesIO(path.read_bytes()), model_objects=model_objects).load()
        return _resolve(data)
    except pickle.UnpicklingError as err:
        raise ValueError(f"{path}: {err}") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as err:
        raise ValueError(f"{path}: not a readable pickle ({err!r}); truncated or corrupt") from None


def _resolve(value):
    if isinstance(value, dict):
        return {k: _resolve(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_resolve(v) for v in value)
    if isinstance(value, _ChumpyArray):
        state = getattr(value, "state", None)
        if not isinstance(state, dict) or "x" not in state:
            raise ValueError("a chumpy object without a stored array ('x'): only chumpy leaves can be read")
        x = _resolve(state["x"])
        if not isinstance(x, np.ndarray):
            raise ValueError(f"a chumpy array holds {type(x).__name__}, not a numpy array")
        return x
    if isinstance(value, (_SparseCSC, _SparseCSR)):
        return _dense(value)
    return value


def _dense(sparse: _SparseCSC | _SparseCSR) -> np.ndarray:
    state = getattr(sparse, "state", None)
    if not isinstance(state, dict):
        raise ValueError("a sparse matrix without its arrays")
    shape = state.get("_shape", state.get("shape"))
    data, indices, indptr = (np.asarray(state.get(k)) for k in ("data", "indices", "indptr"))
    if shape is None or len(shape) != 2 or data.ndim != 1 or indices.shape != data.shape:
        raise ValueError("a sparse matrix with a malformed shape or arrays")
    rows, cols = int(shape[0]), int(shape[1])
    major = cols if isinstance(sparse, _SparseCSC) else rows
    if indptr.shape != (major + 1,) or indptr[-1] != len(data) or np.any(np.diff(indptr) < 0):
        raise ValueError("a sparse matrix whose index pointers do not match its shape")
    outer = np.repeat(np.arange(major), np.diff(indptr))
    inner = indices.astype(np.int64)
    r, c = (inner, outer) if isinstance(sparse, _SparseCSC) else (outer, inner)
    if len(r) and (r.max() >= rows or c.max() >= cols or min(r.min(), c.min()) < 0):
        raise ValueError("a sparse matrix with indices outside its shape")
    out = np.zeros((rows, cols), dtype=np.float64)
    np.add.at(out, (r, c), data.astype(np.float64))
    return out


_MODEL_KEYS = ("v_template", "f", "J_regressor", "weights", "posedirs", "shapedirs", "kintree_table")
_HAND_KEYS = ("hands_componentsl", "hands_componentsr", "hands_meanl", "hands_meanr")


def load_model_arrays(path: str | Path, backend: Backend) -> dict[str, np.ndarray]:
    """The arrays of an official model file (``.npz`` or ``.pkl``) that posing needs, checked:
    ``v_template (V, 3)``, ``f (F, 3)`` int64, ``J_regressor (J, V)`` dense, ``weights (V, J)``,
    ``posedirs (V, 3, 9 (J - 1))``, ``shapedirs (V, 3, S)``, ``parents (J,)`` (root -1, parents first),
    and for SMPL-X ``hands_components{l,r} (C, 45)``, ``hands_mean{l,r} (45,)``. float64 / int64."""
    path = Path(path)
    keys = _MODEL_KEYS + (_HAND_KEYS if backend == "smplx" else ())
    raw: dict = {}
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                raw = {k: z[k] for k in keys if k in z.files}
        except ValueError as err:
            raise ValueError(f"{path}: an array of this .npz is stored as Python objects ({err}); refu reads "
                             f"model .npz files without unpickling") from None
        except (OSError, EOFError) as err:
            raise ValueError(f"{path}: not a readable .npz file ({err})") from None
    elif path.suffix.lower() in (".pkl", ".pickle"):
        data = restricted_unpickle(path, model_objects=True)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a dict of model arrays, got {type(data).__name__}")
        raw = {k: data[k] for k in keys if k in data}
    else:
        raise ValueError(f"{path}: model files are .npz or .pkl, got {path.suffix!r}")
    label = _LABEL[backend]
    missing = [k for k in keys if k not in raw]
    if missing:
        raise ValueError(f"{path}: not an {label} model file (missing {', '.join(missing)})")
    try:
        a = {k: np.asarray(v, dtype=np.int64 if k in ("f", "kintree_table") else np.float64) for k, v in raw.items()}
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: non-numeric model arrays ({err})") from None
    V, names, _ = _TOPOLOGY[backend]
    J = len(names)
    expect = {"v_template": (V, 3), "J_regressor": (J, V), "weights": (V, J), "posedirs": (V, 3, 9 * (J - 1)),
              "kintree_table": (2, J), **({k: (45,) for k in ("hands_meanl", "hands_meanr")})}
    for k, shape in expect.items():
        if k in a and a[k].shape != shape:
            raise ValueError(f"{path}: {k} has shape {a[k].shape}, an {label} model has {shape} "
                             f"({V} vertices, {J} joints)")
    f, sd = a["f"], a["shapedirs"]
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= V:
        raise ValueError(f"{path}: f must be (F, 3) vertex indices below {V}")
    if sd.ndim != 3 or sd.shape[:2] != (V, 3) or sd.shape[2] < (20 if backend == "smplx" else 1):
        raise ValueError(f"{path}: shapedirs has shape {sd.shape}, expected ({V}, 3, S)"
                         + (" with S >= 20 (10 shape + 10 expression)" if backend == "smplx" else ""))
    for side in "lr" if backend == "smplx" else "":
        if a[f"hands_components{side}"].ndim != 2 or a[f"hands_components{side}"].shape[1] != 45:
            raise ValueError(f"{path}: hands_components{side} must be (C, 45)")
    parents = a.pop("kintree_table")[0].copy()
    parents[0] = -1
    if np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, J)):
        raise ValueError(f"{path}: kintree_table must list each joint's parent before the joint")
    a["parents"] = parents
    if not all(np.isfinite(v).all() for v in a.values()):
        raise ValueError(f"{path}: model arrays contain NaN or inf")
    return a


# ------------------------------------------------------------------------------------------ the model
@dataclass(frozen=True, eq=False)
class SMPLTensors:
    """Differentiable outputs of :meth:`SMPLBody.forward` (metres, our axes)."""

    vertices: torch.Tensor
    """(B, V, 3) posed vertices."""
    joints: torch.Tensor
    """(B, J, 3) posed joints."""
    keypoints: torch.Tensor
    """(B, K, 3) keypoints in :data:`KEYPOINT_NAMES` order."""


class SMPLBody:
    """SMPL or SMPL-X behind the :class:`~refu.body.model.BodyModel` protocol.

    ``model_file`` names the file directly; otherwise it is found with :func:`find_model_file` under
    ``model_dir`` (else ``$REFU_SMPL_DIR``, else ``~/.cache/refu/smpl``). Raises :class:`SMPLPackageMissing`
    without smplx, :class:`SMPLModelFilesMissing` without the file, ValueError for a file that is not a model."""

    def __init__(self, backend: Backend = "smplx", *, gender: Gender = "neutral", model_dir: str | Path | None = None,
                 model_file: str | Path | None = None) -> None:
        _check_choice(backend, gender)
        smplx = _import_smplx()
        self.name: str = backend
        self.gender: Gender = gender
        self.path = (Path(model_file) if model_file is not None
                     else find_model_file(backend, gender, directory=model_dir))
        if not self.path.is_file():
            raise SMPLModelFilesMissing(f"{self.path}: no such {_LABEL[backend]} model file")
        a = load_model_arrays(self.path, backend)
        V, self._joint_names, ids_key = _TOPOLOGY[backend]
        S = a["shapedirs"].shape[2]
        if backend == "smplx":  # smplx's own split: 300 + 100 in the 400-component files, else 10 + 10
            n_betas, expr = (300, slice(300, 400)) if S >= 400 else (10, slice(10, 20))
            shapedirs = np.concatenate([a["shapedirs"][..., :n_betas], a["shapedirs"][..., expr]], axis=2)
            self.num_expression = expr.stop - expr.start
            self.hand_components = {"left": a["hands_componentsl"], "right": a["hands_componentsr"]}
            self.hand_mean = {"left": a["hands_meanl"], "right": a["hands_meanr"]}
        else:
            n_betas, shapedirs, self.num_expression = S, a["shapedirs"], 0
            self.hand_components, self.hand_mean = {}, {}
        self.num_betas = n_betas
        self._faces = a["f"]
        self.parents = a["parents"]
        f32 = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)  # noqa: E731
        self._tensors = {"v_template": f32(a["v_template"]), "shapedirs": f32(shapedirs),
                         "posedirs": f32(a["posedirs"].reshape(V * 3, -1).T), "J_regressor": f32(a["J_regressor"]),
                         "weights": f32(a["weights"])}
        self._parents_t = torch.as_tensor(self.parents, dtype=torch.long)
        ids = smplx.vertex_ids.vertex_ids[ids_key]
        vertex_kp = [k for k in KEYPOINT_NAMES if k in _VERTEX_KEYPOINTS]
        self._kp_vertices = torch.tensor([ids[_VERTEX_KEYPOINTS[k]] for k in vertex_kp], dtype=torch.long)
        # Keypoints gathered from [joints, marked vertices] in KEYPOINT_NAMES order.
        J = len(self._joint_names)
        self._kp_index = torch.tensor([self._joint_names.index(k) if k in _COCO_JOINTS
                                       else J + vertex_kp.index(k) for k in KEYPOINT_NAMES], dtype=torch.long)

    # ---------------------------------------------------------------------------- protocol
    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    @property
    def keypoint_names(self) -> tuple[str, ...]:
        return KEYPOINT_NAMES

    def default_shape(self) -> dict[str, float]:
        return {**{f"beta{i}": 0.0 for i in range(self.num_betas)},
                **{f"expr{i}": 0.0 for i in range(self.num_expression)}}

    def pose(self, params: BodyParams) -> BodyMesh:
        return self._mesh(params, rest=False)

    def rest(self, params: BodyParams) -> BodyMesh:
        return self._mesh(params, rest=True)

    def root_position(self, params: BodyParams) -> np.ndarray:
        """(3,) the root joint (pelvis) of ``params``' shape at zero pose and translation, metres: the point
        ``global_rotation`` turns the body about (before ``translation_m``)."""
        rest = BodyParams(backend=params.backend, shape=params.shape)
        with torch.no_grad():
            return self.forward_params([rest]).joints[0, 0].double().numpy()

    def hand_rotations(self, side: Literal["left", "right"], values: np.ndarray, *,
                       flat_hand_mean: bool = False) -> np.ndarray:
        """(15, 3) axis-angle rotations of one SMPL-X hand from a fit's ``{side}_hand_pose``: 45 values are
        axis-angle, fewer are PCA coefficients of the model's hand components; smplx then adds the model's
        mean hand unless the fit was made with ``flat_hand_mean=True``."""
        if self.name != "smplx":
            raise ValueError("hand poses belong to SMPL-X (SMPL's hands are the joints left_hand / right_hand)")
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        comps = self.hand_components[side]
        if v.size == 45:
            aa = v
        elif 0 < v.size <= len(comps):
            aa = v @ comps[: v.size]
        else:
            raise ValueError(f"{side}_hand_pose has {v.size} values: expected 45 (axis-angle) or up to "
                             f"{len(comps)} PCA coefficients")
        return (aa if flat_hand_mean else aa + self.hand_mean[side]).reshape(15, 3)

    # ----------------------------------------------------------------------------- tensors
    def shape_tensor(self, params: list[BodyParams]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, num_betas)`` betas and ``(B, num_expression)`` expression coefficients (defaults 0)."""
        betas = torch.zeros(len(params), self.num_betas)
        expression = torch.zeros(len(params), self.num_expression)
        for b, p in enumerate(params):
            self._check_backend(p)
            for key, value in p.shape.items():
                prefix = "beta" if key.startswith("beta") else "expr" if key.startswith("expr") else None
                limit = self.num_betas if prefix == "beta" else self.num_expression
                index = key[len(prefix):] if prefix else ""
                if not index.isdigit() or int(index) >= limit:
                    raise ValueError(f"unknown {_LABEL[self.name]} shape parameter {key!r}: this model takes beta0.."
                                     f"beta{self.num_betas - 1}" + (f" and expr0..expr{self.num_expression - 1}"
                                                                    if self.num_expression else ""))
                (betas if prefix == "beta" else expression)[b, int(index)] = float(value)
        return betas, expression

    def pose_tensor(self, params: list[BodyParams]) -> torch.Tensor:
        """(B, J, 3) axis-angle per joint in :attr:`joint_names` order (zeros at rest)."""
        out = torch.zeros(len(params), len(self._joint_names), 3)
        for b, p in enumerate(params):
            self._check_backend(p)
            for name, rot in p.pose.items():
                if name not in self._joint_names:
                    raise ValueError(f"unknown {_LABEL[self.name]} joint {name!r} in pose; joints: "
                                     f"{', '.join(self._joint_names)}")
                out[b, self._joint_names.index(name)] = torch.tensor(rot)
        return out

    def forward(self, betas: torch.Tensor, expression: torch.Tensor, pose: torch.Tensor,
                global_rotation: torch.Tensor, translation: torch.Tensor) -> SMPLTensors:
        """Differentiable bodies in metres, our axes.

        betas (B, num_betas); expression (B, num_expression) (width 0 for SMPL); pose (B, J, 3) axis-angle
        per joint; global_rotation (B, 3) axis-angle about the root, composed over pose's root entry;
        translation (B, 3) metres. Model arrays follow ``betas``' device and dtype."""
        from smplx.lbs import batch_rodrigues, lbs

        B, J = betas.shape[0], len(self._joint_names)
        for name, t, shape in (("betas", betas, (B, self.num_betas)),
                               ("expression", expression, (B, self.num_expression)), ("pose", pose, (B, J, 3)),
                               ("global_rotation", global_rotation, (B, 3)), ("translation", translation, (B, 3))):
            if tuple(t.shape) != shape:
                raise ValueError(f"{name} must be {shape}, got {tuple(t.shape)}")
        m = {k: v.to(betas) for k, v in self._tensors.items()}
        rot = batch_rodrigues(pose.reshape(-1, 3).to(betas)).view(B, J, 3, 3)
        root = batch_rodrigues(global_rotation.to(betas)) @ rot[:, 0]
        rot = torch.cat([root[:, None], rot[:, 1:]], dim=1)
        vertices, joints = lbs(torch.cat([betas, expression.to(betas)], dim=1), rot, m["v_template"], m["shapedirs"],
                               m["posedirs"], m["J_regressor"], self._parents_t.to(betas.device), m["weights"],
                               pose2rot=False)
        t = translation.to(betas)[:, None]
        vertices, joints = vertices + t, joints + t
        marked = vertices[:, self._kp_vertices.to(betas.device)]
        keypoints = torch.cat([joints, marked], dim=1)[:, self._kp_index.to(betas.device)]
        return SMPLTensors(vertices=vertices, joints=joints, keypoints=keypoints)

    def forward_params(self, params: list[BodyParams]) -> SMPLTensors:
        """:meth:`forward` on parameter records (float32, no normalisation applied)."""
        betas, expression = self.shape_tensor(params)
        return self.forward(betas, expression, self.pose_tensor(params),
                            torch.tensor([p.global_rotation for p in params], dtype=torch.float32),
                            torch.tensor([p.translation_m for p in params], dtype=torch.float32))

    def _check_backend(self, p: BodyParams) -> None:
        if p.backend != self.name:
            raise ValueError(f"body parameters are for backend {p.backend!r}, this model is {self.name!r}")

    def _mesh(self, params: BodyParams, *, rest: bool) -> BodyMesh:
        if rest:
            params = BodyParams(backend=params.backend, shape=params.shape)
        with torch.no_grad():
            t = self.forward_params([params])
        v, j, k = (x[0].double().numpy() for x in (t.vertices, t.joints, t.keypoints))
        if rest:
            root = j[0].copy()
            v, j, k = v - root, j - root, k - root
        elif params.normalisation is not None:
            v, j, k = (params.normalisation.apply(x) for x in (v, j, k))
        return BodyMesh(vertices=v, faces=self._faces, joints=j, joint_names=self._joint_names,
                        keypoints=k, keypoint_names=KEYPOINT_NAMES)
