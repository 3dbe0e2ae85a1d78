"""Runtime profile of a rollout: teacher context steps, student forecast steps, head decodes, peak memory."""

from __future__ import annotations

import resource
import time

import torch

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
        state, memory = teacher.init_state(1)
        poses, spatial = [], []
        for t in range(context):
            tok, state, memory = teacher.step(state, memory, teacher.encode(images[t]))
            poses.append(tok.pose)
            spatial.append(tok.spatial)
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
