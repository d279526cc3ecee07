"""``agent.action_mask: picks`` (common/masks.py): the object mask on PICKs only. On real scenes of the
simulator the greedy chain never picks where the gripper is off every object, and its PLACEs are free (the
same networks do place on empty floor)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import mask_scenes, tiny_config

from common.config import ConfigError
from common.masks import action_mask, object_pixels
from common.transition import Observation
from learner.agent import QActing

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


def _on_object(o: Observation, a: np.ndarray, cfg) -> bool:  # noqa: ANN001 - a Config
    allowed = object_pixels(o.heightmap[None], cfg.agent.explore_min_height, cfg.agent.mask_window)[0]
    return bool(allowed[a[0], a[1]])


def test_greedy_picks_land_on_objects_and_places_are_free():
    cfg = tiny_config("agent.action_mask=picks")
    obs = [o for task, seed in (("4s", 1), ("h4", 2)) for o in mask_scenes(task, 3, seed)]
    picks, places = [o for o in obs if not o.holding], [o for o in obs if o.holding]
    assert picks and places
    free_picks = free_places = 0
    for init in range(4):  # several random networks: the masked picks obey, the places are not held to it
        torch.manual_seed(init)
        masked = QActing(cfg)
        free = QActing(tiny_config())
        free.nets.load_state_dict(masked.nets.state_dict())
        for group in (picks, places):
            got, unmasked = masked.act(group).actions, free.act(group).actions
            for o, a, u in zip(group, got, unmasked, strict=True):
                if not o.holding:
                    assert _on_object(o, a, cfg), (init, a)
                    free_picks += not _on_object(o, u, cfg)
                else:
                    np.testing.assert_array_equal(a, u)  # a PLACE is chosen as without any mask
                    free_places += not _on_object(o, a, cfg)
    assert free_picks > 0 and free_places > 0  # unmasked, these networks do choose empty floor


def test_the_mask_needs_the_gripper_state_and_spares_holding_rows():
    cfg = tiny_config("agent.action_mask=picks").agent
    hm = np.zeros((2, 90, 90), np.float32)
    hm[:, 40:50, 40:50] = 0.03
    with pytest.raises(ValueError, match="holding"):
        action_mask(hm, cfg)
    mask = action_mask(hm, cfg, np.array([False, True]))
    assert 0 < mask[0].sum() < 90 * 90 and mask[1].all()
    tensor = action_mask(torch.from_numpy(hm), cfg, torch.tensor([False, True]))
    np.testing.assert_array_equal(tensor.numpy(), mask)
    with pytest.raises(ConfigError, match="picks"):
        tiny_config("agent.action_mask=picks", "agent.algorithm=ddpg")
