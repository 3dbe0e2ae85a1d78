"""JSON round trip of the frozen config dataclasses (saved in checkpoint headers)."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def config_to_dict(cfg) -> dict[str, Any]:
    """JSON-ready dict: tuple fields become lists."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(cls: type[T], d: dict[str, Any]) -> T:
    """Inverse of :func:`config_to_dict`; unknown keys are an error (a checkpoint of a different model)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}")
    tuples = {name for name, f in fields.items() if "tuple" in str(f.type)}
    return cls(**{k: tuple(v) if k in tuples and isinstance(v, list) else v for k, v in d.items()})
