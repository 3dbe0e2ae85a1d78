"""Fixtures of the student tests."""

from __future__ import annotations

import pytest

from tests.factories import fake_token_store


@pytest.fixture
def stores(tmp_path):
    """Two small token stores: sequences of 9, 12 and 5 frames, and one of 10."""
    return [fake_token_store(tmp_path / "a.zarr", [9, 12, 5]), fake_token_store(tmp_path / "b.zarr", [10], seed=1)]
