"""Training schedules as types: the learning-rate curve both trainers follow, and named training recipes.

    LRSchedule.of(cfg).at(step)      # the learning rate of a config's step
    Schedule("demo", ..., steps=300, batch=16, lr=1e-3).fields()   # the config fields a recipe sets

The configs keep ``steps``, ``lr``, ``warmup_steps`` and ``min_lr_ratio`` as their own flat fields (they are
what run folders are keyed by and what ``config.json`` holds); :class:`LRSchedule` is derived from them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol


class HasLRSchedule(Protocol):
    steps: int
    lr: float
    warmup_steps: int
    min_lr_ratio: float


@dataclass(frozen=True)
class LRSchedule:
    """Linear warmup over ``warmup_steps`` to ``lr``, then cosine decay to ``min_lr_ratio * lr`` at
    ``steps``."""

    steps: int
    lr: float
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0

    @classmethod
    def of(cls, cfg: HasLRSchedule) -> LRSchedule:
        """The schedule of a training config or recipe."""
        return cls(cfg.steps, cfg.lr, cfg.warmup_steps, cfg.min_lr_ratio)

    def at(self, step: int) -> float:
        """The learning rate of (0-based) ``step``."""
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        p = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        cos = 1 + math.cos(math.pi * min(p, 1.0))
        # Grouped as (1 - r) * 0.5 * cos, not (1 - r) * (0.5 * cos): finished runs were trained with its rounding.
        return self.lr * (self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * cos)


@dataclass(frozen=True)
class Schedule:
    """A named training recipe: how long, how many windows per step, and its learning-rate curve."""

    name: str
    about: str  # one line for --help
    steps: int
    batch: int
    lr: float
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0

    def fields(self) -> dict:
        """The training-config fields this recipe sets (:data:`SCHEDULED_FIELDS`)."""
        return {k: getattr(self, k) for k in SCHEDULED_FIELDS}


# The training-config fields a named recipe sets; a command or flow leaves them to the recipe unless given.
SCHEDULED_FIELDS = ("steps", "batch", "lr", "warmup_steps", "min_lr_ratio")
