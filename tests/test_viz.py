"""Rerun logging writes the documented entities into a real .rrd file that the rerun CLI can read."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.config import VizConfig
from common.viz import Viz, colormap


def _entities(path: Path) -> str:
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    out = subprocess.run([rerun, "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_colormap_spans_range():
    rgb = colormap(np.array([[0.0, 1.0], [0.5, 0.25]]))
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert not np.array_equal(rgb[0, 0], rgb[0, 1])
    assert np.array_equal(
        colormap(np.ones((3, 3))), np.broadcast_to(colormap(np.ones((3, 3)))[0, 0], (3, 3, 3))
    )


def test_actor_and_learner_entities_recorded(tmp_path):
    cfg = VizConfig(enabled=True, save=str(tmp_path / "run.rrd"), every=2, actors=1)
    actor = Viz(cfg, "test-run", "actor", 0)
    assert actor.wants_frame(4) and not actor.wants_frame(3)
    hm = np.random.default_rng(0).random((90, 90), dtype=np.float32) * 0.1
    actor.log_actor_step(0, hm, np.zeros((1, 24, 24), np.float32), hm, (3, 4), {"q2": np.arange(8.0)})
    actor.close()
    learner = Viz(cfg, "test-run", "learner", 0, ["q1", "q2"])
    learner.log_scalars("learner_step", 1, {"learner/loss/td": 0.5})
    learner.close()
    text = _entities(tmp_path / "run.actor-0.rrd")
    for entity in ("actor/0/heightmap", "actor/0/in_hand", "actor/0/q1", "actor/0/q1/chosen", "actor/0/q2"):
        assert entity in text
    learner_text = _entities(tmp_path / "run.learner-0.rrd")
    assert "learner/loss/td" in learner_text and "/viewport" in learner_text  # curves and the blueprint


def test_disabled_for_unsampled_actor_and_missing_sink():
    assert not Viz(VizConfig(enabled=True, save="x.rrd", actors=1), "r", "actor", 3).enabled
    with pytest.raises(ValueError, match="viz.connect"):
        Viz(VizConfig(enabled=True), "r", "learner", 0)
