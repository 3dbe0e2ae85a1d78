"""pipeline.data.api on the tiny world: a store as an xarray Dataset, decoded by its own teacher, joined to its
manifest rows."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
import zarr

from cache_schema.errors import ValidationError
from fr3d_core.teacher.checkpoint import load_checkpoint
from fr3d_core.teacher.tokens import FrameTokens
from pipeline.data import api
from pipeline.data import images
from pipeline.data.manifests import dataset_root_of, load_manifest
from tests.rollout_cache import tiny_token_cache

pytest.importorskip("xarray")  # the notebook extra's; pipeline.data.api imports it when a store is opened


@pytest.fixture
def cache(tiny_world_copy, roots, tmp_path):
    weights, _ = tiny_token_cache(tmp_path, student=False)
    return weights


def test_open_store_has_frame_coordinates_chunks_and_the_store_values(cache):
    ds = api.open_store("synthetic", "val", teacher=cache)
    g = zarr.open_group(ds.attrs["store"], mode="r")
    assert set(ds.data_vars) == {"pose", "spatial"}
    for name in ("sequence_id", "frame_index", "timestamp_ns", "manifest_row"):
        assert ds[name].dims == ("frame",) and name in ds.coords
    assert list(ds["sequence"].values) == list(g["seq_id"][:]) and list(ds["seq_length"].values) == [12]
    n = ds.sizes["frame"]
    assert ds["spatial"].dtype == np.float32 and ds["spatial"].chunks[0] == (n,)  # one task, not one per frame
    np.testing.assert_array_equal(ds["spatial"].values, g["spatial"][:].astype(np.float32))
    np.testing.assert_array_equal(ds["frame_index"].values, np.arange(12))
    seq = api.sequence(ds, "seq_0000")
    assert seq.sizes["frame"] == 12 and float(seq["pose"].mean()) == pytest.approx(float(g["pose"][:].astype(np.float32).mean()))
    with pytest.raises(ValidationError, match="no sequence 'nope'"):
        api.sequence(ds, "nope")


def test_find_store_without_teacher_takes_the_only_store_and_names_several(cache):
    only = api.find_store("synthetic", "val")  # not the shipped teacher's: the split's only store
    assert only == api.find_store("synthetic", "val", teacher=cache)
    shutil.copytree(only.parent, only.parent.with_name("cut3r-other-000000000000"))
    with pytest.raises(ValidationError, match="2 token stores .*pass teacher=WEIGHTS"):
        api.find_store("synthetic", "val")


def test_decode_is_the_store_teachers_heads_and_survives_moved_weights(cache, tmp_path):
    ds = api.open_store("synthetic", "val", teacher=cache)
    frames = ds.isel(frame=[2, 7, 9])
    out = api.decode(frames, teacher=cache, batch=2)  # two batches
    teacher = load_checkpoint(cache).freeze()
    g = zarr.open_group(ds.attrs["store"], mode="r")
    with torch.no_grad():
        ref = teacher.decode_geometry(FrameTokens(torch.from_numpy(g["pose"][[2, 7, 9]].astype(np.float32)),
                                                  torch.from_numpy(g["spatial"][[2, 7, 9]].astype(np.float32))))
    H, W = ds.attrs["input_size"]
    assert out["depth"].shape == (3, H, W) and out["points"].shape == (3, H, W, 3) and out["c2w"].shape == (3, 4, 4)
    np.testing.assert_allclose(out["depth"], ref["depth"].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["c2w"], ref["camera_pose"].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["intrinsics"], ref["intrinsics"].numpy(), rtol=1e-5)
    # the cache's recorded weights path is gone: the teacher is found by its hash in the file given
    moved = shutil.copy(cache, tmp_path / "moved.safetensors")
    cache.unlink()
    np.testing.assert_allclose(api.decode(frames, teacher=moved)["depth"], out["depth"], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValidationError, match="is not there"):
        api.decode(frames)


def test_manifest_rows_and_ground_truth_join_the_store_frames(cache):
    ds = api.open_store("synthetic", "val", teacher=cache)
    frames = ds.isel(frame=[9, 3])  # out of order on purpose
    rows = api.manifest_rows(frames)
    assert list(rows["frame_index"]) == [9, 3] and set(rows["sequence_id"]) == {"seq_0000"}
    gt = api.ground_truth(frames)
    H, W = ds.attrs["input_size"]
    assert gt["rgb"].shape == (2, H, W, 3) and gt["depth"].shape == (2, H, W) and gt["motion"].dtype == bool
    table = load_manifest("synthetic", "val").to_pandas()
    for i, r in enumerate(rows.itertuples()):
        np.testing.assert_array_equal(gt["c2w"][i], np.asarray(r.cam_to_world).reshape(4, 4))
        rgb = images.read_rgb(dataset_root_of(load_manifest("synthetic", "val")) / r.image_path)
        if rgb.shape[:2] == (H, W):  # the tiny world is rendered at the teacher's input size: no crop
            np.testing.assert_array_equal(gt["rgb"][i], rgb)
    assert len(table) == 12


def test_pca_rgb_colours_tokens_per_group():
    rng = np.random.default_rng(0)
    tokens = rng.standard_normal((3, 4, 5, 12))
    tokens[2] = tokens[0]  # the same tokens get the same colours
    out = api.pca_rgb(tokens, {"a": [0, 4], "b": [4, 12]})
    assert set(out) == {"a", "b"}
    for img in out.values():
        assert img.shape == (3, 4, 5, 3) and img.min() >= 0.0 and img.max() <= 1.0
        np.testing.assert_allclose(img[2], img[0])
    # a group whose tokens vary along one direction: the first component orders the tokens along it
    t = np.linspace(-1, 1, 20)
    line = np.outer(t, rng.standard_normal(6)).reshape(1, 4, 5, 6)
    red = api.pca_rgb(line)["all"][..., 0].reshape(-1)
    assert abs(np.corrcoef(red, t)[0, 1]) > 0.99
