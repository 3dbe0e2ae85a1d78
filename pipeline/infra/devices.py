"""The ``device`` setting every compute stage takes (extraction, evaluation, both trainers, teacher scoring).

``"cpu"`` or ``"cuda"`` (``"cuda:N"`` for one GPU of several). Precision follows the device: fp32 on CPU (this
CPU class has no fast bf16; measured in ``pipeline/stages/train_teacher.py``), bf16 autocast on CUDA when the stage
asks for reduced precision. A ``cuda`` setting on a machine without a GPU is a one-line error, not a
traceback from deep inside torch.
"""

from __future__ import annotations

import contextlib

import torch

from cache_schema.errors import ValidationError

DEVICES = ("cpu", "cuda")


def resolve_device(name: str | torch.device | None) -> torch.device:
    """A torch device from a setting (None: cpu); refuses unknown names and absent GPUs."""
    try:
        device = torch.device(name or "cpu")
    except RuntimeError:  # a name torch cannot parse, e.g. "gpu"
        raise ValidationError(f"device {name}", f"not a device name; use one of {', '.join(DEVICES)}") from None
    if device.type not in DEVICES:
        raise ValidationError(f"device {name}", f"unknown device type; use one of {', '.join(DEVICES)}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValidationError(f"device {name}", "no CUDA device on this machine; use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValidationError(f"device {name}", f"only {torch.cuda.device_count()} CUDA device(s) here")
    return device


def autocast(device: torch.device, reduced: bool = False):
    """Autocast for ``device``: bf16 on CUDA when ``reduced``, else (and always on CPU) a no-op, fp32."""
    if device.type == "cuda" and reduced:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


@contextlib.contextmanager
def exact_fp32(device: torch.device):
    """Full fp32 matmuls and convolutions on CUDA (cuDNN convolutions default to TF32 there), so that a
    store's tokens differ between devices by no more than fp32 rounding; a no-op on CPU."""
    if device.type != "cuda":
        yield
        return
    backends = (torch.backends.cuda.matmul, torch.backends.cudnn.conv)
    before = [b.fp32_precision for b in backends]
    for b in backends:
        b.fp32_precision = "ieee"
    try:
        yield
    finally:
        for b, p in zip(backends, before):
            b.fp32_precision = p
