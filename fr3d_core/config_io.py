"""JSON round trip of the frozen config dataclasses (saved in checkpoint headers)."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")

# JSON types a field of each annotated type may hold (ints are valid floats; bools are not ints here).
_JSON_TYPES: dict[str, tuple[type, ...]] = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,)}


def config_to_dict(cfg) -> dict[str, Any]:
    """JSON-ready dict: tuple fields become lists."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def _check_type(cls: type, name: str, annotation: str, value: Any) -> None:
    """A value of the wrong JSON type ("6" for an int) would build a model that fails far from the file."""
    if annotation.endswith(" | None"):
        if value is None:
            return
        annotation = annotation[: -len(" | None")]
    if annotation.startswith("tuple"):
        ok = isinstance(value, (list, tuple))
    elif annotation in _JSON_TYPES:
        ok = isinstance(value, _JSON_TYPES[annotation]) and (annotation == "bool" or not isinstance(value, bool))
    else:
        return  # a type this check does not know: the dataclass's own validation decides
    if not ok:
        raise ValueError(f"{cls.__name__} field {name} must be {annotation}, got {type(value).__name__} {value!r}")


def config_from_dict(cls: type[T], d: dict[str, Any]) -> T:
    """Inverse of :func:`config_to_dict`; unknown keys (a checkpoint of a different model) and values of
    the wrong type are errors."""
    if not isinstance(d, dict):
        raise TypeError(f"{cls.__name__} must be a JSON object, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}")
    for k, v in d.items():
        _check_type(cls, k, str(fields[k].type), v)
    tuples = {name for name, f in fields.items() if "tuple" in str(f.type)}
    return cls(**{k: tuple(v) if k in tuples and isinstance(v, list) else v for k, v in d.items()})
