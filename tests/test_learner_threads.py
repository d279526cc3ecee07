"""The learner's thread count (``learner.threads`` 0 = auto): the rule, and the service switching it.

Rule: every core while the actors are not playing (pretraining, held by the replay's rate limiter), the
cores minus the actors and inference servers on this host while they play, at least 1; a positive setting
is used as is. Service: a real ``LearnerService`` on a Zenoh loopback session switches torch's thread count
when its phase changes and while a real ``FlowPublisher`` holds the actors.
"""

import time

import pytest
import torch
from conftest import free_port, tiny_config

from common.config import ConfigError, TransportConfig
from common.flow import GO, HOLD, FlowPublisher
from common.keys import Keys
from common.transport import open_session
from learner.optim import available_cores, learner_threads
from learner.service import LearnerService


def test_auto_takes_every_core_unless_the_actors_play():
    cfg = tiny_config("actor.count=2")
    assert cfg.learner.threads == 0  # auto is the default
    assert learner_threads(cfg, actors_busy=False, cores=16) == 16
    assert learner_threads(cfg, actors_busy=True, cores=16) == 14
    assert learner_threads(cfg, actors_busy=True, cores=2) == 1  # never below one
    assert learner_threads(cfg, actors_busy=False, cores=2) == 2
    served = tiny_config("actor.count=2", "inference.servers=3")
    assert learner_threads(served, actors_busy=True, cores=16) == 11
    remote = tiny_config("actor.count=8", "learner.host_actors=0")  # the actors run on other hosts
    assert learner_threads(remote, actors_busy=True, cores=16) == 16
    assert learner_threads(cfg, actors_busy=False) == available_cores()


def test_a_fixed_count_is_kept_and_a_negative_one_refused():
    assert learner_threads(tiny_config("learner.threads=3"), actors_busy=False, cores=16) == 3
    assert learner_threads(tiny_config("learner.threads=3"), actors_busy=True, cores=2) == 3
    with pytest.raises(ConfigError, match="learner.threads"):
        learner_threads(tiny_config("learner.threads=-1"), actors_busy=True, cores=2)


def _wait_held(service: LearnerService, held: bool) -> None:
    deadline = time.monotonic() + 10.0
    while (service.flow.held() is not None) != held:
        assert time.monotonic() < deadline, f"the learner never saw flow {'hold' if held else 'go'}"
        time.sleep(0.02)


@pytest.mark.usefixtures("keep_torch_threads")
def test_the_service_switches_threads_with_the_phase_and_the_actors_hold(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = tiny_config(
        "run.name=threads", "actor.count=1", "learner.pretrain_steps=3", f'transport.listen=["{endpoint}"]'
    )
    cores = available_cores()
    if cores < 2:
        pytest.skip("one core: every phase gets the one thread, so a missing switch would pass unseen")
    service = LearnerService(cfg, tmp_path / "run")
    replay = open_session(TransportConfig(connect=[endpoint]))
    flow = FlowPublisher(replay, Keys(cfg.run.name))
    try:
        assert service.phase == "pretrain" and service.apply_threads() == cores == torch.get_num_threads()
        service.agent.step = cfg.learner.pretrain_steps  # self-play: the actor plays on one core
        assert service.apply_threads() == max(1, cores - 1) == torch.get_num_threads()
        flow.update(HOLD, 10, 100, 10.0, time.monotonic())
        _wait_held(service, True)
        assert service.apply_threads() == cores == torch.get_num_threads()  # held actors leave their core
        flow.update(GO, 20, 100, 5.0, time.monotonic())
        _wait_held(service, False)
        assert service.apply_threads() == max(1, cores - 1) == torch.get_num_threads()
    finally:
        flow.close()
        replay.close()
        service.close()
