"""The learner's precision choice: bf16 autocast is the default on a CPU with native bf16 (fp32 on one
without), fp32 the CUDA default (as the paper trained), and both stay selectable with ``learner.precision``."""

import platform

import pytest
import torch

from learner import optim
from learner.optim import resolve_precision


@pytest.mark.parametrize("native", [True, False])
def test_auto_is_bf16_on_a_cpu_with_native_bf16_and_fp32_on_cuda(native, monkeypatch):
    monkeypatch.setattr(optim, "cpu_has_native_bf16", lambda: native)
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_precision("auto", cpu) is (torch.bfloat16 if native else None)
    assert resolve_precision("auto", cuda) is None
    assert resolve_precision("bf16", cpu) is torch.bfloat16
    assert resolve_precision("bf16", cuda) is torch.bfloat16
    assert resolve_precision("fp32", cpu) is None
    with pytest.raises(ValueError, match="learner.precision"):
        resolve_precision("fp16", cpu)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_agent_trains_in_fp32_by_default():
    from conftest import tiny_config

    from learner.agent import Agent

    assert Agent(tiny_config("learner.device=cuda")).amp is None
    assert Agent(tiny_config("learner.device=cuda", "learner.precision=bf16")).amp is torch.bfloat16


@pytest.mark.skipif(platform.machine() != "x86_64", reason="reads the x86 flags of /proc/cpuinfo")
def test_native_bf16_follows_the_cpus_instruction_set():
    # torch's check on x86 is oneDNN's AVX-512 core (BW/VL/DQ) or AMX; an AVX2-only CPU has none of them
    flags = open("/proc/cpuinfo").read().split()
    assert optim.cpu_has_native_bf16() is ("avx512bw" in flags or "amx_bf16" in flags)
