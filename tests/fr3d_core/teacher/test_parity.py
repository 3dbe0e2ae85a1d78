"""The teacher against the official CUT3R code, on two small official-format checkpoints with random weights
(``dpt-small``: the 512 release's DPT head; ``linear-small``: the 224 release's linear head).

Per frame t = 0..3, with state and pose memory carried from frame to frame as the official run did: the tokens
(encoder output, decoder blocks 2, 3 and 4), the pose token into and out of the decoder, the state, the pose
memory, every head, the camera matrix and the focal; then the ray-map query of the state after frame 3. Each
key must match the official output to 1e-4 relative (max |diff| / max |ref| over frames). Here the worst key
is 2.6e-5; the ray-map encoder's 16 heads are worth 2.6e-2 and the linear head's z folding 1.4. The encoder's
float16 rounding around RoPE is worth only ~7e-5 on these small models, so this tolerance does not check it.

The references, the inputs and how they were made (official code, commit, quirks) are described in
``tests/fixtures/cut3r_parity/README.md``; regenerating them needs the official code, as that README says.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fr3d_core.teacher.checkpoint import load_official
from fr3d_core.teacher.decoder import state_positions
from fr3d_core.teacher.focal import estimate_focal
from fr3d_core.teacher.model import Teacher

from tests.conftest import PARITY, PARITY_MODELS as MODELS

TOL = 1e-4
FRAMES = 4
HEADS = {  # official output name -> Teacher.decode's
    "pts3d_in_self_view": "pts3d_self",
    "conf_self": "conf_self",
    "rgb": "rgb",
    "camera_pose": "pose_enc",
    "pts3d_in_other_view": "pts3d_world",
    "conf": "conf_world",
    "c2w": "camera_pose",
}
QUERY_KEYS = ("enc", "dec2", "dec3", "dec4", "pose_in", "pose_out", *HEADS, "focal_pinhole")
FRAME_KEYS = (*QUERY_KEYS, "state", "mem")


def _pinhole_focal(pts: torch.Tensor) -> torch.Tensor:
    """The README's well-conditioned focal input built from a pointmap (B, H, W, 3): z = 1 + |z_pred|,
    X = (u - W//2) z / 76.8 + 1e-3 x_pred, Y = (v - H//2) z / 76.8 + 1e-3 y_pred, and its focal (B,)."""
    _, H, W, _ = pts.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    z = 1 + pts[..., 2].abs()
    X = (u - W // 2) * z / 76.8 + 1e-3 * pts[..., 0]
    Y = (v - H // 2) * z / 76.8 + 1e-3 * pts[..., 1]
    return estimate_focal(torch.stack([X, Y, z], dim=-1))


def _record(teacher: Teacher, encoded, tokens, heads: dict, pose_in: torch.Tensor) -> dict[str, np.ndarray]:
    """One frame's (or the query's) quantities under the official names, batch of 1 removed."""
    c = teacher.config
    spatial = tokens.spatial[0].reshape(-1, c.spatial_dim)  # (N, C_enc + 3 D_dec), row-major tokens
    enc, dec2, dec3, dec4 = spatial.split([c.enc_dim, c.dec_dim, c.dec_dim, c.dec_dim], dim=-1)
    assert torch.equal(enc, encoded.tokens[0])  # the spatial tokens start with the encoder output itself
    out = {"enc": enc, "dec2": dec2, "dec3": dec3, "dec4": dec4, "pose_in": pose_in[0], "pose_out": tokens.pose[0]}
    out |= {name: heads[ours][0] for name, ours in HEADS.items()}
    out["focal_raw"] = estimate_focal(heads["pts3d_self"])[0]
    out["focal_pinhole"] = _pinhole_focal(heads["pts3d_self"])[0]
    return {k: v.detach().float().numpy() for k, v in out.items()}


def _pose_in(teacher: Teacher, memory, encoded) -> torch.Tensor:
    """The pose token entering the decoder: the learned one at frame 0, the memory read after."""
    if not memory.primed:
        return teacher.pose_token[:, 0]
    return teacher.pose_retriever.read(memory.tokens, encoded.tokens.mean(dim=1))


def official_run(teacher: Teacher) -> dict[str, np.ndarray]:
    """The official run on the fixture's inputs: frames 0..3 stepped with update on and no reset, then the ray
    query of the state after frame 3 (no write-back). Keys as in the reference files."""
    inputs = np.load(PARITY / "inputs.npz")
    images = torch.from_numpy(inputs["images_u8"]).float() / 127.5 - 1  # (T, 3, H, W)
    raymap = torch.from_numpy(inputs["query_ray_map"]).permute(2, 0, 1)[None]  # stored (H, W, 6)
    got: dict[str, np.ndarray] = {}
    with torch.no_grad():
        state, memory = teacher.init_state(1)
        got["state_init"], got["mem_init"] = state[0].numpy(), memory.tokens[0].numpy()
        for t in range(FRAMES):
            encoded = teacher.encode(images[t : t + 1])
            pose_in = _pose_in(teacher, memory, encoded)
            tokens, state, memory = teacher.step(state, memory, encoded)
            frame = _record(teacher, encoded, tokens, teacher.decode(tokens), pose_in)
            frame |= {"state": state[0].numpy(), "mem": memory.tokens[0].numpy()}
            got |= {f"f{t}/{k}": v for k, v in frame.items()}
        encoded = teacher.encode_raymap(raymap)
        pose_in = _pose_in(teacher, memory, encoded)
        # A step reads out exactly what a query reads (its write-back is dropped here), so it gives the tokens.
        tokens, _, _ = teacher.step(state, memory, encoded)
        query = teacher.query(state, memory, raymap)
        for k, v in teacher.decode(tokens).items():
            torch.testing.assert_close(query[k], v, rtol=0, atol=0, msg=f"query {k} differs from the step's")
        got |= {f"query/{k}": v for k, v in _record(teacher, encoded, tokens, query, pose_in).items()}
    return got


def _rel(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(got - ref).max() / max(float(np.abs(ref).max()), 1e-30))


@pytest.fixture(scope="module", params=MODELS)
def parity(request, parity_checkpoints):
    name = request.param
    teacher = load_official(parity_checkpoints[name])  # no config: the sizes come from the file
    return name, teacher, dict(np.load(PARITY / f"{name}-reference.npz")), official_run(teacher)


def test_sizes_come_from_the_checkpoint(parity):
    name, teacher, ref, _ = parity
    c = teacher.config
    assert (c.enc_dim, c.enc_depth, c.enc_heads, c.ray_heads) == (64, 3, 2, 16)  # ray heads: upstream's 16
    assert (c.dec_dim, c.dec_depth, c.dec_heads, c.state_dec_heads) == (32, 4, 2, 4)
    assert (c.state_size, c.mem_size, c.mem_heads, c.long_side) == (28, 8, 2, 64)
    assert c.head_type == name.split("-")[0] and c.enc_rope_fp16
    assert list(c.hooks) == ref["hooks"].tolist()
    assert state_positions(c.state_size, c.state_grid_width).tolist() == ref["state_pos"].tolist()


def test_every_token_state_memory_and_head_matches_the_official_code(parity):
    name, _, ref, got = parity
    keys = ["state_init", "mem_init"]
    keys += [f"frames/{k}" for k in FRAME_KEYS] + [f"query/{k}" for k in QUERY_KEYS]
    worst = {}
    for key in keys:
        if key.startswith("frames/"):
            k = key.split("/", 1)[1]
            a = np.stack([got[f"f{t}/{k}"] for t in range(FRAMES)])
            b = np.stack([ref[f"f{t}/{k}"] for t in range(FRAMES)])
        else:
            a, b = got[key], ref[key]
        assert a.shape == b.shape, (key, a.shape, b.shape)
        worst[key] = _rel(a, b)
    failing = {k: f"{v:.2e}" for k, v in worst.items() if not v <= TOL}
    assert not failing, f"{name}: keys off by more than {TOL:g} relative: {failing}"


def test_focal_is_clipped_at_zero_as_upstream(parity):
    """The raw focal of a random-weight pointmap is ill-conditioned (it sits near 0, where tiny pointmap
    differences move it by percents), so only the official clip is checked here: never negative, and 0
    exactly where the official code gives 0 (frame 3 of the DPT model, whose unclipped estimate is below 0)."""
    name, _, ref, got = parity
    for t in [f"f{t}" for t in range(FRAMES)] + ["query"]:
        ours, theirs = float(got[f"{t}/focal_raw"]), float(ref[f"{t}/focal_raw"])
        assert ours >= 0.0, (name, t, ours)
        if theirs == 0.0:
            assert ours == 0.0, (name, t, ours)
    if name == "dpt-small":
        assert float(ref["f3/focal_raw"]) == 0.0


def test_the_linear_self_pointmap_lies_in_front_of_the_camera(parity):
    name, _, _, got = parity
    z = np.stack([got[f"f{t}/pts3d_in_self_view"][..., 2] for t in range(FRAMES)])
    if name == "linear-small":
        assert (z >= 0).all()
    else:  # the DPT head does not fold z, and these random weights put points behind the camera
        assert (z < 0).any()
