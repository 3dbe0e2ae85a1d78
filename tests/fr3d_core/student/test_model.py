"""The forecaster: shapes, masking (no leak of the future frame), coupling of the streams, presets, I/O."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fr3d_core.losses.distill import DistillLossWeights, distill_loss
from fr3d_core.student import Forecaster, StudentConfig, for_tokens, get_variant
from fr3d_core.student.checkpoint import load_student, save_student
from fr3d_core.student.config import FR3D_PAPER, VARIANTS

SMALL = StudentConfig(name="t", pose_dim=12, spatial_dim=20, grid=(3, 4), spatial_hidden=16, spatial_layers=2,
                      spatial_heads=2, pose_hidden=8, pose_layers=2, pose_heads=2, cross_layers=2, dropout=0.0,
                      residual=False)


def _model(**kw) -> Forecaster:
    torch.manual_seed(0)
    m = Forecaster(dataclasses.replace(SMALL, **kw)).eval()
    # zero-initialised outputs make every output equal at init; give them weights so the tests can see
    with torch.no_grad():
        for p in m.parameters():
            if p.abs().sum() == 0 and p.dim() > 1:
                p.normal_(0, 0.3)
            elif p.dim() == 1 and p.abs().sum() == 0:
                p.normal_(0, 0.1)
    return m


def _inputs(B=2, T=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, 12, generator=g), torch.randn(B, T, 3, 4, 20, generator=g)


def test_shapes_and_one_forward_per_frame():
    m = _model()
    z, s = _inputs()
    pz, ps = m(z, s)
    assert pz.shape == (2, 12) and ps.shape == (2, 3, 4, 20)
    fz, fs = m.forecast(z[:, :4], s[:, :4], steps=3)
    assert fz.shape == (2, 3, 12) and fs.shape == (2, 3, 3, 4, 20)
    with pytest.raises(ValueError, match="expects 5 frames"):
        m(z[:, :4], s[:, :4])


def test_future_frame_cannot_leak_into_its_prediction():
    m = _model()
    z, s = _inputs()
    pz, ps = m(z, s)
    z2, s2 = z.clone(), s.clone()
    z2[:, -1] += 100.0
    s2[:, -1] = torch.randn_like(s2[:, -1]) * 50
    qz, qs = m(z2, s2)
    assert torch.equal(pz, qz) and torch.equal(ps, qs)
    # while a context frame does change it (the test is not vacuous)
    s3 = s.clone()
    s3[:, 0] += 1.0
    assert not torch.allclose(m(z, s3)[1], ps)


def test_cross_attention_couples_the_streams():
    shared, alone = _model(share=True), _model(share=False)
    z, s = _inputs()
    s_other = s.clone()
    s_other[:, :-1] += torch.randn_like(s_other[:, :-1])
    # with sharing, the pose forecast depends on the spatial tokens ...
    assert not torch.allclose(shared(z, s)[0], shared(z, s_other)[0])
    # ... without it, it does not: the pose stream sees only pose tokens
    assert torch.equal(alone(z, s)[0], alone(z, s_other)[0])
    z_other = z.clone()
    z_other[:, :-1] += 1.0
    assert not torch.allclose(shared(z, s)[1], shared(z_other, s)[1])
    assert torch.equal(alone(z, s)[1], alone(z_other, s)[1])
    # switching sharing off changes the outputs of the same weights
    m = _model(share=True)
    on = m(z, s)
    m.config = dataclasses.replace(m.config, share=False)
    off = m(z, s)
    assert not torch.allclose(on[1], off[1])


def test_spatial_only_variant_reuses_the_last_context_pose():
    m = _model(pose_stream=False, share=False)
    z, s = _inputs()
    assert torch.equal(m(z, s)[0], z[:, -2])
    assert not hasattr(m, "pose_layers")


def test_residual_model_starts_at_copy_last():
    m = Forecaster(dataclasses.replace(SMALL, residual=True))
    z, s = _inputs()
    pz, ps = m(z, s)
    assert torch.equal(ps, s[:, -2]) and torch.equal(pz, z[:, -2])


def test_standardisation_round_trip_and_other_grids():
    m = _model()
    m.set_token_stats(torch.full((12,), 2.0), torch.full((12,), 3.0), torch.full((20,), -1.0), torch.full((20,), 0.5))
    z, s = _inputs()
    nz, ns = m.normalise(z, s)
    assert torch.allclose(nz, (z - 2) / 3) and torch.allclose(ns, (s + 1) / 0.5)
    bz, bs = m.denormalise(nz, ns)
    assert torch.allclose(bz, z, atol=1e-6) and torch.allclose(bs, s, atol=1e-6)
    # a zero-shot resolution with another patch grid runs (the positional table is interpolated)
    fz, fs = m.forecast(z[:, :4], torch.randn(2, 4, 2, 6, 20), steps=2)
    assert fs.shape == (2, 2, 2, 6, 20)


def test_presets_take_token_sizes_from_the_store_and_variants_match_the_paper():
    attrs = {"teacher_config": {"dec_dim": 768, "enc_dim": 1024, "patch_size": 16}, "input_size": [336, 512]}
    cfg = for_tokens("fr3d-paper", attrs, get_variant("fr3d"))
    assert (cfg.pose_dim, cfg.spatial_dim, cfg.grid) == (768, 3328, (21, 32))
    assert (cfg.spatial_layers, cfg.spatial_heads, cfg.spatial_hidden) == (12, 8, 1152)
    assert (cfg.pose_layers, cfg.pose_heads, cfg.pose_hidden, cfg.cross_layers) == (4, 4, 1152, 4)
    assert cfg == dataclasses.replace(FR3D_PAPER, grid=(21, 32))
    assert [(v.pose_stream, v.share, v.autoregressive) for v in VARIANTS.values()] == [
        (False, False, False), (True, False, False), (True, False, True), (True, True, False), (True, True, True)]
    with torch.device("meta"):
        m = Forecaster(cfg)
    # even spacing: 12 spatial / 4 pose layers in 4 stages, a sharing block closing each
    assert m._spatial_stages == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]]
    assert m._pose_stages == [[0], [1], [2], [3]] and len(m.share) == 4
    with pytest.raises(ValueError, match="unknown student variant"):
        get_variant("A9")


def test_loss_values_on_hand_made_tensors():
    w = DistillLossWeights(beta=0.1, pose_weight=10.0)
    pred_s, tgt_s = torch.zeros(1, 1, 2, 1), torch.tensor([[[[0.05], [1.0]]]])
    pred_z, tgt_z = torch.zeros(1, 2), torch.tensor([[0.02, -0.3]])
    # SmoothL1(beta 0.1): 0.5 x^2 / beta below beta, |x| - beta / 2 above
    spatial = (0.5 * 0.05**2 / 0.1 + (1.0 - 0.05)) / 2
    pose = (0.5 * 0.02**2 / 0.1 + (0.3 - 0.05)) / 2
    total, parts = distill_loss(pred_z, pred_s, tgt_z, tgt_s, w)
    assert parts["spatial"] == pytest.approx(spatial) and parts["pose"] == pytest.approx(pose)
    assert float(total) == pytest.approx(spatial + 10 * pose)
    total, parts = distill_loss(None, pred_s, tgt_z, tgt_s, w)
    assert float(total) == pytest.approx(spatial)


def test_checkpoint_round_trip(tmp_path):
    m = _model()
    m.set_token_stats(torch.ones(12), torch.full((12,), 2.0), torch.zeros(20), torch.ones(20))
    save_student(m, tmp_path / "s.safetensors", {"variant": "A6"})
    m2, info = load_student(tmp_path / "s.safetensors")
    assert info == {"variant": "A6"} and m2.config == m.config
    z, s = _inputs()
    assert torch.equal(m(z, s)[1], m2(z, s)[1])
    (tmp_path / "bad.safetensors").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="bad.safetensors"):
        load_student(tmp_path / "bad.safetensors")
