"""The teacher's sizes from an official CUT3R checkpoint's model string, read without executing it.

An official checkpoint records how its model was built in ``args.model``, a constructor call such as::

    ARCroco3DStereo(ARCroco3DStereoConfig(state_size=768, ..., head_type='dpt', enc_embed_dim=1024, ...))

Upstream rebuilds the model by ``eval``-ing it. Here it is parsed with :mod:`ast`: the call must be exactly
``ARCroco3DStereo(ARCroco3DStereoConfig(<keywords>))`` and every keyword value a literal (numbers, strings,
booleans, tuples, and the names ``inf`` / ``-inf`` that upstream's module defines). Each keyword is either a
size this model takes, a value this model reproduces only in one setting (anything else is refused), or a
training-only setting that does not change the computation. An unknown keyword or a value of the wrong kind is
a :class:`ModelStringError` naming the keyword.
"""

from __future__ import annotations

import ast
import math
import re
from typing import Any

from fr3d_core.teacher.config import PRESETS, TeacherConfig

# Sizes fixed in the upstream code rather than taken from the string; the hooks the heads read,
# (0, d*2//4, d*3//4, d), are TeacherConfig.hooks.
PATCH_SIZE = 16  # CroCo's default patch, which the released strings never change
RAY_ENC_HEADS = 16  # the ray-map encoder's blocks are built with 16 heads whatever enc_num_heads is
MEM_DEPTH = 2  # pose memory: 2 read and 2 write blocks, 2 * dec_embed_dim wide, dec_num_heads heads
FINAL_TRANSFORM_DEPTH = 2  # pose-modulated blocks in front of the world pointmap, in either head
DPT_DIMS, DPT_FEATURES, DPT_HEAD_DIM = (96, 192, 384, 768), 256, 128  # the DPTs' widths, whatever the trunk's

INF = math.inf
# Keywords that size the model; they have no usable upstream default, so the string must hold them.
REQUIRED = ("img_size", "head_type", "enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth",
            "dec_num_heads", "state_size", "pos_embed")
# Sizes the released strings may leave out -> ARCroco3DStereoConfig's default.
DEFAULTS: dict[str, Any] = {"ray_enc_depth": 2, "local_mem_size": 256, "state_dec_num_heads": 16}
# Settings this model implements in one way only -> the accepted values (the first is upstream's default, or
# None where that default is not implemented here, so that the string must say it).
ONLY: dict[str, tuple[Any, ...]] = {
    "output_mode": (None, "pts3d+pose"),
    "rgb_head": (None, True),
    "pose_head": (None, True),
    "depth_mode": (("exp", -INF, INF),),
    "conf_mode": (("exp", 1, INF),),
    "pose_mode": (("exp", -INF, INF),),
    "state_pe": ("2d",),
    "depth_head": (False,),
    "pose_conf_head": (False,),
    "patch_size": (PATCH_SIZE,),
    "mlp_ratio": (4,),
    "norm_im2_in_dec": (True,),
    "model_update_type": ("cut3r",),
}
# Training or input-layout settings that change nothing computed here: which parameters train (freeze), the
# pretraining mask ratio, and the patch-embedding class and landscape flag, which the official loader itself
# replaces (same weights, no transposition).
IGNORED = ("freeze", "mask_ratio", "patch_embed_cls", "landscape_only")


class ModelStringError(ValueError):
    """A model string this model cannot take; ``field`` names the keyword at fault (None: the call itself)."""

    def __init__(self, field: str | None, message: str):
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field


def parse_model_string(text: str) -> dict[str, Any]:
    """The keyword arguments of ``ARCroco3DStereo(ARCroco3DStereoConfig(...))`` as Python values.

    Tuples and lists both become tuples; ``inf`` / ``-inf`` become floats. Nothing is executed.
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise ModelStringError(None, f"not a Python expression ({e.msg})") from None
    outer = tree.body
    if not (_is_call(outer, "ARCroco3DStereo") and len(outer.args) == 1 and not outer.keywords):
        raise ModelStringError(None, "expected ARCroco3DStereo(ARCroco3DStereoConfig(...))")
    inner = outer.args[0]
    if not _is_call(inner, "ARCroco3DStereoConfig") or inner.args:
        raise ModelStringError(None, "expected ARCroco3DStereoConfig(keyword=value, ...) inside")
    kwargs: dict[str, Any] = {}
    for kw in inner.keywords:
        if kw.arg is None:
            raise ModelStringError(None, "** arguments are not literals")
        if kw.arg in kwargs:
            raise ModelStringError(kw.arg, "given twice")
        kwargs[kw.arg] = _literal(kw.value, kw.arg)
    return kwargs


def config_from_model_string(text: str) -> TeacherConfig:
    """The TeacherConfig an official model string describes (see the module docstring for the rules).

    The name is that of the preset with exactly these sizes (``cut3r-512-dpt`` for the 512 release), else
    ``cut3r-<long side>-<head type>-custom``.
    """
    kw = parse_model_string(text)
    unknown = sorted(set(kw) - set(REQUIRED) - set(DEFAULTS) - set(ONLY) - set(IGNORED))
    if unknown:
        raise ModelStringError(unknown[0], "unknown keyword of ARCroco3DStereoConfig for this model")
    for name in REQUIRED:
        if name not in kw:
            raise ModelStringError(name, "missing (no default that this model implements)")
    for name, accepted in ONLY.items():
        value = kw.get(name, accepted[0])
        if value is None:
            raise ModelStringError(name, f"missing; this model implements only {accepted[1]!r}")
        if not any(_same(value, a) for a in accepted if a is not None):
            shown = " or ".join(repr(a) for a in accepted if a is not None)
            raise ModelStringError(name, f"{value!r} is not implemented here (only {shown})")
    if kw.get("patch_embed_cls", "PatchEmbedDust3R") not in ("PatchEmbedDust3R", "ManyAR_PatchEmbed"):
        raise ModelStringError("patch_embed_cls", f"unknown patch embedding {kw['patch_embed_cls']!r}")

    size = kw["img_size"]
    if isinstance(size, tuple) and len(size) == 2 and all(_is_int(s) for s in size):
        long_side = max(size)
    elif _is_int(size):
        long_side = size
    else:
        raise ModelStringError("img_size", f"expected an int or a (height, width) pair, got {size!r}")
    rope = re.fullmatch(r"RoPE(\d+)", str(kw["pos_embed"]))
    if not rope:
        raise ModelStringError("pos_embed", f"{kw['pos_embed']!r} is not implemented here (only RoPE<base>)")
    ints = {}
    for name in ("enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth", "dec_num_heads",
                 "state_size", *DEFAULTS):
        value = kw.get(name, DEFAULTS.get(name))
        if not _is_int(value) or value <= 0:
            raise ModelStringError(name, f"expected a positive int, got {value!r}")
        ints[name] = value
    if kw["head_type"] not in ("dpt", "linear"):
        raise ModelStringError("head_type", f"{kw['head_type']!r} is not implemented here (only 'dpt' or 'linear')")

    sizes = dict(
        patch_size=PATCH_SIZE,
        long_side=long_side,
        enc_dim=ints["enc_embed_dim"],
        enc_depth=ints["enc_depth"],
        enc_heads=ints["enc_num_heads"],
        enc_rope_fp16=True,  # the official image encoder rounds q and k to float16 around RoPE
        ray_enc_depth=ints["ray_enc_depth"],
        ray_enc_heads=RAY_ENC_HEADS,
        dec_dim=ints["dec_embed_dim"],
        dec_depth=ints["dec_depth"],
        dec_heads=ints["dec_num_heads"],
        state_size=ints["state_size"],
        state_dec_heads=ints["state_dec_num_heads"],
        mem_size=ints["local_mem_size"],
        mem_heads=ints["dec_num_heads"],
        mem_read_depth=MEM_DEPTH,
        mem_write_depth=MEM_DEPTH,
        mlp_ratio=4.0,
        final_transform_depth=FINAL_TRANSFORM_DEPTH,
        head_type=kw["head_type"],
        dpt_dims=DPT_DIMS,
        dpt_features=DPT_FEATURES,
        dpt_head_dim=DPT_HEAD_DIM,
        rope_base=float(rope.group(1)),
        norm_eps=1e-6,
    )
    name = f"cut3r-{long_side}-{kw['head_type']}-custom"
    try:
        config = TeacherConfig(name=name, **sizes)
    except ValueError as e:
        raise ModelStringError("sizes", str(e).removeprefix(f"{name}: ")) from None
    same = [p for p in PRESETS.values() if TeacherConfig(name=p.name, **sizes) == p]
    return same[0] if same else config


def _is_call(node: ast.AST, name: str) -> bool:
    return isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == name


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _same(a: Any, b: Any) -> bool:
    """Equality that tells booleans from the numbers 0 and 1 (``True == 1`` in Python)."""
    if isinstance(a, tuple) or isinstance(b, tuple):
        return (isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b)
                and all(_same(x, y) for x, y in zip(a, b)))
    return isinstance(a, bool) == isinstance(b, bool) and a == b


def _literal(node: ast.AST, field: str) -> Any:
    """A keyword value as a Python value; anything but a literal is refused naming the keyword."""
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float, str, bool)):
        return node.value
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(_literal(e, field) for e in node.elts)
    if isinstance(node, ast.Name) and node.id == "inf":
        return INF
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        value = _literal(node.operand, field)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return -value if isinstance(node.op, ast.USub) else value
    raise ModelStringError(field, f"not a literal: {ast.unparse(node)!r}")
