"""Checkpoint loading: safe (no code from the file runs), strict (every key accounted for), clear errors."""

from __future__ import annotations

import copy

import builtins
import json
import os
import sys
import types

import pytest
import torch
from safetensors.torch import save_file

from fr3d_core.teacher.checkpoint import (
    CheckpointError,
    OpaqueObject,
    load_official,
    load_teacher,
    map_official_state_dict,
    read_official_state_dict,
    safe_torch_load,
    save_teacher,
    weights_sha256,
)
from fr3d_core.teacher.config import CUT3R_512_DPT, CUT3R_TINY
from fr3d_core.teacher.model import Teacher

from .helpers import CUT3R_512_STRING, is_alias, official_key_shapes, tiny_teacher, with_official_wrapping

EXECUTED: list[object] = []  # anything a trap below ran; a safe loader leaves it empty


def _trap(*args):
    EXECUTED.append(args)
    return "executed"


class ReduceTrap:
    """Unpickling this calls _trap (the way a malicious pickle runs code)."""

    def __reduce__(self):
        return (_trap, ("reduce",))


class StateTrap:
    """Unpickling this calls __setstate__ (code of the file's choosing)."""

    def __init__(self):
        self.model = "ARCroco3DStereo(ARCroco3DStereoConfig(state_size=768, ...))"

    def __setstate__(self, state):
        EXECUTED.append(("setstate", state))
        self.__dict__.update(state)


@pytest.fixture(autouse=True)
def _clear_traps():
    EXECUTED.clear()
    yield
    EXECUTED.clear()


@pytest.fixture(scope="module")
def tiny() -> Teacher:
    return tiny_teacher()


@pytest.fixture(scope="module")
def tiny_pth(tmp_path_factory, tiny):
    """The tiny teacher saved the way upstream saves its checkpoint (read-only for tests)."""
    path = tmp_path_factory.mktemp("official") / "cut3r_tiny.pth"
    _save_official_like(path, with_official_wrapping(tiny.state_dict()))
    return path


def _fake_omegaconf_args():
    """An object pickled under omegaconf's class names (omegaconf itself is not installed at load time)."""
    mod = types.ModuleType("omegaconf.dictconfig")

    class DictConfig:
        def __getstate__(self):
            return {
                "_content": {"model": CUT3R_512_STRING, "lr": 1e-4},
                "_metadata": {"ref_type": object},
            }

        def __setstate__(self, state):
            EXECUTED.append(("DictConfig.__setstate__", state))

    DictConfig.__module__, DictConfig.__qualname__ = "omegaconf.dictconfig", "DictConfig"
    mod.DictConfig = DictConfig
    return mod, DictConfig()


def _save_official_like(path, sd, **extra):
    """torch.save the way upstream does: {'model': state dict, 'args': config object, 'epoch': int}."""
    mod, args = _fake_omegaconf_args()
    fake = {"omegaconf": types.ModuleType("omegaconf"), "omegaconf.dictconfig": mod}
    sys.modules.update(fake)  # only while pickling: the loader must not need omegaconf
    try:
        torch.save(
            {"model": sd, "args": args, "epoch": 12, "traps": [ReduceTrap(), StateTrap()], **extra}, path
        )
    finally:
        for name in fake:
            del sys.modules[name]


def test_traps_fire_under_a_plain_unpickle():
    """Control: the traps are armed, so the safe-load tests below can fail.

    copy.copy rebuilds objects through the same __reduce_ex__ / __setstate__ protocol a plain unpickler
    follows, so the traps fire here without the test itself unpickling anything.
    """
    copy.copy(ReduceTrap())
    copy.copy(StateTrap())
    assert ("reduce",) in EXECUTED and any(e[0] == "setstate" for e in EXECUTED)


def test_official_file_loads_tensors_and_runs_nothing(tiny, tiny_pth):
    model, path = tiny, tiny_pth
    sd = read_official_state_dict(path, CUT3R_TINY)
    assert EXECUTED == []
    assert sd.keys() == model.state_dict().keys()
    for k, v in model.state_dict().items():
        torch.testing.assert_close(sd[k], v, rtol=0, atol=0)

    top = safe_torch_load(path)
    assert EXECUTED == []
    assert top["epoch"] == 12
    assert (
        isinstance(top["args"], OpaqueObject)
        and top["args"].pickled_name == "omegaconf.dictconfig.DictConfig"
    )
    assert all(isinstance(t, OpaqueObject) for t in top["traps"])


def test_loaded_official_model_reproduces_outputs(tiny, tiny_pth):
    model = tiny
    loaded = load_official(tiny_pth, CUT3R_TINY)
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    x = torch.rand(1, 2, 3, 32, 48) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(loaded(x)["pts3d_world"], model(x)["pts3d_world"])
    assert weights_sha256(loaded) == weights_sha256(model)


def test_code_payloads_are_refused_or_neutralised(tmp_path, tiny):
    marker = tmp_path / "pwned"
    sd = tiny.state_dict()

    class SystemCall:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "system.pth"
    torch.save({"model": sd, "args": SystemCall()}, path)
    with pytest.raises(CheckpointError, match="system.pth: refused: .*posix"):
        read_official_state_dict(path, CUT3R_TINY)

    class Exec:
        def __reduce__(self):
            return (builtins.exec, (f"open({str(marker)!r}, 'w').write('x')",))

    path = tmp_path / "exec.pth"
    torch.save({"model": sd, "args": Exec()}, path)
    assert len(read_official_state_dict(path, CUT3R_TINY)) == len(sd)  # exec became an inert stand-in
    assert not marker.exists()


def _official_meta_dict(prefix: str = "module.", drop_aliases: bool = False, drop_canonical: bool = False):
    out = {}
    for k, shape in official_key_shapes().items():
        if (drop_aliases and is_alias(k)) or (drop_canonical and ".scratch.layer" in k and not is_alias(k)):
            continue
        out[prefix + k] = torch.empty(shape, device="meta")
    return out


@pytest.mark.parametrize(
    "variant",
    [
        {},  # as upstream saves: prefix and both aliases
        {"prefix": ""},
        {"drop_aliases": True},
        {"drop_canonical": True},
    ],
)
def test_official_key_table_maps_strictly(variant):
    sd = map_official_state_dict(_official_meta_dict(**variant), CUT3R_512_DPT, "cut3r_512_dpt_4_64.pth")
    with torch.device("meta"):
        expected = Teacher(CUT3R_512_DPT).state_dict()
    assert sd.keys() == expected.keys()
    assert sum(v.numel() for v in sd.values()) == 793_307_858


def test_wrong_checkpoints_name_every_problem():
    sd = _official_meta_dict()
    del sd["module.enc_blocks.3.attn.qkv.weight"]
    sd["module.depth_head.weight"] = torch.empty(1, device="meta")
    sd["module.pose_retriever.mem"] = torch.empty(1, 255, 1536, device="meta")
    with pytest.raises(CheckpointError) as err:
        map_official_state_dict(sd, CUT3R_512_DPT, "broken.pth")
    msg = str(err.value)
    assert msg.startswith("broken.pth: does not match preset 'cut3r-512-dpt'")
    assert "1 missing key(s): enc_blocks.3.attn.qkv.weight" in msg
    assert "1 unexpected key(s): depth_head.weight" in msg
    assert "pose_retriever.mem (file (1, 255, 1536), model (1, 256, 1536))" in msg


def test_partial_module_prefix_is_not_guessed():
    sd = _official_meta_dict()
    sd["pose_token"] = sd.pop("module.pose_token")  # one key without the prefix: not a wrapped model
    with pytest.raises(CheckpointError, match="missing key"):
        map_official_state_dict(sd, CUT3R_512_DPT, "mixed.pth")


def test_conflicting_aliases_are_an_error(tiny):
    sd = with_official_wrapping(tiny.state_dict())
    key = "module.downstream_head.dpt_rgb.scratch.layer_rn.2.weight"
    sd[key] = sd[key] + 1
    with pytest.raises(CheckpointError, match="layer_rn.2.weight and its alias .*layer3_rn.weight"):
        map_official_state_dict(sd, CUT3R_TINY, "x.pth")


def test_preset_mismatch_lists_keys(tiny_pth):
    with pytest.raises(
        CheckpointError, match=r"cut3r_tiny.pth: does not match preset 'cut3r-512-dpt'.*mis-shaped"
    ):
        read_official_state_dict(tiny_pth)


def test_truncated_and_foreign_files(tmp_path, tiny_pth):
    path = tmp_path / "cut.pth"
    data = tiny_pth.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"cut.pth: not a readable torch checkpoint \(truncated"):
        read_official_state_dict(path, CUT3R_TINY)
    with pytest.raises(CheckpointError, match="no such file"):
        read_official_state_dict(tmp_path / "missing.pth", CUT3R_TINY)
    listing = tmp_path / "list.pth"
    torch.save([1, 2, 3], listing)
    with pytest.raises(CheckpointError, match="expected a dict with a 'model' state dict"):
        read_official_state_dict(listing, CUT3R_TINY)


def test_safetensors_round_trip(tmp_path):
    model = tiny_teacher(seed=5)
    path = tmp_path / "teacher.safetensors"
    digest = save_teacher(model, path)
    assert digest == weights_sha256(model)
    loaded = load_teacher(path)
    assert loaded.config == CUT3R_TINY
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    assert load_teacher(path, frozen=False).training
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # every tensor, bit for bit
    x = torch.rand(1, 1, 3, 32, 32) * 2 - 1
    with torch.no_grad():  # the same function; kernels may round differently by memory layout (AVX-512 here)
        torch.testing.assert_close(loaded(x)["depth"], model(x)["depth"], rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        model.enc_norm.bias[0] += 1e-3
    assert weights_sha256(model) != digest


def test_safetensors_errors(tmp_path, tiny):
    model = tiny
    path = tmp_path / "teacher.safetensors"
    save_teacher(model, path)
    data = path.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match="cut.safetensors: not a readable safetensors file"):
        load_teacher(cut)
    bare = tmp_path / "bare.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(bare))
    with pytest.raises(CheckpointError, match="no fr3d-teacher config"):
        load_teacher(bare)
    config = json.dumps({**CUT3R_TINY.to_dict(), "dec_depth": 5})  # the file holds 6 decoder blocks
    short = tmp_path / "short.safetensors"
    save_file(
        {k: v.contiguous() for k, v in model.state_dict().items()},
        str(short),
        metadata={"format": "fr3d-teacher", "format_version": "1", "config": config},
    )
    with pytest.raises(
        CheckpointError, match=r"short.safetensors: does not match.*unexpected key\(s\): dec_blocks.5"
    ):
        load_teacher(short)
