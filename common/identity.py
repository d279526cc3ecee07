"""Actor ids and incarnations that stay unique without a central supervisor (docs/cluster.md).

The replay keeps delivery state per (actor id, incarnation) and lets a newer incarnation supersede older ones
(replay/delivery.py), so on a cluster, where actors join and leave at any time, two rules must hold with no
process handing numbers out:

- **Incarnation** (``--incarnation auto``): the current Unix time in milliseconds, raised past the last one
  recorded for this id in the run folder when there is one (``<run dir>/actors/incarnation-<id>``), so a
  restart of the same id always gets a larger number even on a host whose clock is behind. Values stay far
  below 2^53 (the year 2255 is at 9e12 ms), so they survive msgpack, JSON and float64 unchanged.
- **Id** (``--id auto``): the task rank when the engine gives one — ``SLURM_PROCID`` inside an ``srun`` step,
  ``JOB_COMPLETION_INDEX`` in a Kubernetes Indexed Job — plus ``ASRSE3_ACTOR_ID_BASE``; otherwise (a
  Kubernetes Deployment scaled with ``kubectl scale``) the lowest id that no live actor holds, claimed over
  Zenoh liveliness by :func:`claim_actor_id`.

The claim: list the ids held (``alive/actor/*``) or being claimed (``alive/actor-claim/<id>.<nonce>``), pick
the lowest free one, declare a claim token for it, wait ``settle`` seconds (much longer than a liveliness
round trip), and list the claims again. Claimants that overlapped see each other and the smallest nonce
wins; the others withdraw and try again after a random pause. The winner keeps its claim token for its whole
life, so the id stays taken while its actor starts and after (the actor's own ``alive/actor/<id>`` follows).
"""

from __future__ import annotations

import logging
import os
import random
import secrets
import time
from pathlib import Path
from typing import Any

from common.errors import UsageError
from common.framing import replace_file
from common.keys import Keys
from common.rundir import RunDir

log = logging.getLogger(__name__)

AUTO = "auto"
MAX_INCARNATION = 2**53 - 1
CLAIM_ROLE = "actor-claim"
CLAIM_CLOSE_SECONDS = 5.0
RANK_VARIABLES = ("SLURM_PROCID", "JOB_COMPLETION_INDEX")


class IdentityError(UsageError):
    """An id or incarnation could not be parsed or claimed; the message says what to do."""


def parse_id(value: str) -> int | None:
    """``--id``: a non-negative integer, or None for ``auto``."""
    return None if value == AUTO else _non_negative(value, "--id")


def parse_incarnation(value: str) -> int | None:
    """``--incarnation``: a non-negative integer below 2^53, or None for ``auto``."""
    if value == AUTO:
        return None
    n = _non_negative(value, "--incarnation")
    if n > MAX_INCARNATION:
        raise IdentityError(f"--incarnation {n} is not below 2^53; use 'auto' (Unix time in ms)")
    return n


def _non_negative(value: str, flag: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise IdentityError(f"{flag} must be a non-negative integer or 'auto', got {value!r}") from None
    if n < 0:
        raise IdentityError(f"{flag} must be a non-negative integer or 'auto', got {n}")
    return n


def next_incarnation(actor_id: int, run_dir: str | Path | None = None, now_ms: int | None = None) -> int:
    """Unix time in ms, above the last incarnation of ``actor_id`` recorded in ``run_dir`` (then recorded)."""
    value = int(time.time() * 1000) if now_ms is None else int(now_ms)
    if run_dir is None:
        return value
    path = RunDir(run_dir).actor_incarnation(actor_id)
    try:
        value = max(value, int(path.read_text().strip()) + 1)
    except FileNotFoundError:
        pass
    except ValueError:
        log.warning("ignored %s: not an integer", path)
    if value > MAX_INCARNATION:
        raise IdentityError(f"{path} holds an incarnation near 2^53; delete the file to start again")
    path.parent.mkdir(parents=True, exist_ok=True)
    replace_file(path, f"{value}\n".encode())
    return value


def rank_from_environment(env: dict[str, str] | None = None) -> int | None:
    """The task rank the cluster engine gives this process plus ``ASRSE3_ACTOR_ID_BASE``, or None."""
    env = dict(os.environ if env is None else env)
    base = _non_negative(env.get("ASRSE3_ACTOR_ID_BASE", "0"), "ASRSE3_ACTOR_ID_BASE")
    for name in RANK_VARIABLES:
        if name == "SLURM_PROCID" and "SLURM_STEP_ID" not in env:
            continue  # a batch script's own shell has a SLURM_PROCID too; only srun tasks have a rank
        if name in env:
            return base + _non_negative(env[name], name)
    return None


def _held_ids(session: Any, keys: Keys, timeout: float) -> tuple[set[int], dict[int, set[str]]]:
    """Ids with a live actor token, and the nonces of the current claims per id."""
    held: set[int] = set()
    claims: dict[int, set[str]] = {}
    for role in ("actor", CLAIM_ROLE):
        for reply in session.liveliness().get(keys.alive_of(role), timeout=timeout):
            if reply.ok is None:
                continue
            ident, _, nonce = Keys.last_chunk(str(reply.ok.key_expr)).partition(".")
            if not ident.isdigit():
                continue
            if nonce:
                claims.setdefault(int(ident), set()).add(nonce)
            else:
                held.add(int(ident))
    return held, claims


def claim_actor_id(
    session: Any,
    keys: Keys,
    *,
    base: int = 0,
    settle: float = 1.0,
    attempts: int = 20,
    timeout: float = 2.0,
) -> tuple[int, Any]:
    """Claim the lowest free actor id >= ``base``; returns it and the claim token (keep it while running)."""
    for _ in range(attempts):
        held, claims = _held_ids(session, keys, timeout)
        taken = held | set(claims)
        candidate = next(i for i in range(base, base + len(taken) + 1) if i not in taken)
        nonce = secrets.token_hex(8)
        token = session.liveliness().declare_token(keys.alive(CLAIM_ROLE, f"{candidate}.{nonce}"))
        time.sleep(settle)
        held, claims = _held_ids(session, keys, timeout)
        rivals = claims.get(candidate, set())
        if candidate not in held and min(rivals | {nonce}) == nonce:
            log.info("claimed actor id %d (%d rival claim(s))", candidate, len(rivals - {nonce}))
            return candidate, token
        token.undeclare()
        time.sleep(random.uniform(0.0, settle))
    raise IdentityError(
        f"could not claim an actor id in {attempts} attempts (many actors starting at once?); "
        "retry, or give --id N explicitly"
    )


class Identity:
    """A resolved actor id and incarnation; ``close`` releases the id claim (if one was made)."""

    def __init__(self, actor_id: int, incarnation: int, claim: tuple[Any, Any] | None = None) -> None:
        self.actor_id, self.incarnation, self._claim = actor_id, incarnation, claim

    def close(self) -> None:
        from common.transport import close_within

        if self._claim is not None:
            session, token = self._claim
            self._claim = None
            token.undeclare()
            if not close_within(session, CLAIM_CLOSE_SECONDS):
                log.warning("the id claim's zenoh session did not close within %.0f s", CLAIM_CLOSE_SECONDS)


def resolve(cfg: Any, id_arg: str, incarnation_arg: str, run_dir: str | Path | None = None) -> Identity:
    """``asrse3 actor --id {N|auto} --incarnation {K|auto}`` as numbers (module docstring for the rules).

    A claimed id holds its own Zenoh session (``cfg.transport``) open until ``close``, so the claim token
    stays declared while the actor runs."""
    actor_id = parse_id(id_arg)
    incarnation = parse_incarnation(incarnation_arg)
    claim = None
    if actor_id is None:
        actor_id = rank_from_environment()
    if actor_id is None and cfg.transport.security.enabled:
        raise IdentityError(
            "--id auto in the secure profile needs a task rank (SLURM_PROCID, JOB_COMPLETION_INDEX): each "
            "actor id has its own credentials (docs/security.md), so give --id N with user actor-N"
        )
    if actor_id is None:
        from common.transport import open_session

        session = open_session(cfg.transport)
        try:
            base = _non_negative(os.environ.get("ASRSE3_ACTOR_ID_BASE", "0"), "ASRSE3_ACTOR_ID_BASE")
            actor_id, token = claim_actor_id(session, Keys(cfg.run.name), base=base)
        except BaseException:
            session.close()
            raise
        claim = (session, token)
    if incarnation is None:
        incarnation = next_incarnation(actor_id, run_dir)
    return Identity(actor_id, incarnation, claim)
