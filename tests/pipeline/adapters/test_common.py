"""The adapters' shared file helpers: 16-bit depth PNGs (1/256 m steps), image and JPEG header sizes."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.adapters.common import encode_depth_png, image_size, jpeg_size, read_depth_png


def test_depth_png_encoding(tmp_path):
    d = np.array([[0.0, 1.0, 12.3456], [300.0, np.nan, 255.9]])
    p = tmp_path / "d.png"
    p.write_bytes(encode_depth_png(d))
    assert image_size(p) == (3, 2)
    back = read_depth_png(p)
    assert back[0, 0] == 0 and back[0, 1] == 1.0 and abs(back[0, 2] - 12.3456) <= 0.5 / 256
    assert back[1, 0] == 0 and back[1, 1] == 0  # beyond 256 m and NaN are invalid, not clipped
    assert abs(back[1, 2] - 255.9) <= 0.5 / 256


def test_jpeg_header_size():
    data = cv2.imencode(".jpg", np.zeros((37, 53, 3), np.uint8))[1].tobytes()
    assert jpeg_size(data, "x") == (53, 37)
