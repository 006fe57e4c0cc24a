"""Typed dataclass configs without a CLI dependency: json coercion, ``--a.b VALUE`` overrides, field docstrings.

Supports the field shapes the recipe configs use: ``bool``, ``int``, ``float``, ``str``, ``X | None``,
``Literal[...]``, ``tuple[X, ...]`` / fixed-length tuples, and nested dataclasses. Everything else is a
``TypeError`` at use, so a new field type cannot silently parse wrong.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import functools
import inspect
import itertools
import textwrap
import types
import typing
from collections.abc import Sequence
from typing import Any, Literal

_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}
_NONE = {"none", "null"}


@functools.cache
def type_hints(cls: type) -> dict[str, Any]:
    """Resolved field annotations (the modules use ``from __future__ import annotations``)."""
    return typing.get_type_hints(cls)


def _split_optional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> (X, True); anything else -> (tp, False)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
        raise TypeError(f"unsupported union type {tp}")
    return tp, False


def type_name(tp: Any) -> str:
    """Short human name of a field type, for help and errors (``float or none``, ``{cosine,constant}``)."""
    inner, optional = _split_optional(tp)
    origin = typing.get_origin(inner)
    if origin is Literal:
        name = "{" + ",".join(str(a) for a in typing.get_args(inner)) + "}"
    elif origin is tuple:
        args = typing.get_args(inner)
        name = f"{args[0].__name__},..." if args[-1] is Ellipsis else ",".join(a.__name__ for a in args)
    else:
        name = getattr(inner, "__name__", str(inner))
    return f"{name} or none" if optional else name


def coerce(value: Any, tp: Any, where: str) -> Any:
    """Check a json value against ``tp`` and convert it (ints pass as floats, lists become tuples, objects
    become dataclasses). Unknown keys and wrong types raise, naming ``where``."""
    inner, optional = _split_optional(tp)
    if value is None:
        if optional:
            return None
        raise TypeError(f"{where}: None is not allowed (type {type_name(tp)})")
    if dataclasses.is_dataclass(inner):
        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected an object for {inner.__name__}, got {type(value).__name__}")
        names = {f.name for f in dataclasses.fields(inner)}
        unknown = sorted(set(value) - names)
        if unknown:
            raise KeyError(f"{where}: unknown field(s) {unknown}; known: {sorted(names)}")
        hints = type_hints(inner)
        return inner(**{k: coerce(v, hints[k], f"{where}.{k}") for k, v in value.items()})
    origin = typing.get_origin(inner)
    if origin is Literal:
        if value not in typing.get_args(inner):
            raise ValueError(f"{where}: {value!r} is not one of {list(typing.get_args(inner))}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise TypeError(f"{where}: expected a list, got {type(value).__name__}")
        args = typing.get_args(inner)
        if args[-1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if inner is bool:
        if not isinstance(value, bool):
            raise TypeError(f"{where}: expected a bool, got {value!r}")
        return value
    if inner is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{where}: expected an int, got {value!r}")
        return value
    if inner is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if inner is str:
        if not isinstance(value, str):
            raise TypeError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{where}: unsupported field type {tp}")


def parse_text(text: str, tp: Any, where: str) -> Any:
    """Convert one command-line string to ``tp``: ``none``/``null`` for None, comma-separated tuples,
    true/false/1/0/yes/no for bools."""
    inner, optional = _split_optional(tp)
    if optional and text.lower() in _NONE:
        return None
    origin = typing.get_origin(inner)
    try:
        if origin is tuple:
            args = typing.get_args(inner)
            parts = [p.strip() for p in text.split(",")] if text.strip() else []
            elems = [args[0]] * len(parts) if args[-1] is Ellipsis else list(args)
            if len(elems) != len(parts):
                raise ValueError(f"expected {len(elems)} comma-separated values, got {len(parts)}")
            return tuple(parse_text(p, t, where) for p, t in zip(parts, elems))
        if origin is Literal:
            for choice in typing.get_args(inner):
                if str(choice) == text:
                    return choice
            raise ValueError(f"{text!r} is not one of {list(typing.get_args(inner))}")
        if inner is bool:
            if text.lower() in _TRUE:
                return True
            if text.lower() in _FALSE:
                return False
            raise ValueError(f"{text!r} is not a bool (true/false)")
        if inner is int:
            return int(text)
        if inner is float:
            return float(text)
        if inner is str:
            return text
    except ValueError as e:
        raise ValueError(f"--{where}: {e} (type {type_name(tp)})") from None
    raise TypeError(f"--{where}: unsupported field type {tp}")


def leaf_fields(cls: type, prefix: str = "") -> dict[str, Any]:
    """Dotted path -> type for every non-dataclass field reachable from ``cls``."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            out.update(leaf_fields(tp, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = tp
    return out


def apply_overrides(cfg: Any, overrides: dict[str, Any]) -> Any:
    """``cfg`` with dotted-path fields replaced by (already typed) values; ``__post_init__`` checks rerun."""
    names = {f.name for f in dataclasses.fields(cfg)}
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if head not in names:
            raise KeyError(f"unknown config field {key!r}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = value
    for head, sub in nested.items():
        direct[head] = apply_overrides(getattr(cfg, head), sub)
    return dataclasses.replace(cfg, **direct)


def parse_args(
    args: Sequence[str], cls: type, *, options: Sequence[str] = ()
) -> tuple[dict[str, str], dict[str, Any]]:
    """Split ``--name VALUE`` / ``--name=VALUE`` arguments into plain string ``options`` (e.g. ``config``) and
    typed field overrides of ``cls``. A bare ``--flag`` sets a bool field to True. Unknown fields raise
    ``KeyError`` with the closest names; missing or bad values raise ``ValueError``."""
    fields = leaf_fields(cls)
    found: dict[str, str] = {}
    overrides: dict[str, Any] = {}
    i = 0
    while i < len(args):
        arg = args[i]
        if not arg.startswith("--") or arg == "--":
            raise ValueError(f"unexpected argument {arg!r}; overrides look like --train.lr 1e-4")
        key, has_value, text = arg[2:].partition("=")
        key = key.replace("-", "_")
        nxt = args[i + 1] if i + 1 < len(args) else None
        if key in options:
            if not has_value:
                if nxt is None or nxt.startswith("--"):
                    raise ValueError(f"--{key} needs a value")
                text, i = nxt, i + 1
            found[key] = text
        elif key in fields:
            tp = fields[key]
            if not has_value:
                bare_flag = _split_optional(tp)[0] is bool and (
                    nxt is None or nxt.lower() not in _TRUE | _FALSE | _NONE
                )
                if bare_flag:
                    text = "true"
                elif nxt is None or (nxt.startswith("--") and not _is_number(nxt)):
                    raise ValueError(f"--{key} needs a value (type {type_name(tp)})")
                else:
                    text, i = nxt, i + 1
            overrides[key] = parse_text(text, tp, key)
        else:
            close = difflib.get_close_matches(key, [*fields, *options], n=3)
            hint = f"; did you mean {', '.join('--' + c for c in close)}?" if close else ""
            raise KeyError(f"unknown config field --{key}{hint} (--help lists them)")
        i += 1
    return found, overrides


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (torchtitan style), read from its source."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, nxt in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(inspect.cleandoc(nxt.value.value).split())
    return docs


def describe_fields(cfg: Any, prefix: str = "") -> list[str]:
    """Help lines: ``--path (type, default VALUE): docstring``, one ``[section]`` header per nested dataclass."""
    cls = type(cfg)
    docs = field_docs(cls)
    lines = []
    for f in dataclasses.fields(cls):
        value = getattr(cfg, f.name)
        doc = docs.get(f.name, "")
        if dataclasses.is_dataclass(value):
            lines.append(f"\n[{prefix}{f.name}] {doc}")
            lines.extend(describe_fields(value, f"{prefix}{f.name}."))
        else:
            lines.append(
                f"  --{prefix}{f.name} ({type_name(type_hints(cls)[f.name])}, default {value!r}): {doc}"
            )
    return lines
