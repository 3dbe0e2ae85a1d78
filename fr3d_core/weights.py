"""What the teacher and the student share about their weights: the transformer init, and our safetensors
files (config JSON in the header metadata, written atomically, read back without loading the tensors)."""

from __future__ import annotations

import errno
import json
import os
import re
from pathlib import Path

from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import nn

from cache_schema.errors import ValidationError


class CheckpointError(ValidationError):
    """A checkpoint that cannot be loaded; the message reads ``<file>: <what is wrong>``.

    A ValidationError, so a bad ``--weights`` / ``--student`` file is a one-line error like any bad input."""


def init_weights(module: nn.Module) -> None:
    """Transformer init: trunc-normal(0.02) linear weights, zero biases, unit LayerNorms.

    Convolutions keep PyTorch's default (fan-in scaled) init, which suits the ReLU DPT stacks.
    """
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def write_safetensors(model: nn.Module, path: str | os.PathLike, format_name: str, format_version: str,
                      **metadata: str) -> dict:
    """Write ``model``'s state dict with ``format``, ``format_version``, the model's ``config`` (JSON) and
    ``metadata`` in the header, atomically (temp + rename). Returns the CPU state dict written."""
    path = Path(path)
    sd = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    meta = {"format": format_name, "format_version": format_version,
            "config": json.dumps(model.config.to_dict(), sort_keys=True), **metadata}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        save_file(sd, str(tmp), metadata=meta)
        os.replace(tmp, path)
    except (OSError, SafetensorError) as e:
        # A full disk: the earlier file stays as it was, and no half-written temporary is left beside it.
        # safetensors reports the OS error inside its own message ("... (os error 28)").
        code = getattr(e, "errno", None) or int((re.search(r"os error (\d+)", str(e)) or [0, errno.EIO])[1])
        raise OSError(code, f"cannot write {path}: {os.strerror(code)}", str(path)) from e
    finally:
        tmp.unlink(missing_ok=True)
    return sd


def read_safetensors_header(path: str | os.PathLike, format_name: str) -> tuple[dict, dict[str, tuple[int, ...]]]:
    """Metadata and tensor shapes of one of our safetensors files (``format`` = ``format_name``, with a
    ``config``), without reading the tensors. Any problem is a CheckpointError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118 (not iterable)
    except (SafetensorError, OSError) as e:
        raise CheckpointError(path, f"not a readable safetensors file (truncated or corrupt?): {e}") from e
    found = meta.get("format")
    if found and found != format_name:
        # e.g. a student's weights handed where a teacher's are wanted
        raise CheckpointError(path, f"is a {found} file, not a {format_name} file")
    if found != format_name or "config" not in meta:
        raise CheckpointError(path, f"no {format_name} config in the safetensors metadata")
    return meta, shapes
