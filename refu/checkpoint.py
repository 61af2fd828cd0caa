"""Checkpoints and training state: safetensors files with a JSON document, written atomically, never pickled.

A checkpoint holds the weights of any subset of the stages (``initial``, ``refine``, ``fusion``, an input
estimator such as ``body``), each stage's tensors under the prefix ``"<stage>."``, and one JSON document in
the safetensors metadata under the key ``"refu"``: ``{"format": "refu.checkpoint/1", "stages": {name:
{"config", "info", "tensors"}}, ...meta}``, where ``meta`` is the caller's (``preset``, ``camera``,
``normalisation``, ``provenance`` with ``data``, ``git``, ``created``, ``metrics``). The training state
beside it (:func:`training_state_path`) is a second safetensors file holding one nested Python value
(step, optimiser and scheduler state dicts, the weights they pair with, RNG states, data-loader position):
:func:`flatten_state` splits it into tensors and a JSON skeleton (format ``refu.training_state/1``). Both
files are written through :func:`atomic_write` (temporary file in the same directory, fsync, ``os.replace``)
so a killed process leaves the previous file whole. Loading parses the header as JSON itself, so a wrong
file is named as such (not safetensors, not refu's, a newer format, truncated) before safetensors reads
the tensors; :func:`config_to_dict` / :func:`config_from_dict` carry frozen config dataclasses through JSON.
The generic machinery (configs through JSON, nested state <-> tensors, atomic writes, safetensors header
checks) lives in :mod:`refu.serialization` and is re-exported here. :func:`build_checked` builds a stage's
module from its recorded config only after checking, on the meta device, that the config fits the stored
tensors, so an edited or damaged config cannot ask for memory the file does not justify.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import random
import re
import subprocess
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as safetensors_bytes
from torch import nn

from refu.serialization import (
    CheckpointError, _read_header, _to_json, atomic_write, config_from_dict, config_to_dict, flatten_state,
    unflatten_state,
)

__all__ = [
    "CHECKPOINT_FORMAT", "FORMAT_VERSION", "INPUT_STAGES", "KNOWN_STAGES", "MAX_UNSTORED_VALUES", "METADATA_KEY",
    "PIPELINE_STAGES", "TRAINING_STATE_FORMAT", "Checkpoint", "CheckpointError", "LoadReport", "StageState",
    "TrainingState", "atomic_write", "build_checked", "capture_rng", "config_from_dict", "config_to_dict",
    "flatten_state", "git_revision", "load_checkpoint", "load_into", "load_training_state", "merge_checkpoints",
    "provenance", "restore_rng", "save_checkpoint", "save_training_state", "training_state_path", "unflatten_state",
]

CHECKPOINT_FORMAT = "refu.checkpoint"
TRAINING_STATE_FORMAT = "refu.training_state"
FORMAT_VERSION = 1
METADATA_KEY = "refu"
PIPELINE_STAGES = ("initial", "refine", "fusion")
INPUT_STAGES = ("body",)
"""Stages of the input estimators a checkpoint may carry (``refu.inputs.body_estimator.STAGE_NAME``)."""
KNOWN_STAGES = (*PIPELINE_STAGES, *INPUT_STAGES)
"""Every stage name refu writes: what ``refu-ckpt merge --take`` accepts."""
_STAGE_NAME = re.compile(r"[a-z][a-z0-9_]*")
M = TypeVar("M", bound=nn.Module)


# ------------------------------------------------------------------------------- safetensors files
def _save(path: str | os.PathLike, tensors: Mapping[str, torch.Tensor], document: Mapping[str, Any]) -> Path:
    try:
        text = json.dumps(document, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the metadata of {path} is not JSON-serialisable: {e}") from e
    prepared, storages = {}, set()
    for name, t in tensors.items():
        t = t.detach().cpu().contiguous()
        if t.untyped_storage().data_ptr() in storages and t.numel():  # safetensors refuses shared memory
            t = t.clone()
        storages.add(t.untyped_storage().data_ptr())
        prepared[name] = t
    # Serialised in memory and written by us (save_file would write its own temporary file beside ours).
    blob = safetensors_bytes(prepared, metadata={METADATA_KEY: text})
    return atomic_write(path, lambda tmp: tmp.write_bytes(blob))


def _read_document(path: Path, kind: str) -> tuple[dict[str, Any], list[str]]:
    """The refu JSON document of ``path`` (format ``kind``/version checked) and its tensor names."""
    header = _read_header(path)
    metadata = header.get("__metadata__") or {}
    if METADATA_KEY not in metadata:
        raise CheckpointError(f"this is not a refu checkpoint: {path} is a safetensors file without refu's "
                              f"metadata (metadata keys: {sorted(metadata) or 'none'})")
    try:
        document = json.loads(metadata[METADATA_KEY])
        found_kind, _, version = document["format"].partition("/")
        version = int(version)
    except (json.JSONDecodeError, TypeError, KeyError, ValueError, AttributeError) as e:
        raise CheckpointError(f"this is not a refu checkpoint: {path} has unreadable refu metadata ({e!r})") from e
    if found_kind != kind:
        names = {CHECKPOINT_FORMAT: "a checkpoint", TRAINING_STATE_FORMAT: "a training state"}
        readers = {CHECKPOINT_FORMAT: " (read it with load_checkpoint)",
                   TRAINING_STATE_FORMAT: " (read it with load_training_state)"}
        raise CheckpointError(f"{path} holds {names.get(found_kind, repr(found_kind))}, not {names[kind]}"
                              + readers.get(found_kind, ""))
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{path} has format {document['format']}, newer than this refu reads "
                              f"({kind}/{FORMAT_VERSION}): update refu")
    if version < 1:
        raise CheckpointError(f"{path} has an invalid format version {document['format']!r}")
    return document, [k for k in header if k != "__metadata__"]


def _load_tensors(path: Path, names: Iterable[str], map_location: str | torch.device) -> dict[str, torch.Tensor]:
    """The tensors ``names`` of ``path``, in memory of their own. safetensors' CPU tensors are views of the
    file's memory map: a file rewritten in place (``cp new.safetensors it.safetensors``) under a running
    viewer or training run would change its weights, and the stages a run carries into its next checkpoint
    (measured: a refiner run's saved initial stage became the new file's bytes at the old offsets)."""
    try:
        with safe_open(str(path), framework="pt", device=str(map_location)) as f:
            tensors = {name: f.get_tensor(name) for name in names}
        return {name: t.clone() if t.device.type == "cpu" else t for name, t in tensors.items()}
    except SafetensorError as e:
        raise CheckpointError(f"{path}: safetensors could not read it: {e}") from e


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def git_revision(directory: str | os.PathLike | None = None) -> str | None:
    """Commit of the git work tree holding ``directory`` (default: this package), ``+dirty`` when tracked
    files differ from it; None outside git."""
    cwd = Path(directory) if directory is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10)
        if head.returncode:
            return None
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--"], cwd=cwd, capture_output=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.returncode else "")


def provenance(*, data: Any, metrics: Mapping[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    """A ``meta["provenance"]`` entry: ``data`` (what was trained on), the git revision, the creation time
    (UTC, ISO 8601), measured ``metrics`` and any ``extra`` JSON-ready items."""
    return {"data": data, "git": git_revision(), "created": _now(), "metrics": dict(metrics or {}), **extra}


# ------------------------------------------------------------------------------------- checkpoints
@dataclass(frozen=True, eq=False)
class StageState:
    """One stage's weights and description."""

    state_dict: Mapping[str, torch.Tensor]
    """The stage module's ``state_dict()`` (keys without the stage prefix)."""
    config: Mapping[str, Any] = field(default_factory=dict)
    """JSON-ready architecture config (:func:`config_to_dict` of the stage's config dataclass)."""
    info: Mapping[str, Any] = field(default_factory=dict)
    """JSON-ready facts about the weights: ``steps``, ``metrics`` (name -> number), anything else."""

    def __post_init__(self) -> None:
        bad = [k for k, v in self.state_dict.items() if not (isinstance(k, str) and isinstance(v, torch.Tensor))]
        if bad:
            raise TypeError(f"state_dict must map str -> torch.Tensor; offending keys: {bad[:5]}")

    @classmethod
    def from_module(cls, module: nn.Module, *, config: Any = None, info: Mapping[str, Any] | None = None
                    ) -> StageState:
        """The state of ``module``; ``config`` may be a config dataclass (converted) or a dict."""
        if dataclasses.is_dataclass(config) and not isinstance(config, type):
            config = config_to_dict(config)
        return cls(state_dict=dict(module.state_dict()), config=dict(config or {}), info=dict(info or {}))

    @property
    def num_values(self) -> int:
        """Number of scalars in the state dict (parameters and buffers)."""
        return sum(t.numel() for t in self.state_dict.values())


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """A loaded checkpoint: the stages it was asked for, and the rest of the file's description."""

    path: Path
    """The file read."""
    meta: Mapping[str, Any]
    """The JSON document without ``format`` and ``stages``: preset, camera, normalisation, provenance..."""
    stages: dict[str, StageState]
    """The loaded stages by name."""
    available: tuple[str, ...] = ()
    """Every stage in the file, loaded or not (``load_checkpoint(stages=...)`` may load fewer)."""
    format: str = f"{CHECKPOINT_FORMAT}/{FORMAT_VERSION}"
    """The file's format string."""

    def has(self, stage: str) -> bool:
        """Whether ``stage`` was loaded."""
        return stage in self.stages

    def missing(self, required: Iterable[str] = PIPELINE_STAGES) -> list[str]:
        """The stages of ``required`` that were not loaded, in ``required``'s order."""
        return [s for s in required if s not in self.stages]

    def describe(self, required: Iterable[str] = PIPELINE_STAGES) -> str:
        """Human summary for CLIs and the viewer: preset, each stage (steps, size, metrics, or missing, and
        for a merged file the input it came from), training data, metrics, creation time and git revision."""
        required = list(required)
        prov = self.meta.get("provenance") or {}
        sources = prov.get("stage_sources") if isinstance(prov.get("stage_sources"), Mapping) else {}
        lines = [f"refu checkpoint {self.path} ({self.format}), preset {self.meta.get('preset', 'unknown')}"]
        for name in [*required, *(s for s in self.available if s not in required)]:
            origin = f"; from {sources[name]}" if name in sources and name in self.available else ""
            if name in self.stages:
                stage = self.stages[name]
                steps = stage.info.get("steps")
                parts = [f"{steps:,} steps" if isinstance(steps, int) else "steps unknown",
                         f"{stage.num_values:,} values"]
                if stage.info.get("metrics"):
                    parts.append(_format_metrics(stage.info["metrics"]))
                lines.append(f"  {name}: " + ", ".join(parts) + origin)
            else:
                lines.append(f"  {name}: " + ("in the file, not loaded" if name in self.available else "missing")
                             + origin)
        if not sources and isinstance(prov.get("merged_from"), Mapping):  # merged before stage_sources existed
            lines.append("  merged from (later files' stages win): " + "; ".join(
                f"{path} ({', '.join(map(str, held))})" for path, held in prov["merged_from"].items()))
        if "data" in prov:
            lines.append(f"  data: {prov['data'] if isinstance(prov['data'], str) else json.dumps(prov['data'])}")
        if prov.get("metrics"):
            lines.append(f"  metrics: {_format_metrics(prov['metrics'])}")
        lines.append(f"  created {prov.get('created', 'unknown')}, git {prov.get('git') or 'unknown'}")
        return "\n".join(lines)


def _format_metrics(metrics: Any, prefix: str = "") -> str:
    if not isinstance(metrics, Mapping):
        return f"{prefix}{metrics}"
    items = []
    for k, v in metrics.items():
        if isinstance(v, Mapping):
            items.append(_format_metrics(v, f"{prefix}{k}."))
        else:
            items.append(f"{prefix}{k} {v:.4g}" if isinstance(v, float) else f"{prefix}{k} {v}")
    return ", ".join(items)


def save_checkpoint(path: str | os.PathLike, *, stages: Mapping[str, StageState],
                    meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``stages`` (name -> :class:`StageState`) and ``meta`` (JSON-ready; dataclass values are
    converted) to ``path`` atomically. ``meta["provenance"]["created"]`` is filled in when absent."""
    if not stages:
        raise ValueError("stages must hold at least one stage")
    meta = _to_json(dict(meta or {}), "meta")
    if reserved := [k for k in ("format", "stages") if k in meta]:
        raise ValueError(f"meta must not set {reserved}: the checkpoint writes them")
    prov = meta.setdefault("provenance", {})
    if not isinstance(prov, dict):
        raise TypeError(f"meta['provenance'] must be a mapping, got {type(prov).__name__}")
    prov.setdefault("created", _now())
    tensors, described = {}, {}
    for name, stage in stages.items():
        if not (isinstance(name, str) and _STAGE_NAME.fullmatch(name)):
            raise ValueError(f"stage names must match [a-z][a-z0-9_]*, got {name!r}")
        if not isinstance(stage, StageState):
            raise TypeError(f"stages[{name!r}] must be a StageState, got {type(stage).__name__}")
        described[name] = {"config": _to_json(dict(stage.config), f"stages.{name}.config"),
                           "info": _to_json(dict(stage.info), f"stages.{name}.info"),
                           "tensors": len(stage.state_dict)}
        tensors.update({f"{name}.{k}": v for k, v in stage.state_dict.items()})
    document = {"format": f"{CHECKPOINT_FORMAT}/{FORMAT_VERSION}", "stages": described, **meta}
    return _save(path, tensors, document)


def load_checkpoint(path: str | os.PathLike, *, stages: Iterable[str] | None = None,
                    map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint; ``stages`` picks which of the file's stages to load (absent ones are skipped and
    reported by :meth:`Checkpoint.missing`), tensors go to ``map_location``. Raises :class:`CheckpointError`
    for a file that is not a (whole, readable) refu checkpoint."""
    path = Path(path)
    document, names = _read_document(path, CHECKPOINT_FORMAT)
    declared = document.get("stages")
    if not isinstance(declared, dict) or not all(isinstance(v, dict) for v in declared.values()):
        raise CheckpointError(f"{path}: the refu metadata has no valid 'stages' table")
    by_stage: dict[str, list[str]] = {name: [] for name in declared}
    for tensor_name in names:
        stage = tensor_name.split(".", 1)[0]
        if stage not in by_stage:
            raise CheckpointError(f"{path}: tensor {tensor_name!r} belongs to no stage listed in the metadata")
        by_stage[stage].append(tensor_name)
    for stage, found in by_stage.items():
        if len(found) != declared[stage].get("tensors"):
            raise CheckpointError(f"{path}: stage {stage!r} lists {declared[stage].get('tensors')} tensors, "
                                  f"the file holds {len(found)}")
    if isinstance(stages, str):
        stages = (stages,)
    wanted = list(declared) if stages is None else [s for s in stages if s in declared]
    tensors = _load_tensors(path, [n for s in wanted for n in by_stage[s]], map_location)
    loaded = {s: StageState(state_dict={n[len(s) + 1:]: tensors[n] for n in by_stage[s]},
                            config=declared[s].get("config", {}), info=declared[s].get("info", {}))
              for s in wanted}
    meta = {k: v for k, v in document.items() if k not in ("format", "stages")}
    return Checkpoint(path=path, meta=meta, stages=loaded, available=tuple(declared), format=document["format"])


def merge_checkpoints(paths: Iterable[str | os.PathLike], out: str | os.PathLike, *,
                      take: Iterable[tuple[str, str | os.PathLike]] | Mapping[str, str | os.PathLike] = ()
                      ) -> Path:
    """Write one checkpoint holding the stages of all ``paths`` (a later file's stage replaces an earlier
    one's), then each ``take`` stage (``(stage, file)`` pairs or a stage -> file mapping; a stage of
    :data:`KNOWN_STAGES`, at most once each) from its file whatever the order. The meta is the last of
    ``paths``' (the last ``take`` file's when ``paths`` is empty), except that taking ``fusion`` takes its
    file's meta: the preset configuration records the fusion field's views (2 or 4). ``provenance`` gains
    ``merged_from`` (each input -> the stages it holds), ``stage_sources`` (each stage -> the input it came
    from) and ``merged_by`` (the git revision of the code that merged; ``git`` stays the meta file's).
    Every file must be of the same preset; ``out`` must not be one of the inputs (never modified)."""
    paths = [Path(p) for p in paths]
    take = _take_pairs(take)
    out = Path(out)
    if not paths and not take:
        raise ValueError("merge needs at least one checkpoint (an input or a --take)")
    if any(out.resolve() == p.resolve() for p in [*paths, *take.values()] if p.exists()):
        raise ValueError(f"the merged checkpoint {out} must not be one of its inputs")
    loaded = [load_checkpoint(p) for p in paths]
    taken = {stage: load_checkpoint(p, stages=(stage,)) for stage, p in take.items()}
    for stage, c in taken.items():
        if stage not in c.available:
            raise CheckpointError(f"--take {stage}={c.path}: the file has no {stage} stage (it has: "
                                  f"{', '.join(c.available) or 'nothing'})")
    everything = [*loaded, *taken.values()]
    presets = {c.meta.get("preset") for c in everything}
    if len(presets) != 1:
        found = ", ".join(f"{c.path}: {c.meta.get('preset')}" for c in everything)
        raise CheckpointError(f"the checkpoints are of different presets ({found}); merge checkpoints of one preset")
    stages: dict[str, StageState] = {}
    sources: dict[str, str] = {}
    for c in everything:
        stages.update(c.stages)
        sources.update({s: str(c.path) for s in c.stages})
    meta_from = taken.get("fusion") or (loaded or everything)[-1]
    meta = json.loads(json.dumps(meta_from.meta))
    prov = meta.setdefault("provenance", {})
    prov["merged_from"] = {str(c.path): sorted(c.available) for c in everything}
    prov["stage_sources"] = {s: sources[s] for s in stages}
    prov["merged_by"] = git_revision()
    prov.pop("created", None)
    return save_checkpoint(out, stages=stages, meta=meta)


def _take_pairs(take: Iterable[tuple[str, str | os.PathLike]] | Mapping[str, str | os.PathLike]
                ) -> dict[str, Path]:
    """``merge_checkpoints``' ``take`` as stage -> file, each stage known and taken once."""
    pairs = list(take.items()) if isinstance(take, Mapping) else list(take)
    chosen: dict[str, Path] = {}
    for stage, path in pairs:
        if stage not in KNOWN_STAGES:
            raise ValueError(f"--take {stage}={path}: unknown stage {stage!r}; choose from {', '.join(KNOWN_STAGES)}")
        if stage in chosen:
            raise ValueError(f"--take {stage}: the stage is taken twice ({chosen[stage]} and {path}); take it once")
        chosen[stage] = Path(path)
    return chosen


@dataclass(frozen=True)
class LoadReport:
    """What :func:`load_into` left out (only ever non-empty with ``strict=False``)."""

    missing: tuple[str, ...]
    """Module keys the stage did not provide (they keep the module's values)."""
    unexpected: tuple[str, ...]
    """Stage keys the module does not have (ignored)."""


def _fit_problems(expected: Mapping[str, torch.Tensor], given: Mapping[str, torch.Tensor], *, strict: bool,
                  built: str = "module", shown: int = 10) -> list[str]:
    """What keeps ``given`` from loading into a module whose state dict is ``expected`` (shapes only)."""
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    mismatched = [f"{k}: stored {tuple(given[k].shape)}, {built} {tuple(expected[k].shape)}"
                  for k in expected if k in given and given[k].shape != expected[k].shape]
    problems = [(f"shape mismatches ({len(mismatched)})", mismatched)]
    if strict:
        problems += [(f"missing keys ({len(missing)})", missing), (f"unexpected keys ({len(unexpected)})", unexpected)]
    return [f"{title}: {', '.join(keys[:shown])}{', ...' if len(keys) > shown else ''}" for title, keys in problems
            if keys]


def load_into(module: nn.Module, stage: StageState | Mapping[str, torch.Tensor], *, strict: bool = True,
              name: str = "stage") -> LoadReport:
    """Copy a stage's tensors into ``module`` (onto its parameters' device and dtype). Shape mismatches
    always raise :class:`CheckpointError`; missing or unexpected keys raise when ``strict``. The message
    names the offending keys (the first 10 of each kind), mismatches with both shapes."""
    given = stage.state_dict if isinstance(stage, StageState) else stage
    expected = module.state_dict()
    if problems := _fit_problems(expected, given, strict=strict):
        raise CheckpointError(f"{name} does not match {type(module).__name__}: " + "; ".join(problems))
    module.load_state_dict({k: v for k, v in given.items() if k in expected}, strict=False)
    return LoadReport(missing=tuple(k for k in expected if k not in given),
                      unexpected=tuple(k for k in given if k not in expected))


MAX_UNSTORED_VALUES = 1 << 26
"""Values (parameters and buffers) a module built from a checkpoint may hold beyond the tensors the file
stores (256 MiB of float32: buffers recomputed at construction); more means the config asks for memory the
file does not justify."""


def build_checked(factory: Callable[[], M], stage: StageState, *, name: str) -> M:
    """``factory()`` (the module a stage's recorded config describes) with the stage's tensors loaded, built
    for real only once it is known to fit them: it is first built on the meta device (nothing allocated),
    and every state-dict shape and the total size it implies are compared with the stored tensors. So a
    checkpoint whose config sizes the networks beyond its tensors (an edited or damaged file) is refused
    before it can ask for memory. Config values the module rejects become :class:`CheckpointError` too."""
    try:
        with torch.device("meta"):
            probe = factory()
    except (TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{name}: its recorded config is invalid ({e}); the file is damaged or was edited")
    stored = sum(t.numel() for t in stage.state_dict.values())
    implied = sum(t.numel() for t in probe.parameters()) + sum(t.numel() for t in probe.buffers())
    problems = _fit_problems(probe.state_dict(), stage.state_dict, strict=True, built="config implies",
                             shown=2)
    if not problems and implied > stored + MAX_UNSTORED_VALUES:
        problems = [f"the config implies {implied:,} values, the file stores {stored:,}"]
    if problems:
        raise CheckpointError(f"{name}: its recorded config does not fit its tensors (the file is damaged or was "
                              f"edited; nothing was allocated): " + "; ".join(problems))
    module = factory()
    load_into(module, stage, name=name)
    return module


# ---------------------------------------------------------------------------------- training state
def capture_rng(*, numpy_generators: Mapping[str, np.random.Generator] | None = None) -> dict[str, Any]:
    """Every random state a resumed run needs: torch's CPU generator, each CUDA device's (when CUDA is
    available), python's ``random``, numpy's legacy global generator and the named ``numpy_generators``."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy_global": _plain(np.random.get_state()),
        "numpy": {name: _plain(g.bit_generator.state) for name, g in (numpy_generators or {}).items()},
    }
    if torch.cuda.is_available():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def _plain(value: Any) -> Any:
    """numpy arrays and scalars inside an RNG state -> python lists and numbers (the state setters take them)."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    if isinstance(value, (tuple, list)):
        return type(value)(_plain(v) for v in value)
    return {k: _plain(v) for k, v in value.items()} if isinstance(value, dict) else value


def restore_rng(state: Mapping[str, Any], *,
                numpy_generators: Mapping[str, np.random.Generator] | None = None) -> None:
    """Put back what :func:`capture_rng` captured. ``numpy_generators`` must carry the same names; CUDA
    states need at least as many devices as were saved (drop ``state["torch_cuda"]`` to resume inexactly)."""
    given = dict(numpy_generators or {})
    saved = state.get("numpy", {})
    if set(saved) != set(given):
        raise ValueError(f"the RNG state holds numpy generators {sorted(saved)}, "
                         f"numpy_generators has {sorted(given)}")
    cuda = state.get("torch_cuda", [])
    available = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if len(cuda) > available:
        raise ValueError(f"the RNG state holds {len(cuda)} CUDA generators, this process sees {available} devices")
    torch.set_rng_state(state["torch"].cpu())
    for i, s in enumerate(cuda):
        torch.cuda.set_rng_state(s.cpu(), device=i)
    random.setstate(state["python"])
    kind, keys, *rest = state["numpy_global"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), *rest))
    for name, generator in given.items():
        generator.bit_generator.state = saved[name]


@dataclass(frozen=True, eq=False)
class TrainingState:
    """What :func:`save_training_state` wrote, ready for ``load_state_dict`` / :func:`restore_rng`."""

    path: Path
    """The file read."""
    step: int
    """Optimisation steps done."""
    optimizers: dict[str, dict[str, Any]]
    """Optimiser state dicts by name."""
    schedulers: dict[str, dict[str, Any]]
    """Learning-rate scheduler state dicts by name."""
    models: dict[str, dict[str, torch.Tensor]]
    """Module state dicts by name: the weights the optimiser state belongs to."""
    rng: dict[str, Any] | None
    """:func:`capture_rng`'s output, or None."""
    extra: dict[str, Any]
    """Anything else saved (data-loader epoch and position, best metric...)."""


def _state_dicts(objects: Mapping[str, Any] | None) -> dict[str, Any]:
    return {name: dict(o.state_dict()) if hasattr(o, "state_dict") else o for name, o in (objects or {}).items()}


def training_state_path(checkpoint_path: str | os.PathLike) -> Path:
    """Where the training state of ``checkpoint_path`` lives: ``run/initial.safetensors`` ->
    ``run/initial.training.safetensors``."""
    p = Path(checkpoint_path)
    return p.with_name(f"{p.stem}.training{p.suffix or '.safetensors'}")


def save_training_state(path: str | os.PathLike, *, step: int, optimizers: Mapping[str, Any],
                        schedulers: Mapping[str, Any] | None = None, models: Mapping[str, Any] | None = None,
                        rng: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None) -> Path:
    """Write a resumable training state atomically. ``optimizers``, ``schedulers`` and ``models`` map names
    to objects with ``state_dict()`` or to state dicts. Pass ``models`` too: the checkpoint and this file
    are two writes, and a kill between them must not pair weights and optimiser moments of different steps."""
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step must be a non-negative int, got {step!r}")
    value = {"step": step, "optimizers": _state_dicts(optimizers),
             "schedulers": _state_dicts(schedulers), "models": _state_dicts(models),
             "rng": None if rng is None else dict(rng), "extra": dict(extra or {})}
    tensors, skeleton = flatten_state(value)
    document = {"format": f"{TRAINING_STATE_FORMAT}/{FORMAT_VERSION}", "step": step, "created": _now(),
                "skeleton": skeleton}
    return _save(path, tensors, document)


def load_training_state(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> TrainingState:
    """Read :func:`save_training_state`'s file. Keep ``map_location="cpu"``: ``Optimizer.load_state_dict``
    moves moments to the parameters' device itself, and RNG states must be CPU tensors."""
    path = Path(path)
    document, names = _read_document(path, TRAINING_STATE_FORMAT)
    value = unflatten_state(_load_tensors(path, names, map_location), document.get("skeleton"))
    keys = ("step", "optimizers", "schedulers", "models", "rng", "extra")
    if not isinstance(value, dict) or set(value) != set(keys):
        raise CheckpointError(f"{path}: the training state does not hold {keys}")
    return TrainingState(path=path, **value)
