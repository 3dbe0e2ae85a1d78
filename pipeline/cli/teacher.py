"""``fr3d teacher inspect``: what a teacher checkpoint holds (the sizes it states) and the token shapes it
produces; and ``fr3d eval-teacher``: a teacher's depth and poses scored against ground truth.

    fr3d teacher inspect cut3r_512_dpt_4_64.pth --size 336x512
    fr3d teacher inspect cut3r_224_linear_4.pth --size 224x224
    fr3d teacher inspect teacher.safetensors
    fr3d eval-teacher teacher.safetensors --splits val --device cuda

Shapes come from running the modules on the meta device, so even the full-size preset costs no
weights and no compute. ``eval-teacher``'s arguments are the fields of
:class:`pipeline.stages.eval_teacher.EvalTeacherConfig` (``pipeline.infra.config_args``).
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from cache_schema.errors import ValidationError
from fr3d_core.teacher.config import PRESETS

OFFICIAL_PRESET = "cut3r-512-dpt"  # what a .pth without a model string is taken for


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH in pixels, e.g. 336x512, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _n(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


def _inspect(args) -> int:
    from fr3d_core.teacher import checkpoint as ck
    from fr3d_core.teacher.model import token_shapes
    from fr3d_core.teacher.preprocess import plan_crop

    path = Path(args.checkpoint)
    try:
        if path.suffix == ".safetensors":
            config, shapes = ck.read_teacher_header(path)
            if args.preset and args.preset != config.name:
                raise ValidationError(path, f"holds preset {config.name!r}, not --preset {args.preset!r}")
            ck.check_shapes(shapes, ck.expected_shapes(config), str(path), config.name)
            kind, sizes_from = "fr3d safetensors", "the file's metadata"
            weights = ck.load_teacher(path) if args.sha256 else None
        else:
            config, weights, sizes_from = ck.read_official(path, PRESETS[args.preset] if args.preset else None)
            sizes_from = "--preset" if args.preset else sizes_from
            shapes = {k: tuple(v.shape) for k, v in weights.items()}
            kind = "official torch checkpoint"
        digest = ck.weights_sha256(weights) if args.sha256 else None
    except ck.CheckpointError as e:
        raise ValidationError(e.where, e.rule) from e

    # Default: a 3:2 landscape frame through the preset's preprocessing (336x512, 144x224).
    H, W = args.size or plan_crop((2000, 3000), config.long_side, config.patch_size).out_size
    p = config.patch_size
    if H % p or W % p or H <= 0 or W <= 0:
        raise ValidationError("--size", f"{H}x{W} (HxW) must be positive multiples of the patch size {p}")
    tok = token_shapes(config, H, W)
    _, h1, h2, h3 = config.hooks
    d = config.dec_dim
    parts = f"encoder {config.enc_dim} | dec[{h1}] {d} | dec[{h2}] {d} | dec[{h3}] {d}"
    c = config
    lines = [
        ("checkpoint", f"{path} ({kind})"),
        ("preset", config.name),
        ("sizes from", sizes_from),
        ("head", f"{c.head_type}; input long side {c.long_side} px"),
        ("encoder", f"{c.enc_dim} wide, {_n(c.enc_depth, 'block')}, {_n(c.enc_heads, 'head')}; "
                    f"ray-map encoder {_n(c.ray_enc_depth, 'block')}, {_n(c.ray_heads, 'head')}"),
        ("decoders", f"{c.dec_dim} wide, {_n(c.dec_depth, 'block')}, {_n(c.dec_heads, 'head')} "
                     f"(state decoder {c.state_dec_heads}); heads read dec[{', '.join(map(str, c.hooks))}]"),
        ("state", f"{_n(c.state_size, 'token')}; pose memory {_n(c.mem_size, 'token')} x {c.mem_dim}, "
                  f"{_n(c.mem_heads, 'head')}, {c.mem_read_depth} read / {c.mem_write_depth} write"),
        ("tensors", f"{len(shapes):,}"),
        ("parameters", f"{sum(math.prod(s) for s in shapes.values()):,}"),
        ("input", f"{H}x{W} (HxW) -> {H // p}x{W // p} patches"),
        ("pose token", f"{tok['pose']}"),
        ("spatial tokens", f"{tok['spatial']}  [{parts}]"),
        ("state shapes", f"{tok['state']}, pose memory {tok['memory']}"),
    ]
    if digest:
        lines.append(("weights sha256", digest))
    width = max(len(k) for k, _ in lines)
    print("\n".join(f"{k:<{width}}  {v}" for k, v in lines))
    return 0


def _eval_teacher(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.stages.eval_teacher import EvalTeacherConfig, evaluate_teacher, results_markdown

    print(results_markdown(evaluate_teacher(config_from_args(EvalTeacherConfig, args))))
    return 0


def register_eval_teacher(sub: argparse._SubParsersAction) -> None:
    """``fr3d eval-teacher WEIGHTS [--splits ...] [--device ...]``: the weights positional, the rest flags."""
    from pipeline.infra.config_args import add_config_arguments, field_help
    from pipeline.stages.eval_teacher import EvalTeacherConfig

    p = sub.add_parser(
        "eval-teacher",
        help="score a teacher's depth and poses against ground truth",
        description="Run the teacher over whole sequences (state carried) and report per-frame depth AbsRel "
        "/ delta1 (scale+shift, median and no alignment, GT up to --max-depth) and Sim(3)-aligned ATE / RPE.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("weights", metavar="WEIGHTS", help=field_help(EvalTeacherConfig)["weights"])
    add_config_arguments(p, EvalTeacherConfig, skip=("weights",))
    p.set_defaults(func=_eval_teacher)


def register(sub: argparse._SubParsersAction) -> None:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser(
        "teacher",
        help="inspect CUT3R teacher checkpoints",
        description="The frozen CUT3R-style teacher: checkpoint inspection.",
        formatter_class=fmt,
    )
    tsub = p.add_subparsers(dest="teacher_command", required=True, metavar="TEACHER_COMMAND")
    q = tsub.add_parser(
        "inspect",
        help="load a checkpoint strictly and print its sizes, parameter count and token shapes",
        description=(
            "Load an official CUT3R .pth (read safely: tensors only, no code from the file runs; its sizes are "
            "read from the model string it carries) or an fr3d teacher .safetensors, map it strictly onto those "
            "sizes, and print them, the number of tensors and parameters loaded, and the pose / spatial token "
            "shapes for one input size."
        ),
        formatter_class=argparse.HelpFormatter,  # the defaults depend on the file, so the help text says them
    )
    q.add_argument(
        "checkpoint",
        metavar="CHECKPOINT",
        help="an official-format .pth (e.g. cut3r_512_dpt_4_64.pth) or an fr3d teacher .safetensors file",
    )
    q.add_argument(
        "--size",
        type=_size,
        default=None,
        metavar="HxW",
        help="input height x width in pixels, multiples of 16 (e.g. 336x512 for a 512-wide 3:2 frame); "
        "default: a 3:2 landscape frame at the preset's long side (336x512 official, 144x224 tiny)",
    )
    q.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="preset a .pth is mapped onto instead of the sizes its model string states (a .pth without one "
        f"is taken as {OFFICIAL_PRESET}); a .safetensors file names its own preset, and a different --preset "
        "is an error",
    )
    q.add_argument(
        "--sha256",
        action="store_true",
        help="also print the weights hash used in cache keys (reads every tensor: seconds at full size)",
    )
    q.set_defaults(func=_inspect)
