"""One error type for bad input, which always says where and which rule."""

from __future__ import annotations


class ValidationError(ValueError):
    """Bad input: names the place (file, or dataset/split/sequence/frame) and the rule broken.

    The message reads ``<where>: <rule>`` so that a user can go straight to the offending file.
    """

    def __init__(self, where: str, rule: str):
        self.where = str(where)
        self.rule = rule
        super().__init__(f"{self.where}: {rule}")
