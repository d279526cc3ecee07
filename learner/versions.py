"""Weights versions that only ever grow, across learner restarts, and the run identity weights carry.

A learner that restarts from its last checkpoint would reuse the versions it published after that
checkpoint for different weights (actors keep the old ones: they only take newer versions). So the newest
published version is persisted in the run folder *before* it goes out (``weights_version``, atomic rename,
fsync'd) and a restarted learner continues above it. The run identity ``<run name>:<id>`` (``run_id``, made
once per run folder) lets actors refuse weights from another run.
"""

from __future__ import annotations

import logging
import re
import secrets
from pathlib import Path

from common.errors import Asrse3Error
from common.framing import replace_file

VERSION_FILE = "weights_version"
RUN_ID_FILE = "run_id"
_RUN_ID = re.compile(r"^[0-9a-f]{16}$")

log = logging.getLogger(__name__)


class VersionFileError(Asrse3Error):
    """The persisted weights version cannot be read; the message says what to do."""


class VersionCounter:
    """The learner's weights versions: ``next()`` persists a version before it is used, so none repeats."""

    def __init__(self, folder: Path, floor: int = 0) -> None:
        self.path = Path(folder) / VERSION_FILE
        self.value = max(int(floor), self._persisted())

    def _persisted(self) -> int:
        if not self.path.exists():
            return 0
        text = self.path.read_text().strip()
        if not text.isdigit():
            raise VersionFileError(
                f"{self.path} holds {text[:40]!r}, not a version number: write the newest weights version the "
                "actors may hold into it (or a larger number) and restart the learner"
            )
        return int(text)

    def next(self) -> int:
        """The next version, written to the run folder first."""
        version = self.value + 1
        replace_file(self.path, f"{version}\n".encode())
        self.value = version
        return version


def run_identity(folder: Path, run_name: str) -> str:
    """``<run name>:<id>``, the id made once for the run folder ``folder`` and kept across restarts."""
    path = Path(folder) / RUN_ID_FILE
    ident = path.read_text().strip() if path.exists() else ""
    if not _RUN_ID.match(ident):
        if path.exists():
            log.warning(
                "%s held %r, not a run id: a new one is made (actors re-confirm it)", path, ident[:40]
            )
        ident = secrets.token_hex(8)
        replace_file(path, (ident + "\n").encode())
    return f"{run_name}:{ident}"
