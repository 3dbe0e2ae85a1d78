"""The Prefect flows wire the same stage functions and skip finished work."""

from __future__ import annotations

import pytest

pytest.importorskip("prefect")
from prefect.testing.utilities import prefect_test_harness  # noqa: E402

# ~11 s to start the Prefect test server the module's tests share: whichever runs first pays it
pytestmark = pytest.mark.slow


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


def test_data_flows_build_their_stage_config_from_their_parameters(prefect_harness, roots):
    """The parameters are the config's fields: lists from JSON become the config's tuples, a root or out folder
    given as a string is used, and ``force`` rebuilds an up-to-date split."""
    from flows.data import ingest_frames_flow, render_world_flow

    out = roots[0] / "elsewhere"
    render = render_world_flow(world="tiny", splits=["val"], workers=1, out=str(out))
    assert render["out"] == str(out) and (out / "val" / "seq_0000" / "meta.json").is_file()
    first = ingest_frames_flow(root=render["out"], splits=["val"])
    assert [s["status"] for s in first["splits"]] == ["built"] and first["root"] == str(out)
    again = ingest_frames_flow(root=render["out"], splits=["val"], force=True)
    assert [s["status"] for s in again["splits"]] == ["built"]
