"""Rigid transforms: inversion round trip, Euler 3-2-1 against its definition."""

from __future__ import annotations

import numpy as np

from fr3d_core import rigid
from tests.fr3d_core.sensors.test_quaternion import _random_rotations


def test_rigid_invert_round_trip():
    R, _ = _random_rotations(10, seed=1)
    T = rigid.make(R, np.random.default_rng(2).normal(size=(10, 3)) * 1000)
    np.testing.assert_allclose(rigid.invert(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-9)
    np.testing.assert_allclose(rigid.invert(T), np.linalg.inv(T), atol=1e-9)
    # Euler 3-2-1 against its definition.
    np.testing.assert_allclose(
        rigid.euler_zyx(0.1, -0.2, 0.3), rigid.rot_z(0.3) @ rigid.rot_y(-0.2) @ rigid.rot_x(0.1)
    )
