"""Unit quaternions (scalar first): round trip with rotation matrices, slerp."""

from __future__ import annotations

import numpy as np

from fr3d_core import rigid
from fr3d_core.sensors import quaternion


def _random_rotations(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return quaternion.wxyz_to_matrix(q), q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quaternion_round_trip_and_order():
    R, q = _random_rotations(50)
    for Ri, qi in zip(R, q):
        back = quaternion.matrix_to_wxyz(Ri)
        assert np.allclose(back, qi) or np.allclose(back, -qi)
    # Scalar first: [cos(a/2), 0, 0, sin(a/2)] is a rotation by a about +z.
    a = 0.7
    np.testing.assert_allclose(
        quaternion.wxyz_to_matrix([np.cos(a / 2), 0, 0, np.sin(a / 2)]), rigid.rot_z(a), atol=1e-12
    )


def test_slerp_endpoints_and_midpoint():
    q0 = [1.0, 0, 0, 0]
    q1 = [np.cos(0.5), 0, 0, np.sin(0.5)]  # 1 rad about z
    np.testing.assert_allclose(quaternion.slerp_wxyz(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(quaternion.slerp_wxyz(q0, q1, 1.0), q1, atol=1e-12)
    np.testing.assert_allclose(
        quaternion.wxyz_to_matrix(quaternion.slerp_wxyz(q0, q1, 0.5)), rigid.rot_z(0.5), atol=1e-12
    )
    # The short way round: -q1 is the same rotation.
    np.testing.assert_allclose(
        quaternion.wxyz_to_matrix(quaternion.slerp_wxyz(q0, -np.asarray(q1), 0.5)),
        rigid.rot_z(0.5),
        atol=1e-12,
    )
