"""Waymo range images to 3D points, without TensorFlow (a numpy port of the devkit's
``range_image_utils`` as called by ``v2/perception/utils/lidar_utils.py``).

A range image row is one laser beam (row 0 = the highest beam), a column one azimuth step
(column 0 = azimuth +pi, i.e. looking backwards, sweeping clockwise seen from above). Channel 0 is the
range in metres; <= 0 means no return.
"""

from __future__ import annotations

import numpy as np

from fr3d_core import rigid


def beam_inclinations(height: int, inc_min: float, inc_max: float, values=None) -> np.ndarray:
    """Inclination (rad) of each range-image row (height,), row 0 the highest beam.

    ``values`` (non-uniform beams, given lowest first) win over the uniform ramp, which the devkit
    places at bin centres: ``min + (i + 0.5) / H * (max - min)``.
    """
    if values is not None and len(values) > 0:
        inc = np.asarray(values, dtype=np.float64)
        if inc.shape != (height,):
            raise ValueError(f"{inc.size} beam inclinations for a range image of {height} rows")
    else:
        inc = inc_min + (np.arange(height, dtype=np.float64) + 0.5) / height * (inc_max - inc_min)
    return inc[::-1].copy()


def column_azimuths(width: int, T_vehicle_lidar: np.ndarray) -> np.ndarray:
    """Azimuth (rad) of each column (width,) in the LiDAR frame.

    The devkit spans [+pi, -pi) in the *vehicle* frame and subtracts the LiDAR's yaw on the vehicle, so
    that after the extrinsic the columns point where the scanner looked.
    """
    yaw = np.arctan2(T_vehicle_lidar[1, 0], T_vehicle_lidar[0, 0])
    ratios = (np.arange(width, 0, -1, dtype=np.float64) - 0.5) / width
    return (ratios * 2.0 - 1.0) * np.pi - yaw


def range_image_to_points(
    ranges: np.ndarray,
    inclinations: np.ndarray,
    T_vehicle_lidar: np.ndarray,
    pixel_pose: np.ndarray | None = None,
    T_world_vehicle_frame: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points in the frame's vehicle coordinates from one range image.

    Args:
        ranges: (H, W) metres, <= 0 = no return.
        inclinations: (H,) from :func:`beam_inclinations`.
        T_vehicle_lidar: (4, 4) LiDAR extrinsic.
        pixel_pose: optional (H, W, 6) roll, pitch, yaw, x, y, z of vehicle->world per pixel (TOP LiDAR
            only). The scanner turns for ~0.1 s while the car moves; each column is taken back to the
            world with the pose at its own capture time, then into the vehicle frame of
            ``T_world_vehicle_frame`` (the frame's ``vehicle_pose``).
        T_world_vehicle_frame: (4, 4), required with ``pixel_pose``.

    Returns:
        (points (N, 3), mask (H, W)) with the points of the pixels where ``mask`` is True, row-major.
    """
    ranges = np.asarray(ranges, dtype=np.float64)
    H, W = ranges.shape
    az = column_azimuths(W, T_vehicle_lidar)[None, :]
    inc = np.asarray(inclinations, dtype=np.float64)[:, None]
    cos_inc = np.cos(inc)
    p_lidar = np.stack(
        [
            np.broadcast_to(ranges * cos_inc * np.cos(az), (H, W)),
            np.broadcast_to(ranges * cos_inc * np.sin(az), (H, W)),
            np.broadcast_to(ranges * np.sin(inc), (H, W)),
        ],
        axis=-1,
    )
    mask = ranges > 0
    pts = rigid.apply(T_vehicle_lidar, p_lidar[mask])
    if pixel_pose is not None:
        if T_world_vehicle_frame is None:
            raise ValueError("pixel_pose needs T_world_vehicle_frame")
        pp = np.asarray(pixel_pose, dtype=np.float64)[mask]
        R = rigid.euler_zyx(pp[:, 0], pp[:, 1], pp[:, 2])
        world = (R @ pts[:, :, None])[:, :, 0] + pp[:, 3:6]
        pts = rigid.apply(rigid.invert(T_world_vehicle_frame), world)
    return pts, mask
