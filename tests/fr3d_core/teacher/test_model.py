"""The composed teacher: token shapes, the encode/step/decode split, recurrence rules, precision."""

from __future__ import annotations

import pytest
import torch

from fr3d_core.teacher.config import CUT3R_512_DPT, CUT3R_TINY
from fr3d_core.teacher.heads import pointmap_activation, pose_activation, pose_to_matrix
from fr3d_core.teacher.model import token_shapes
from fr3d_core.teacher.raymap import build_raymap
from fr3d_core.teacher.tokens import EncodedFrame, FrameTokens

from .helpers import tiny_teacher

H, W = 32, 48  # 2x3 patches: small enough for fast tests, not square


@pytest.fixture(scope="module")
def model():
    return tiny_teacher()


@pytest.fixture(scope="module")
def frames():
    torch.manual_seed(1)
    return torch.rand(2, 3, 3, H, W) * 2 - 1  # (B, T, 3, H, W)


@pytest.mark.parametrize(
    "size, grid", [((336, 512), (21, 32)), ((288, 512), (18, 32)), ((144, 512), (9, 32))]
)
def test_official_token_shapes(size, grid):
    s = token_shapes(CUT3R_512_DPT, *size)
    assert s["pose"] == (1, 768)
    assert s["spatial"] == (1, *grid, 3328)
    assert s["encoder"] == (1, grid[0] * grid[1], 1024)
    assert s["state"] == (1, 768, 768)
    assert s["memory"] == (1, 256, 1536)


def test_tiny_token_shapes_at_training_size():
    s = token_shapes(CUT3R_TINY, 144, 224)
    assert s["pose"] == (1, CUT3R_TINY.dec_dim)
    assert s["spatial"] == (1, 9, 14, CUT3R_TINY.spatial_dim)


def test_stepwise_equals_forward(model, frames):
    with torch.no_grad():
        full = model(frames)
        state, memory = model.init_state(frames.shape[0])
        for t in range(frames.shape[1]):
            tokens, state, memory = model.step(state, memory, model.encode(frames[:, t]))
            out = model.decode(tokens)
            for k, v in out.items():
                torch.testing.assert_close(v, full[k][:, t], rtol=1e-4, atol=1e-5, msg=f"{k} at t={t}")
    assert set(full) >= {"depth", "pts3d_self", "conf_self", "pts3d_world", "conf_world", "rgb"}
    assert full["depth"].shape == (2, 3, H, W)
    assert full["pts3d_world"].shape == (2, 3, H, W, 3)
    assert full["camera_pose"].shape == (2, 3, 4, 4)
    assert full["intrinsics"].shape == (2, 3, 3, 3)
    torch.testing.assert_close(full["depth"], full["pts3d_self"][..., 2])
    assert (full["conf_self"] >= 1).all() and (full["rgb"].abs() < 1).all()


def test_spatial_channels_are_encoder_then_hooks(model, frames):
    with torch.no_grad():
        enc = model.encode(frames[:, 0])
        state, memory = model.init_state(2)
        tokens, _, _ = model.step(state, memory, enc)
    c = CUT3R_TINY
    assert tokens.spatial.shape == (2, H // 16, W // 16, c.spatial_dim)
    # Channels 0:C_enc are the encoder output itself, on the row-major grid.
    torch.testing.assert_close(tokens.spatial[..., : c.enc_dim].reshape(2, -1, c.enc_dim), enc.tokens)
    # The last D_dec channels are layer-normalised tokens (the final block after dec_norm).
    last = tokens.spatial[..., -c.dec_dim :]
    unscaled = (last - model.dec_norm.bias) / model.dec_norm.weight
    torch.testing.assert_close(unscaled.mean(-1), torch.zeros(unscaled.shape[:-1]), atol=1e-4, rtol=0)
    torch.testing.assert_close(
        unscaled.var(-1, unbiased=False), torch.ones(unscaled.shape[:-1]), atol=1e-3, rtol=0
    )


def test_first_frame_uses_pose_token_later_frames_read_memory(model, frames):
    def tokens_per_frame():
        with torch.no_grad():
            state, memory = model.init_state(2)
            out = []
            for t in range(2):
                tokens, state, memory = model.step(state, memory, model.encode(frames[:, t]))
                out.append(tokens.pose.clone())
        return out

    before = tokens_per_frame()
    with torch.no_grad():
        model.pose_retriever.mem.add_(0.5)  # the initial memory only matters from frame 1 on
    after = tokens_per_frame()
    with torch.no_grad():
        model.pose_retriever.mem.sub_(0.5)
    torch.testing.assert_close(after[0], before[0])
    assert not torch.allclose(after[1], before[1])


def test_update_mask_keeps_state_and_memory(model, frames):
    with torch.no_grad():
        state, memory = model.init_state(2)
        enc = model.encode(frames[:, 0])
        _, s_all, m_all = model.step(state, memory, enc)
        _, s_mask, m_mask = model.step(state, memory, enc, update_mask=torch.tensor([True, False]))
    torch.testing.assert_close(s_mask[0], s_all[0])
    torch.testing.assert_close(s_mask[1], state[1])
    torch.testing.assert_close(m_mask.tokens[0], m_all.tokens[0])
    torch.testing.assert_close(m_mask.tokens[1], memory.tokens[1])
    assert not torch.allclose(s_all[1], state[1])
    assert m_mask.primed


def test_decode_accepts_foreign_tokens(model):
    c = CUT3R_TINY
    torch.manual_seed(2)
    tokens = FrameTokens(pose=torch.randn(3, c.dec_dim), spatial=torch.randn(3, 2, 4, c.spatial_dim))
    with torch.no_grad():
        out = model.decode(tokens)
    assert out["pts3d_world"].shape == (3, 32, 64, 3)
    assert out["camera_pose"].shape == (3, 4, 4)
    assert all(torch.isfinite(v).all() for v in out.values())
    with torch.no_grad():  # cached tokens are often stored in half precision
        half = model.decode(FrameTokens(pose=tokens.pose.half(), spatial=tokens.spatial.half()))
    torch.testing.assert_close(half["depth"], out["depth"], rtol=0.02, atol=0.02)


def test_gradients_flow_through_a_sequence(frames):
    model = tiny_teacher(seed=3).train()
    out = model(frames[:1, :2])
    (out["pts3d_world"].square().mean() + out["pose_enc"].square().mean() + out["depth"].mean()).backward()
    for name in (
        "patch_embed.proj.weight",
        "enc_blocks.0.attn.qkv.weight",
        "pose_token",  # frame 0
        "pose_retriever.read_blocks.0.cross_attn.projk.weight",  # frame 1 reads the memory ...
        "pose_retriever.write_blocks.0.mlp.fc1.weight",  # ... that frame 0 wrote
        "register_tokens.weight",
        "dec_blocks_state.0.attn.qkv.weight",
        "downstream_head.final_transform.0.norm1.mlp.1.weight",
        "downstream_head.dpt_cross.head.4.weight",
    ):
        grad = model.get_parameter(name).grad
        assert grad is not None and grad.abs().sum() > 0, name


def test_bfloat16_autocast_matches_float32(model, frames):
    with torch.no_grad():
        ref = model(frames[:, :2])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(frames[:, :2])
    for k in ("depth", "pts3d_world", "rgb"):
        assert low[k].dtype == torch.float32 and torch.isfinite(low[k]).all()
        rel = (low[k] - ref[k]).abs().mean() / ref[k].abs().mean()
        assert rel < 0.05, (k, float(rel))


def test_any_multiple_of_16_and_portrait(model):
    with torch.no_grad():
        out = model(torch.zeros(1, 1, 3, 64, 16))
        assert out["depth"].shape == (1, 1, 64, 16)
        with pytest.raises(ValueError, match="multiple of the patch size"):
            model.encode(torch.zeros(1, 3, 50, 64))


def test_query_reads_the_state_without_writing(model, frames):
    with torch.no_grad():
        state, memory = model.init_state(2)
        _, state, memory = model.step(state, memory, model.encode(frames[:, 0]))
        saved_state, saved_mem = state.clone(), memory.tokens.clone()
        K = torch.tensor([[60.0, 0, W // 2], [0, 60.0, H // 2], [0, 0, 1]]).expand(2, 3, 3)
        raymap = build_raymap(torch.eye(4).expand(2, 4, 4), K, H, W)
        out = model.query(state, memory, raymap)
        out_masked = model.query(state, memory, raymap, add_masked_img_token=True)
    torch.testing.assert_close(state, saved_state)
    torch.testing.assert_close(memory.tokens, saved_mem)
    assert out["pts3d_self"].shape == (2, H, W, 3) and out["rgb"].shape == (2, H, W, 3)
    assert not torch.allclose(out["pts3d_self"], out_masked["pts3d_self"])


def test_encoded_frame_positions_are_row_major(model):
    with torch.no_grad():
        enc: EncodedFrame = model.encode(torch.zeros(1, 3, H, W))
    assert enc.grid == (2, 3)
    assert enc.pos.tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]


def test_pose_and_pointmap_activations():
    raw = torch.tensor([[0.3, -0.4, 0.0, -0.5, 0.5, 0.5, 0.5]])
    pose = pose_activation(raw)
    d = 0.5  # |t_raw|
    torch.testing.assert_close(pose[0, :3], raw[0, :3] / d * torch.expm1(torch.tensor(d)))
    torch.testing.assert_close(pose[0, 3:], torch.tensor([0.5, -0.5, -0.5, -0.5]))  # unit, w >= 0
    # 90 degrees about z: x -> y.
    c = 2**-0.5
    T = pose_to_matrix(torch.tensor([[1.0, 2.0, 3.0, c, 0.0, 0.0, c]]))[0]
    torch.testing.assert_close(T[:3, :3] @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]))
    torch.testing.assert_close(T[:3, 3], torch.tensor([1.0, 2, 3]))
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0, 0, 1]))
    v = torch.tensor([[3.0, 0.0, 4.0]])
    torch.testing.assert_close(pointmap_activation(v), v / 5 * torch.expm1(torch.tensor(5.0)))


def test_raymap_keeps_the_plus_t_quirk():
    K = torch.tensor([[[50.0, 0, 8], [0, 50.0, 4], [0, 0, 1]]])
    c2w = torch.eye(4)[None].clone()
    c2w[0, :3, 3] = torch.tensor([1.0, 0, 0])
    rays = build_raymap(c2w, K, 8, 16)  # (1, 6, H, W)
    assert rays.shape == (1, 6, 8, 16)
    torch.testing.assert_close(rays[0, :3, 5, 7], torch.tensor([1.0, 0, 0]))  # camera centre everywhere
    # At the principal point the camera ray is +z; the upstream quirk adds t before normalising.
    torch.testing.assert_close(rays[0, 3:, 4, 8], torch.tensor([1.0, 0, 1]) / 2**0.5)
