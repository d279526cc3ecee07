"""The run's self-play episode count, which the ε schedule follows (vanilla DQN: ε 0.5 → 0 over 20k episodes).

The schedule is a function of the *run's* self-play episodes, not of one actor's counter, so a restarted or
added actor continues it instead of exploring from ε_start again. The replay already holds that count
durably: it writes every self-play episode to the run folder's episode records (restored when a run is
continued) and reports their number as ``episodes`` in ``stats/replay/0`` every second. An actor keeps the
newest report and adds the episodes it finished since (the others' are in the next report):

    clock = RunEpisodes(session, keys)
    clock.wait(stop)          # before the first episode: the replay's first report (logged while waiting)
    eps = epsilon_at(cfg, clock.current())
    clock.finished()          # after each of this actor's episodes

Why the replay and not the weights message or the run folder: the learner never sees episodes, and actors on
other hosts share no run folder with the replay; the replay's stats already reach every actor over Zenoh.
"""

from __future__ import annotations

import logging
import time

import zenoh

from common.keys import Keys
from common.runtime import Stop
from common.statkeys import ReplayStat
from common.transport import LatestSubscriber
from common.wire import WireError, decode_stats

log = logging.getLogger(__name__)

WAIT_LOG_SECONDS = 10.0


class RunEpisodes:
    """The newest run-wide self-play episode count the replay reported, plus this actor's episodes since."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str = "") -> None:
        self.name = name
        self.reported: int | None = None  # None until the replay's first report
        self.since = 0
        self._sub = LatestSubscriber(session, keys.stats("replay", 0))

    def poll(self) -> bool:
        """Take the newest replay report if one came; True when the count was updated."""
        data = self._sub.take()
        if data is None:
            return False
        try:
            value = decode_stats(data).data.get(ReplayStat.EPISODES)
        except WireError as exc:
            log.error("actor %s: refused a replay stats message: %s", self.name, exc)
            return False
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            return False
        self.reported, self.since = value, 0
        return True

    def wait(self, stop: Stop) -> bool:
        """Block until the replay's first report (or a stop); False when stopped first."""
        start, last_log = time.monotonic(), time.monotonic()
        while self.reported is None and not stop.is_set():
            if self.poll():
                break
            if time.monotonic() - last_log >= WAIT_LOG_SECONDS:
                last_log = time.monotonic()
                log.info(
                    "actor %s: waiting for the replay's episode count (the ε schedule follows it), %.0f s",
                    self.name,
                    last_log - start,
                )
            stop.wait(0.1)
        return self.reported is not None

    def finished(self) -> None:
        """Count one of this actor's own episodes until the next report includes it."""
        self.since += 1

    def current(self) -> int:
        """The run's self-play episode index for the next episode's ε."""
        self.poll()
        return (self.reported or 0) + self.since

    def close(self) -> None:
        self._sub.close()
