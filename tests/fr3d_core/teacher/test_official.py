"""Official checkpoints of any size: the model string read without running it, ``args`` dug out of what the
safe loader leaves of it, and the full-size 224 linear release loaded strictly from a fabricated checkpoint."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
import torch

from fr3d_core.teacher.checkpoint import (
    SIZES_FROM_DEFAULT,
    SIZES_FROM_STRING,
    CheckpointError,
    expected_shapes,
    load_official,
    model_string,
    read_official,
    safe_torch_load,
)
from fr3d_core.teacher.config import CUT3R_224_LINEAR, CUT3R_512_DPT
from fr3d_core.teacher.official import ModelStringError, config_from_model_string, parse_model_string
from fr3d_core.teacher.tokens import FrameTokens
from pipeline.stages.extract import sequence_tokens

from .helpers import (
    CUT3R_224_STRING,
    CUT3R_512_STRING,
    pooled_random_state_dict,
    save_official_checkpoint,
    tiny_teacher,
    with_official_wrapping,
)

SMALL = (  # the parity fixture's DPT model string (tests/fixtures/cut3r_parity/README.md)
    "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=28, state_pe='2d', pos_embed='RoPE100', "
    "rgb_head=True, pose_head=True, patch_embed_cls='ManyAR_PatchEmbed', img_size=(64, 64), head_type='dpt', "
    "output_mode='pts3d+pose', depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), "
    "pose_mode=('exp', -inf, inf), enc_embed_dim=64, enc_depth=3, enc_num_heads=2, dec_embed_dim=32, dec_depth=4, "
    "dec_num_heads=2, state_dec_num_heads=4, local_mem_size=8, landscape_only=False))"
)


def test_the_released_strings_are_the_presets():
    assert config_from_model_string(CUT3R_512_STRING) == CUT3R_512_DPT
    assert config_from_model_string(CUT3R_224_STRING) == CUT3R_224_LINEAR
    c = CUT3R_224_LINEAR
    assert (c.enc_dim, c.enc_depth, c.enc_heads, c.dec_dim, c.dec_depth, c.dec_heads) == (1024, 24, 16, 768, 12, 12)
    assert (c.state_size, c.mem_size, c.long_side, c.head_type, c.ray_heads) == (768, 256, 224, "linear", 16)


def test_a_string_of_other_sizes_gets_them_and_upstreams_fixed_ones():
    c = config_from_model_string(SMALL)
    assert c.name == "cut3r-64-dpt-custom"
    assert (c.enc_dim, c.enc_depth, c.enc_heads, c.dec_dim, c.dec_depth, c.dec_heads) == (64, 3, 2, 32, 4, 2)
    assert (c.state_size, c.state_dec_heads, c.mem_size, c.long_side) == (28, 4, 8, 64)
    # fixed upstream whatever the string says: 16 ray-map heads, 2 + 2 memory blocks at the decoder's heads,
    # 2 final_transform blocks, the DPT widths, patch 16, float16 q/k rounding in the image encoder
    assert (c.ray_heads, c.ray_enc_depth, c.mem_heads, c.mem_read_depth, c.mem_write_depth) == (16, 2, 2, 2, 2)
    assert (c.final_transform_depth, c.dpt_dims, c.dpt_features, c.dpt_head_dim) == (2, (96, 192, 384, 768), 256, 128)
    assert c.patch_size == 16 and c.enc_rope_fp16 and c.rope_base == 100.0 and c.hooks == (0, 2, 3, 4)
    # defaults of the upstream config for what the 512 string leaves out
    assert (CUT3R_512_DPT.mem_size, CUT3R_512_DPT.state_dec_heads) == (256, 16)


def test_literals_are_read_and_nothing_runs():
    kw = parse_model_string("ARCroco3DStereo(ARCroco3DStereoConfig(a=-inf, b=[1, 2], c=+3, d='x', e=True))")
    assert kw == {"a": -np.inf, "b": (1, 2), "c": 3, "d": "x", "e": True}
    for code in ("__import__('os').system('true')", "open('/etc/passwd')", "inf.real", "2 ** 10", "x"):
        with pytest.raises(ModelStringError, match=r"^enc_depth: not a literal"):
            parse_model_string(f"ARCroco3DStereo(ARCroco3DStereoConfig(enc_depth={code}))")


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("enc_depth=24", "enc_depth='24'"), "enc_depth: expected a positive int, got '24'"),
    (lambda s: s.replace("enc_depth=24", "enc_depth=True"), "enc_depth: expected a positive int, got True"),
    (lambda s: s.replace(", enc_depth=24", ""), "enc_depth: missing"),
    (lambda s: s.replace("freeze='encoder'", "pose_conf_head=True"), "pose_conf_head: True is not implemented"),
    (lambda s: s.replace("head_type='dpt'", "head_type='catmlp+dpt'"), "head_type: 'catmlp+dpt' is not implemented"),
    (lambda s: s.replace("output_mode='pts3d+pose'", "output_mode='pts3d'"), "output_mode: 'pts3d' is not"),
    (lambda s: s.replace("('exp',1,inf)", "('exp',0,inf)"), "conf_mode: ('exp', 0, inf) is not implemented"),
    (lambda s: s.replace("pos_embed='RoPE100'", "pos_embed='cosine'"), "pos_embed: 'cosine' is not implemented"),
    (lambda s: s.replace("freeze='encoder'", "use_mask=True"), "use_mask: unknown keyword"),
    (lambda s: s.replace("enc_num_heads=16", "enc_num_heads=6"), "sizes: encoder head dim 1024/6 must be"),
    (lambda s: s.replace("img_size=(512,512)", "img_size=(512,)"), "img_size: expected an int or a (height, width)"),
    (lambda s: s.replace("state_size=768", "state_size=768, state_size=28"), "state_size: given twice"),
    (lambda s: s.replace("ARCroco3DStereoConfig(", "Other("), "expected ARCroco3DStereoConfig(keyword=value"),
    (lambda s: s[:-1], "not a Python expression"),
])
def test_malformed_or_unknown_strings_name_the_field(edit, message):
    with pytest.raises(ModelStringError) as e:
        config_from_model_string(edit(CUT3R_512_STRING))
    assert str(e.value).startswith(message.split(" is not")[0]) and message in str(e.value)


def test_args_is_found_in_each_way_it_is_pickled(tmp_path):
    sd = with_official_wrapping(tiny_teacher().state_dict())
    for args in ("omegaconf", "dict"):
        path = save_official_checkpoint(tmp_path / f"{args}.pth", sd, SMALL, args=args)
        assert model_string(safe_torch_load(path)["args"]) == SMALL
    namespace = tmp_path / "namespace.pth"  # older trainers keep their argparse namespace
    torch.save({"model": sd, "args": argparse.Namespace(model=SMALL, lr=1e-4)}, namespace)
    assert model_string(safe_torch_load(namespace)["args"]) == SMALL
    assert model_string(safe_torch_load(save_official_checkpoint(tmp_path / "none.pth", sd, None))["args"]) is None
    with pytest.raises(CheckpointError, match=r"x.pth: args.model is a int, not a model string"):
        model_string({"model": 3}, "x.pth")


def test_a_file_without_a_string_is_the_512_release_and_a_config_given_wins(tmp_path):
    small = config_from_model_string(SMALL)
    sd = {k: torch.zeros(s) for k, s in expected_shapes(small).items()}
    path = save_official_checkpoint(tmp_path / "plain.pth", sd, None)
    with pytest.raises(CheckpointError, match=r"plain.pth: does not match preset 'cut3r-512-dpt' \(sizes from "
                       + SIZES_FROM_DEFAULT):
        read_official(path)
    assert read_official(path, small).sizes_from != SIZES_FROM_STRING
    both = save_official_checkpoint(tmp_path / "string.pth", sd, SMALL)
    assert read_official(both).config == small and read_official(both).sizes_from == SIZES_FROM_STRING
    other = dataclasses.replace(small, name="mine", enc_rope_fp16=False)
    assert load_official(both, other).config == other


@pytest.mark.slow  # ~7 s: one full-size frame (24 encoder blocks at 1024, 768 state tokens) on one thread
def test_full_size_224_linear_checkpoint_loads_strictly_and_gives_its_tokens(tmp_path):
    sd = pooled_random_state_dict(CUT3R_224_LINEAR)
    path = save_official_checkpoint(tmp_path / "cut3r_224_linear_4.pth", with_official_wrapping(sd), CUT3R_224_STRING)
    teacher = load_official(path)  # sizes from the file's model string, every key mapped strictly
    assert teacher.config == CUT3R_224_LINEAR
    assert teacher.num_parameters() == 748_443_655
    torch.manual_seed(0)
    images = torch.rand(1, 3, 224, 224) * 2 - 1
    pose, spatial = sequence_tokens(teacher, images)  # what the extract stage stores
    assert pose.shape == (1, 768) and spatial.shape == (1, 14, 14, 3328)
    assert np.isfinite(pose).all() and np.isfinite(spatial).all()
    with torch.no_grad():
        out = teacher.decode(FrameTokens(torch.from_numpy(pose), torch.from_numpy(spatial)))
    assert out["pts3d_self"].shape == out["pts3d_world"].shape == out["rgb"].shape == (1, 224, 224, 3)
    assert out["camera_pose"].shape == (1, 4, 4) and (out["depth"] >= 0).all()  # linear self view: z folded >= 0
    assert all(torch.isfinite(v).all() for v in out.values())
