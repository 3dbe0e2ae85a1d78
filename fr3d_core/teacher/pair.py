"""The teacher's pair readout: DUSt3R's two-view pass run through CUT3R's own modules.

CUT3R's decoders start from DUSt3R's, which start from CroCo's cross-view completion, so they already match
two views before the recurrent state is trained. The small teacher has no such ancestor, and trained through
the recurrent path alone its decoders never learn to match (the second frame of any window decodes the mean
step). This readout gives them the pair task first: the reference frame's encoder tokens, projected by
``decoder_embed_state`` and placed on the image grid, stand in for the state stream, and the image stream of
the other frame reads them through the same interleaved decoders. The pose token comes from the pose
retriever reading its initial memory, the path a later frame's token takes, so what trains here is what the
recurrent step runs; only the state's content differs (a frame's tokens instead of what the state decoder
wrote).

Everything is a parameter of :class:`~fr3d_core.teacher.model.Teacher`, so a pair-trained teacher is a
teacher of the same structure and file format.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fr3d_core.teacher.decoder import run_decoders
from fr3d_core.teacher.model import Teacher

# Parameter prefixes the pair readout trains: both decoders, their projections and norms, the pose retriever
# and the pose head. The encoder stays frozen (CUT3R trains with freeze='encoder'); the DPTs are not reached.
PAIR_PATH = ("decoder_embed", "dec_blocks", "dec_norm", "pose_retriever.", "downstream_head.pose_head.")


def pair_pose_token(model: Teacher, ref: Tensor, view: Tensor, pos: Tensor) -> Tensor:
    """Output pose token of ``view`` read against ``ref`` in the state stream.

    Args:
        model: the teacher.
        ref, view: (B, N, C_enc) encoder tokens of the reference frame and of the frame whose pose is read.
        pos: (N, 2) their grid positions (both frames share the grid).

    Returns:
        (B, D_dec) pose token after ``dec_norm``; ``model.decode_pose`` of it is the pose of ``view``'s camera
        in ``ref``'s camera frame.
    """
    B = view.shape[0]
    state = model.decoder_embed_state(ref)
    z = model.pose_retriever.read(model.pose_retriever.initial(B), view.mean(dim=1))
    img = torch.cat([z[:, None], model.decoder_embed(view)], dim=1)
    img_pos = torch.cat([pos.new_full((1, 2), -1), pos], dim=0)
    _, layers = run_decoders(img, img_pos, state, pos, model.dec_blocks, model.dec_blocks_state, model.dec_norm,
                             model.dec_norm_state)
    return layers[-1][:, 0]


def pair_path_parameters(model: Teacher) -> list[torch.nn.Parameter]:
    """The weights :func:`pair_pose_token` trains (see ``PAIR_PATH``)."""
    return model.parameters_under(PAIR_PATH)
