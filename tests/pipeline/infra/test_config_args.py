"""A command's flag help is the comment beside its config field, also for a field the config inherits."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.infra.config_args import field_help


@dataclass
class _Base:
    steps: int = 4  # optimisation steps
    seed: int = 0  # the base's seed


@dataclass
class _Derived(_Base):
    # the derived's seed, said above
    seed: int = 1
    name: str = "x"  # file stem


def test_inherited_fields_keep_their_base_comment_and_overridden_ones_take_the_new_one():
    assert field_help(_Derived) == {"steps": "optimisation steps", "seed": "the derived's seed, said above",
                                    "name": "file stem"}
    assert field_help(_Base) == {"steps": "optimisation steps", "seed": "the base's seed"}
