"""The Prefect flows wire the same stage functions and skip finished work."""

from __future__ import annotations

import pytest

pytest.importorskip("prefect")
from prefect.testing.utilities import prefect_test_harness  # noqa: E402


@pytest.fixture(scope="module")
def prefect_harness(tmp_path_factory):
    import os

    os.environ["PREFECT_HOME"] = str(tmp_path_factory.mktemp("prefect_home"))
    with prefect_test_harness(server_startup_timeout=90):
        yield


def test_render_and_ingest_flows(prefect_harness, roots):
    from flows.data import ingest_frames_flow, render_world_flow

    out = render_world_flow(world="tiny", splits=["val"], workers=1)
    assert out["splits"][0]["rendered"] == 12
    again = render_world_flow(world="tiny", splits=["val"], workers=1)
    assert again["splits"][0]["rendered"] == 0
    first = ingest_frames_flow(dataset="synthetic")
    assert [s["status"] for s in first["splits"]] == ["built"]
    assert first["splits"][0]["frames"] == 12
    second = ingest_frames_flow(dataset="synthetic")
    assert [s["status"] for s in second["splits"]] == ["up to date"]
