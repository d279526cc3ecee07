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


class LearnerStat:
    """The learner's periodic stats (``stats/learner/0``); loss terms are ``loss`` and ``loss_<term>``."""

    STEP = "step"
    VERSION = "version"
    PHASE = "phase"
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
    SAMPLES_PER_INSERT = "samples_per_insert"
    FRAMES = "frames"
    LOG_RECORDS = "log_records"
    INSERT_RATE = "insert_rate"
    SAMPLE_RATE = "sample_rate"
