"""What the replay tells about damage and hostile input without flooding its log: segment-log damage found at
restore is in its stats and in ``asrse3 status``; a flood of refused messages logs the first few of each
reason and then summary lines of counts (``common.loglimit.RefusalLog``)."""

from __future__ import annotations

import logging
import os
import re

import numpy as np
from conftest import episode

from common.config import load_config
from common.loglimit import RefusalLog
from common.ops.status import render
from common.rundir import RunDir
from common.statkeys import ReplayStat
from common.wire import encode_transition
from replay.service import ReplayService


def _counted(summary: str) -> int:
    return int(re.search(r"(\d+) more not logged", summary).group(1))


def _service(tmp_path) -> ReplayService:
    cfg = load_config(None, [f"run.name=damage-{os.getpid()}", "replay.segment_bytes=1024"])
    return ReplayService(cfg, session=None, run_dir=RunDir(tmp_path))


def _fill_selfplay(tmp_path, n: int) -> list:
    """``n`` self-play transitions, one ingest round (and so one segment) each; the segment files."""
    service = _service(tmp_path)
    key = service.keys.transitions("actor0")
    for seq, tr in enumerate(episode(np.random.default_rng(0), n)):
        meta = dict(actor="actor0", incarnation=1, episode=0, t=seq, seq=seq)
        service.ingest([(key, encode_transition(tr, **meta))])
    paths = service.logs[1].segments()
    service.close()
    return paths


def test_segment_log_damage_is_in_the_stats_and_the_status(tmp_path):
    paths = _fill_selfplay(tmp_path, 6)
    records = [p for p in paths if p.stat().st_size > 200]  # segments holding a record, not only a header
    records[1].unlink()  # a deleted segment
    with records[-1].open("r+b") as f:
        f.truncate(records[-1].stat().st_size - 7)  # a torn tail
    service = _service(tmp_path)
    stats = service.stats()
    service.close()
    assert service.storage.sizes()["selfplay"] == 4
    assert stats[ReplayStat.LOG_DAMAGE] == {"expert": 0, "selfplay": 1}
    assert stats[ReplayStat.LOG_TORN] == {"expert": 0, "selfplay": 1}
    assert stats[ReplayStat.LOG_MISSING] == {"expert": 0, "selfplay": 1}
    picture = {"alive": ["replay/0"], "episodes": [], "latest": {"replay/0": stats}}
    line = next(x for x in render(picture).splitlines() if "damage" in x)
    assert "stretches skipped {'expert': 0, 'selfplay': 1}" in line and "segment files missing" in line
    clean = {k: {"expert": 0, "selfplay": 0} if k.startswith("log_") else v for k, v in stats.items()}
    assert "damage" not in render({"alive": [], "episodes": [], "latest": {"replay/0": clean}})


def test_a_flood_of_refused_messages_logs_a_bounded_number_of_lines(tmp_path, caplog):
    service = _service(tmp_path)
    key = service.keys.transitions("rogue")
    with caplog.at_level(logging.WARNING, logger="replay.service"):
        for _ in range(10):
            service.ingest([(key, b"\x00\x01 not msgpack")] * 200)
        service.refusals.flush(force=True)
    service.close()
    assert sum(service.rejected.values()) == 2000
    lines = [r.getMessage() for r in caplog.records if r.name == "replay.service"]
    assert len(lines) <= 2 * service.refusals.first + 10, lines[-5:]  # reasons: malformed, rate_limited
    assert "from 'rogue'" in lines[0]
    summaries = [x for x in lines if "more not logged one by one" in x]
    assert summaries and "busiest senders: 'rogue'" in summaries[-1]
    logged = sum(service.refusals.logged.values())
    assert logged + sum(_counted(x) for x in summaries) == 2000


def test_refusal_log_summarises_once_per_period(caplog):
    now = [0.0]
    refusals = RefusalLog(logging.getLogger("t"), "t: dropped", first=2, period=10.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="t"):
        for i in range(50):
            now[0] = i * 0.5  # 25 s of refusals
            refusals.warn("malformed", "dropped one from %s", f"s{i % 3}", sender=f"s{i % 3}")
        refusals.flush(force=True)
        refusals.flush(force=True)  # nothing new: no line
    lines = [r.getMessage() for r in caplog.records]
    assert lines[:2] == ["dropped one from s0", "dropped one from s1 (further ones are counted, not logged)"]
    summaries = lines[2:]
    assert len(summaries) == 3  # at 10 s, at 20 s, and the forced one at the end
    assert sum(_counted(x) for x in summaries) == 48
    assert all("malformed" in x and "'s" in x for x in summaries)
