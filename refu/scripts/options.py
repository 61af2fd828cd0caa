"""Command-line options generated from a config dataclass (as nerfstudio does with tyro): one
``--kebab-case`` option per field, typed from its annotation, defaulting to the field's default, helped by
the field's one-line docstring; :func:`options_from` turns the parsed namespace back into the fields.

Types: ``int``, ``float``, ``str``, ``Path``, ``X | None`` (as ``X``), ``Literal[...]`` (choices),
``tuple[X, ...]`` (a repeatable option), and ``bool`` (``--name`` when the default is False,
``--no-name`` when it is True)."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import textwrap
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

_SCALARS = (int, float, str, Path)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass ``cls`` (whitespace folded to single spaces)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _plain(text: str) -> str:
    """A docstring line without its reST markup (for ``--help``)."""
    return re.sub(r":\w+:`~?([^`]+)`", r"\1", text).replace("``", "")


def _unwrap_optional(hint: Any) -> Any:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _field_kwargs(hint: Any, default: Any) -> dict[str, Any]:
    """argparse keyword arguments for a field of type ``hint`` with ``default``."""
    hint = _unwrap_optional(hint)
    if hint is bool:
        return {"action": "store_false" if default else "store_true"}
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        return {"choices": choices, "type": type(choices[0])}
    if typing.get_origin(hint) is tuple:
        item = typing.get_args(hint)[0]
        if item in _SCALARS:
            return {"action": "append", "type": item}
    if hint in _SCALARS:
        return {"type": hint}
    raise TypeError(f"no command-line option for a field of type {hint!r}")


def add_options(parser: argparse.ArgumentParser, cls: type, names: Iterable[str], *,
                flags: Mapping[str, str] | None = None, defaults: Mapping[str, Any] | None = None,
                metavars: Mapping[str, str] | None = None, dest_prefix: str = "") -> None:
    """Add an option for each field ``names`` of dataclass ``cls``. ``flags`` renames a field's option
    (``{"init_from": "--from"}``), ``defaults`` replaces a field's default on the command line (a field
    without a default is a required option), ``metavars`` names a value. ``dest_prefix`` keeps the fields apart
    in the namespace from another class's of the same name (give :func:`options_from` the same)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    docs = field_docs(cls)
    flags, defaults, metavars = dict(flags or {}), dict(defaults or {}), dict(metavars or {})
    for name in names:
        f = fields[name]
        default = defaults.get(name, f.default)
        kwargs = _field_kwargs(hints[name], default)
        flag = flags.get(name, "--" + name.replace("_", "-"))
        if kwargs.get("action") == "store_false" and name not in flags:
            flag = "--no-" + name.replace("_", "-")
        if default is dataclasses.MISSING:
            kwargs["required"] = True
        else:
            kwargs["default"] = None if kwargs.get("action") == "append" else default
        if name in metavars:
            kwargs["metavar"] = metavars[name]
        elif dest_prefix and kwargs.get("action") not in ("store_true", "store_false"):
            kwargs["metavar"] = name.upper()
        help_text = _plain(docs.get(name, ""))
        if kwargs.get("action") not in ("store_true", "store_false") and default not in (dataclasses.MISSING, None):
            help_text += f" (default: {default})"
        parser.add_argument(flag, dest=dest_prefix + name, help=help_text.replace("%", "%%"), **kwargs)


def options_from(args: argparse.Namespace, cls: type, names: Iterable[str], *,
                 dest_prefix: str = "") -> dict[str, Any]:
    """The values of fields ``names`` of ``cls`` from ``args`` (repeated options as tuples; a repeatable
    option not given takes the field's default), added with ``dest_prefix``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for name in names:
        value = getattr(args, dest_prefix + name)
        if isinstance(value, list):
            value = tuple(value)
        elif value is None and typing.get_origin(_unwrap_optional(typing.get_type_hints(cls)[name])) is tuple:
            value = fields[name].default
        out[name] = value
    return out
