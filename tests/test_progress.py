"""The progress line: a rate and ETA for counted work; a time budget shows no 's/s' rate, only its ETA."""

import io

from common.progress import Progress


def test_counted_work_shows_its_rate_and_a_time_budget_does_not():
    out = io.StringIO()
    steps = Progress("pretrain", 100, "steps", stream=out)
    steps.update(0)
    steps.update(50, force=True, loss=0.5)
    assert "steps/s" in out.getvalue() and "loss=0.5" in out.getvalue()

    out = io.StringIO()
    clock = Progress("train", 240, "s", stream=out)
    clock.update(0)
    clock.update(120, force=True, episodes=7)
    line = out.getvalue().splitlines()[-1]
    assert line.startswith("train 120/240 s  ETA ") and "s/s" not in line and "episodes=7" in line


def test_expert_progress_has_no_rate_when_nothing_was_tried():
    from actor.expert_gen import _progress_fields

    assert _progress_fields(0, 0)["valid_rate"] == "n/a", "a rerun over a complete dataset tried nothing"
    assert _progress_fields(4, 3)["valid_rate"] == "75.0%"
