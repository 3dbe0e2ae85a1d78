"""The device setting: names resolve to torch devices, bad ones are one-line errors naming the setting."""

from __future__ import annotations

import pytest
import torch

from cache_schema.errors import ValidationError
from pipeline.infra.devices import autocast, exact_fp32, resolve_device


def test_cpu_and_default():
    assert resolve_device(None) == resolve_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("name, rule", [("gpu", "not a device name"), ("mps", "unknown device type")])
def test_bad_names(name, rule):
    with pytest.raises(ValidationError, match=f"device {name}: {rule}"):
        resolve_device(name)


def test_cuda_without_a_gpu():
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(ValidationError, match="device cuda:1: no CUDA device"):
        resolve_device("cuda:1")


def test_cpu_precision_stays_fp32():
    x = torch.randn(4, 4)
    with autocast(torch.device("cpu"), reduced=True), exact_fp32(torch.device("cpu")):
        assert (x @ x).dtype == torch.float32


@pytest.mark.gpu
def test_cuda_autocast_and_exact_fp32():
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")
    dev = resolve_device("cuda")
    x = torch.randn(8, 8, device=dev)
    with autocast(dev, reduced=True):
        assert (x @ x).dtype == torch.bfloat16
    before = torch.backends.cuda.matmul.fp32_precision
    with exact_fp32(dev):
        assert torch.backends.cuda.matmul.fp32_precision == "ieee"
    assert torch.backends.cuda.matmul.fp32_precision == before
