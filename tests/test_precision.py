"""The learner's precision choice: bf16 autocast is the CPU default, fp32 the CUDA default (as the paper
trained), and both stay selectable with ``learner.precision``."""

import pytest
import torch

from learner.optim import resolve_precision


def test_auto_is_bf16_on_cpu_and_fp32_on_cuda():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_precision("auto", cpu) is torch.bfloat16
    assert resolve_precision("auto", cuda) is None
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
