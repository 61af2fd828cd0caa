"""Generic serialisation machinery under refu's checkpoints: frozen config dataclasses to and from JSON
(:func:`config_to_dict` / :func:`config_from_dict`, following the type hints: nested dataclasses, tuples,
Literals, unions), nested Python values split into named tensors and a tagged JSON skeleton and back
(:func:`flatten_state` / :func:`unflatten_state`, never pickled), crash-safe file replacement
(:func:`atomic_write`: temporary file beside the target, fsync, ``os.replace``) and the safetensors header
checks that name a wrong or damaged file (not safetensors, a pickle, truncated) before safetensors reads
it. :mod:`refu.checkpoint` builds the checkpoint and training-state formats on these and re-exports them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import secrets
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

import torch

_MAX_EXACT_INT = 2**53  # larger ints go to JSON as strings: other JSON readers hold numbers as doubles
_MAX_HEADER = 100_000_000  # safetensors' own limit on the header length
T = TypeVar("T")


class CheckpointError(ValueError):
    """A file that is not what was asked for, or whose content does not fit; the message names the file."""


# --------------------------------------------------------------------------------------- configs
def config_to_dict(config: Any) -> dict[str, Any]:
    """A (nested, frozen) config dataclass -> a JSON-ready dict: tuples become lists, nested dataclasses
    dicts; fields with ``init=False`` are left out (they are derived)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"config must be a dataclass instance, got {type(config).__name__}")
    return _to_json(config, type(config).__name__)


def _to_json(value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_json(getattr(value, f.name), f"{where}.{f.name}")
                for f in dataclasses.fields(value) if f.init}
    if isinstance(value, (tuple, list)):
        return [_to_json(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"{where}: JSON objects need string keys, got {[type(k).__name__ for k in value]}")
        return {k: _to_json(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{where}: {value} is not representable in strict JSON")
        return float(value)
    if value is None or isinstance(value, (bool, int, str)):
        return value
    raise TypeError(f"{where}: a {type(value).__name__} is not JSON-serialisable "
                    "(use numbers, strings, None, lists/tuples, string-keyed dicts and dataclasses)")


def config_from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    """Rebuild the dataclass ``cls`` (nested dataclasses, tuples, Literals, unions) from
    :func:`config_to_dict`'s output, following ``cls``'s type hints. Missing keys take the field's
    default; an unknown key, a value of the wrong type or a value outside a Literal raises ValueError
    naming the key path and the class."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"cls must be a dataclass type, got {cls!r}")
    return _build(cls, data, cls.__name__)


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected a mapping of {cls.__name__}'s fields, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ValueError(f"{where}: unknown key{'s' * (len(unknown) > 1)} {', '.join(map(repr, unknown))} for "
                         f"{cls.__name__} (its fields: {', '.join(fields)})")
    required = [n for n, f in fields.items() if n not in data
                and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if required:
        raise ValueError(f"{where}: missing key {required[0]!r} for {cls.__name__}, which has no default")
    kwargs = {name: _from_json(hints[name], data[name], f"{where}.{name}") for name in fields if name in data}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {cls.__name__} rejected the stored values: {e}") from e


def _from_json(hint: Any, value: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
        raise ValueError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _from_json(option, value, where)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(f"{where}: {value!r} fits none of {hint}: " + "; ".join(errors))
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    if hint in (tuple, list) or origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis) and len(args) != len(value):
            raise ValueError(f"{where}: expected {len(args)} entries, got {len(value)}")
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            item_hints = [args[0]] * len(value)
        else:
            item_hints = list(args) or [Any] * len(value)
        items = [_from_json(h, v, f"{where}[{i}]") for i, (h, v) in enumerate(zip(item_hints, value))]
        return tuple(items) if (origin or hint) is tuple else items
    if hint is dict or origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ValueError(f"{where}: expected a mapping, got {value!r}")
        value_hint = args[1] if args else Any
        return {k: _from_json(value_hint, v, f"{where}[{k!r}]") for k, v in value.items()}
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint in (bool, int, str, type(None)):
        if type(value) is hint or (hint is type(None) and value is None):
            return value
        raise ValueError(f"{where}: expected {hint.__name__}, got {value!r}")
    raise TypeError(f"{where}: cannot rebuild a {hint} from JSON")


# --------------------------------------------------------------------------- nested state <-> tensors
def flatten_state(obj: Any) -> tuple[dict[str, torch.Tensor], Any]:
    """Split a nested value (dict/list/tuple/int/float/bool/None/str/torch.Tensor) into named tensors and
    a JSON skeleton. Every dict and tuple in the skeleton is a one-key tagged object (``{"dict": ...}``,
    ``{"items": [[key, value], ...]}`` for non-string keys, ``{"tuple": [...]}``, ``{"tensor": name}``,
    ``{"int": "digits"}`` for ints beyond 2^53, ``{"float": "inf"}``), so types and key types survive.
    Tensor names are the key paths joined by dots. Tuple subclasses (named tuples) come back as tuples."""
    tensors: dict[str, torch.Tensor] = {}
    return tensors, _flatten(obj, "", tensors)


def _flatten(obj: Any, path: str, tensors: dict[str, torch.Tensor]) -> Any:
    def child(key: Any) -> str:
        return f"{path}.{key}" if path else str(key)

    if isinstance(obj, torch.Tensor):
        if obj.layout != torch.strided:
            raise TypeError(f"{path or 'state'}: only dense tensors can be saved, got layout {obj.layout}")
        base = name = path or "state"
        n = 1
        while name in tensors:  # keys holding dots can make two paths join to one name
            name, n = f"{base}#{n}", n + 1
        tensors[name] = obj.detach()
        return {"tensor": name}
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj) if abs(obj) <= _MAX_EXACT_INT else {"int": str(int(obj))}
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else {"float": repr(float(obj))}
    if isinstance(obj, tuple):
        return {"tuple": [_flatten(v, child(i), tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_flatten(v, child(i), tensors) for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        if all(isinstance(k, str) for k in obj):
            return {"dict": {k: _flatten(v, child(k), tensors) for k, v in obj.items()}}
        items = []
        for k, v in obj.items():
            key_tensors: dict[str, torch.Tensor] = {}
            key = _flatten(k, child(k), key_tensors)
            if key_tensors:
                raise TypeError(f"{child(k)}: tensors cannot be dict keys")
            items.append([key, _flatten(v, child(k), tensors)])
        return {"items": items}
    raise TypeError(f"{path or 'state'}: cannot save a {type(obj).__name__} "
                    "(state holds dict/list/tuple/int/float/bool/None/str/torch.Tensor)")


def unflatten_state(tensors: Mapping[str, torch.Tensor], skeleton: Any) -> Any:
    """Inverse of :func:`flatten_state`; every tensor must be used exactly as the skeleton names it."""
    used: set[str] = set()
    value = _unflatten(skeleton, tensors, "state", used)
    if unused := sorted(set(tensors) - used):
        raise CheckpointError(f"{len(unused)} tensors are not in the skeleton, e.g. {unused[:3]}")
    return value


def _unflatten(node: Any, tensors: Mapping[str, torch.Tensor], where: str, used: set[str]) -> Any:
    if node is None or isinstance(node, (bool, int, float, str)):
        return node
    if isinstance(node, list):
        return [_unflatten(v, tensors, f"{where}[{i}]", used) for i, v in enumerate(node)]
    if isinstance(node, dict) and len(node) == 1:
        ((tag, body),) = node.items()
        if tag == "tensor" and isinstance(body, str):
            if body not in tensors:
                raise CheckpointError(f"{where}: tensor {body!r} is missing from the file")
            used.add(body)
            return tensors[body]
        if tag == "tuple" and isinstance(body, list):
            return tuple(_unflatten(v, tensors, f"{where}[{i}]", used) for i, v in enumerate(body))
        if tag == "dict" and isinstance(body, dict):
            return {k: _unflatten(v, tensors, f"{where}.{k}", used) for k, v in body.items()}
        if tag == "items" and isinstance(body, list):
            return {_unflatten(k, tensors, where, used): _unflatten(v, tensors, f"{where}.{k}", used)
                    for k, v in body}
        if tag in ("int", "float") and isinstance(body, str):
            return int(body) if tag == "int" else float(body)
    raise CheckpointError(f"{where}: unrecognised skeleton node {str(node)[:80]!r}")


# ----------------------------------------------------------------------------------- atomic files
def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Run ``write(tmp)`` on a fresh temporary file beside ``path``, fsync it, then ``os.replace`` it onto
    ``path`` (and fsync the directory). Until then ``path`` keeps its previous content; if ``write`` raises,
    the temporary file is removed. A process killed mid-write leaves a ``.<name>.*.tmp`` file behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))  # mode honours the umask
    try:
        write(tmp)
        _fsync(tmp, os.O_RDWR)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        _fsync(path.parent, os.O_RDONLY)  # makes the rename itself durable; not possible on every platform
    except OSError:
        pass
    return path


def _fsync(path: Path, flags: int) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- safetensors headers
def _read_header(path: Path) -> dict[str, Any]:
    """The safetensors header of ``path`` as a dict, checked against the file's length."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else -1
        start = f.read(min(max(n, 0), 64))
    if not (0 < n <= _MAX_HEADER and (start.startswith(b"{") or (start == b"" and size == 8))):
        if head[:4] == b"PK\x03\x04" or head[:1] == b"\x80":
            raise CheckpointError(f"{path} is not a safetensors file: it looks like a torch.save/pickle file, "
                                  "which refu never loads")
        raise CheckpointError(f"{path} is not a safetensors file ({size} bytes, no safetensors header)")
    if 8 + n > size:
        raise CheckpointError(f"{path} is truncated: its header alone needs {8 + n} bytes, the file has {size}")
    try:
        with open(path, "rb") as f:
            f.seek(8)
            header = json.loads(f.read(n))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} is not a safetensors file (its header is not JSON: {e})") from e
    if not isinstance(header, dict):
        raise CheckpointError(f"{path} is not a safetensors file (its header is not a JSON object)")
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__" and isinstance(v, dict)
            and isinstance(v.get("data_offsets"), list) and len(v["data_offsets"]) == 2
            and isinstance(v["data_offsets"][1], int)]
    expected = 8 + n + max(ends, default=0)
    if size < expected:
        raise CheckpointError(f"{path} is truncated: its header describes {expected} bytes, the file has {size} "
                              "(an interrupted copy or download?)")
    return header
