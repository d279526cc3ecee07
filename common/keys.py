"""Zenoh key expressions of one run (docs/design.md §3), all under the prefix ``asrse3/<run>/``.

Every role builds its keys through ``Keys(run_name)`` so that a typo in a key cannot split a run in two.
Actor and role ids become one key chunk each, so they must be plain words (letters, digits, ``_ . -``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(value: str, what: str) -> str:
    """Return ``value`` if it can be one key chunk, else raise ValueError naming ``what``."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"{what} must be a non-empty word of letters, digits, '_', '.', '-', got {value!r}")
    return value


@dataclass(frozen=True)
class Keys:
    """The key expressions of the run ``run``."""

    run: str

    def __post_init__(self) -> None:
        check_chunk(self.run, "run name")

    @property
    def prefix(self) -> str:
        return f"asrse3/{self.run}"

    def transitions(self, actor: str) -> str:
        """Where actor ``actor`` publishes its transitions (RELIABLE, BLOCK)."""
        return f"{self.prefix}/transitions/{check_chunk(actor, 'actor id')}"

    @property
    def transitions_all(self) -> str:
        """What the replay subscribes to."""
        return f"{self.prefix}/transitions/*"

    def acks(self, actor: str) -> str:
        """Where the replay acknowledges actor ``actor``'s transitions."""
        return f"{self.prefix}/acks/{check_chunk(actor, 'actor id')}"

    @property
    def sample(self) -> str:
        """The replay's queryable: a sample request in, one batch (or a retry) out."""
        return f"{self.prefix}/sample"

    @property
    def weights(self) -> str:
        return f"{self.prefix}/weights"

    @property
    def weights_latest(self) -> str:
        return f"{self.prefix}/weights/latest"

    def stats(self, role: str, ident: str | int) -> str:
        return f"{self.prefix}/stats/{check_chunk(role, 'role')}/{check_chunk(str(ident), 'role id')}"

    @property
    def stats_all(self) -> str:
        return f"{self.prefix}/stats/**"

    def stats_sender(self, key: str) -> tuple[str, str] | None:
        """The (role, id) that the key ``stats/<role>/<id>`` names, else None. In the secure profile the
        router lets a user publish only on its own stats key (docs/security.md), so this — never the
        payload's ``role``/``id`` — is who sent a stats message: readers drop a message whose payload claims
        another identity than its key."""
        head = f"{self.prefix}/stats/"
        parts = str(key).removeprefix(head).split("/") if str(key).startswith(head) else []
        return (parts[0], parts[1]) if len(parts) == 2 and all(_CHUNK.match(p) for p in parts) else None

    def alive(self, role: str, ident: str | int) -> str:
        return f"{self.prefix}/alive/{check_chunk(role, 'role')}/{check_chunk(str(ident), 'role id')}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def alive_of(self, role: str) -> str:
        """The liveliness tokens of every process of ``role`` (e.g. the inference servers an actor picks from)."""
        return f"{self.prefix}/alive/{check_chunk(role, 'role')}/*"

    @property
    def control(self) -> str:
        return f"{self.prefix}/control"

    @property
    def flow(self) -> str:
        """The replay's flow-control state for the self-play actors (hold / go, ``common.flow``)."""
        return f"{self.prefix}/flow"

    def act(self, server: str | int) -> str:
        """The queryable of inference server ``server``: an act request in, an act reply out."""
        return f"{self.prefix}/act/{check_chunk(str(server), 'inference server id')}"

    def serve_act(self, name: str) -> str:
        """The queryable of ``asrse3 serve --name <name>``: a robot's serve request in, a serve reply out."""
        return f"{self.prefix}/serve/{check_chunk(name, 'policy server name')}/act"

    @staticmethod
    def last_chunk(key: str) -> str:
        """The sender id at the end of a key such as ``asrse3/run/transitions/<actor>``."""
        return str(key).rsplit("/", 1)[-1]
