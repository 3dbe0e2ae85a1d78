"""Shared test helpers: the official key table transcribed from the spec (§9), the released model strings,
official-format checkpoints, and small builders."""

from __future__ import annotations

import contextlib
import sys
import types

import torch

from fr3d_core.teacher.checkpoint import expected_shapes
from fr3d_core.teacher.config import CUT3R_TINY, TeacherConfig
from fr3d_core.teacher.model import Teacher

E, D, M = 1024, 768, 1536  # encoder, decoder, pose-memory widths of cut3r_512_dpt_4_64.pth


def official_key_shapes() -> dict[str, tuple[int, ...]]:
    """Every key of the official state dict (1,248, aliases included) with its shape, per the spec."""
    keys: dict[str, tuple[int, ...]] = {}

    def add(name: str, *shape: int) -> None:
        keys[name] = shape

    def linear(p: str, out: int, inp: int) -> None:
        add(f"{p}.weight", out, inp)
        add(f"{p}.bias", out)

    def norm(p: str, d: int) -> None:
        add(f"{p}.weight", d)
        add(f"{p}.bias", d)

    def conv(p: str, out: int, inp: int, k: int, bias: bool = True) -> None:
        add(f"{p}.weight", out, inp, k, k)
        if bias:
            add(f"{p}.bias", out)

    def enc_block(p: str, d: int) -> None:
        norm(f"{p}.norm1", d)
        norm(f"{p}.norm2", d)
        linear(f"{p}.attn.qkv", 3 * d, d)
        linear(f"{p}.attn.proj", d, d)
        linear(f"{p}.mlp.fc1", 4 * d, d)
        linear(f"{p}.mlp.fc2", d, 4 * d)

    def dec_block(p: str, d: int) -> None:
        enc_block(p, d)
        norm(f"{p}.norm3", d)
        norm(f"{p}.norm_y", d)
        for name in ("projq", "projk", "projv", "proj"):
            linear(f"{p}.cross_attn.{name}", d, d)

    conv("patch_embed.proj", E, 3, 16)
    conv("patch_embed_ray_map.proj", E, 6, 16)
    for i in range(24):
        enc_block(f"enc_blocks.{i}", E)
    for i in range(2):
        enc_block(f"enc_blocks_ray_map.{i}", E)
    norm("enc_norm", E)
    norm("enc_norm_ray_map", E)
    for i in range(12):
        dec_block(f"dec_blocks.{i}", D)
        dec_block(f"dec_blocks_state.{i}", D)
    for i in range(2):
        dec_block(f"pose_retriever.write_blocks.{i}", M)
        dec_block(f"pose_retriever.read_blocks.{i}", M)
    linear("decoder_embed", D, E)
    linear("decoder_embed_state", D, E)
    norm("dec_norm", D)
    norm("dec_norm_state", D)
    add("register_tokens.weight", 768, E)
    add("pose_token", 1, 1, D)
    add("masked_img_token", 1, E)
    add("masked_ray_map_token", 1, E)
    add("pose_retriever.mem", 1, 256, M)
    add("pose_retriever.masked_token", 1, 1, D)
    linear("pose_retriever.proj_q", D, E)
    linear("downstream_head.pose_head.mlp.fc1", 3072, D)
    linear("downstream_head.pose_head.mlp.fc2", 7, 3072)
    for i in range(2):
        p = f"downstream_head.final_transform.{i}"
        for n in ("norm1", "norm2"):
            norm(f"{p}.{n}.norm", D)
            linear(f"{p}.{n}.mlp.1", 2 * D, D)
        linear(f"{p}.attn.qkv", 3 * D, D)
        linear(f"{p}.attn.proj", D, D)
        linear(f"{p}.mlp.fc1", 4 * D, D)
        linear(f"{p}.mlp.fc2", D, 4 * D)
    for head, c_out in (("dpt_self", 4), ("dpt_cross", 4), ("dpt_rgb", 3)):
        p = f"downstream_head.{head}"
        conv(f"{p}.act_postprocess.0.0", 96, 1024, 1)
        add(f"{p}.act_postprocess.0.1.weight", 96, 96, 4, 4)  # ConvTranspose: (in, out, k, k)
        add(f"{p}.act_postprocess.0.1.bias", 96)
        conv(f"{p}.act_postprocess.1.0", 192, 768, 1)
        add(f"{p}.act_postprocess.1.1.weight", 192, 192, 2, 2)
        add(f"{p}.act_postprocess.1.1.bias", 192)
        conv(f"{p}.act_postprocess.2.0", 384, 768, 1)
        conv(f"{p}.act_postprocess.3.0", 768, 768, 1)
        conv(f"{p}.act_postprocess.3.1", 768, 768, 3)
        for j, c in enumerate((96, 192, 384, 768)):
            conv(f"{p}.scratch.layer{j + 1}_rn", 256, c, 3, bias=False)
            conv(f"{p}.scratch.layer_rn.{j}", 256, c, 3, bias=False)
        for r in range(1, 5):
            conv(f"{p}.scratch.refinenet{r}.out_conv", 256, 256, 1)
            for u in (1, 2):
                for c in (1, 2):
                    conv(f"{p}.scratch.refinenet{r}.resConfUnit{u}.conv{c}", 256, 256, 3)
        conv(f"{p}.head.0", 128, 256, 3)
        conv(f"{p}.head.2", 128, 128, 3)
        conv(f"{p}.head.4", c_out, 128, 1)
    return keys


def is_alias(key: str) -> bool:
    return ".scratch.layer_rn." in key


def tiny_teacher(seed: int = 0) -> Teacher:
    """A randomly initialised cut3r-tiny teacher in eval mode."""
    torch.manual_seed(seed)
    return Teacher(CUT3R_TINY).eval()


def with_official_wrapping(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our state dict as upstream saves it: ``module.`` prefix and the DPT ``layer_rn.N`` aliases (shared)."""
    out = {}
    for k, v in sd.items():
        out[f"module.{k}"] = v
        for j in range(4):
            if k.endswith(f".scratch.layer{j + 1}_rn.weight"):
                out[f"module.{k.replace(f'layer{j + 1}_rn', f'layer_rn.{j}')}"] = v
    return out


# The released model strings, verbatim (upstream config/dpt_512_vary_4_64.yaml as recorded in the reference
# spec, and config/linear_224_fixed_16.yaml with its double space).
CUT3R_512_STRING = (
    "ARCroco3DStereo(ARCroco3DStereoConfig(state_size=768, state_pe='2d', pos_embed='RoPE100', rgb_head=True, "
    "pose_head=True, patch_embed_cls='ManyAR_PatchEmbed', img_size=(512,512), head_type='dpt', "
    "output_mode='pts3d+pose', depth_mode=('exp',-inf,inf), conf_mode=('exp',1,inf), pose_mode=('exp',-inf,inf), "
    "enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12, "
    "landscape_only=False, freeze='encoder'))"
)
CUT3R_224_STRING = (
    "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=768, state_pe='2d', pos_embed='RoPE100', "
    "rgb_head=True, pose_head=True,  img_size=(224, 224), head_type='linear', output_mode='pts3d+pose', "
    "depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), pose_mode=('exp', -inf, inf), enc_embed_dim=1024, "
    "enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12))"
)


def _omegaconf_like(entries: dict) -> object:
    """An object that pickles as the official ``args`` does: an ``omegaconf.dictconfig.DictConfig`` whose state
    holds ``_metadata``, ``_parent`` and ``_content``, each entry an ``omegaconf.nodes.AnyNode`` whose state keeps
    the value under ``_val`` (and its parent). Build it inside :func:`_fake_omegaconf_modules`."""
    mods = sys.modules
    dict_config = mods["omegaconf.dictconfig"].DictConfig()
    content = {}
    for key, value in entries.items():
        node = mods["omegaconf.nodes"].AnyNode()
        node.state = {"_metadata": mods["omegaconf.base"].Metadata(), "_parent": dict_config, "_val": value}
        content[key] = node
    meta = mods["omegaconf.base"].ContainerMetadata()
    dict_config.state = {"_metadata": meta, "_parent": None, "_content": content}
    return dict_config


@contextlib.contextmanager
def _fake_omegaconf_modules():
    """omegaconf's class names, importable only while pickling (the loader must never need omegaconf)."""
    names = {"omegaconf.dictconfig": ["DictConfig"], "omegaconf.nodes": ["AnyNode"],
             "omegaconf.base": ["Metadata", "ContainerMetadata"]}
    fake = {"omegaconf": types.ModuleType("omegaconf")}
    for module, classes in names.items():
        fake[module] = types.ModuleType(module)
        for cls_name in classes:
            cls = type(cls_name, (), {"state": {}, "__getstate__": lambda self: self.state})
            cls.__module__, cls.__qualname__ = module, cls_name
            setattr(fake[module], cls_name, cls)
    sys.modules.update(fake)
    try:
        yield
    finally:
        for name in fake:
            del sys.modules[name]


def save_official_checkpoint(path, sd: dict[str, torch.Tensor], model: str | None, args: str = "omegaconf"):
    """``torch.save`` as the official trainer does: {'model': state dict, 'args': ..., 'epoch': 0}, with
    ``args`` holding the model string as OmegaConf pickles it (``args="omegaconf"``) or as a plain dict
    (``"dict"``); ``model=None`` leaves the string out."""
    entries = {"model": model, "lr": 1e-6} if model is not None else {"lr": 1e-6}
    with _fake_omegaconf_modules():
        top = {"model": sd, "args": _omegaconf_like(entries) if args == "omegaconf" else entries, "epoch": 0}
        torch.save(top, path)
    return path


def pooled_random_state_dict(config: TeacherConfig, seed: int = 0, pool: int = 1 << 20,
                             std: float = 0.02) -> dict[str, torch.Tensor]:
    """Random weights for every key of ``Teacher(config)`` held in one shared pool of ``pool`` floats, so a
    full-size checkpoint costs a few MB: each tensor reads a window of the pool at a random offset, its last
    axis contiguous and every other axis stepping 7x the next (rows overlap shifted, so no two are equal).
    LayerNorm scales are 1 + noise, as trained ones are near 1."""
    g = torch.Generator().manual_seed(seed)
    values = torch.randn(pool, generator=g) * std
    ones = values + 1.0
    out = {}
    for key, shape in expected_shapes(config).items():
        strides = [7 ** (len(shape) - 1 - i) for i in range(len(shape))]
        span = 1 + sum((n - 1) * s for n, s in zip(shape, strides))
        offset = int(torch.randint(0, pool - span, (1,), generator=g))
        base = ones if ".norm" in key and key.endswith(".weight") else values
        out[key] = base.as_strided(shape, strides, offset)
    return out
