"""Durable per-episode records (``common.episodes``) and the paper's moving-average success curve."""

import numpy as np
import pytest

from common.episodes import FIELDS, EpisodeLog, EpisodeRecord, moving_average, read_episodes, success_curve


def rec(actor: str, inc: int, ep: int, success: bool = True, reason: str = "") -> EpisodeRecord:
    return EpisodeRecord(actor, inc, ep, 3, 120, float(success), 4, success, reason, 1.7e9 + ep)


def test_append_continue_and_skip_duplicates(tmp_path):
    path = tmp_path / "run" / "episodes.csv"
    log = EpisodeLog(path)
    assert log.append([rec("0", 0, 0), rec("0", 0, 1, False, "step cap"), rec("1", 0, 0)]) == 3
    assert log.append([rec("0", 0, 1)]) == 0  # the same (actor, incarnation, episode) again
    assert log.append([rec("2", 0, 0), rec("2", 0, 0)]) == 1  # and twice in one call
    log.close()
    log = EpisodeLog(path)  # a continued run: appends, keeps what was there
    assert len(log) == 4
    assert log.append([rec("0", 1, 0), rec("0", 0, 0)]) == 1  # new incarnation yes, old episode no
    log.close()
    rows = read_episodes(path)
    assert path.read_text().splitlines()[0] == ",".join(FIELDS)
    assert rows["actor"].tolist() == ["0", "0", "1", "2", "0"]
    assert rows["incarnation"].tolist() == [0, 0, 0, 0, 1]
    assert rows["success"].tolist() == [True, False, True, True, True]
    assert rows["invalid_reason"].tolist() == ["", "step cap", "", "", ""]
    assert rows["learner_step"].tolist() == [120] * 5 and rows["reward"].dtype == np.float64


def test_no_records_no_file_and_a_header_only_file_reads_as_no_episodes(tmp_path):
    log = EpisodeLog(tmp_path / "sub" / "none.csv")
    assert log.append([]) == 0
    log.close()
    assert not (tmp_path / "sub").exists()  # a replay that never saw an episode end leaves nothing
    (tmp_path / "header.csv").write_text(",".join(FIELDS) + "\n")
    assert len(read_episodes(tmp_path / "header.csv")["success"]) == 0


def test_torn_tail_is_cut_and_bad_files_are_named(tmp_path):
    path = tmp_path / "episodes.csv"
    log = EpisodeLog(path)
    log.append([rec("0", 0, 0), rec("0", 0, 1)])
    log.close()
    with open(path, "a") as f:
        f.write("0,0,2,3,12")  # a crash in the middle of a row
    assert len(read_episodes(path)["episode"]) == 2
    log = EpisodeLog(path)
    log.append([rec("0", 0, 2)])
    log.close()
    assert read_episodes(path)["episode"].tolist() == [0, 1, 2]
    bad = tmp_path / "bad.csv"
    bad.write_text("actor,reward\n0,1\n")
    with pytest.raises(ValueError, match="bad.csv.*header"):
        read_episodes(bad)
    bad.write_text(",".join(FIELDS) + "\n0,zero,0,0,0,0,0,0,,0\n")
    with pytest.raises(ValueError, match="incarnation"):
        read_episodes(bad)


def test_moving_average_matches_a_plain_loop():
    x = np.random.default_rng(0).random(2500) < 0.3
    want = [x[max(0, i + 1 - 1000) : i + 1].mean() for i in range(len(x))]
    assert np.allclose(moving_average(x, 1000), want)
    with pytest.raises(ValueError, match="window"):
        moving_average(x, 0)


def test_success_curve_over_1000_episodes_from_the_records(tmp_path):
    path = tmp_path / "episodes.csv"
    log = EpisodeLog(path)
    # 1500 failures, then 1500 successes: the 1000-window average reaches 1 only 1000 episodes after the switch
    log.append([rec("0", 0, i, success=i >= 1500) for i in range(3000)])
    log.close()
    curve = success_curve(read_episodes(path), window=1000, points=301)
    by_n = {p["episodes"]: p["success_rate"] for p in curve}
    assert curve[-1] == {
        "episodes": 3000,
        "success_rate": 1.0,
        "policy_version": 3,
        "learner_step": 120,
        "wall_s": 2999.0,
    }
    assert by_n[1500] == 0.0 and by_n[2000] == pytest.approx(0.5) and by_n[2500] == 1.0
    assert len(curve) <= 301 and curve[0]["episodes"] == 1
    (tmp_path / "none.csv").write_text(",".join(FIELDS) + "\n")
    assert success_curve(read_episodes(tmp_path / "none.csv")) == []
