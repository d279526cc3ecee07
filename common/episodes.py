"""Durable per-episode records of a run's self-play, and the paper's success curve computed from them.

The paper reports success as the moving average over the last 1000 self-play episodes against episodes
(docs/method.md §5); stats messages are lossy (DROP), so the curve comes from these records instead. Each
finished self-play episode is one CSV row of ``FIELDS`` in ``<run dir>/episodes.csv``; rows are appended
(never rewritten) when a run is continued, and a row whose (actor, incarnation, episode) is already in the
file is skipped, so replays of the same episode (resends, a crash between write and acknowledgement) never
count twice. A torn last line (a crash mid-write) is cut when the file is opened.

    log = EpisodeLog(path)                 # reads the keys already there, cuts a torn tail
    log.append([record, ...]); log.flush()  # when the replay stores the episode's last transition
    log.sync()                               # before it acknowledges that transition
    rows = read_episodes(path)             # columns as numpy arrays, in file order
    curve = success_curve(rows, window=1000)
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import astuple, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished self-play episode (``invalid_reason`` is "" for a success)."""

    actor: str
    incarnation: int
    episode: int
    policy_version: int
    learner_step: int
    reward: float
    length: int
    success: bool
    invalid_reason: str
    time: float  # unix seconds when the replay stored the episode's last transition

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.actor, self.incarnation, self.episode)


FIELDS = tuple(f.name for f in fields(EpisodeRecord))
_INTS = ("incarnation", "episode", "policy_version", "learner_step", "length")


def _row(rec: EpisodeRecord) -> list[str]:
    values = list(astuple(rec))
    values[FIELDS.index("success")] = int(rec.success)
    values[FIELDS.index("time")] = f"{rec.time:.3f}"
    return [str(v) for v in values]


class EpisodeLog:
    """Append-only episode records with duplicate keys skipped (one writer: the replay). The file (and its
    folder) is created with the first record, so a replay that never sees an episode end leaves none."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.keys: set[tuple[str, int, int]] = set()
        if self.path.is_file() and self.path.stat().st_size:
            self._cut_torn_tail()
            rows = read_episodes(self.path)
            self.keys = set(
                zip(
                    rows["actor"].tolist(),
                    rows["incarnation"].tolist(),
                    rows["episode"].tolist(),
                    strict=True,
                )
            )
        self._file: io.TextIOWrapper | None = None
        self._dirty = False

    def _cut_torn_tail(self) -> None:
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):
            with open(self.path, "r+b") as f:
                f.truncate(data.rfind(b"\n") + 1)

    def _writer(self) -> Any:  # a csv writer on the file, opened (with the header if new) on first use
        if self._file is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            new = not self.path.is_file() or self.path.stat().st_size == 0
            self._file = open(self.path, "a", newline="")  # noqa: SIM115 - held open for the log's lifetime
            if new:
                csv.writer(self._file).writerow(FIELDS)
        return csv.writer(self._file)

    def __len__(self) -> int:
        return len(self.keys)

    def append(self, records: list[EpisodeRecord]) -> int:
        """Write the records not yet in the file; returns how many were written (call ``sync`` after)."""
        fresh = []
        for rec in records:
            if rec.key not in self.keys:
                self.keys.add(rec.key)
                fresh.append(_row(rec))
        if fresh:
            self._writer().writerows(fresh)
            self._dirty = True
        return len(fresh)

    def flush(self) -> None:
        """Hand the rows written so far to the OS (they survive a crash of this process)."""
        if self._file is not None:
            self._file.flush()

    def sync(self) -> None:
        """Make the rows durable (fsync), if any were written since the last sync."""
        if self._dirty and self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._dirty = False

    def close(self) -> None:
        self.sync()
        if self._file is not None:
            self._file.close()
            self._file = None


def read_episodes(path: str | Path) -> dict[str, np.ndarray]:
    """The records of ``path`` as columns (``FIELDS``), in file order; a torn last line is ignored.

    Raises ValueError naming the file and line when the header or a value is not what ``EpisodeLog``
    writes."""
    text = Path(path).read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        return {name: np.array([]) for name in FIELDS}
    if tuple(header) != FIELDS:
        raise ValueError(f"episode records '{path}': header {header} is not {list(FIELDS)}")
    rows = list(reader)
    for i, row in enumerate(rows):
        if len(row) != len(FIELDS):
            raise ValueError(
                f"episode records '{path}' line {i + 2}: {len(row)} values, expected {len(FIELDS)}"
            )
    cols = list(zip(*rows, strict=True)) if rows else [()] * len(FIELDS)
    out: dict[str, np.ndarray] = {}
    try:
        for name, col in zip(FIELDS, cols, strict=True):
            if name in _INTS:
                out[name] = np.array(col, dtype=np.int64)
            elif name in ("reward", "time"):
                out[name] = np.array(col, dtype=np.float64)
            elif name == "success":
                out[name] = np.array(col, dtype=np.int64).astype(bool)
            else:
                out[name] = np.array(col, dtype=str)
    except ValueError as exc:
        raise ValueError(f"episode records '{path}': column '{name}': {exc}") from exc
    return out


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values at each index (fewer at the start)."""
    if window < 1:
        raise ValueError(f"the moving-average window must be >= 1, got {window}")
    x = np.asarray(values, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def success_curve(
    rows: dict[str, np.ndarray], window: int = 1000, points: int = 500
) -> list[dict[str, float]]:
    """The paper's curve from ``read_episodes`` columns: success averaged over the last ``window`` self-play
    episodes, against episodes.

    At most ``points`` evenly spaced points (the last episode always included), each ``{"episodes": n,
    "success_rate": mean over episodes max(0, n − window) .. n, "policy_version", "learner_step", "wall_s"}``
    (the last three of episode n; ``wall_s`` counts from the first record)."""
    avg = moving_average(rows["success"], window)
    if len(avg) == 0:
        return []
    at = np.unique(np.linspace(1, len(avg), num=min(points, len(avg))).round().astype(np.int64))
    version, step, wall = rows["policy_version"], rows["learner_step"], rows["time"] - rows["time"][0]
    return [
        {
            "episodes": int(n),
            "success_rate": round(float(avg[n - 1]), 4),
            "policy_version": int(version[n - 1]),
            "learner_step": int(step[n - 1]),
            "wall_s": round(float(wall[n - 1]), 2),
        }
        for n in at
    ]
