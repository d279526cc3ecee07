"""Replay tables: preallocated arrays, observation frames stored once, float16 heights, batch sampling.

docs/design.md §5. A ``Table`` keeps transitions as rows of small arrays (frame indices, action, reward, ...) and
observations (heightmap, in-hand image, holding) in a separate frame pool. Within an episode the ``next_obs``
of step t is the ``obs`` of step t+1, so consecutive transitions of one actor share that frame: each step
stores one frame instead of two. Frames are reference counted and come from a LIFO free list, so the pool's
resident memory is the peak number of live frames, not its (lazily zeroed) preallocated size.

Images are stored as float16: the error is at most 0.061 mm for heights below 0.25 m (0.12 mm up to 0.5 m)
and zero for the 6-DOF voxel counts. Batches come out float16 too; the wire decodes them to float32.

- ``expert`` table: never evicted; it grows when full (loaded from a dataset file and/or expert actors).
- ``selfplay`` table: a FIFO of ``capacity`` transitions; the oldest is evicted first.

``ReplayStorage.sample(batch_size, phase, rng)`` draws with replacement: expert-only in ``pretrain``; in
``selfplay`` ``round(B·expert_fraction)`` from the expert table and the rest from self-play once both hold
that many, uniformly over both tables before that. Gathers are vectorised.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from common.transition import Observation, Transition, TransitionBatch
from common.wire import WireSpec

EXPERT, SELFPLAY = 0, 1
TABLE_NAMES = ("expert", "selfplay")


@dataclass
class _Stream:
    """The frame one actor incarnation left pending: the next_obs of its step ``t`` of ``episode``, by slot
    and as it arrived (comparing against the arrival arrays avoids a float16 conversion)."""

    episode: int
    t: int
    slot: int
    obs: Observation


def _grown(arr: np.ndarray, length: int) -> np.ndarray:
    out = np.zeros((length, *arr.shape[1:]), dtype=arr.dtype)
    out[: arr.shape[0]] = arr
    return out


class Table:
    """One table of transitions over a reference-counted frame pool (see the module docstring)."""

    def __init__(self, name: str, spec: WireSpec, capacity: int, evict: bool) -> None:
        if capacity < 1:
            raise ValueError(f"replay table '{name}': capacity must be >= 1, got {capacity}")
        self.name = name
        self.spec = spec
        self.evict = evict
        self.capacity = capacity
        self.head = 0  # transitions inserted so far (also the next insert id)
        self.size = 0
        n_act = len(spec.action_sizes)
        self._obs = np.zeros(capacity, np.int64)
        self._next = np.zeros(capacity, np.int64)
        self._action = np.zeros((capacity, n_act), np.int16)
        self._reward = np.zeros(capacity, np.float32)
        self._done = np.zeros(capacity, bool)
        self._step_left = np.zeros(capacity, np.int32)
        self._expert = np.zeros(capacity, bool)
        self._policy = np.zeros(capacity, np.int64)
        self._id = np.zeros(capacity, np.int64)
        frames = 2 * capacity + 1024 if evict else capacity + capacity // 2 + 16
        self._hm = np.zeros((frames, *spec.heightmap_shape), np.float16)
        self._ih = np.zeros((frames, *spec.in_hand_shape), np.float16)
        self._hold = np.zeros(frames, bool)
        self._ref = np.zeros(frames, np.int32)
        self._free: list[int] = list(range(frames - 1, -1, -1))
        self._streams: dict[tuple[str, int], _Stream] = {}

    # -- frames -----------------------------------------------------------------------------------------
    @property
    def frames_live(self) -> int:
        return self._ref.shape[0] - len(self._free)

    def _grow_frames(self, need: int) -> None:
        old = self._ref.shape[0]
        new = max(old + need, old + old // 2)
        self._hm, self._ih = _grown(self._hm, new), _grown(self._ih, new)
        self._hold, self._ref = _grown(self._hold, new), _grown(self._ref, new)
        self._free = list(range(new - 1, old - 1, -1)) + self._free

    def _alloc(self, k: int) -> np.ndarray:
        if len(self._free) < k:
            self._grow_frames(k - len(self._free))
        slots = np.asarray(self._free[-k:][::-1], dtype=np.int64)
        del self._free[-k:]
        self._ref[slots] = 1
        return slots

    def _decref(self, slots: np.ndarray) -> None:
        slots = np.asarray(slots, dtype=np.int64).reshape(-1)
        np.subtract.at(self._ref, slots, 1)
        dead = np.unique(slots[self._ref[slots] == 0])
        self._free.extend(dead.tolist())

    @staticmethod
    def _same_obs(a: Observation, b: Observation) -> bool:
        return (
            a.holding == b.holding
            and a.heightmap.dtype == b.heightmap.dtype
            and np.array_equal(a.heightmap, b.heightmap)
            and np.array_equal(a.in_hand, b.in_hand)
        )

    # -- rows -------------------------------------------------------------------------------------------
    def _make_room(self, k: int) -> np.ndarray:
        """Row positions for ``k`` new transitions, evicting or growing as the table's policy says."""
        if self.evict:
            if k > self.capacity:
                raise ValueError(f"replay table '{self.name}': {k} rows exceed capacity {self.capacity}")
            over = self.size + k - self.capacity
            if over > 0:
                oldest = (self.head - self.size + np.arange(over)) % self.capacity
                self._decref(np.concatenate([self._obs[oldest], self._next[oldest]]))
                self.size -= over
            return (self.head + np.arange(k)) % self.capacity
        if self.size + k > self.capacity:
            new = max(self.size + k, self.capacity * 2)
            for name in (
                "_obs",
                "_next",
                "_action",
                "_reward",
                "_done",
                "_step_left",
                "_expert",
                "_policy",
                "_id",
            ):
                setattr(self, name, _grown(getattr(self, name), new))
            self.capacity = new
        return self.size + np.arange(k)

    def _write_rows(
        self,
        pos: np.ndarray,
        obs: np.ndarray,
        nxt: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        step_left: np.ndarray,
        expert: np.ndarray,
        policy: np.ndarray,
    ) -> None:
        k = pos.shape[0]
        self._obs[pos], self._next[pos] = obs, nxt
        self._action[pos] = action
        self._reward[pos], self._done[pos] = reward, done
        self._step_left[pos], self._expert[pos], self._policy[pos] = step_left, expert, policy
        self._id[pos] = self.head + np.arange(k)
        self.head += k
        self.size += k

    def add(
        self, tr: Transition, *, stream: tuple[str, int], episode: int, t: int, policy_version: int = 0
    ) -> int:
        """Insert one transition of ``stream`` = (actor, incarnation); returns its insert id."""
        pos = self._make_room(1)
        prev = self._streams.pop(stream, None)
        if (
            prev is not None
            and prev.episode == episode
            and prev.t + 1 == t
            and self._same_obs(prev.obs, tr.obs)
        ):
            obs_slot = prev.slot  # the stream's reference moves to this row
        else:
            if prev is not None:
                self._decref(np.asarray([prev.slot]))
            obs_slot = int(self._alloc(1)[0])
            self._hm[obs_slot], self._ih[obs_slot] = tr.obs.heightmap, tr.obs.in_hand
            self._hold[obs_slot] = bool(tr.obs.holding)
        next_slot = int(self._alloc(1)[0])
        self._hm[next_slot], self._ih[next_slot] = tr.next_obs.heightmap, tr.next_obs.in_hand
        self._hold[next_slot] = bool(tr.next_obs.holding)
        if not tr.done:
            self._ref[next_slot] += 1
            nxt = tr.next_obs
            kept = Observation(np.array(nxt.heightmap), np.array(nxt.in_hand), bool(nxt.holding))
            self._streams[stream] = _Stream(episode, t, next_slot, kept)
        ident = self.head
        self._write_rows(
            pos,
            np.asarray([obs_slot]),
            np.asarray([next_slot]),
            np.asarray(tr.action, dtype=np.int64)[None],
            np.asarray([tr.reward], np.float32),
            np.asarray([tr.done]),
            np.asarray([tr.step_left]),
            np.asarray([tr.expert]),
            np.asarray([policy_version]),
        )
        return ident

    def end_streams(self, actor: str, keep_incarnation: int | None = None) -> None:
        """Forget ``actor``'s pending frames (all incarnations except ``keep_incarnation``)."""
        for key in [k for k in self._streams if k[0] == actor and k[1] != keep_incarnation]:
            self._decref(np.asarray([self._streams.pop(key).slot]))

    def add_batch(self, batch: TransitionBatch) -> None:
        """Insert rows in episode order (a dataset chunk); row i's obs reuses row i-1's next_obs if equal."""
        n = len(batch)
        if n == 0:
            return
        if self.evict and n > self.capacity:
            batch, n = batch.index(slice(n - self.capacity, n)), self.capacity
        hm, nhm = batch.heightmap.astype(np.float16), batch.next_heightmap.astype(np.float16)
        ih, nih = batch.in_hand.astype(np.float16), batch.next_in_hand.astype(np.float16)
        reuse = np.zeros(n, bool)
        reuse[1:] = (
            ~batch.done[:-1]
            & (nhm[:-1] == hm[1:]).all(axis=(1, 2))
            & (nih[:-1] == ih[1:]).all(axis=(1, 2, 3))
            & (batch.next_holding[:-1] == batch.holding[1:])
        )
        pos = self._make_room(n)
        next_slots = self._alloc(n)
        self._hm[next_slots], self._ih[next_slots], self._hold[next_slots] = nhm, nih, batch.next_holding
        obs_slots = np.empty(n, np.int64)
        fresh = np.nonzero(~reuse)[0]
        obs_slots[fresh] = self._alloc(fresh.shape[0])
        self._hm[obs_slots[fresh]], self._ih[obs_slots[fresh]] = hm[fresh], ih[fresh]
        self._hold[obs_slots[fresh]] = batch.holding[fresh]
        shared = np.nonzero(reuse)[0]
        obs_slots[shared] = next_slots[shared - 1]
        self._ref[obs_slots[shared]] += 1
        self._write_rows(
            pos,
            obs_slots,
            next_slots,
            batch.action,
            batch.reward,
            batch.done,
            batch.step_left,
            batch.expert,
            np.zeros(n, np.int64),
        )

    # -- reads ------------------------------------------------------------------------------------------
    def positions(self, idx: np.ndarray) -> np.ndarray:
        """Row positions of live indices 0..size-1 (0 = oldest)."""
        return (self.head - self.size + idx) % self.capacity if self.evict else idx

    def gather(self, idx: np.ndarray) -> tuple[TransitionBatch, np.ndarray, np.ndarray]:
        """The transitions at live indices ``idx``: (batch with float16 images, insert ids, policy versions)."""
        pos = self.positions(np.asarray(idx, dtype=np.int64))
        o, x = self._obs[pos], self._next[pos]
        batch = TransitionBatch(
            heightmap=self._hm[o],
            in_hand=self._ih[o],
            holding=self._hold[o],
            action=self._action[pos].astype(np.int64),
            reward=self._reward[pos],
            done=self._done[pos],
            next_heightmap=self._hm[x],
            next_in_hand=self._ih[x],
            next_holding=self._hold[x],
            step_left=self._step_left[pos].astype(np.int64),
            expert=self._expert[pos],
        )
        return batch, self._id[pos], self._policy[pos]

    def nbytes(self) -> int:
        """Bytes the table would occupy with every preallocated page touched."""
        arrays = (
            self._obs,
            self._next,
            self._action,
            self._reward,
            self._done,
            self._step_left,
            self._expert,
        )
        frames = (self._hm, self._ih, self._hold, self._ref)
        return sum(a.nbytes for a in arrays + frames + (self._policy, self._id))


@dataclass
class Sampled:
    """A batch drawn from the tables, with where each row came from."""

    batch: TransitionBatch
    ids: np.ndarray
    table: np.ndarray
    policy_version: np.ndarray


class ReplayStorage:
    """The expert and self-play tables behind one lock, and the mixing sampler."""

    def __init__(
        self, spec: WireSpec, selfplay_capacity: int, expert_fraction: float, expert_capacity: int = 1024
    ):
        if not 0.0 <= expert_fraction <= 1.0:
            raise ValueError(f"replay expert_fraction must lie in [0, 1], got {expert_fraction}")
        self.spec = spec
        self.expert_fraction = expert_fraction
        self.tables = (
            Table("expert", spec, expert_capacity, evict=False),
            Table("selfplay", spec, selfplay_capacity, evict=True),
        )
        self.lock = threading.Lock()

    @property
    def expert(self) -> Table:
        return self.tables[EXPERT]

    @property
    def selfplay(self) -> Table:
        return self.tables[SELFPLAY]

    def sizes(self) -> dict[str, int]:
        return {t.name: t.size for t in self.tables}

    def add(
        self, tr: Transition, *, actor: str, incarnation: int, episode: int, t: int, policy_version: int = 0
    ) -> int:
        """Insert into the expert table if ``tr.expert`` else into self-play; returns the table code."""
        code = EXPERT if tr.expert else SELFPLAY
        with self.lock:
            self.tables[code].add(
                tr, stream=(actor, incarnation), episode=episode, t=t, policy_version=policy_version
            )
        return code

    def add_expert_batches(self, batches: Iterable[TransitionBatch]) -> int:
        """Load dataset chunks (in file order) into the expert table; returns the rows added."""
        total = 0
        for batch in batches:
            with self.lock:
                self.expert.add_batch(batch)
            total += len(batch)
        return total

    def end_streams(self, actor: str, keep_incarnation: int) -> None:
        with self.lock:
            for table in self.tables:
                table.end_streams(actor, keep_incarnation)

    def mix(self, batch_size: int, phase: str) -> tuple[int, int] | None:
        """How many rows (expert, self-play) a batch takes, or None if the tables cannot serve it yet."""
        n_exp, n_self = self.expert.size, self.selfplay.size
        if phase == "pretrain":
            return (batch_size, 0) if n_exp > 0 else None
        if n_exp + n_self == 0:
            return None
        want_exp = int(round(batch_size * self.expert_fraction))
        if n_exp >= want_exp and n_self >= batch_size - want_exp:
            return want_exp, batch_size - want_exp
        return -1, -1  # uniform over both tables

    def sample(self, batch_size: int, phase: str, rng: np.random.Generator) -> Sampled | None:
        """One batch drawn with replacement (see the module docstring); None if the tables are empty."""
        with self.lock:
            mix = self.mix(batch_size, phase)
            if mix is None:
                return None
            n_exp, n_self = self.expert.size, self.selfplay.size
            if mix == (-1, -1):
                draw = rng.integers(0, n_exp + n_self, batch_size)
                idx_e, idx_s = draw[draw < n_exp], draw[draw >= n_exp] - n_exp
            else:
                idx_e = rng.integers(0, n_exp, mix[0]) if mix[0] else np.zeros(0, np.int64)
                idx_s = rng.integers(0, n_self, mix[1]) if mix[1] else np.zeros(0, np.int64)
            parts = [
                (self.tables[code].gather(idx), code)
                for code, idx in ((EXPERT, idx_e), (SELFPLAY, idx_s))
                if len(idx)
            ]
        return Sampled(
            batch=TransitionBatch.concatenate([p[0][0] for p in parts]),
            ids=np.concatenate([p[0][1] for p in parts]),
            table=np.concatenate([np.full(len(p[0][1]), p[1], np.uint8) for p in parts]),
            policy_version=np.concatenate([p[0][2] for p in parts]),
        )
