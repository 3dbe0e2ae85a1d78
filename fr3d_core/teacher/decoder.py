"""The two interleaved decoders: image tokens and state tokens cross-attend to each other every layer.

As for the encoder, the decoder modules (``decoder_embed``, ``dec_blocks``, ``dec_blocks_state``,
``dec_norm``, ...) are top-level attributes of the Teacher to match the official keys; this module holds
the positions and the interleaved pass.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def state_positions(n: int, width: int, device: torch.device | str | None = None) -> Tensor:
    """(n, 2) int64 positions of the state tokens on a grid ``width`` columns wide: i -> (i // w, i % w)."""
    i = torch.arange(n, device=device)
    return torch.stack([i // width, i % width], dim=-1)


def run_decoders(
    img: Tensor,
    img_pos: Tensor,
    state: Tensor,
    state_pos: Tensor,
    img_blocks: nn.ModuleList,
    state_blocks: nn.ModuleList,
    img_norm: nn.LayerNorm,
    state_norm: nn.LayerNorm,
) -> tuple[Tensor, list[Tensor]]:
    """Run both decoders in lock step, each layer reading the other stream's previous-layer output.

    state_l = StateBlock_l(state_{l-1}, img_{l-1});  img_l = ImgBlock_l(img_{l-1}, state_{l-1}).

    Args:
        img: (B, N + 1, D) [pose token ; projected encoder tokens].
        img_pos: (N + 1, 2) positions, the pose token's being (-1, -1).
        state: (B, S, D) current state.
        state_pos: (S, 2) state positions.

    Returns:
        new_state (B, S, D) after ``state_norm``, and the image decoder's outputs after every block,
        a list of ``depth`` tensors (B, N + 1, D), the last one after ``img_norm``.
    """
    outputs = []
    for img_blk, state_blk in zip(img_blocks, state_blocks, strict=True):
        state, img = state_blk(state, img, state_pos, img_pos), img_blk(img, state, img_pos, state_pos)
        outputs.append(img)
    outputs[-1] = img_norm(outputs[-1])
    return state_norm(state), outputs
