"""notebooks/inspect_cache.ipynb runs headless against the tiny world, every cell without an error."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.rollout_cache import HORIZONS

pytest.importorskip("xarray")  # the notebook extra
pytest.importorskip("ipykernel")
nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "inspect_cache.ipynb"


@pytest.mark.slow  # ~15 s: a Jupyter kernel runs every cell
def test_inspect_cache_notebook_runs_on_the_tiny_world(tiny_trained, monkeypatch):
    weights, student = tiny_trained
    # the kernel inherits the environment: the tiny caches, their teacher and student
    monkeypatch.setenv("FR3D_NB_TEACHER", str(weights))
    monkeypatch.setenv("FR3D_NB_STUDENT", str(student))
    monkeypatch.setenv("FR3D_NB_HORIZONS", " ".join(map(str, HORIZONS)))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")  # committed without outputs
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK.parents[1])}})
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on any error
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs)
    assert "12 frames in 1 sequences" in text and "from frames" in text
    pictures = sum("image/png" in o.get("data", {}) for o in outputs)
    assert pictures >= 7  # frames, token PCA, pose path, depth, cloud, forecast depth rows, forecast cloud
