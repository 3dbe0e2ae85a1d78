"""Runtime profile of a rollout: teacher context steps, student forecast steps, head decodes, peak memory,
and the FLOPs of each (so a time ratio can be read against the work ratio)."""

from __future__ import annotations

import resource
import time

import torch

from fr3d_core.teacher.stream import stream
from fr3d_core.teacher.tokens import FrameTokens


def _peak_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kilobytes


@torch.no_grad()
def runtime_profile(teacher, student, height: int, width: int, context: int = 4, steps: int = 10,
                    device: str | torch.device = "cpu", repeats: int = 1) -> dict:
    """Time one rollout of ``context`` observed + ``steps`` forecast frames (median of ``repeats``).

    Returns context_step_ms (teacher encode + state step, per frame), forecast_step_ms (student, per frame),
    decode_ms (heads per forecast frame: depth, pose, intrinsics), total_s, peak_mb (CUDA max allocated
    on a GPU, process max RSS on CPU), device.
    """
    device = torch.device(device)
    teacher, student = teacher.to(device).eval(), student.to(device).eval()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    images = torch.rand(context, 1, 3, height, width, device=device) * 2 - 1
    runs = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        poses, spatial = [], []
        for s in stream(teacher, (teacher.encode(images[t]) for t in range(context))):
            poses.append(s.tokens.pose)
            spatial.append(s.tokens.spatial)
        sync()
        t1 = time.perf_counter()
        fp, fs = student.forecast(torch.stack(poses, 1), torch.stack(spatial, 1), steps=steps)
        sync()
        t2 = time.perf_counter()
        for k in range(steps):
            teacher.decode_geometry(FrameTokens(fp[:, k], fs[:, k]))
        sync()
        t3 = time.perf_counter()
        runs.append((t1 - t0, t2 - t1, t3 - t2, t3 - t0))
    runs.sort(key=lambda r: r[3])
    c, f, d, total = runs[len(runs) // 2]
    return {"context_step_ms": 1e3 * c / context, "forecast_step_ms": 1e3 * f / steps, "decode_ms": 1e3 * d / steps,
            "total_s": total, "peak_mb": _peak_mb(device), "device": str(device) if device.type == "cpu"
            else torch.cuda.get_device_name(device)}


def flop_counter(depth: int = 2):
    """torch's FlopCounterMode that also counts CPU flash attention (torch's table has only the CUDA
    kernels, so scaled_dot_product_attention on CPU would count 0 FLOPs), with torch's own SDPA formulas."""
    from torch.utils import flop_counter as fc

    aten = torch.ops.aten
    mapping = {}
    cpu_fwd = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    cpu_bwd = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu_backward", None)
    if cpu_fwd is not None and cpu_fwd not in fc.flop_registry:
        mapping[cpu_fwd] = lambda q, k, v, *_, out_shape=None, **__: fc.sdpa_flop_count(q, k, v)
    if cpu_bwd is not None and cpu_bwd not in fc.flop_registry:
        mapping[cpu_bwd] = (lambda g, q, k, v, *_, out_shape=None, **__:
                            fc.sdpa_backward_flop_count(g, q, k, v))
    return fc.FlopCounterMode(display=False, depth=depth, custom_mapping=mapping)


@torch.no_grad()
def step_flops(teacher, student, height: int, width: int) -> dict:
    """FLOPs (:func:`flop_counter`: matmuls, convolutions and attention) of one teacher context step
    (encode + state step), one student forecast step from ``student.config.context`` frames, and one head
    decode, at ``height`` x ``width``, in GFLOP; the forecast step's also per top-level part of the student.
    Random inputs: FLOPs depend on shapes only."""
    device = next(teacher.parameters()).device
    teacher, student = teacher.eval(), student.eval()

    def counted(fn):
        counter = flop_counter(depth=3)
        with counter:
            out = fn()
        return out, counter

    image = torch.rand(1, 3, height, width, device=device) * 2 - 1
    state, memory = teacher.init_state(1)
    enc, c_enc = counted(lambda: teacher.encode(image))
    (tok, _, _), c_step = counted(lambda: teacher.step(state, memory, enc))
    n = student.config.context
    pose = tok.pose[:, None].expand(-1, n, *tok.pose.shape[1:])
    spatial = tok.spatial[:, None].expand(-1, n, *tok.spatial.shape[1:])
    _, c_fc = counted(lambda: student.forecast(pose, spatial, steps=1))
    _, c_dec = counted(lambda: teacher.decode_geometry(FrameTokens(tok.pose, tok.spatial)))
    parts: dict[str, float] = {}
    for name, ops in c_fc.get_flop_counts().items():
        # a part is a called child ("Forecaster.spatial_in") or one list of blocks ("Forecaster.share.0", ...)
        bits = name.split(".")
        if len(bits) == 2 or (len(bits) == 3 and bits[2].isdigit()):
            parts[bits[1]] = parts.get(bits[1], 0.0) + sum(ops.values()) / 1e9
    ctx = (c_enc.get_total_flops() + c_step.get_total_flops()) / 1e9
    fc = c_fc.get_total_flops() / 1e9
    return {"context_step_gflop": ctx, "encode_gflop": c_enc.get_total_flops() / 1e9,
            "state_step_gflop": c_step.get_total_flops() / 1e9, "forecast_step_gflop": fc,
            "forecast_over_context_flops": fc / ctx, "decode_gflop": c_dec.get_total_flops() / 1e9,
            "forecast_parts_gflop": parts}
