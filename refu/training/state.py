"""Resume bookkeeping every trainer shares: refuse what a resume cannot honour, and say so in one line.

- **Settings.** A run saves the settings that decide its results (preset, architecture, recipe, seed, loss
  switches...: a frozen settings record per trainer) in its training state; :func:`check_settings` compares
  them with the resumed run's field by field and refuses a mismatch, naming each difference (saved vs now)
  and the way out (the saved flags, ``--force-resume``, or a new ``--out``); settings saved before the
  architecture/recipe split are brought to today's layout first (:func:`upgrade_settings`).
- **State.** :func:`restore_state` loads weights, optimisers, RNG states and named generators, turning a
  damaged or mismatched part into a :class:`~refu.checkpoint.CheckpointError` that names the file and the
  part, and refuses non-finite weights.
- **Divergence.** :func:`require_finite_terms` / :func:`require_finite_weights` stop training at the first
  non-finite loss or weight (:class:`NonFiniteError`) before it is saved, so the last checkpoint stays good.
- **Log.** :func:`start_log` opens ``log.csv``: new with its header, or on resume cut back to the resumed
  step (rows logged after the last save would otherwise appear twice).
- **Temporaries.** :func:`remove_orphan_temporaries` deletes the temporary files of killed processes
  (:func:`~refu.checkpoint.atomic_write`'s ``.<name>.<pid>.<hex>.tmp``, the refine cache's
  ``<name>.tmp<pid>``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import re
from collections.abc import Collection, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from refu.checkpoint import CheckpointError, TrainingState, atomic_write, load_into, restore_rng
from refu.configs import LEGACY_TRAINING_KEYS

SETTINGS_KEY = "settings"
"""Key of the run's settings in ``TrainingState.extra``."""
_SHOWN = 6  # differences listed in a refusal


class NonFiniteError(ValueError):
    """A loss or a weight became NaN or infinite: training stops before saving it."""


# ----------------------------------------------------------------------------------- settings
def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    if isinstance(value, tuple):
        value = list(value)
    return {prefix[:-1]: value}


_CONFIG_OF_PRESET = ("preset_config.", "recipe.")  # decided by the preset's name


def settings_differences(saved: Any, now: Any, *, ignore: Collection[str] = ()) -> list[str]:
    """``"key: saved X, now Y"`` for every setting that differs, field by field (``saved`` and ``now`` are
    settings records or their saved dicts; nested keys dotted), except the dotted keys of ``ignore``; a
    differing ``preset`` name hides the differences of the architecture and the recipe it names
    (``preset_config.*``, ``recipe.*``)."""
    a, b = _flat(_to_plain(saved)), _flat(_to_plain(now))
    keys = [k for k in dict.fromkeys([*a, *b]) if a.get(k, "<unset>") != b.get(k, "<unset>") and k not in ignore]
    if "preset" in keys:
        keys = [k for k in keys if not k.startswith(_CONFIG_OF_PRESET)]
    return [f"{k}: saved {a.get(k, '<unset>')!r}, now {b.get(k, '<unset>')!r}" for k in keys]


def _to_plain(value: Any) -> Any:
    """Settings as JSON would give them back (records as dicts, tuples as lists, paths as strings)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    if isinstance(value, os.PathLike):
        return str(value)
    return value


def plain_settings(settings: Any) -> dict[str, Any]:
    """``settings`` (a settings record or a mapping) in the form they are saved in: records as dicts,
    tuples as lists, paths as strings."""
    return _to_plain(settings)


def upgrade_settings(saved: Mapping[str, Any], now: Any, *, legacy_recipe: str) -> dict[str, Any]:
    """Settings saved before the architecture/recipe split (issue 18) in today's layout, so an older run
    resumes when nothing that decides it changed. Those settings held the whole preset as ``preset_config``,
    every stage's training numbers included (``initial``, ``fusion``, ``refine_training``), or (the body
    stage) the numbers alone as ``training``. ``legacy_recipe`` is where this stage's were (``initial``,
    ``fusion``, ``refine_training`` inside ``preset_config``, or the top-level ``training``): they become
    ``recipe``; the other stages' are dropped (they never decided this stage's results). What those settings
    did not record is taken as ``now``'s: the body estimator's architecture (``preset_config.body``, or the
    whole ``preset_config`` of a body run) and the body recipe's ``iterations`` (left out then, as
    ``--steps`` extends a run). Settings already in today's layout (with ``recipe``) come back as they are."""
    saved, now = _to_plain(saved), _to_plain(now)
    if "recipe" in saved:
        return saved
    config = saved.get("preset_config")
    if legacy_recipe == "training":
        recipe = saved.pop("training", None)
        if isinstance(recipe, Mapping) and "iterations" in now.get("recipe", {}):
            recipe = {**recipe, "iterations": now["recipe"]["iterations"]}
    elif isinstance(config, Mapping):
        recipe = config.get(legacy_recipe)
    else:
        recipe = None
    if isinstance(config, Mapping):
        config = {k: v for k, v in config.items() if k not in LEGACY_TRAINING_KEYS}
        if "body" in now.get("preset_config", {}):
            config.setdefault("body", now["preset_config"]["body"])
    elif "preset_config" in now:
        config = now["preset_config"]
    upgraded = {**saved, "preset_config": config}
    if recipe is not None:
        upgraded["recipe"] = recipe
    return upgraded


def fill_added_settings(saved: Mapping[str, Any], added: Iterable[tuple[str, Any]]) -> dict[str, Any]:
    """``saved`` (a plain settings dict) with each dotted key of ``added`` that it lacks set to its value:
    settings a record gained after older runs were saved, with the value those runs trained with (a
    settings record lists them as its class attribute ``ADDED_SINCE``). A key whose parent is missing too
    is left alone (that older layout is :func:`upgrade_settings`' business)."""
    out = _to_plain(saved)
    for key, value in added:
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf not in node:
            node[leaf] = _to_plain(value)
    return out


def check_settings(state: TrainingState, now: Any, *, force: bool, legacy_recipe: str | None = None) -> list[str]:
    """Compare the saved run's settings with ``now`` (a settings record), field by field; settings of an
    older layout are first brought to today's (:func:`upgrade_settings`, when ``legacy_recipe`` says where
    their training numbers were), and fields the record gained since take their older value
    (:func:`fill_added_settings`); the record's ``NOT_COMPARED`` keys (dotted) are left out. A mismatch raises
    :class:`CheckpointError` (which settings differ, how to override) unless ``force``; returns the differences
    (empty when they agree or the state predates saved settings)."""
    saved = state.extra.get(SETTINGS_KEY)
    if not isinstance(saved, Mapping):
        return []
    if legacy_recipe is not None:
        saved = upgrade_settings(saved, now, legacy_recipe=legacy_recipe)
    saved = fill_added_settings(saved, getattr(now, "ADDED_SINCE", ()))
    differences = settings_differences(saved, now, ignore=getattr(now, "NOT_COMPARED", ()))
    if differences and not force:
        shown = "; ".join(differences[:_SHOWN]) + (f"; and {len(differences) - _SHOWN} more"
                                                     if len(differences) > _SHOWN else "")
        raise CheckpointError(f"--resume: {state.path.parent} was started with other settings ({shown}); resume with "
                              "the saved settings, pass --force-resume to continue with the new ones, or choose a "
                              "new --out")
    return differences


# -------------------------------------------------------------------------------------- state
def restore_state(state: TrainingState, *, models: Mapping[str, nn.Module],
                  optimizers: Mapping[str, torch.optim.Optimizer],
                  generators: Mapping[str, torch.Generator] | None = None,
                  fallbacks: Mapping[str, str] | None = None) -> None:
    """Load ``state`` into ``models`` and ``optimizers`` (by name), put back the RNG states and the named
    torch ``generators`` (``state.extra[name]``). ``fallbacks`` maps a model missing from an older state to
    the saved model that starts it. Every damaged, missing or mismatched part, and non-finite weights, is a
    :class:`CheckpointError` naming the file and the part."""
    where = state.path
    fallbacks = dict(fallbacks or {})
    for name, module in models.items():
        saved = state.models.get(name, state.models.get(fallbacks.get(name, ""), None))
        if not isinstance(saved, Mapping):
            raise CheckpointError(f"{where}: the training state holds no weights for {name!r}; start a new --out")
        if bad := _non_finite(saved.items()):
            raise CheckpointError(f"{where}: the saved {name} weights are not finite ({', '.join(bad[:3])}): the run "
                                  "diverged before that save; start a new --out (or resume from a copy of an "
                                  "earlier save)")
        load_into(module, saved, name=f"{where} {name} weights")
    for name, optimizer in optimizers.items():
        try:
            optimizer.load_state_dict(state.optimizers[name])
        except (KeyError, ValueError, TypeError, RuntimeError, IndexError) as e:
            raise CheckpointError(f"{where}: the {name} optimiser state is damaged or of another model "
                                  f"({type(e).__name__}: {e}); start a new --out") from e
    try:
        if state.rng is None:
            raise KeyError("no RNG state saved")
        restore_rng(state.rng)
        for name, generator in (generators or {}).items():
            generator.set_state(state.extra[name])
    except (KeyError, ValueError, TypeError, RuntimeError, IndexError, AttributeError) as e:
        raise CheckpointError(f"{where}: the saved random-number state is damaged ({type(e).__name__}: {e}); "
                              "the run cannot continue exactly, start a new --out") from e


def extra_int(state: TrainingState, key: str) -> int:
    """``state.extra[key]`` as a non-negative int (the data position); a CheckpointError when damaged."""
    value = state.extra.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise CheckpointError(f"{state.path}: the saved {key!r} is damaged ({value!r}); start a new --out")
    return value


def _non_finite(tensors: Iterable[tuple[str, Any]]) -> list[str]:
    return [name for name, t in tensors
            if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all())]


# --------------------------------------------------------------------------------- divergence
def require_finite_terms(terms: Mapping[str, float], step: int) -> None:
    """Raise :class:`NonFiniteError` when a loss term of step ``step`` is NaN or infinite."""
    bad = [f"{k} = {v}" for k, v in terms.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise NonFiniteError(f"training diverged at step {step}: {', '.join(bad[:4])}; stopped before saving it, "
                             "the last checkpoint is intact: lower the learning rate and start a new --out")


def require_finite_weights(modules: Mapping[str, nn.Module], step: int) -> None:
    """Raise :class:`NonFiniteError` when a parameter or buffer of ``modules`` is NaN or infinite (checked
    before a save, so the last checkpoint on disk stays usable)."""
    for name, module in modules.items():
        if bad := _non_finite(module.state_dict().items()):
            raise NonFiniteError(f"training diverged at step {step}: the {name} weights are not finite "
                                 f"({', '.join(bad[:3])}); stopped before saving them, the last checkpoint is "
                                 "intact: lower the learning rate and start a new --out")


# ---------------------------------------------------------------------------------------- log
def start_log(path: Path, fields: Sequence[str], *, resume: bool, step: int) -> float:
    """Make ``log.csv``: a new file holding the header, or (``resume``) the existing one cut back to the
    rows of steps up to ``step``, the step the run resumes from (atomically rewritten). Returns the training
    seconds the last kept row records (its ``seconds`` column; 0.0 for a new log or one without such a row),
    from which a resumed run goes on counting, so the column adds up the sessions of a run split into pieces
    (the time between that row and the checkpoint resumed from is not counted)."""
    rows: list[list[str]] = []
    if resume and path.is_file():
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r]
        rows = rows[:1] + [r for r in rows[1:] if _step_of(r) is not None and _step_of(r) <= step]
        if rows and rows[0] != list(fields) and list(fields)[:len(rows[0])] == rows[0]:
            rows[0] = list(fields)  # a run logged before columns were appended: its rows leave them empty
    if not rows:
        rows = [list(fields)]
    text = io.StringIO()
    csv.writer(text).writerows(rows)
    atomic_write(path, lambda tmp: tmp.write_text(text.getvalue()))
    return _seconds_of(rows[-1], rows[0]) if len(rows) > 1 else 0.0


def _seconds_of(row: list[str], header: list[str]) -> float:
    """The finite, non-negative ``seconds`` value of a log row, else 0.0."""
    try:
        value = float(row[header.index("seconds")])
    except (ValueError, IndexError):
        return 0.0
    return value if math.isfinite(value) and value >= 0 else 0.0


def _step_of(row: list[str]) -> int | None:
    try:
        return int(row[0])
    except (ValueError, IndexError):
        return None


# -------------------------------------------------------------------------------- temporaries
_ORPHANS = (re.compile(r"^\..+\.(\d+)\.[0-9a-f]{8}\.tmp$"), re.compile(r"^.+\.tmp(\d+)$"))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def remove_orphan_temporaries(*folders: Path) -> list[Path]:
    """Delete the temporary files in ``folders`` (not recursive) whose writing process no longer runs;
    returns them."""
    removed = []
    for folder in folders:
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            for pattern in _ORPHANS:
                m = pattern.match(p.name)
                if m and p.is_file() and int(m.group(1)) != os.getpid() and not _alive(int(m.group(1))):
                    p.unlink(missing_ok=True)
                    removed.append(p)
                    break
    return removed
