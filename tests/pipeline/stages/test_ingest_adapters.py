"""The real-dataset adapters behind the generic ``ingest-frames`` stage (fingerprint, manifest, reload)."""

from __future__ import annotations

import pytest
from tests.fixtures.nuscenes import write_nuscenes
from tests.fixtures.re10k import write_dre10k, write_re10k
from tests.fixtures.waymo import write_waymo

from pipeline.stages.ingest import ingest_frames

from pipeline.data.manifests import load_manifest


@pytest.mark.parametrize(
    ("dataset", "writer", "options", "splits"),
    [
        ("nuscenes", write_nuscenes, None, {"mini_train", "mini_val"}),
        ("waymo", write_waymo, {"camera": "FRONT"}, {"training"}),
        ("re10k", write_re10k, None, {"test"}),
        ("dre10k", lambda p: write_dre10k(p.parent), None, {"test", "train"}),
    ],
)
def test_ingest_and_reload(tmp_path, dataset, writer, options, splits):
    root = tmp_path / "data" / ("dynamic_re10k" if dataset == "dre10k" else dataset)
    root.mkdir(parents=True)
    writer(root)
    cache = tmp_path / "cache"
    summary = ingest_frames(dataset, root=root, cache=cache, options=options, log=lambda *_: None)
    assert {s.split for s in summary.splits} == splits
    assert all(s.status == "built" and s.frames > 0 for s in summary.splits)
    for s in summary.splits:
        table = load_manifest(dataset, s.split, cache=cache, check_files=True)
        assert table.num_rows == s.frames
    again = ingest_frames(dataset, root=root, cache=cache, options=options, log=lambda *_: None)
    assert all(s.status == "up to date" for s in again.splits)
