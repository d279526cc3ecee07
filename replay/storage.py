"""Replay tables: preallocated arrays, observation frames stored once, float16 heights, batch sampling.

docs/design.md §5. A ``Table`` keeps transitions as rows of small arrays (frame indices, action, reward, ...) and
observations (heightmap, in-hand image, holding) in a separate frame pool; both are preallocated from the
run's transition schema (``spec.schema``: one array per field, in its store dtype). Within an episode the ``next_obs``
of step t is the ``obs`` of step t+1, so consecutive transitions of one actor share that frame: each step
stores one frame instead of two. Frames are reference counted and come from a LIFO free list, so the pool's
resident memory is the peak number of live frames, not its (lazily zeroed) preallocated size.

Images are stored as float16: the error is at most 0.061 mm for heights below 0.25 m (0.12 mm up to 0.5 m)
and zero for the 6-DOF voxel counts. Batches come out float16 too; the wire decodes them to float32.

- ``expert`` table: never evicted; it grows when full (loaded from a dataset file and/or expert actors).
- ``selfplay`` table: a FIFO of ``capacity`` transitions; the oldest is evicted first.

Each row is marked *stalled* when it ended its episode without success, or when it left the scene as it was
(the same grasp state, and under ``STALL_SHARE`` of the pixels moved by ``STALL_HEIGHT_M`` or more: a cube put
back lands a few mm off, which moves 12-20 of 8100 pixels, while picking the smallest cube moves 83, measured in
pybullet on 4s, h4 and imh2): alone (an empty grasp) or together with
the pick before it (a cube put back where it was picked; both rows are marked). With
``replay.stalled_priority`` = w ≠ 1 the self-play share of a batch draws a stalled row w times as often as
another (no importance weights: the bias toward them is the point); 1 is the paper's uniform sampling. The
marks are computed from the rows themselves, so a restored replay recomputes them.

``ReplayStorage.sample(batch_size, phase, rng)`` draws with replacement: expert-only in ``pretrain``; in
``selfplay`` ``round(B·expert_fraction)`` from the expert table and the rest from self-play once both hold
that many, uniformly over both tables before that. Gathers are vectorised.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from common.schema import value
from common.transition import Observation, Transition, TransitionBatch, observation
from common.wire import EXPERT_TABLE as EXPERT
from common.wire import SELFPLAY_TABLE as SELFPLAY
from common.wire import TABLE_NAMES, WireSpec

__all__ = ["EXPERT", "SELFPLAY", "TABLE_NAMES", "ReplayStorage", "Sampled", "Table"]
_BOOKKEEPING = {"_obs": np.int64, "_next": np.int64, "_policy": np.int64, "_id": np.int64, "_stalled": bool}
# a step left the scene as it was when fewer than STALL_SHARE of the pixels moved by STALL_HEIGHT_M or more
STALL_HEIGHT_M = 0.01
STALL_SHARE = 0.005


@dataclass
class _Stream:
    """The frame one actor incarnation left pending: the next_obs of its step ``t`` of ``episode``, by slot
    and as it arrived (comparing against the arrival arrays avoids a float16 conversion); ``row`` and
    ``ident``: where step ``t`` itself was stored, for a pick-and-place pair that changed nothing."""

    episode: int
    t: int
    slot: int
    obs: Observation
    row: int
    ident: int


def _unchanged(before_hm: np.ndarray, before_holding: bool, after: Observation) -> bool:
    """True if ``after`` has the grasp state and (see ``STALL_SHARE``) the heights of the state before."""
    if bool(before_holding) != bool(after.holding):
        return False
    moved = np.abs(np.asarray(after.heightmap, np.float32) - before_hm.astype(np.float32)) >= STALL_HEIGHT_M
    return float(moved.mean()) < STALL_SHARE


def _grown(arr: np.ndarray, length: int) -> np.ndarray:
    out = np.zeros((length, *arr.shape[1:]), dtype=arr.dtype)
    out[: arr.shape[0]] = arr
    return out


class Table:
    """One table of transitions over a reference-counted frame pool (see the module docstring).

    Its arrays are the run's schema (``spec.schema``): one row array per row field and one frame array per
    frame field, in each field's store dtype (float16 images), plus frame indices, policy versions and ids.
    """

    def __init__(self, name: str, spec: WireSpec, capacity: int, evict: bool) -> None:
        if capacity < 1:
            raise ValueError(f"replay table '{name}': capacity must be >= 1, got {capacity}")
        self.name = name
        self.spec = spec
        self.schema = spec.schema
        self.evict = evict
        self.capacity = capacity
        self.head = 0  # transitions inserted so far (also the next insert id)
        self.size = 0
        self._rows = {n: np.zeros(capacity, dt) for n, dt in _BOOKKEEPING.items()}
        self._rows |= {f.name: np.zeros((capacity, *f.shape), f.store_dtype) for f in self.schema.row_fields}
        frames = 2 * capacity + 1024 if evict else capacity + capacity // 2 + 16
        self._frames = {f.name: np.zeros((frames, *f.shape), f.store_dtype) for f in self.schema.frame_fields}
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
        self._frames = {n: _grown(a, new) for n, a in self._frames.items()}
        self._ref = _grown(self._ref, new)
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

    def _same_obs(self, a: Observation, b: Observation) -> bool:
        for f in self.schema.frame_fields:
            x, y = np.asarray(value(a, f.name)), np.asarray(value(b, f.name))
            if x.dtype != y.dtype or not np.array_equal(x, y):
                return False
        return True

    def _write_frame(self, slot: int, obs: Observation) -> None:
        for name, arr in self._frames.items():
            arr[slot] = value(obs, name)

    # -- rows -------------------------------------------------------------------------------------------
    def _make_room(self, k: int) -> np.ndarray:
        """Row positions for ``k`` new transitions, evicting or growing as the table's policy says."""
        if self.evict:
            if k > self.capacity:
                raise ValueError(f"replay table '{self.name}': {k} rows exceed capacity {self.capacity}")
            over = self.size + k - self.capacity
            if over > 0:
                oldest = (self.head - self.size + np.arange(over)) % self.capacity
                self._decref(np.concatenate([self._rows["_obs"][oldest], self._rows["_next"][oldest]]))
                self.size -= over
            return (self.head + np.arange(k)) % self.capacity
        if self.size + k > self.capacity:
            new = max(self.size + k, self.capacity * 2)
            self._rows = {n: _grown(a, new) for n, a in self._rows.items()}
            self.capacity = new
        return self.size + np.arange(k)

    def _write_rows(self, pos: np.ndarray, rows: dict[str, np.ndarray]) -> None:
        """Write ``rows`` (``_obs``, ``_next``, ``_policy`` and every row field) at positions ``pos``."""
        k = pos.shape[0]
        for name, arr in rows.items():
            self._rows[name][pos] = arr
        self._rows["_id"][pos] = self.head + np.arange(k)
        self.head += k
        self.size += k

    def _pair_start(self, prev: _Stream | None, tr: Transition) -> np.ndarray | None:
        """The heights before the pick (empty-handed) that ``tr``'s place completes, if that pick is stored."""
        if prev is None or not tr.obs.holding or tr.next_obs.holding:
            return None
        slot = self._rows["_obs"][prev.row]
        if self._rows["_id"][prev.row] != prev.ident or self._frames["holding"][slot]:
            return None
        return self._frames["heightmap"][slot].copy()

    def add(
        self, tr: Transition, *, stream: tuple[str, int], episode: int, t: int, policy_version: int = 0
    ) -> int:
        """Insert one transition of ``stream`` = (actor, incarnation); returns its insert id."""
        prev = self._streams.pop(stream, None)
        follows = (
            prev is not None
            and prev.episode == episode
            and prev.t + 1 == t
            and self._same_obs(prev.obs, tr.obs)
        )
        pair = self._pair_start(prev, tr) if follows else None  # read before eviction can free its frame
        stalled = (tr.done and tr.reward <= 0) or _unchanged(
            np.asarray(tr.obs.heightmap), tr.obs.holding, tr.next_obs
        )
        pair_stalled = pair is not None and _unchanged(pair, False, tr.next_obs)
        pos = self._make_room(1)
        if follows:
            obs_slot = prev.slot  # the stream's reference moves to this row
        else:
            if prev is not None:
                self._decref(np.asarray([prev.slot]))
            obs_slot = int(self._alloc(1)[0])
            self._write_frame(obs_slot, tr.obs)
        next_slot = int(self._alloc(1)[0])
        self._write_frame(next_slot, tr.next_obs)
        ident = self.head
        if not tr.done:
            self._ref[next_slot] += 1
            nxt = tr.next_obs
            kept = {f.name: np.array(value(nxt, f.name)) for f in self.schema.frame_fields}
            self._streams[stream] = _Stream(episode, t, next_slot, observation(kept), int(pos[0]), ident)
        rows = {f.name: np.asarray(value(tr, f.name))[None] for f in self.schema.row_fields}
        rows |= {"_obs": np.asarray([obs_slot]), "_next": np.asarray([next_slot]), "_policy": policy_version}
        rows["_stalled"] = np.asarray([stalled or pair_stalled])
        self._write_rows(pos, rows)
        if pair_stalled and self._rows["_id"][prev.row] == prev.ident:
            self._rows["_stalled"][prev.row] = True
        return ident

    def end_streams(self, actor: str, keep_incarnation: int | None = None) -> None:
        """Forget ``actor``'s pending frames (all incarnations except ``keep_incarnation``)."""
        for key in [k for k in self._streams if k[0] == actor and k[1] != keep_incarnation]:
            self._decref(np.asarray([self._streams.pop(key).slot]))

    def _chain(
        self, batch: TransitionBatch, frames: dict[str, np.ndarray], nexts: dict[str, np.ndarray]
    ) -> np.ndarray:
        """Rows whose obs equals the previous row's next_obs (same episode): their frame can be shared."""
        n = len(batch)
        reuse = np.zeros(n, bool)
        same = ~batch.done[:-1]
        for name in frames:
            a, b = nexts[name][:-1], frames[name][1:]
            same &= (a == b).reshape(n - 1, -1).all(axis=1)
        reuse[1:] = same
        return reuse

    def add_batch(self, batch: TransitionBatch) -> None:
        """Insert rows in episode order (a dataset chunk); row i's obs reuses row i-1's next_obs if equal."""
        n = len(batch)
        if n == 0:
            return
        if self.evict and n > self.capacity:
            batch, n = batch.index(slice(n - self.capacity, n)), self.capacity
        names = [f.name for f in self.schema.frame_fields]
        frames = {k: batch.arrays[k].astype(self._frames[k].dtype) for k in names}
        nexts = {k: batch.arrays[f"next_{k}"].astype(self._frames[k].dtype) for k in names}
        reuse = self._chain(batch, frames, nexts)
        pos = self._make_room(n)
        next_slots = self._alloc(n)
        obs_slots = np.empty(n, np.int64)
        fresh = np.nonzero(~reuse)[0]
        obs_slots[fresh] = self._alloc(fresh.shape[0])
        for k in names:
            self._frames[k][next_slots] = nexts[k]
            self._frames[k][obs_slots[fresh]] = frames[k][fresh]
        shared = np.nonzero(reuse)[0]
        obs_slots[shared] = next_slots[shared - 1]
        self._ref[obs_slots[shared]] += 1
        rows = {f.name: batch.arrays[f.name] for f in self.schema.row_fields}
        rows |= {"_obs": obs_slots, "_next": next_slots, "_policy": np.zeros(n, np.int64)}
        rows["_stalled"] = np.zeros(n, bool)  # dataset rows (the expert's) are sampled uniformly
        self._write_rows(pos, rows)

    # -- reads ------------------------------------------------------------------------------------------
    def positions(self, idx: np.ndarray) -> np.ndarray:
        """Row positions of live indices 0..size-1 (0 = oldest)."""
        return (self.head - self.size + idx) % self.capacity if self.evict else idx

    def stalled(self, idx: np.ndarray) -> np.ndarray:
        """The stalled marks of live indices ``idx``."""
        return self._rows["_stalled"][self.positions(np.asarray(idx, dtype=np.int64))]

    def draw(self, k: int, rng: np.random.Generator, stalled_weight: float = 1.0) -> np.ndarray:
        """``k`` live indices drawn with replacement, a stalled row ``stalled_weight`` times as likely."""
        if k == 0:
            return np.zeros(0, np.int64)
        if stalled_weight == 1.0:
            return rng.integers(0, self.size, k)
        weights = np.where(self.stalled(np.arange(self.size)), stalled_weight, 1.0)
        cum = np.cumsum(weights)
        return np.minimum(np.searchsorted(cum, rng.random(k) * cum[-1], side="right"), self.size - 1)

    def gather(self, idx: np.ndarray) -> tuple[TransitionBatch, np.ndarray, np.ndarray]:
        """The transitions at live indices ``idx``: (batch with float16 images, insert ids, policy versions);
        row fields come back in their batch dtypes, images stay float16."""
        pos = self.positions(np.asarray(idx, dtype=np.int64))
        o, x = self._rows["_obs"][pos], self._rows["_next"][pos]
        arrays = {}
        for f in self.schema.frame_fields:
            arrays[f.name], arrays[f"next_{f.name}"] = self._frames[f.name][o], self._frames[f.name][x]
        for f in self.schema.row_fields:
            arrays[f.name] = self._rows[f.name][pos].astype(f.dtype, copy=False)
        batch = TransitionBatch(**{n: arrays[n] for n in self.schema.batch_names})
        return batch, self._rows["_id"][pos], self._rows["_policy"][pos]

    def nbytes(self) -> int:
        """Bytes the table would occupy with every preallocated page touched."""
        arrays = [*self._rows.values(), *self._frames.values(), self._ref]
        return sum(a.nbytes for a in arrays)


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
        self,
        spec: WireSpec,
        selfplay_capacity: int,
        expert_fraction: float,
        expert_capacity: int = 1024,
        stalled_priority: float = 1.0,
    ):
        if not 0.0 <= expert_fraction <= 1.0:
            raise ValueError(f"replay expert_fraction must lie in [0, 1], got {expert_fraction}")
        if not (np.isfinite(stalled_priority) and stalled_priority > 0):
            raise ValueError(f"replay stalled_priority must be a positive number, got {stalled_priority}")
        self.spec = spec
        self.expert_fraction = expert_fraction
        self.stalled_priority = float(stalled_priority)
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

    def stalled_share(self) -> float:
        """The share of live self-play rows marked stalled (0 while the table is empty)."""
        with self.lock:
            n = self.selfplay.size
            return float(self.selfplay.stalled(np.arange(n)).mean()) if n else 0.0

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
                idx_s = self.selfplay.draw(mix[1], rng, self.stalled_priority)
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
