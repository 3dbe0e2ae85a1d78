"""The CUT3R-style teacher, split into the stages FR3D needs.

    encoded = teacher.encode(images)                       # per frame, independent of the past
    state, memory = teacher.init_state(B)                  # once per sequence
    tokens, state, memory = teacher.step(state, memory, encoded)
    out = teacher.decode(tokens)                           # also decodes a student's forecast tokens

A sequence is stepped through by :func:`fr3d_core.teacher.stream.stream` (the one frame loop).

Parameter names reproduce the official ``cut3r_512_dpt_4_64.pth`` keys, which is why the encoder and
decoder modules are attributes of :class:`Teacher` itself rather than of sub-modules. Batch first
everywhere; images are (B, 3, H, W) in [-1, 1] with H and W multiples of 16 (see ``preprocess``).
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor, nn

from fr3d_core.teacher.blocks import DecoderBlock
from fr3d_core.weights import init_weights
from fr3d_core.teacher.config import TeacherConfig
from fr3d_core.teacher.decoder import run_decoders, state_positions
from fr3d_core.teacher.encoder import PatchEmbed, build_encoder_blocks, run_encoder
from fr3d_core.teacher.focal import estimate_focal, intrinsics_from_focal
from fr3d_core.teacher.heads import build_downstream_head, pose_to_matrix
from fr3d_core.teacher.memory import PoseMemory, PoseRetriever
from fr3d_core.teacher.rope import RoPE2D
from fr3d_core.teacher.stream import stream
from fr3d_core.teacher.tokens import EncodedFrame, FrameTokens


# parameter-name prefixes of the ray-map encoder (the readout of a query camera, CUT3R-Prompt's path)
RAY_PATH = ("patch_embed_ray_map.", "enc_blocks_ray_map.", "enc_norm_ray_map.")
# parameter-name prefixes of the image encoder (what CUT3R trains frozen, freeze='encoder')
IMAGE_ENCODER = ("patch_embed.", "enc_blocks.", "enc_norm.")
# parameter-name prefix of the heads (pointmaps, confidences, pose, intrinsics, RGB)
HEADS = ("downstream_head.",)


class Teacher(nn.Module):
    """CUT3R: image encoder, recurrent state + pose memory, interleaved decoders, DPT or linear heads.

    Args:
        config: dimensions; see :mod:`fr3d_core.teacher.config` for the presets.
    """

    def __init__(self, config: TeacherConfig):
        super().__init__()
        self.config = c = config
        rope = RoPE2D(c.rope_base)
        eps = c.norm_eps

        # Image encoder (dec[0] is its normalised output).
        self.patch_embed = PatchEmbed(3, c.enc_dim, c.patch_size)
        self.enc_blocks = build_encoder_blocks(
            c.enc_depth, c.enc_dim, c.enc_heads, c.mlp_ratio, rope, eps, c.enc_rope_fp16
        )
        self.enc_norm = nn.LayerNorm(c.enc_dim, eps=eps)

        # Ray-map encoder for state readout; the official one runs RoPE in float32.
        self.patch_embed_ray_map = PatchEmbed(6, c.enc_dim, c.patch_size)
        self.enc_blocks_ray_map = build_encoder_blocks(
            c.ray_enc_depth, c.enc_dim, c.ray_heads, c.mlp_ratio, rope, eps
        )
        self.enc_norm_ray_map = nn.LayerNorm(c.enc_dim, eps=eps)
        self.masked_img_token = nn.Parameter(torch.zeros(1, c.enc_dim))
        self.masked_ray_map_token = nn.Parameter(torch.zeros(1, c.enc_dim))

        # State and the two interleaved decoders.
        self.register_tokens = nn.Embedding(c.state_size, c.enc_dim)
        self.decoder_embed = nn.Linear(c.enc_dim, c.dec_dim)
        self.decoder_embed_state = nn.Linear(c.enc_dim, c.dec_dim)
        self.pose_token = nn.Parameter(torch.zeros(1, 1, c.dec_dim))
        self.dec_blocks = nn.ModuleList(
            DecoderBlock(c.dec_dim, c.dec_heads, c.mlp_ratio, rope, eps) for _ in range(c.dec_depth)
        )
        self.dec_blocks_state = nn.ModuleList(
            DecoderBlock(c.dec_dim, c.state_dec_heads, c.mlp_ratio, rope, eps) for _ in range(c.dec_depth)
        )
        self.dec_norm = nn.LayerNorm(c.dec_dim, eps=eps)
        self.dec_norm_state = nn.LayerNorm(c.dec_dim, eps=eps)

        self.pose_retriever = PoseRetriever(
            c.enc_dim,
            c.dec_dim,
            c.mem_size,
            c.mem_heads,
            c.mem_read_depth,
            c.mem_write_depth,
            c.mlp_ratio,
            eps,
        )
        self.downstream_head = build_downstream_head(c, rope)
        self._init_weights()

    def _init_weights(self) -> None:
        self.apply(init_weights)
        learned_tokens = (
            self.pose_token,
            self.masked_img_token,
            self.masked_ray_map_token,
            self.register_tokens.weight,
            self.pose_retriever.mem,
            self.pose_retriever.masked_token,
        )
        for p in learned_tokens:
            nn.init.trunc_normal_(p, std=0.02)
        # Start the pose head at the identity rotation: a near-zero quaternion has no stable direction.
        with torch.no_grad():
            self.downstream_head.pose_head.mlp.fc2.bias[3] = 1.0

    # ----------------------------------------------------------------------------------- encoders

    def encode(self, images: Tensor) -> EncodedFrame:
        """Image encoder.

        Args:
            images: (B, 3, H, W) in [-1, 1], H and W multiples of the patch size.

        Returns:
            EncodedFrame: tokens (B, N, C_enc), pos (N, 2), grid (h, w), N = h * w.
        """
        images = images.to(self.patch_embed.proj.weight.dtype)
        return run_encoder(images, self.patch_embed, self.enc_blocks, self.enc_norm)

    def encode_raymap(self, raymap: Tensor, add_masked_img_token: bool = False) -> EncodedFrame:
        """Ray-map encoder, for a view that has a ray map and no image.

        Args:
            raymap: (B, 6, H, W) from :func:`fr3d_core.teacher.raymap.build_raymap`.
            add_masked_img_token: add ``masked_img_token`` as the training path does for ray-only views;
                the official step-wise inference paths leave it out.
        """
        raymap = raymap.to(self.patch_embed_ray_map.proj.weight.dtype)
        enc = run_encoder(raymap, self.patch_embed_ray_map, self.enc_blocks_ray_map, self.enc_norm_ray_map)
        if add_masked_img_token:
            enc.tokens = enc.tokens + self.masked_img_token
        return enc

    # ------------------------------------------------------------------------------- recurrence

    def init_state(self, batch: int) -> tuple[Tensor, PoseMemory]:
        """Initial state (B, S, D_dec) and pose memory (B, M, 2 * D_dec), not yet primed."""
        state = self.decoder_embed_state(self.register_tokens.weight)  # (S, D_dec)
        return state.expand(batch, -1, -1), PoseMemory(self.pose_retriever.initial(batch), primed=False)

    def step(
        self, state: Tensor, memory: PoseMemory, encoded: EncodedFrame, update_mask: Tensor | None = None
    ) -> tuple[FrameTokens, Tensor, PoseMemory]:
        """Read the state with one frame and update state and pose memory.

        Args:
            state: (B, S, D_dec).
            memory: pose memory; unprimed means this is the sequence's first frame (learned pose token).
            encoded: the frame's encoder output.
            update_mask: (B,) bool; where False the returned state and memory tokens are the old ones
                (the frame is still read out). None updates all.

        Returns:
            tokens (pose (B, D_dec), spatial (B, h, w, C_spatial)), new state, new memory (primed).
        """
        summary = encoded.tokens.mean(dim=1)  # (B, C_enc)
        tokens, new_state = self._read_out(state, memory, encoded, summary)
        new_mem = self.pose_retriever.write(memory.tokens, summary, tokens.pose)
        if update_mask is not None:
            keep = ~update_mask.to(device=state.device, dtype=torch.bool)[:, None, None]
            new_state = torch.where(keep, state, new_state)
            new_mem = torch.where(keep, memory.tokens, new_mem)
        return tokens, new_state, PoseMemory(new_mem, primed=True)

    def _read_out(
        self, state: Tensor, memory: PoseMemory, encoded: EncodedFrame, summary: Tensor
    ) -> tuple[FrameTokens, Tensor]:
        """Pose token in, both decoders, hooks out. Returns (tokens, state after the state decoder)."""
        B = encoded.tokens.shape[0]
        if memory.primed:
            z = self.pose_retriever.read(memory.tokens, summary)  # (B, D_dec)
        else:
            z = self.pose_token[:, 0].expand(B, -1)
        img = torch.cat([z[:, None], self.decoder_embed(encoded.tokens)], dim=1)  # (B, N + 1, D_dec)
        # The pose token sits at (-1, -1), outside the patch grid.
        img_pos = torch.cat([encoded.pos.new_full((1, 2), -1), encoded.pos], dim=0)
        state_pos = state_positions(state.shape[1], self.config.state_grid_width, state.device)
        new_state, layers = run_decoders(
            img, img_pos, state, state_pos, self.dec_blocks, self.dec_blocks_state, self.dec_norm,
            self.dec_norm_state,
        )  # fmt: skip
        _, h1, h2, h3 = self.config.hooks
        hooks = [encoded.tokens] + [layers[i - 1][:, 1:] for i in (h1, h2, h3)]
        h, w = encoded.grid
        spatial = torch.cat(hooks, dim=-1).reshape(B, h, w, -1)  # (B, h, w, C_enc + 3 D_dec)
        return FrameTokens(pose=layers[-1][:, 0], spatial=spatial), new_state

    # ---------------------------------------------------------------------------------- readout

    def decode(self, tokens: FrameTokens, with_intrinsics: bool = True) -> dict[str, Tensor]:
        """Heads on one frame's tokens (from :meth:`step` or forecast by a student).

        Args:
            tokens: pose (B, D_dec) and spatial (B, h, w, C_spatial), any float dtype (cached tokens are
                often half precision); the image is (16h, 16w).
            with_intrinsics: also estimate the focal length (10 reweighting passes over the pointmap).

        Returns:
            depth (B, H, W) z of the self pointmap; pts3d_self (B, H, W, 3) current camera frame;
            conf_self (B, H, W); pts3d_world (B, H, W, 3) first frame's camera frame; conf_world (B, H, W);
            rgb (B, H, W, 3) in (-1, 1); pose_enc (B, 7) [t, q (w, x, y, z)]; camera_pose (B, 4, 4)
            camera-to-world in the first frame's OpenCV camera frame; intrinsics (B, 3, 3) if asked for.
            All float32.
        """
        dtype = self.pose_token.dtype
        out = self.downstream_head(tokens.pose.to(dtype), tokens.spatial.to(dtype))
        out["depth"] = out["pts3d_self"][..., 2]
        out["camera_pose"] = pose_to_matrix(out["pose_enc"])
        if with_intrinsics:
            _, H, W, _ = out["pts3d_self"].shape
            out["intrinsics"] = intrinsics_from_focal(estimate_focal(out["pts3d_self"]), H, W)
        return out

    def decode_geometry(self, tokens: FrameTokens, with_intrinsics: bool = True) -> dict[str, Tensor]:
        """The part of :meth:`decode` that forecasting is scored on, at a third of its cost (no world or
        RGB DPT): depth, pts3d_self, conf_self, pose_enc, camera_pose and (optionally) intrinsics."""
        dtype = self.pose_token.dtype
        pts, conf = self.downstream_head.self_pointmap(tokens.spatial.to(dtype))
        out = {"pts3d_self": pts, "conf_self": conf, "depth": pts[..., 2], **self.decode_pose(tokens.pose)}
        if with_intrinsics:
            _, H, W, _ = pts.shape
            out["intrinsics"] = intrinsics_from_focal(estimate_focal(pts), H, W)
        return out

    def decode_pose(self, pose: Tensor) -> dict[str, Tensor]:
        """Camera pose from pose tokens (B, D_dec) alone: pose_enc (B, 7) and camera_pose (B, 4, 4)."""
        enc = self.downstream_head.pose(pose.to(self.pose_token.dtype))
        return {"pose_enc": enc, "camera_pose": pose_to_matrix(enc)}

    def query(
        self, state: Tensor, memory: PoseMemory, raymap: Tensor, add_masked_img_token: bool = False,
        with_intrinsics: bool = True,
    ) -> dict[str, Tensor]:
        """State readout for a query camera: ray-map encoder, memory read, decoders, heads; no write-back.

        Args:
            state, memory: after the last observed frame.
            raymap: (B, 6, H, W) query ray map.
            add_masked_img_token: see :meth:`encode_raymap`.
            with_intrinsics: see :meth:`decode`.

        Returns:
            The :meth:`decode` dict; pts3d_self is in the query camera's frame.
        """
        encoded = self.encode_raymap(raymap, add_masked_img_token)
        tokens, _ = self._read_out(state, memory, encoded, encoded.tokens.mean(dim=1))
        return self.decode(tokens, with_intrinsics)

    def forward(self, images: Tensor, state_after: int | None = None) -> dict[str, Tensor]:
        """Whole sequence: encode every frame, step through time, decode every frame.

        Args:
            images: (B, T, 3, H, W) in [-1, 1].
            state_after: also return the state and pose memory after this frame (0-based) as ``"state"`` and
                ``"memory"``, in the same graph, so a readout of them (:meth:`query`) trains through the image
                steps without running them twice.

        Returns:
            The :meth:`decode` dict with a time axis after the batch axis, e.g. depth (B, T, H, W).
        """
        B, T = images.shape[:2]
        # Encoder and heads are per-frame, so they run on all B*T frames at once; only the step recurs.
        enc = self.encode(images.flatten(0, 1))
        frame_tokens = enc.tokens.unflatten(0, (B, T))  # (B, T, N, C_enc)
        poses, spatials = [], []
        frames = (EncodedFrame(tokens=frame_tokens[:, t], pos=enc.pos, grid=enc.grid) for t in range(T))
        for s in stream(self, frames, B):
            poses.append(s.tokens.pose)
            spatials.append(s.tokens.spatial)
            if s.t == state_after:
                kept = {"state": s.state, "memory": s.memory}
        stacked = FrameTokens(
            pose=torch.stack(poses, 1).flatten(0, 1), spatial=torch.stack(spatials, 1).flatten(0, 1)
        )
        out = {k: v.unflatten(0, (B, T)) for k, v in self.decode(stacked).items()}
        return {**out, **kept} if state_after is not None else out

    # ------------------------------------------------------------------------------------ utils

    def parameters_under(self, prefixes: tuple[str, ...]) -> list[nn.Parameter]:
        """The weights whose names start with one of ``prefixes`` (``RAY_PATH``, ``IMAGE_ENCODER``, ``HEADS``...)."""
        return [p for n, p in self.named_parameters() if n.startswith(prefixes)]

    def ray_path_parameters(self) -> list[nn.Parameter]:
        """The ray-map encoder's weights: all that CUT3R-Prompt's readout has that the image path has not."""
        return self.parameters_under(RAY_PATH)

    def image_encoder_parameters(self) -> list[nn.Parameter]:
        """The image encoder's weights: all that a frame's tokens depend on before the state is read."""
        return self.parameters_under(IMAGE_ENCODER)

    def head_parameters(self) -> list[nn.Parameter]:
        """The heads' weights (pointmaps, confidences, pose, intrinsics): what reads the decoders' tokens out."""
        return self.parameters_under(HEADS)

    def freeze(self) -> Teacher:
        """Frozen-teacher mode: eval() and no gradients. Returns self."""
        self.eval()
        self.requires_grad_(False)
        return self

    def num_parameters(self) -> int:
        """Number of (unique) parameters."""
        return sum(p.numel() for p in self.parameters())


def token_shapes(
    config: TeacherConfig, height: int, width: int, batch: int = 1
) -> dict[str, tuple[int, ...]]:
    """Shapes of one frame's tokens at (height, width), from the modules run on the meta device
    (no weights, no compute, so the full-size preset costs nothing).

    Returns:
        encoder (B, N, C_enc), state (B, S, D_dec), memory (B, M, 2 D_dec), pose (B, D_dec),
        spatial (B, h, w, C_spatial).
    """
    model = _meta_teacher(config)
    with torch.device("meta"):
        encoded = model.encode(torch.empty(batch, 3, height, width))
        state, memory = model.init_state(batch)
        memory = PoseMemory(memory.tokens, primed=True)  # a later frame: exercise the memory read too
        tokens, state, memory = model.step(state, memory, encoded)
    return {
        "encoder": tuple(encoded.tokens.shape),
        "state": tuple(state.shape),
        "memory": tuple(memory.tokens.shape),
        "pose": tuple(tokens.pose.shape),
        "spatial": tuple(tokens.spatial.shape),
    }


@functools.lru_cache(maxsize=4)
def _meta_teacher(config: TeacherConfig) -> Teacher:
    with torch.device("meta"):
        return Teacher(config)
