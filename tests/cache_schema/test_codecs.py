"""The token store's codecs (cache_schema/codecs.py, pipeline.stages.extract.CODECS) and the `fr3d cache study`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from cache_schema.codecs import (
    BITROUND,
    QUANTIZE_U8,
    Float16BitRound,
    Uint8Quantize,
    bitround_float16,
    quantize_u8,
)
from pipeline.stages.extract import CODECS, LOSSY_CODECS, StaleStoreError, codec_kwargs, open_or_create_store
from tests.factories import fake_token_store

GROUPS = {"encoder": [0, 8], "decoder_block_3": [8, 16], "decoder_block_4": [16, 24], "decoder_block_6": [24, 32]}


def _tokens(n=3, seed=0) -> np.ndarray:
    """Token-like float16 (n, 3, 4, 32): channels of different scales and offsets."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, 3, 4, 32)) * np.linspace(0.2, 3, 32) + np.linspace(-1, 1, 32)
    return x.astype(np.float16)


def _array(path: Path, x: np.ndarray, **kw) -> zarr.Array:
    a = zarr.create_array(str(path), shape=x.shape, chunks=(1, *x.shape[1:]), dtype="float16", **kw)
    a[:] = x
    return zarr.open_array(str(path), mode="r")


def _chunk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and p.name != "zarr.json")


@pytest.mark.parametrize("keepbits", range(11))
def test_bitround_error_bound_ties_and_specials(keepbits):
    x = _tokens().ravel()
    x = x[np.abs(x) >= 2**-14]  # normal values: the relative bound
    r = bitround_float16(x, keepbits)
    assert r.dtype == np.float16
    rel = np.abs(r.astype(np.float64) - x) / np.abs(x.astype(np.float64))
    assert rel.max() <= 2.0 ** -(keepbits + 1)
    low = r.view(np.uint16) & np.uint16((1 << (10 - keepbits)) - 1)
    assert not low.any()  # the dropped bits are zero
    if keepbits == 10:
        assert np.array_equal(r.view(np.uint16), x.view(np.uint16))
    special = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 65504.0], np.float16)
    s = bitround_float16(special, keepbits)
    assert np.isnan(s[0]) and s[1] == np.inf and s[2] == -np.inf and s[3] == 0 and np.isfinite(s[5])
    if keepbits == 1:  # 1.25 = 1.01b, 1.75 = 1.11b: ties round to even mantissa (1.0 and 2.0)
        t = bitround_float16(np.array([1.25, 1.75], np.float16), 1)
        assert t.tolist() == [1.0, 2.0]


def test_bitround_codec_in_a_zarr_array_and_smaller(tmp_path):
    x = _tokens(6)
    for k in (7, 5, 3):
        a = _array(tmp_path / f"k{k}.zarr", x, **codec_kwargs(f"bitround-k{k}"))
        assert a.metadata.codecs[0] == Float16BitRound(keepbits=k)
        y = a[:]
        assert y.dtype == np.float16 and np.array_equal(y, bitround_float16(x, k))
    _array(tmp_path / "ll.zarr", x, **codec_kwargs("blosc-zstd3-bitshuffle"))
    lossless = _chunk_bytes(tmp_path / "ll.zarr")
    sizes = [_chunk_bytes(tmp_path / f"k{k}.zarr") for k in (7, 5, 3)]
    assert lossless > sizes[0] > sizes[1] > sizes[2]
    assert Float16BitRound.from_dict(Float16BitRound(keepbits=4).to_dict()) == Float16BitRound(keepbits=4)
    assert Float16BitRound(keepbits=4).to_dict() == {"name": BITROUND, "configuration": {"keepbits": 4}}
    with pytest.raises(ValueError, match="keepbits"):
        Float16BitRound(keepbits=11)
    with pytest.raises(ValueError, match="float16"):
        zarr.create_array(str(tmp_path / "f32.zarr"), shape=(2, 3), dtype="float32", filters=Float16BitRound())


@pytest.mark.parametrize("groups", [None, GROUPS])
def test_q8_error_within_half_a_step_per_channel(tmp_path, groups):
    x = _tokens(4)
    codec = "q8" if groups is None else "q8-groups"
    a = _array(tmp_path / "q.zarr", x, **codec_kwargs(codec, groups))
    assert isinstance(a.metadata.codecs[0], Uint8Quantize)
    y = a[:]
    assert y.dtype == np.float16 and y.shape == x.shape
    bounds = [(c, c + 1) for c in range(32)] if groups is None else list(groups.values())
    for f in range(len(x)):
        _, scale, _ = quantize_u8(x[f], None if groups is None else list(groups.values()))
        xf, yf = x[f].astype(np.float64), y[f].astype(np.float64)
        for (lo, hi), s in zip(bounds, scale):
            err = np.abs(yf[..., lo:hi] - xf[..., lo:hi])
            # half a quantisation step, plus the float16 rounding of the decoded value
            assert (err <= s / 2 * (1 + 1e-5) + np.abs(xf[..., lo:hi]) * 2**-11 + 1e-7).all()
    if groups is None:  # per channel: every channel's min and max are codes 0 and 255, decoded within fp16
        assert np.allclose(y.min(axis=(1, 2)), x.min(axis=(1, 2)), rtol=2**-10)
    # per channel this tiny chunk (12 positions) carries 8 header bytes per channel for 12 codes
    assert _chunk_bytes(tmp_path / "q.zarr") < x.nbytes * (0.9 if groups is None else 0.6)


def test_q8_serialisation_size_and_constant_channels(tmp_path):
    q = Uint8Quantize()
    assert Uint8Quantize.from_dict(q.to_dict()) == q and q.to_dict() == {"name": QUANTIZE_U8}
    qg = Uint8Quantize(channel_groups=[[0, 16], [16, 32]])
    assert Uint8Quantize.from_dict(json.loads(json.dumps(qg.to_dict()))) == qg
    x = np.full((2, 3, 4, 32), 1.5, np.float16)  # constant: scale 0, decoded exactly
    a = _array(tmp_path / "c.zarr", x, serializer=Uint8Quantize(), compressors=None)
    assert np.array_equal(a[:], x)
    # uncompressed: 1 byte per value + 8 header bytes per channel per chunk (compute_encoded_size's count)
    assert _chunk_bytes(tmp_path / "c.zarr") == 2 * (3 * 4 * 32 + 8 * 32)
    with pytest.raises(ValueError, match="NaN or inf"):
        bad = x.copy()
        bad[0, 0, 0, 0] = np.nan
        zarr.create_array(str(tmp_path / "n.zarr"), shape=x.shape, chunks=(1, 3, 4, 32), dtype="float16",
                          serializer=Uint8Quantize(), compressors=None)[:] = bad
    with pytest.raises(ValueError, match="tile"):
        zarr.create_array(str(tmp_path / "g.zarr"), shape=x.shape, dtype="float16",
                          serializer=Uint8Quantize(channel_groups=[[0, 8]]))


@pytest.mark.parametrize("name", sorted(CODECS))
def test_every_codec_name_round_trips(tmp_path, name):
    x = _tokens(2)
    a = _array(tmp_path / "a.zarr", x, **codec_kwargs(name, GROUPS))
    y = a[:]
    if name in LOSSY_CODECS:
        d = y.astype(np.float64) - x
        assert 0 < np.sqrt((d**2).sum() / (x.astype(np.float64) ** 2).sum()) < 0.05  # relative RMS
    else:
        assert np.array_equal(y.view(np.uint16), x.view(np.uint16))  # bit-exact


def test_a_store_of_another_codec_is_refused(tmp_path):
    path = fake_token_store(tmp_path / "val.zarr", [5], enc_dim=8, dec_dim=8)
    g = zarr.open_group(str(path), mode="r")
    attrs = {k: v for k, v in g.attrs.items() if k not in ("created", "code_version", "complete")}
    seqs = [{"id": "s0", "offset": 0, "length": 5, "rows": list(range(5)), "timestamps": [0] * 5}]
    assert attrs["codec"] == "zstd1"
    with pytest.raises(StaleStoreError, match="codec"):
        open_or_create_store(path, {**attrs, "codec": "q8"}, seqs)
    g = open_or_create_store(path, {**attrs, "codec": "q8"}, seqs, overwrite=True)  # rebuilt with the codec
    assert g.attrs["codec"] == "q8" and isinstance(g["spatial"].metadata.codecs[0], Uint8Quantize)
    assert not any(isinstance(c, Uint8Quantize) for c in g["pose"].metadata.codecs)  # the pose stays lossless


def test_a_plain_zarr_process_decodes_through_the_entry_points(tmp_path):
    x = _tokens(2)
    for name in ("q8-groups", "bitround-k5"):
        _array(tmp_path / f"{name}.zarr", x, **codec_kwargs(name, GROUPS))
    script = (
        "import sys, zarr, numpy as np\n"
        "assert not any(m.split('.')[0] in ('cache_schema', 'pipeline', 'fr3d_core') for m in sys.modules)\n"
        f"for name in ('q8-groups', 'bitround-k5'):\n"
        f"    a = zarr.open_array({str(tmp_path)!r} + '/' + name + '.zarr', mode='r')\n"
        "    np.save(sys.stdout.buffer, a[:])\n"
        "assert not any(m.split('.')[0] in ('pipeline', 'fr3d_core') for m in sys.modules)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, timeout=60)
    assert r.returncode == 0, ("a process that never imported fr3d could not decode the codecs; are the "
                               "zarr.codecs entry points installed (pip install -e .)?\n" + r.stderr.decode())
    import io

    buf = io.BytesIO(r.stdout)
    for name in ("q8-groups", "bitround-k5"):
        assert np.array_equal(np.load(buf), zarr.open_array(str(tmp_path / f"{name}.zarr"), mode="r")[:])
