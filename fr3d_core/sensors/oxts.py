"""KITTI OXTS (GPS/IMU) packets to IMU poses, following the KITTI raw devkit and pykitti.

A packet holds 30 numbers: lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au wx wy wz wf wl
wu pos_accuracy vel_accuracy navstat numsats posmode velmode orimode (deg, deg, m, rad, m/s, m/s^2,
rad/s; yaw 0 = east, counter-clockwise positive). The position is a Mercator projection whose scale
``cos(lat_0)`` comes from the drive's *first* packet, so every pose of a drive uses one flat map.
"""

from __future__ import annotations

import numpy as np

from fr3d_core import rigid

EARTH_RADIUS_M = 6378137.0
OXTS_FIELDS = 30
LAT, LON, ALT, ROLL, PITCH, YAW = range(6)
VF, VL, VU = 8, 9, 10  # forward / leftward / upward velocity, m/s


def mercator_scale(lat0_deg: float) -> float:
    """Scale of the drive's Mercator map: cos of the first packet's latitude."""
    return float(np.cos(np.deg2rad(lat0_deg)))


def mercator_xyz(lat_deg, lon_deg, alt_m, scale: float) -> np.ndarray:
    """Map coordinates (..., 3) in metres: east, north, up (devkit ``latlonToMercator`` plus altitude)."""
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    tx = scale * EARTH_RADIUS_M * np.deg2rad(lon)
    ty = scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
    tz = np.broadcast_to(np.asarray(alt_m, dtype=np.float64), tx.shape)
    return np.stack([tx, ty, tz], axis=-1)


def packets_to_poses(packets: np.ndarray, scale: float | None = None) -> np.ndarray:
    """IMU-to-map poses ``T_map_imu`` (N, 4, 4) of packets (N, 30).

    Args:
        packets: OXTS packets of one drive, in time order.
        scale: Mercator scale; default ``cos(lat)`` of ``packets[0]``.
    """
    packets = np.asarray(packets, dtype=np.float64)
    if scale is None:
        scale = mercator_scale(packets[0, LAT])
    t = mercator_xyz(packets[:, LAT], packets[:, LON], packets[:, ALT], scale)
    R = rigid.euler_zyx(packets[:, ROLL], packets[:, PITCH], packets[:, YAW])
    return rigid.make(R, t)
