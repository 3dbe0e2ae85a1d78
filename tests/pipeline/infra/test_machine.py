"""pipeline.infra.machine: the machine description and the dense matmul yardstick."""

from __future__ import annotations

from pipeline.infra.machine import machine_description, matmul_gflops


def test_machine_description_and_matmul():
    d = machine_description()
    assert {"cpu", "cores", "avx512", "torch", "torch_threads", "ram_gb", "summary"} <= set(d)
    assert d["cores"] >= 1 and isinstance(d["avx512"], bool)
    assert matmul_gflops(n=128, reps=2, warmup=1) > 0
