"""This machine in figures: a dense fp32 matmul's GFLOP/s (the yardstick every benchmark compares to) and a
short description (CPU, cores, torch and its threads, AVX-512, RAM, GPU).

    from pipeline.infra.machine import machine_description, matmul_gflops
    print(machine_description()["summary"], f"{matmul_gflops():.0f} GFLOP/s")
"""

from __future__ import annotations

import os
import platform
import time


def matmul_gflops(n: int = 2048, reps: int = 5, warmup: int = 2, device: str = "cpu") -> float:
    """Achieved GFLOP/s of a dense fp32 ``n x n`` matmul (``2 n^3`` FLOPs): the median of ``reps`` timed ones
    after ``warmup`` untimed ones, with torch's current thread count (the median: a shared machine's other
    load moves it less than a mean, and it flatters less than the best)."""
    import torch

    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    sync = torch.cuda.synchronize if a.is_cuda else (lambda: None)
    for _ in range(warmup):
        a @ b
    sync()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        sync()
        times.append(time.perf_counter() - t)
    return 2 * n**3 / sorted(times)[len(times) // 2] / 1e9


def _cpuinfo() -> tuple[str, set[str]]:
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model in ("", platform.machine(), platform.processor()):
                    model = value.strip()
                elif key == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    return model, flags


def _ram_gb() -> float | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
    except (ValueError, OSError, AttributeError):
        return None


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def machine_description() -> dict:
    """CPU model, cores (logical; usable by this process), torch version and threads, AVX-512, RAM, GPU, and
    ``summary``: all of it on one line."""
    import torch

    model, flags = _cpuinfo()
    usable = usable_cores()
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 - older torch
        capability = "unknown"
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    ram = _ram_gb()
    d = {
        "cpu": model,
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "avx512": "avx512f" in flags if flags else capability.startswith("AVX512"),
        "torch_cpu_capability": capability,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "ram_gb": round(ram, 1) if ram else None,
        "gpu": gpu,
        "python": platform.python_version(),
    }
    d["summary"] = (f"{d['cpu']}, {d['cores_usable']}/{d['cores']} cores, "
                    f"AVX-512 {'yes' if d['avx512'] else 'no'} (torch {capability}), "
                    f"{d['ram_gb']} GB RAM, torch {d['torch']} with {d['torch_threads']} threads"
                    + (f", GPU {gpu}" if gpu else ", no GPU"))
    return d
