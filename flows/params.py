"""Flow parameters are a stage config's fields: one helper builds the config from a flow's arguments.

Prefect hands tuples over as JSON lists; the configs hold tuples (hashable, and what the CLI builds), so
list values of tuple fields are converted back. A test (tests/test_stage_settings.py) walks every field of every stage
config against its flow's signature: same names, same defaults.
"""

from __future__ import annotations

from pipeline.infra.config_args import config_from_values


def config_of(cls, params: dict, **given):
    """``cls(**fields)`` from a flow's ``locals()``: the keys that are fields, lists made tuples."""
    return config_from_values(cls, params, **given)
