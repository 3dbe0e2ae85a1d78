"""The official-format parity fixtures (``tests/fixtures/cut3r_parity``, see its README), unpacked once a run."""

from __future__ import annotations

import lzma
from pathlib import Path

import pytest

PARITY = Path(__file__).resolve().parents[1] / "fixtures" / "cut3r_parity"
MODELS = ("dpt-small", "linear-small")


@pytest.fixture(scope="session")
def parity_checkpoints(tmp_path_factory) -> dict[str, Path]:
    """name -> the unpacked official checkpoint (``dpt-small.pth``, ``linear-small.pth``); read-only."""
    folder = tmp_path_factory.mktemp("cut3r_parity")
    out = {}
    for name in MODELS:
        out[name] = folder / f"{name}.pth"
        out[name].write_bytes(lzma.decompress((PARITY / f"{name}.pth.xz").read_bytes()))
    return out
