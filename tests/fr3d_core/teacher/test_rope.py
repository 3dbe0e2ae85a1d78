"""RoPE-2D: direct angles (negative positions work), rotate-half pairing, relative-position property."""

from __future__ import annotations

import math

import torch

from fr3d_core.teacher.rope import RoPE2D


def _hand_rotation(x: list[float], row: int, col: int, base: float) -> list[float]:
    """Rotate a head vector (d = 8) the way the spec describes, one 2x2 rotation at a time."""
    d = len(x)
    quarter = d // 4
    out = list(x)
    for half, position in ((0, row), (1, col)):
        offset = half * d // 2
        for j in range(quarter):
            a, b = offset + j, offset + j + quarter  # rotate-half pairing: j with j + d/4
            angle = position * base ** (-j / quarter)
            out[a] = x[a] * math.cos(angle) - x[b] * math.sin(angle)
            out[b] = x[b] * math.cos(angle) + x[a] * math.sin(angle)
    return out


def test_matches_hand_computation_at_negative_positions():
    rope = RoPE2D(100.0)
    x = [0.3, -1.2, 0.7, 2.0, -0.5, 0.9, 1.1, -0.4]
    for row, col in ((-1, -1), (-3, 5), (0, 0), (7, -2)):
        got = rope(torch.tensor(x).view(1, 1, 1, 8), torch.tensor([[row, col]]))
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got.view(-1), torch.tensor(_hand_rotation(x, row, col, 100.0)))


def test_position_zero_is_identity_and_norm_is_kept():
    rope = RoPE2D(100.0)
    x = torch.randn(2, 3, 5, 16)
    torch.testing.assert_close(rope(x, torch.zeros(5, 2, dtype=torch.long)), x)
    pos = torch.randint(-20, 20, (5, 2))
    torch.testing.assert_close(rope(x, pos).norm(dim=-1), x.norm(dim=-1))


def test_scores_depend_only_on_the_position_difference():
    torch.manual_seed(0)
    rope = RoPE2D(100.0)
    q, k = torch.randn(1, 1, 1, 32), torch.randn(1, 1, 1, 32)

    def score(p1, p2):
        return (rope(q, torch.tensor([p1])) * rope(k, torch.tensor([p2]))).sum()

    base = score((-1, -1), (3, 4))
    for shift in ((5, 2), (-7, 11), (1, -9)):
        p1, p2 = (-1 + shift[0], -1 + shift[1]), (3 + shift[0], 4 + shift[1])
        torch.testing.assert_close(score(p1, p2), base, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(score((-1, -1), (3, 5)), base)  # a different offset gives a different score


def test_batched_positions_and_dtype():
    rope = RoPE2D(100.0)
    x = torch.randn(2, 2, 4, 8)
    pos = torch.randint(-3, 3, (2, 4, 2))
    for b in range(2):
        torch.testing.assert_close(rope(x, pos)[b : b + 1], rope(x[b : b + 1], pos[b]))
    assert rope(x.bfloat16(), pos).dtype == torch.bfloat16
