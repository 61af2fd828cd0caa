"""Real scan folders through every command: subject splits from a list file, and the body model that the
folder's fits need (Anny for refu-synth folders, SMPL-X for THUman2.0's fits).

A THUman2.0 release (``THuman2.0_Release/NNNN/NNNN.obj`` + ``material0.*``, SMPL-X fits in
``THuman2.0_smplx/NNNN/smplx_param.pkl``; see ``refu.data.scans``) has no ``index.json`` and THUman2.0
ships no official split: the paper holds out 50 of its 526 scans without naming them. The split
therefore comes from a list file (:func:`read_split_file`): a JSON object ``{"train": [ids], "test":
[ids], ...}`` (``index.json``'s ``{"splits": {...}}`` is read too), or a folder of ``<split>.txt`` files
with one subject id per line (the layout ICON's and PIFu's THUman2.0 scripts use). ``refu-data split``
writes one. The fits are posed with the licensed SMPL-X model files (``smpl_dir``, else
``$REFU_SMPL_DIR``, else ``~/.cache/refu/smpl``; the ``smpl`` extra installs ``smplx``).

:class:`ScanOptions` carries these choices from the command line to every dataset a command builds;
:func:`body_model_factory` picks the body model from the subjects' backend, and
:func:`conditioning` says which one a checkpoint was trained with (stored in its stage info).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from refu.data.scans import ScanInfo

Gender = Literal["neutral", "male", "female"]
LayoutChoice = Literal["auto", "refu", "generic", "thuman2"]


@dataclass(frozen=True)
class ScanOptions:
    """How a command reads a scan folder beyond its path (defaults: a refu-synth folder as it is)."""

    layout: LayoutChoice = "auto"
    """Folder layout (``refu.data.scans``); auto detects it."""
    split_file: Path | None = None
    """Subject splits: JSON ``{split: [ids]}`` or a folder of ``<split>.txt`` (None: the folder's index.json)."""
    body_root: Path | None = None
    """Folder of THUman2.0 SMPL-X fits (None: ``THuman2.0_smplx`` or ``smplx`` beside the scan folder)."""
    smpl_dir: Path | None = None
    """Folder of the licensed SMPL/SMPL-X model files (None: ``$REFU_SMPL_DIR``, else ~/.cache/refu/smpl)."""
    smpl_gender: Gender = "neutral"
    """Which SMPL-X model poses the fits (a fit's own ``gender`` is not read)."""
    view_cache: Path | None = None
    """Folder of pre-rendered source/back views (``refu.data.views``, ``refu-data prerender``); None: render."""

    def splits(self) -> dict[str, tuple[str, ...]] | None:
        """The split file's splits, or None when there is none."""
        return None if self.split_file is None else read_split_file(self.split_file)


def read_split_file(path: str | Path) -> dict[str, tuple[str, ...]]:
    """Splits by subject id from a JSON file or a folder of ``<split>.txt`` (module docstring). Raises
    FileNotFoundError / ValueError naming the file and what it expected."""
    path = Path(path)
    if path.is_dir():
        lists = sorted(path.glob("*.txt"))
        if not lists:
            raise ValueError(f"split folder {path} holds no <split>.txt files (one subject id per line)")
        return _checked({p.stem: [line.strip() for line in p.read_text().splitlines() if line.strip()
                                  and not line.startswith("#")] for p in lists}, path)
    if not path.is_file():
        raise FileNotFoundError(f"split file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"split file {path}: not valid JSON ({err}); expected {{\"train\": [ids], ...}} or a "
                         f"folder of <split>.txt files") from None
    if isinstance(data, dict) and isinstance(data.get("splits"), dict):
        data = data["splits"]
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise ValueError(f"split file {path}: expected a JSON object of lists of subject ids, {{\"train\": [...]}}")
    return _checked(data, path)


def _checked(splits: dict, source: Path) -> dict[str, tuple[str, ...]]:
    out: dict[str, tuple[str, ...]] = {}
    owner: dict[str, str] = {}
    for name, ids in splits.items():
        ids = tuple(str(i) for i in ids)
        for i in ids:
            if i in owner:
                raise ValueError(f"split file {source}: subject {i!r} is in splits {owner[i]!r} and {name!r}")
            owner[i] = name
        out[str(name)] = ids
    return out


def write_split_file(path: str | Path, ids: Sequence[str], *, test: int, seed: int = 0) -> dict[str, tuple[str, ...]]:
    """Write ``{"train": [...], "test": [...]}`` to ``path``: ``test`` subjects drawn without replacement
    with ``numpy.random.default_rng(seed)``, the rest for training (both sorted). Returns the splits."""
    import numpy as np

    ids = sorted(str(i) for i in ids)
    if not 0 <= test < len(ids):
        raise ValueError(f"test must be in [0, {len(ids)}) for {len(ids)} subjects, got {test}")
    held = set(np.random.default_rng(seed).choice(len(ids), size=test, replace=False).tolist())
    splits = {"train": tuple(i for k, i in enumerate(ids) if k not in held),
              "test": tuple(i for k, i in enumerate(ids) if k in held)}
    Path(path).write_text(json.dumps({k: list(v) for k, v in splits.items()}, indent=1) + "\n")
    return splits


def subject_backend(info: ScanInfo) -> str:
    """The body backend of a subject's fit without loading its mesh: ``smplx`` for a THUman2.0 pickle,
    else the ``backend`` of its body.json (``anny`` when it has none)."""
    if info.body_path is None:
        return "anny"
    if info.body_path.suffix.lower() == ".pkl":
        return "smplx"
    try:
        return str(json.loads(info.body_path.read_text()).get("backend", "anny"))
    except (OSError, ValueError, AttributeError):
        return "anny"  # the dataset's own reader reports a broken file with its name


@dataclass(frozen=True)
class SMPLBodyFactory:
    """Builds an SMPL/SMPL-X body model in each data process (picklable, unlike the model)."""

    backend: Literal["smpl", "smplx"] = "smplx"
    model_dir: Path | None = None
    gender: Gender = "neutral"

    def __call__(self):
        from refu.body.smpl_backend import SMPLBody

        return SMPLBody(self.backend, gender=self.gender, model_dir=self.model_dir)


def body_model_factory(subjects: Sequence[ScanInfo], options: ScanOptions) -> SMPLBodyFactory | None:
    """The factory the subjects' fits need (None: Anny, the dataset's default). Raises ValueError when the
    subjects mix backends."""
    backends = {subject_backend(s) for s in subjects}
    if len(backends) > 1:
        raise ValueError(f"the subjects' body fits mix backends {sorted(backends)}; train on one at a time")
    backend = backends.pop() if backends else "anny"
    if backend == "anny":
        return None
    return SMPLBodyFactory(backend, options.smpl_dir, options.smpl_gender)


def conditioning(factory) -> str:
    """What a checkpoint's body volume V_O was made from: ``"anny"`` (no factory), ``"smplx (neutral)"``
    for an :class:`SMPLBodyFactory`, else the factory's name."""
    if factory is None:
        return "anny"
    if isinstance(factory, SMPLBodyFactory):
        return f"{factory.backend} ({factory.gender})"
    return f"custom ({getattr(factory, '__name__', type(factory).__name__)})"


# ------------------------------------------------------------------------------ command lines
def add_scan_arguments(parser) -> None:
    """The ``--layout``/``--splits``/``--fits``/``--smpl-dir``/``--smpl-gender`` options of the commands that
    read a scan folder (``refu-train``, ``refu-eval``, ``refu-data``)."""
    parser.add_argument("--layout", choices=("auto", "refu", "generic", "thuman2"), default="auto",
                        help="scan-folder layout (default: detected)")
    parser.add_argument("--splits", type=Path, default=None, metavar="FILE",
                        help="subject splits: JSON {\"train\": [ids], \"test\": [ids]} or a folder of <split>.txt "
                             "(default: the folder's index.json; THUman2.0 has none, see refu-data split)")
    parser.add_argument("--fits", type=Path, default=None, metavar="DIR",
                        help="THUman2.0 SMPL-X fits folder (default: THuman2.0_smplx or smplx beside --data)")
    parser.add_argument("--smpl-dir", type=Path, default=None, metavar="DIR",
                        help="licensed SMPL-X model files for SMPL-X fits (default: $REFU_SMPL_DIR, else "
                             "~/.cache/refu/smpl)")
    parser.add_argument("--smpl-gender", choices=("neutral", "male", "female"), default="neutral",
                        help="SMPL-X model that poses the fits (default: neutral)")
    parser.add_argument("--view-cache", type=Path, default=None, metavar="DIR",
                        help="pre-rendered source/back views (refu-data prerender); missing views are rendered")


def scan_options_from(args) -> ScanOptions:
    """:class:`ScanOptions` from the arguments :func:`add_scan_arguments` added."""
    return ScanOptions(layout=args.layout, split_file=args.splits, body_root=args.fits, smpl_dir=args.smpl_dir,
                       smpl_gender=args.smpl_gender, view_cache=args.view_cache)


def body_params(body: dict, model, *, source: str = "body parameters"):
    """``BodyParams`` of a validated "refu.body/1" dict (``ScanSubject.body``) for ``model``: SMPL/SMPL-X
    fits with grouped arrays (as ``refu.data.scans`` writes THUman2.0's) go through ``refu.body.smpl_params``,
    which needs the model to split hands and expression; Anny bodies are read as they are."""
    from refu.body.model import BodyParams

    if body.get("backend") in ("smpl", "smplx"):
        from refu.body.smpl_params import _from_refu_dict  # the reader of refu.body/1 SMPL dicts, both forms

        return _from_refu_dict(body, source).to_params(model)
    return BodyParams.from_dict(body)
