"""One replay per storage folder: an exclusive ``flock`` on ``<storage>/replay.lock`` held for the process's
lifetime (docs/design.md §5).

Two replays on one folder would both append to its segment logs (every row logged twice, restored twice)
and both to the run's episode records. The lock is advisory and taken before anything is read: a second
replay refuses to start with one line naming the holder's pid (written into the file). The kernel releases
it when the holder exits in any way, kill -9 included, so a stale lock file never blocks a restart.
"""

from __future__ import annotations

import fcntl
import os
import socket
from pathlib import Path

from common.errors import Asrse3Error

LOCK_NAME = "replay.lock"


class StorageInUse(Asrse3Error):
    """Another live replay holds the storage folder's lock."""


class StorageLock:
    """The held lock of one storage folder; ``close`` (or the process's exit) releases it."""

    def __init__(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / LOCK_NAME
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise StorageInUse(
                f"replay storage {directory} is in use by another replay (pid {holder}); stop that one first "
                "or give this one another --run-dir or replay.storage_dir"
            ) from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        except OSError:  # a full disk: the lock holds all the same, the holder is then "unknown"
            pass
        self._fd: int | None = fd

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
