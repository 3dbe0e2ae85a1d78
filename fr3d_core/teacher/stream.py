"""The teacher's frame loop, written once: encoded frames in, each frame's tokens out, state and memory carried.

    for s in stream(teacher, (teacher.encode(x) for x in images)):   # EncodedFrames, in order
        s.tokens                               # FrameTokens of frame s.t: what the heads decode, what is cached
        s.state, s.memory                      # after frame s.t: what the ray query (CUT3R-Prompt) reads

Every consumer (the extraction's token blocks, the batched forward, the runtime profile, CUT3R-Prompt and the
teacher trainer's readouts) iterates it and takes what it needs at each step: the loop itself, and so the
numerics the token stores hold, is this one. Gradients follow the caller's grad mode, as in a plain loop.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import NamedTuple

from torch import Tensor

from fr3d_core.teacher.memory import PoseMemory
from fr3d_core.teacher.tokens import EncodedFrame, FrameTokens


class Step(NamedTuple):
    """One frame stepped through: its index in the stream, its tokens, and the state and memory after it."""

    t: int
    tokens: FrameTokens
    state: Tensor
    memory: PoseMemory


def stream(teacher, frames: Iterable[EncodedFrame], batch: int = 1, state: Tensor | None = None,
           memory: PoseMemory | None = None, cut_every: int | None = None) -> Iterator[Step]:
    """Step ``teacher`` through ``frames`` in order, from ``state`` and ``memory`` (None: the initial ones for
    ``batch`` sequences, made when the first frame is asked for).

    ``cut_every``: for training through the recurrence, the gradient of state and memory is cut before every
    ``cut_every``-th frame (truncated backpropagation through time; None: never)."""
    for t, frame in enumerate(frames):
        if state is None:
            state, memory = teacher.init_state(batch)
        elif cut_every and t % cut_every == 0:
            state, memory = state.detach(), PoseMemory(memory.tokens.detach(), memory.primed)
        tokens, state, memory = teacher.step(state, memory, frame)
        yield Step(t, tokens, state, memory)
