"""The teacher's one frame loop (fr3d_core/teacher/stream.py)."""

from __future__ import annotations

import torch

from fr3d_core.teacher.stream import stream

from .helpers import tiny_teacher


def _images(T: int = 5, B: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.rand(T, B, 3, 32, 48, generator=g) * 2 - 1


@torch.no_grad()
def test_the_stream_is_the_step_loop_with_state_and_memory_carried():
    teacher, images = tiny_teacher(), _images()
    state, memory = teacher.init_state(1)
    by_hand = []
    for x in images:
        tokens, state, memory = teacher.step(state, memory, teacher.encode(x))
        by_hand.append((tokens, state))
    got = list(stream(teacher, (teacher.encode(x) for x in images)))
    assert [s.t for s in got] == list(range(len(images)))
    for s, (tokens, st) in zip(got, by_hand, strict=True):
        assert torch.equal(s.tokens.pose, tokens.pose) and torch.equal(s.tokens.spatial, tokens.spatial)
        assert torch.equal(s.state, st)
    assert torch.equal(got[-1].memory.tokens, memory.tokens)


@torch.no_grad()
def test_a_stream_resumed_from_a_steps_state_goes_on_as_one_stream():
    """What the extraction relies on between its encode batches."""
    teacher, images = tiny_teacher(seed=1), _images(T=6)
    whole = list(stream(teacher, (teacher.encode(x) for x in images)))
    first = list(stream(teacher, (teacher.encode(x) for x in images[:2])))
    rest = list(stream(teacher, (teacher.encode(x) for x in images[2:]), state=first[-1].state,
                       memory=first[-1].memory))
    for a, b in zip(whole, first + rest, strict=True):
        assert torch.equal(a.tokens.pose, b.tokens.pose) and torch.equal(a.tokens.spatial, b.tokens.spatial)
    assert not torch.equal(whole[2].tokens.pose, list(stream(teacher, [teacher.encode(images[2])]))[0].tokens.pose)


def test_gradients_follow_the_callers_grad_mode():
    teacher, images = tiny_teacher(seed=2).train(), _images(T=2)
    with torch.no_grad():
        assert not any(s.tokens.pose.requires_grad for s in stream(teacher, (teacher.encode(x) for x in images)))
    assert all(s.tokens.pose.requires_grad for s in stream(teacher, (teacher.encode(x) for x in images)))


def test_cut_every_cuts_the_gradient_through_the_recurrence_not_the_values():
    teacher, images = tiny_teacher(seed=3).train(), _images(T=4)
    with torch.no_grad():
        enc = [teacher.encode(x) for x in images]
    for e in enc:
        e.tokens.requires_grad_(True)
    whole = list(stream(teacher, enc))
    cut = list(stream(teacher, enc, cut_every=2))
    assert all(torch.allclose(a.tokens.pose, b.tokens.pose) for a, b in zip(whole, cut))
    # a random readout: the plain sum of a layer-normed token is constant, its gradient rounding noise
    w = torch.randn(cut[3].tokens.pose.shape, generator=torch.Generator().manual_seed(0))
    grads = torch.autograd.grad((cut[3].tokens.pose * w).sum(), [e.tokens for e in enc], allow_unused=True)
    assert grads[0] is None or not grads[0].any()  # frame 0 is behind the cut before frame 2
    assert grads[2] is not None and grads[2].abs().max() > 1e-4
    full = torch.autograd.grad((whole[3].tokens.pose * w).sum(), [enc[0].tokens], allow_unused=True)[0]
    assert full is not None and full.abs().max() > 1e-4
