"""Names of the fields in ``stats/<role>/<id>`` messages, shared by the roles that publish them and the
readers (supervisor, ``asrse3 status``, metrics writers), so a renamed field cannot silently read as missing.
"""

from __future__ import annotations


class ActorStat:
    """One finished episode of an actor (``stats/actor/<id>``)."""

    SUCCESS = "success"
    LENGTH = "length"
    REWARD = "reward"
    INVALID_REASON = "invalid_reason"
    POLICY_VERSION = "policy_version"
    EPSILON = "epsilon"
    EPISODE = "episode"
    TASK = "task"
    INCARNATION = "incarnation"
    POLICY = "policy"  # the actor's policy kind: learned, random or expert
    STEPS_PER_S = "steps_per_s"
    UNACKED = "unacked"
    HELD_S = "held_s"  # seconds this actor incarnation was held back by the replay's rate limiter
    WAITING = "waiting"  # in the stats sent while the actor waits: "pretrain" (no episode in that message)
    LEARNER_STEP = "learner_step"  # the learner step of the newest weights held


class LearnerStat:
    """The learner's periodic stats (``stats/learner/0``); loss terms are ``loss`` and ``loss_<term>``."""

    STEP = "step"
    VERSION = "version"
    PHASE = "phase"
    PRETRAIN_STEPS = "pretrain_steps"  # with STEP: the progress line's "pretrain 120/300"
    PAUSED = "paused"
    STEPS_PER_S = "steps_per_s"
    SAMPLES_PER_S = "samples_per_s"
    POLICY_LAG = "policy_lag"
    TD_ERROR = "td_error"
    LOSS = "loss"
    LOSS_PREFIX = "loss_"
    REPLAY_RETRIES = "replay_retries"
    REPLAY_LAST_RETRY = "replay_last_retry"
    REPLAY_TIMEOUTS = "replay_timeouts"
    WEIGHTS_PUBLISHED = "weights_published"
    WEIGHTS_SERVED = "weights_served"


class ReplayStat:
    """The replay's periodic stats (``stats/replay/0``)."""

    SIZES = "sizes"
    INSERTED = "inserted"
    SAMPLES = "samples"
    RETRIES = "retries"
    DUPLICATES = "duplicates"
    REJECTED = "rejected"
    SAMPLES_PER_INSERT = "samples_per_insert"  # measured by this replay process (restored counts excluded)
    SPI_BAND = "spi_band"  # [spi - error, spi + error]: where the two-sided limiter keeps the ratio
    LEARNER_WAIT_S = "learner_wait_s"  # seconds the learner was refused by the ratio
    ACTOR_HOLD_S = "actor_hold_s"  # seconds the actors were told to hold
    FLOW = "flow"  # the flow state now: "hold" or "go"
    EPISODES = "episodes"  # self-play episode records in the run folder's episodes.csv
    FRAMES = "frames"
    # the share of live self-play rows that changed nothing or failed (what replay.stalled_priority weighs)
    STALLED_SHARE = "stalled_share"
    LOG_RECORDS = "log_records"
    # Segment-log damage found when the tables were restored, per table (``asrse3 status`` shows it when non-zero):
    LOG_DAMAGE = "log_damage"  # stretches of bytes skipped (torn tails included)
    LOG_TORN = "log_torn"  # of those, torn tails (a crash mid-write)
    LOG_MISSING = "log_missing"  # segment files missing from the numbering (deleted?)
    # "" while the storage folder takes writes; else why it does not (e.g. "No space left on device"): the
    # replay then acknowledges nothing, the actors keep and resend, and it resumes by itself (show it):
    STORAGE_ERROR = "storage_error"
    WRITE_FAILURES = "write_failures"  # ingest rounds whose write failed, since this process started
    INSERT_RATE = "insert_rate"
    SAMPLE_RATE = "sample_rate"


def learner_phase(data: dict) -> str:
    """The learner's phase as the progress line and ``asrse3 status`` show it: ``pretrain 120/300`` while
    pretraining, ``selfplay`` after, ``-`` before the first learner stats."""
    phase = data.get(LearnerStat.PHASE, "-")
    if phase == "pretrain" and LearnerStat.PRETRAIN_STEPS in data:
        return f"pretrain {data.get(LearnerStat.STEP, 0)}/{data[LearnerStat.PRETRAIN_STEPS]}"
    return str(phase)
