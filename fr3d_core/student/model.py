"""The FR3D forecaster: a spatial masked transformer M_F and a pose masked transformer M_z that share
information through cross-attention, forecasting the next frame's teacher tokens from the last N.

    student = Forecaster(config)
    pose_next, spatial_next = student.forecast(pose_ctx, spatial_ctx)      # teacher space, one step
    out = teacher.decode(FrameTokens(pose_next, spatial_next))            # depth, pose, intrinsics

Inside, tokens are standardised per channel with statistics of the training store (buffers, saved with
the weights; identity until :meth:`set_token_stats`), the future frame's slot holds learned mask tokens,
and one forward pass predicts it (no iterative refinement). Model code only: no I/O.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fr3d_core.student.config import StudentConfig
from fr3d_core.student.layers import PoseLayer, ShareBlock, SpatialLayer
from fr3d_core.weights import init_weights  # the same trunc-normal(0.02) Linear / unit LayerNorm init


class Forecaster(nn.Module):
    """Args:
        config: see :mod:`fr3d_core.student.config`; ``pose_stream`` / ``share`` select the ablation.
    """

    def __init__(self, config: StudentConfig):
        super().__init__()
        self.config = c = config
        Df, Dz, Cs, Cz = c.spatial_hidden, c.pose_hidden, c.spatial_dim, c.pose_dim
        h, w = c.grid
        self.register_buffer("spatial_mean", torch.zeros(Cs))
        self.register_buffer("spatial_std", torch.ones(Cs))
        self.register_buffer("pose_mean", torch.zeros(Cz))
        self.register_buffer("pose_std", torch.ones(Cz))

        self.spatial_in = nn.Linear(Cs, Df)
        self.spatial_mask = nn.Parameter(torch.zeros(Df))
        self.spatial_pos = nn.Parameter(torch.zeros(h, w, Df))  # learned 2D table at the training grid
        self.spatial_time = nn.Parameter(torch.zeros(c.frames, Df))
        self.spatial_layers = nn.ModuleList(
            SpatialLayer(Df, c.spatial_heads, c.mlp_ratio, c.dropout) for _ in range(c.spatial_layers))
        self.spatial_norm = nn.LayerNorm(Df)
        self.spatial_out = nn.Linear(Df, Cs)
        learned = [self.spatial_mask, self.spatial_pos, self.spatial_time]
        if c.pose_stream:
            self.pose_in = nn.Linear(Cz, Dz)
            self.pose_mask = nn.Parameter(torch.zeros(Dz))
            self.pose_time = nn.Parameter(torch.zeros(c.frames, Dz))
            self.pose_layers = nn.ModuleList(
                PoseLayer(Dz, c.pose_heads, c.mlp_ratio, c.dropout) for _ in range(c.pose_layers))
            self.pose_norm = nn.LayerNorm(Dz)
            self.pose_out = nn.Linear(Dz, Cz)
            learned += [self.pose_mask, self.pose_time]
        if c.share:
            self.share = nn.ModuleList(
                ShareBlock(Df, Dz, c.spatial_heads, c.pose_heads, c.dropout) for _ in range(c.cross_layers))
        # Layers run in stages; a sharing block (when on) closes each stage, so the blocks sit evenly
        # spaced through both depths, the last one just before the output heads.
        stages = c.cross_layers if c.pose_stream else 1
        self._spatial_stages = [a.tolist() for a in np.array_split(np.arange(c.spatial_layers), stages)]
        self._pose_stages = ([a.tolist() for a in np.array_split(np.arange(c.pose_layers), stages)]
                             if c.pose_stream else [])
        self.apply(init_weights)
        for p in learned:
            nn.init.trunc_normal_(p, std=0.02)
        # Zero output weights (DINO-Foresight): with residual prediction the untrained model is Copy Last.
        outs = [self.spatial_out] + ([self.pose_out] if c.pose_stream else [])
        for lin in outs:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    # ----------------------------------------------------------------------------- normalisation

    @torch.no_grad()
    def set_token_stats(self, pose_mean: Tensor, pose_std: Tensor, spatial_mean: Tensor, spatial_std: Tensor) -> None:
        """Per-channel statistics of the training tokens; tokens are standardised with them inside."""
        for buf, v in ((self.pose_mean, pose_mean), (self.pose_std, pose_std),
                       (self.spatial_mean, spatial_mean), (self.spatial_std, spatial_std)):
            buf.copy_(torch.as_tensor(v, dtype=buf.dtype))

    def normalise(self, pose: Tensor, spatial: Tensor) -> tuple[Tensor, Tensor]:
        """Teacher space -> model space (per-channel standardisation), any leading dims."""
        return (pose.float() - self.pose_mean) / self.pose_std, (spatial.float() - self.spatial_mean) / self.spatial_std

    def denormalise(self, pose: Tensor, spatial: Tensor) -> tuple[Tensor, Tensor]:
        """Model space -> teacher space (what the teacher's heads decode)."""
        return pose * self.pose_std + self.pose_mean, spatial * self.spatial_std + self.spatial_mean

    # ----------------------------------------------------------------------------------- forward

    def _spatial_positions(self, h: int, w: int) -> Tensor:
        pos = self.spatial_pos
        if (h, w) != tuple(pos.shape[:2]):
            pos = F.interpolate(pos.permute(2, 0, 1)[None], size=(h, w), mode="bilinear",
                                align_corners=False)[0].permute(1, 2, 0)
        return pos.reshape(h * w, -1)

    def forward(self, pose: Tensor, spatial: Tensor) -> tuple[Tensor, Tensor]:
        """Predict the last frame of the window from the ones before it, in model (standardised) space.

        Args:
            pose: (B, T, C_z) with T = context + 1; the last frame's values are never read.
            spatial: (B, T, h, w, C_s), likewise.

        Returns:
            pose (B, C_z) and spatial (B, h, w, C_s) of the last frame. Without the pose stream the pose is
            the last context frame's.
        """
        c = self.config
        B, T, h, w, Cs = spatial.shape
        if T != c.frames:
            raise ValueError(f"forecaster expects {c.frames} frames (context {c.context} + 1), got {T}")
        N = h * w
        ctx_s = spatial[:, :-1]
        xs = self.spatial_in(ctx_s.reshape(B, T - 1, N, Cs))
        # The future slot is the mask token only: its true tokens never enter the computation.
        xs = torch.cat([xs, self.spatial_mask.expand(B, 1, N, -1)], dim=1)
        xs = xs + self._spatial_positions(h, w)[None, None] + self.spatial_time[None, :, None]
        if c.pose_stream:
            xz = self.pose_in(pose[:, :-1])
            xz = torch.cat([xz, self.pose_mask.expand(B, 1, -1)], dim=1) + self.pose_time[None]
        for stage, s_idx in enumerate(self._spatial_stages):
            for i in s_idx:
                xs = self.spatial_layers[i](xs)
            if c.pose_stream:
                for i in self._pose_stages[stage]:
                    xz = self.pose_layers[i](xz)
                if c.share:
                    xs, xz = self.share[stage](xs, xz)
        ds = self.spatial_out(self.spatial_norm(xs[:, -1])).reshape(B, h, w, Cs)
        last_s, last_z = spatial[:, -2], pose[:, -2]
        out_s = last_s + ds if c.residual else ds
        if c.pose_stream:
            dz = self.pose_out(self.pose_norm(xz[:, -1]))
            out_z = last_z + dz if c.residual else dz
        else:
            out_z = last_z
        return out_z, out_s

    def step(self, pose_ctx: Tensor, spatial_ctx: Tensor) -> tuple[Tensor, Tensor]:
        """One forecast step in model space from exactly ``context`` frames: (B, N, C_z), (B, N, h, w, C_s)."""
        pose = torch.cat([pose_ctx, pose_ctx[:, -1:]], dim=1)  # placeholder slot; forward never reads it
        spatial = torch.cat([spatial_ctx, spatial_ctx[:, -1:]], dim=1)
        return self(pose, spatial)

    @torch.no_grad()
    def forecast(self, pose_ctx: Tensor, spatial_ctx: Tensor, steps: int = 1) -> tuple[Tensor, Tensor]:
        """Autoregressive rollout in teacher space (each prediction becomes context for the next).

        Args:
            pose_ctx: (B, N, C_z) teacher pose tokens of the last N frames (any float dtype).
            spatial_ctx: (B, N, h, w, C_s).
            steps: future frames to predict.

        Returns:
            pose (B, steps, C_z), spatial (B, steps, h, w, C_s), float32 teacher space.
        """
        zp, sp = self.normalise(pose_ctx, spatial_ctx)
        poses, spatials = [], []
        for _ in range(steps):
            z, s = self.step(zp, sp)
            poses.append(z)
            spatials.append(s)
            zp, sp = torch.cat([zp[:, 1:], z[:, None]], 1), torch.cat([sp[:, 1:], s[:, None]], 1)
        return self.denormalise(torch.stack(poses, 1), torch.stack(spatials, 1))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

