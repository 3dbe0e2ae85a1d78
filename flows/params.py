"""Flow parameters are a stage config's fields: one helper builds the config from a flow's arguments.

Prefect hands tuples over as JSON lists; the configs hold tuples (hashable, and what the CLI builds), so
list values of tuple fields are converted back. A test (tests/test_flows.py) walks every field of every stage
config against its flow's signature: same names, same defaults.
"""

from __future__ import annotations

import dataclasses


def config_of(cls, params: dict, **given):
    """``cls(**fields)`` from a flow's ``locals()``: the keys that are fields, lists made tuples."""
    names = {f.name for f in dataclasses.fields(cls)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items() if k in names}
    return cls(**{**values, **given})
