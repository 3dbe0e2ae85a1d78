"""TokenWindows' fast read path (chunk files decoded by the array's own codec chain) against zarr itself: every
codec the extract stage can write, fallbacks, a chunk file that vanished after opening."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import zarr

import cache_schema.token_store as TS
from cache_schema.errors import ValidationError
from pipeline.stages import extract
from pipeline.data.token_windows import ChunkReader, TokenWindows, batch_indices
from tests.factories import fake_token_store


# tiling all 8 + 3 * 8 channels, as the extract stage writes them (the q8-groups codec needs that)
GROUPS = {"encoder": [0, 8], **{f"decoder_{i}": [8 + 8 * i, 16 + 8 * i] for i in range(3)}}


def _zarr_windows(w: TokenWindows, indices, length: int):
    """The reference: plain zarr reads of each window, cast to float32."""
    pose, spatial = [], []
    for i in np.asarray(indices).reshape(-1):
        si, o = w.starts[i]
        p, s = w._zarr[si]
        rows = w._frames(int(o), length, int(w.strides[i]))
        pose.append(p[rows])
        spatial.append(s[rows])
    return np.stack(pose).astype(np.float32), np.stack(spatial).astype(np.float32)


def _all_sync(path) -> bool:
    g = zarr.open_group(str(path), mode="r")
    return all(callable(getattr(c, "_decode_sync", None))
               for n in (TS.POSE, TS.SPATIAL) for c in g[n].metadata.codecs)


@pytest.mark.parametrize("stride", [1, 2, (2, 3)])
@pytest.mark.slow  # ~13-18 s a stride: a store per codec
def test_fast_path_equals_zarr_for_every_codec(tmp_path, stride):
    names = sorted(extract.CODECS)  # looked up now: codecs added later are covered too
    assert names
    for name in names:
        stores = [fake_token_store(tmp_path / f"{name}-{k}.zarr", lens, pose_dim=12, grid=(3, 4),
                                   enc_dim=8, dec_dim=8, seed=k, codec=name,
                                   channel_groups=GROUPS)
                  for k, lens in enumerate(([9, 14, 7], [11]))]
        w = TokenWindows(stores, max_length=5, stride=stride)
        assert w.fast == all(_all_sync(s) for s in stores), name
        for step in range(4):
            idx = batch_indices(len(w), 6, 0, step)
            idx[-1] = idx[0]  # a window twice in one batch
            for length in (5, 3):
                got = w.read(idx, length)
                want = _zarr_windows(w, idx, length)
                for g_, w_ in zip(got, want):
                    assert g_.dtype == np.float32 and g_.shape == w_.shape, name
                    np.testing.assert_array_equal(g_, w_, err_msg=f"codec {name}")
                for g_, d_ in zip(got, w.read_dask(idx, length)):
                    np.testing.assert_array_equal(g_, d_, err_msg=f"codec {name}")
        with pytest.raises(ValueError, match="max_length"):
            w.read([0], 6)


def test_one_thread_and_a_pool_read_the_same(tmp_path):
    store = fake_token_store(tmp_path / "s.zarr", [12, 10])
    w = TokenWindows([store], max_length=4)
    idx = batch_indices(len(w), 8, 3, 0)
    one = TokenWindows([store], max_length=4, threads=1)
    for a, b in zip(w.read(idx, 4), one.read(idx, 4)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("rows", [1, 4, 5, 23])
def test_chunk_reader_gathers_rows_of_multi_frame_chunks(tmp_path, rows):
    data = np.random.default_rng(0).standard_normal((23, 3, 5)).astype(np.float16)
    arr = zarr.create_array(str(tmp_path / "a.zarr"), shape=data.shape, chunks=(rows, 3, 5), dtype="float16",
                            compressors=zarr.codecs.BloscCodec(cname="zstd", shuffle="bitshuffle"))
    arr[:] = data
    r = ChunkReader.of(zarr.open_array(str(tmp_path / "a.zarr"), mode="r"), "a")
    assert r is not None
    frames = np.array([22, 0, 4, 5, 4, 21, 9])
    out = np.full((len(frames) + 2, 3, 5), np.nan, np.float32)
    r.gather(frames, out, dest=np.arange(len(frames)) + 2)
    np.testing.assert_array_equal(out[2:], data[frames].astype(np.float32))
    assert np.isnan(out[:2]).all()


def test_only_zarr_reads_what_the_fast_path_cannot(tmp_path):
    data = np.arange(4 * 6, dtype=np.float16).reshape(4, 6)
    sharded = zarr.create_array(str(tmp_path / "sh.zarr"), shape=(4, 6), chunks=(1, 6), shards=(2, 6),
                                dtype="float16")
    memory = zarr.create_array(zarr.storage.MemoryStore(), shape=(4, 6), chunks=(1, 6), dtype="float16")
    split = zarr.create_array(str(tmp_path / "split.zarr"), shape=(4, 6), chunks=(1, 3), dtype="float16")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zarr's numcodecs wrappers are marked unstable
        no_sync = zarr.create_array(str(tmp_path / "delta.zarr"), shape=(4, 6), chunks=(1, 6), dtype="float16",
                                    filters=[zarr.codecs.numcodecs.Delta(dtype="<f2")])
    for a in (sharded, memory, split, no_sync):
        a[:] = data
        assert ChunkReader.of(a, "x") is None
    plain = zarr.create_array(str(tmp_path / "plain.zarr"), shape=(4, 6), chunks=(1, 6), dtype="float16")
    plain[:] = data
    assert ChunkReader.of(plain, "x") is not None


def test_a_chunk_that_vanished_after_opening_is_an_error_not_zeros(tmp_path):
    store = fake_token_store(tmp_path / "s.zarr", [8])
    w = TokenWindows([store], max_length=4)
    assert w.fast
    (store / "spatial" / "c" / "3" / "0" / "0" / "0").unlink()
    with pytest.raises(ValidationError) as e:
        w.read([0], 4)
    assert str(e.value).startswith(f"{store}/spatial: chunk c/3/0/0/0 (frames 3..3) is missing")
    w.read([4], 4)  # frames 4..7 are still there


def test_a_damaged_chunk_is_an_error_naming_it(tmp_path):
    store = fake_token_store(tmp_path / "s.zarr", [8])
    w = TokenWindows([store], max_length=4)
    chunk = store / "spatial" / "c" / "2" / "0" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:10])
    with pytest.raises(ValidationError, match=r"/spatial: chunk c/2/0/0/0 \(frames 2..2\) cannot be decoded"):
        w.read([0], 4)


def test_stores_of_different_codecs_are_not_mixed_in_one_run(tmp_path):
    a = fake_token_store(tmp_path / "a.zarr", [6, 6], codec="zstd1")
    b = fake_token_store(tmp_path / "b.zarr", [6, 6], codec="q8")
    TokenWindows([a, fake_token_store(tmp_path / "c.zarr", [6], codec="zstd1")], max_length=3)  # same codec: fine
    with pytest.raises(ValidationError, match=r"b\.zarr.*codec differs"):
        TokenWindows([a, b], max_length=3)


def test_several_strides_make_each_start_a_window_at_each_stride(tmp_path):
    """Windows at 2 and 3 frames per step: every start frame with room for the window at that stride, each read
    ``stride`` rows apart (the rows' pose values are their frame numbers here)."""
    store = fake_token_store(tmp_path / "s.zarr", [12, 20], pose_dim=12, grid=(3, 4), enc_dim=8, dec_dim=8, seed=0,
                             channel_groups=GROUPS)
    g = zarr.open_group(str(store), mode="r")
    w = TokenWindows([store], max_length=5, stride=(2, 3))
    # spans 9 and 13 frames: 4 + 12 starts at stride 2, 0 + 8 at stride 3
    assert len(w) == 24 and sorted(set(w.strides.tolist())) == [2, 3] and int((w.strides == 3).sum()) == 8
    assert TokenWindows([store], max_length=5, stride=2).starts.tolist() == w.starts[w.strides == 2].tolist()
    pose = g[TS.POSE][:].astype(np.float32)
    got, _ = w.read(np.arange(len(w)), 5)
    for i in range(len(w)):
        o, st = int(w.starts[i, 1]), int(w.strides[i])
        np.testing.assert_array_equal(got[i], pose[o : o + 4 * st + 1 : st])
        assert o + 4 * st < (12 if o < 12 else 32)  # never across a sequence boundary
