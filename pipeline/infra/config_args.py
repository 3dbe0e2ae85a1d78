"""Command-line flags derived from a stage's config dataclass, so each setting is declared once.

Every field becomes ``--field-name`` with the field's default and, as help, the comment written beside (or
just above) the field in the dataclass. Types map as users expect: ``bool`` -> ``--x / --no-x``, ``int`` /
``float`` / ``str`` (optional or not) -> one value, ``tuple[...]`` -> one or more values, ``dict[str, str]`` ->
``NAME=VALUE`` pairs. A field a command sets itself (or hides) is left out with ``skip``.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import tokenize
import types
import typing
from typing import Any

_MISSING = dataclasses.MISSING


def field_help(cls) -> dict[str, str]:
    """Field name -> the comment beside it (or the comment lines just above it) in the source of ``cls`` or, for a
    field it inherits, of the dataclass it comes from."""
    out: dict[str, str] = {}
    for base in reversed([b for b in cls.__mro__ if dataclasses.is_dataclass(b)]):
        out.update(_own_field_help(base))
    return out


def _own_field_help(cls) -> dict[str, str]:
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    above: list[str] = []
    pending: str | None = None  # the field whose line is being read
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            if pending is not None:
                out[pending] = text.replace("%", "%%")  # argparse %-formats help strings
            else:
                above.append(text.replace("%", "%%"))
        elif tok.type == tokenize.NAME and tok.start[1] == 4 and tok.string in names and pending is None:
            pending = tok.string
            if above:
                out[pending] = " ".join(above)
        elif tok.type in (tokenize.NEWLINE, tokenize.NL):
            if pending is not None:
                above = []
            pending = None
        elif tok.type not in (tokenize.INDENT, tokenize.DEDENT) and pending is None:
            above = []
    return out


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _strip_optional(tp):
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]
    return tp


def _default(f: dataclasses.Field):
    if f.default is not _MISSING:
        return f.default
    if f.default_factory is not _MISSING:
        return f.default_factory()
    return None


def _pairs(values: list[str] | None) -> dict[str, str] | None:
    if values is None:
        return None
    bad = [v for v in values if "=" not in v]
    if bad:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {bad[0]!r}")
    return dict(v.split("=", 1) for v in values)


def _tuple_item(tp):
    args = [a for a in typing.get_args(tp) if a is not Ellipsis]
    return args[0] if args else str


def add_config_arguments(p: argparse.ArgumentParser, cls, skip=(), metavars: dict | None = None,
                         aliases: dict | None = None, choices: dict | None = None, unset: dict | None = None,
                         nested=()) -> None:
    """One flag per field of the dataclass ``cls`` (but ``skip``), defaults and help from the dataclass;
    ``aliases``: field -> further option strings (e.g. the singular ``--student``); ``choices``: field ->
    the values it accepts; ``unset``: field -> where its value comes from when the flag is not given (e.g. a
    named schedule): such a field is left out of the parsed arguments unless given; ``nested``: fields holding a
    dataclass of their own, whose fields become ``--field-sub-field`` flags (e.g. ``--loss-depth-weight``)."""
    hints, helps = _hints(cls), field_help(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag, tp, default = "--" + f.name.replace("_", "-"), _strip_optional(hints[f.name]), _default(f)
        kw: dict[str, Any] = {"dest": f.name, "default": default, "help": helps.get(f.name, f.name.replace("_", " "))}
        if metavars and f.name in metavars:
            kw["metavar"] = metavars[f.name]
        if choices and f.name in choices:
            kw["choices"] = list(choices[f.name])
        if unset and f.name in unset:
            kw["default"] = argparse.SUPPRESS
            kw["help"] += f" (default: {unset[f.name]})"
        origin = typing.get_origin(tp)
        if dataclasses.is_dataclass(tp) and f.name in (nested or ()):
            _add_nested(p, f.name, tp)
            continue
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is tuple:
            kw.update(nargs="+", type=_tuple_item(tp))
        elif origin is dict:
            kw.update(nargs="*")
        elif tp in (int, float, str):
            kw["type"] = tp
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no flag for type {tp!r}; skip it and add one by hand")
        p.add_argument(flag, *(aliases or {}).get(f.name, ()), **kw)


def _add_nested(p: argparse.ArgumentParser, name: str, cls) -> None:
    """Flags of a nested dataclass's scalar fields, left out of the parsed arguments unless given."""
    hints, helps = _hints(cls), field_help(cls)
    for f in dataclasses.fields(cls):
        tp = _strip_optional(hints[f.name])
        if tp not in (int, float, str):
            raise TypeError(f"{cls.__name__}.{f.name}: nested flags take int, float or str, not {tp!r}")
        p.add_argument(f"--{name}-{f.name}".replace("_", "-"), dest=f"{name}.{f.name}", type=tp,
                       default=argparse.SUPPRESS, help=f"{helps.get(f.name, f.name)} (default: {_default(f)})")


def config_from_args(cls, args: argparse.Namespace, **given):
    """The ``cls`` instance the parsed flags describe (fields in ``given`` set by the caller)."""
    return cls(**fields_from_args(cls, args, **given))


def fields_from_args(cls, args: argparse.Namespace, **given) -> dict:
    """The field values the parsed flags hold (those left unset are absent), typed as ``cls`` declares."""
    hints = _hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in given:
            values[f.name] = given[f.name]
            continue
        sub = {k.split(".", 1)[1]: v for k, v in vars(args).items() if k.startswith(f.name + ".")}
        if sub:  # a nested dataclass: the flags given, over its defaults
            values[f.name] = _strip_optional(hints[f.name])(**sub)
            continue
        if not hasattr(args, f.name):
            continue
        v, tp = getattr(args, f.name), _strip_optional(hints[f.name])
        if typing.get_origin(tp) is tuple and isinstance(v, list):
            v = tuple(v)
        elif typing.get_origin(tp) is dict and isinstance(v, list):
            v = _pairs(v)
        values[f.name] = v
    return values


def config_from_values(cls, values: dict, **given):
    """``cls(**fields)`` from plain values (a flow's arguments, a JSON file): the keys that are fields, lists made
    tuples (JSON and Prefect hand tuples over as lists; the configs hold tuples, as the flags build them)."""
    names = {f.name for f in dataclasses.fields(cls)}
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in names}
    return cls(**{**fields, **given})
