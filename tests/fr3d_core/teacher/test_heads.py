"""The linear head (``head_type`` 'linear', the 224 release) wherever the teacher is used: decode and
decode_geometry, extraction into a token store from an official checkpoint, and every rollout method."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import zarr
from tests.fixtures.re10k import DRE_FRAMES, write_dre10k

from cache_schema import token_store as TS
from fr3d_core import rigid
from fr3d_core.rollout.methods import BASELINES, StudentMethod, Windows
from fr3d_core.student.config import for_tokens
from fr3d_core.student.model import Forecaster
from fr3d_core.teacher.checkpoint import load_official
from fr3d_core.teacher.heads import LinearHead
from fr3d_core.teacher.model import Teacher
from fr3d_core.teacher.tokens import FrameTokens
from pipeline import cli
from pipeline.data import stores
from pipeline.stages.extract import sequence_tokens
from tests.factories import TINY_STUDENT, micro_config

H, W, T = 32, 48, 7  # 2 x 3 patches, 7 frames: context 0..3, future 4..6


@pytest.fixture(scope="module")
def linear():
    """A micro teacher with the linear head, and its tokens of a random sequence (pose (T, D), spatial)."""
    torch.manual_seed(0)
    teacher = Teacher(dataclasses.replace(micro_config(), name="micro-linear", head_type="linear")).freeze()
    images = torch.rand(T, 3, H, W) * 2 - 1
    pose, spatial = (torch.from_numpy(a) for a in sequence_tokens(teacher, images))
    return teacher, images, pose, spatial


def test_the_linear_teacher_has_the_official_head_keys(linear):
    teacher = linear[0]
    assert isinstance(teacher.downstream_head, LinearHead)
    heads = {k.split(".")[1] for k in teacher.state_dict() if k.startswith("downstream_head.")}
    assert heads == {"proj", "rgb_proj", "cross_proj", "pose_head", "final_transform"}
    p2, d = 16 * 16, teacher.config.dec_dim
    assert teacher.downstream_head.proj.fc2.weight.shape == (4 * p2, 4 * d)  # MLP D -> 4D -> 4 * patch^2
    assert teacher.downstream_head.rgb_proj.fc2.weight.shape == (3 * p2, 4 * d)


def test_decode_geometry_is_the_same_as_decode(linear):
    teacher, _, pose, spatial = linear
    tokens = FrameTokens(pose[:3], spatial[:3])
    with torch.no_grad():
        full, geo = teacher.decode(tokens), teacher.decode_geometry(tokens)
    for k in ("pts3d_self", "conf_self", "depth", "pose_enc", "camera_pose", "intrinsics"):
        torch.testing.assert_close(geo[k], full[k], rtol=0, atol=0, msg=k)
    assert full["pts3d_world"].shape == full["rgb"].shape == (3, H, W, 3)
    assert (full["depth"] >= 0).all() and (full["rgb"].abs() < 1).all() and (full["conf_world"] >= 1).all()


def test_the_linear_head_reads_only_the_last_block(linear):
    teacher, _, pose, spatial = linear
    last = teacher.config.dec_dim
    other = spatial.clone()
    other[..., :-last] = torch.randn_like(other[..., :-last])  # encoder and hooks 1, 2: not read
    with torch.no_grad():
        a = teacher.decode(FrameTokens(pose[:1], spatial[:1]))
        b = teacher.decode(FrameTokens(pose[:1], other[:1]))
        other[..., -1] += 1.0
        c = teacher.decode(FrameTokens(pose[:1], other[:1]))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert not torch.allclose(c["pts3d_self"], b["pts3d_self"])


def _windows(images, pose, spatial, teacher) -> Windows:
    K = np.tile(np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]]), (T, 1, 1))
    c2w = np.stack([rigid.make(np.eye(3), np.array([0.0, 0.0, 0.3 * t])) for t in range(T)])
    with torch.no_grad():
        decoded = teacher.decode_pose(pose[2:4])["camera_pose"].double().numpy()
    return Windows("s", [0], [3], [1, 2, 3], 1, pose[None, :4], spatial[None, :4], pose[None, 4:], spatial[None, 4:],
                   decoded[1:], decoded[:1], K, c2w, images=lambda n: images[:n], depth_gt=np.full((T, H, W), 5.0))


def test_every_rollout_method_runs_on_a_linear_teacher(linear):
    teacher, images, pose, spatial = linear
    w = _windows(images, pose, spatial, teacher)
    attrs = {"teacher_config": teacher.config.to_dict(), "input_size": [H, W]}
    student = Forecaster(for_tokens("fr3d-tiny", attrs, **TINY_STUDENT)).eval()
    methods = [make() for make in BASELINES.values()] + [StudentMethod("A6", "FR3D (A6)", student)]
    with torch.no_grad():
        oracle = teacher.decode_geometry(FrameTokens(pose[4:], spatial[4:]))["depth"].numpy()
    for method in methods:
        (f,) = method.forecast(teacher, w)
        assert f.depth or f.c2w is not None, method.id
        for k, depth in f.depth.items():
            assert depth.shape == (H, W) and np.isfinite(depth).all(), (method.id, k)
        if f.c2w is not None:
            assert f.c2w.shape == (3, 4, 4) and np.isfinite(f.c2w).all(), method.id
        if method.id == "oracle":  # the teacher's heads on the real future tokens
            for k in (1, 2, 3):  # one frame at a time there, three here: the same up to kernel rounding
                np.testing.assert_allclose(f.depth[k], oracle[k - 1], rtol=1e-5, atol=1e-6)


def test_fr3d_extract_stores_the_tokens_of_an_official_linear_checkpoint(roots, parity_checkpoints):
    root = write_dre10k(roots[0])  # 4 frames of 64 x 48
    assert cli.main(["ingest", "--dataset", "dre10k", "--root", str(root), "--splits", "test"]) == 0
    weights = parity_checkpoints["linear-small"]
    assert cli.main(["extract", "--dataset", "dre10k", "--splits", "test", "--teacher", str(weights),
                     "--codec", "zstd1", "--no-progress"]) == 0
    store = stores.store_path("dre10k", "test", str(weights), codec="zstd1")
    attrs = TS.validate_token_store(store)
    assert attrs["teacher_preset"] == "cut3r-64-linear-custom" and attrs["teacher_config"]["head_type"] == "linear"
    assert attrs["input_size"] == [48, 64] and store.name == "48x64-zstd1.zarr"
    group = zarr.open_group(str(store), mode="r")
    assert group["spatial"].shape == (DRE_FRAMES, 3, 4, 160) and group["pose"].shape == (DRE_FRAMES, 32)
    # the stored tokens (float16 with this codec) decode with the checkpoint's linear head
    teacher = load_official(weights)
    tokens = FrameTokens(*(torch.from_numpy(np.asarray(group[k][:1])).float() for k in ("pose", "spatial")))
    with torch.no_grad():
        out = teacher.decode_geometry(tokens)
    assert out["depth"].shape == (1, 48, 64) and (out["depth"] >= 0).all() and torch.isfinite(out["depth"]).all()
