"""CUT3R preprocessing: long side, crop to multiples of 16, and intrinsics that follow the pixels."""

from __future__ import annotations

import pytest
import torch

from fr3d_core.teacher.preprocess import apply_crop, plan_crop, preprocess_images, transform_intrinsics


@pytest.mark.parametrize(
    "in_size, long_side, out_size",
    [
        ((480, 640), 512, (384, 512)),
        ((1080, 1920), 512, (288, 512)),
        ((2000, 3000), 512, (336, 512)),
        ((375, 1242), 512, (144, 512)),  # KITTI
        ((1000, 1000), 512, (384, 512)),  # square -> 4:3
        ((3000, 2000), 512, (512, 336)),  # portrait stays portrait
        ((2000, 3000), 224, (144, 224)),  # tiny preset's training size
        ((700, 700), 224, (160, 224)),  # square at 224, height kept a multiple of 16
    ],
)
def test_output_sizes(in_size, long_side, out_size):
    rec = plan_crop(in_size, long_side)
    assert rec.out_size == out_size
    assert max(rec.resized) == long_side


def test_random_sizes_give_centred_multiples_of_16():
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        H, W = (int(x) for x in torch.randint(100, 2000, (2,), generator=g))
        rec = plan_crop((H, W), 512)
        oh, ow = rec.out_size
        assert oh % 16 == 0 and ow % 16 == 0 and oh > 0 and ow > 0
        assert 0 <= rec.top and rec.top + oh <= rec.resized[0]
        assert 0 <= rec.left and rec.left + ow <= rec.resized[1]
        assert abs(rec.top - (rec.resized[0] - oh - rec.top)) <= 1  # centred


def test_images_are_normalised():
    img = torch.randint(0, 256, (2, 3, 500, 700), dtype=torch.uint8)
    x, rec = preprocess_images(img, 512)
    assert x.shape == (2, 3, *rec.out_size) and x.dtype == torch.float32
    assert x.min() >= -1 and x.max() <= 1
    black, _ = preprocess_images(torch.zeros(1, 3, 100, 200), 64)
    assert (black == -1).all()


def test_intrinsics_follow_the_pixels():
    """A blob drawn where a 3D point projects lands, after preprocessing, where the new K projects it."""
    H, W = 500, 700
    K = torch.tensor([[600.0, 0, 351.3], [0, 610.0, 247.9], [0, 0, 1]])
    point = torch.tensor([0.4, -0.2, 5.0])
    u, v = (K @ point / point[2])[:2]
    yy, xx = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    blob = torch.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 6.0**2)).float()
    x, rec = preprocess_images(blob.expand(3, H, W), 512)
    assert rec.top > 0  # the test exercises both the resize and the crop
    w = (x[0].double() + 1) / 2
    ys, xs = torch.meshgrid(
        torch.arange(w.shape[0], dtype=torch.float64),
        torch.arange(w.shape[1], dtype=torch.float64),
        indexing="ij",
    )
    centroid = torch.stack([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])
    K2 = transform_intrinsics(K, rec)
    expected = (K2.double() @ point.double() / point[2])[:2]
    torch.testing.assert_close(centroid, expected, atol=0.01, rtol=0)


def test_dense_maps_are_not_blended():
    depth = torch.randint(1, 5, (1, 1, 300, 400)).float()
    rec = plan_crop((300, 400), 224)
    out = apply_crop(depth, rec, mode="nearest-exact")
    assert out.shape[-2:] == rec.out_size
    assert set(out.unique().tolist()) <= {1.0, 2.0, 3.0, 4.0}
    with pytest.raises(ValueError, match="record expects"):
        apply_crop(depth[..., :-1], rec)
