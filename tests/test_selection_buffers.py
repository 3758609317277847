"""Selection (top fraction of successful), FIFO D+, D_acc accumulation, the 0.4 : 1 mix, rankings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lerobot_prefpi.ranking import Ranking, RolloutSummary, select_top_successful, top_m, validate_ranking
from lerobot_prefpi.steering.buffers import BranchMixSampler, Buffers, EpisodeRef
from lerobot_prefpi.steering.preferences import FileSource, HeightPreference, TimePreference


def summaries(heights, success):
    return [RolloutSummary(episode=i, success=s, metrics={"max_height_grasped": h, "completion_time": 10 - h},
                           length=5) for i, (h, s) in enumerate(zip(heights, success, strict=True))]


def test_top_fraction_of_successful_only():
    heights = [0.30, 0.05, 0.20, 0.10, 0.25, 0.15, 0.02, 0.12, 0.18, 0.22]
    success = [False, True, True, True, True, True, True, True, True, False]
    r = HeightPreference().build().rank(0, summaries(heights, success), None)
    # Failed episodes 0 and 9 are last even though 0 is the highest.
    assert r.order[-2:] == [0, 9]
    sel = select_top_successful(r, dict(enumerate(success)), 0.4)
    # 8 successful -> ceil(3.2) = 4 best among them: 4 (0.25), 2 (0.20), 8 (0.18), 5 (0.15)
    assert sel == [4, 2, 8, 5]
    assert select_top_successful(r, dict(enumerate(success)), 1.0) == [e for e in r.order if success[e]]
    assert select_top_successful(r, {i: False for i in range(10)}, 0.4) == []
    with pytest.raises(ValueError, match=r"top_fraction.*\(0, 1\].*1.5"):
        select_top_successful(r, dict(enumerate(success)), 1.5)
    with pytest.raises(ValueError, match="top_fraction"):
        select_top_successful(r, dict(enumerate(success)), 0.0)


def test_top_m_is_the_one_count_the_driver_and_the_page_use(tmp_path):
    assert [top_m(n, 0.4) for n in range(8)] == [0, 1, 1, 2, 2, 2, 3, 3]  # 0.4 * 5 = 2, not 3
    from lerobot_prefpi.ranking_ui.server import RankingSession

    session = RankingSession(iteration=0, iteration_dir=tmp_path, rollouts=[], success={}, top_fraction=0.4)
    session.rollouts = [type("R", (), {"episode": e, "detected": True, "metrics": {}, "length": 1, "failure_reason": "",
                                       "videos": {}})() for e in range(7)]
    session.success = dict.fromkeys(range(7), True)
    assert session.state()["top_m"] == [top_m(n, 0.4) for n in range(8)]


def test_success_overrides_from_a_person():
    r = Ranking(order=[2, 0, 1], success_overrides={2: False, 1: True})
    assert select_top_successful(r, {0: True, 1: False, 2: True}, 1.0) == [0, 1]


def test_time_preference_prefers_faster():
    s = summaries([0.1, 0.3, 0.2], [True, True, True])  # completion_time = 10 - h
    assert TimePreference().build().rank(0, s, None).order == [1, 2, 0]  # times 9.9, 9.7, 9.8


def test_fifo_eviction_and_accumulation():
    b = Buffers(preferred_size=3, negative_size=5)
    b.add_iteration([EpisodeRef(0, i) for i in range(4)], [EpisodeRef(0, 1), EpisodeRef(0, 3)])
    b.add_iteration([EpisodeRef(1, i) for i in (0, 2)], [EpisodeRef(1, 2), EpisodeRef(1, 0)])
    assert list(b.preferred) == [EpisodeRef(0, 3), EpisodeRef(1, 2), EpisodeRef(1, 0)]  # (0,1) evicted first
    assert len(b.accumulated) == 6 and EpisodeRef(0, 1) in b.accumulated  # D_acc keeps everything
    again = Buffers.from_json(json.loads(json.dumps(b.to_json())))
    assert list(again.preferred) == list(b.preferred) and again.accumulated == b.accumulated
    again.add_iteration([], [EpisodeRef(2, 0)])
    assert len(again.preferred) == 3 and again.preferred[0] == EpisodeRef(1, 2)


def test_uncond_window_keeps_the_newest_iterations_of_d_acc():
    b = Buffers(preferred_size=4, negative_size=4)
    b.add_iteration([EpisodeRef(0, 0), EpisodeRef(0, 2)], [EpisodeRef(0, 0)])
    b.add_iteration([], [])  # iteration 1: no successful rollout
    b.add_iteration([EpisodeRef(2, 1)], [EpisodeRef(2, 1)])
    b.add_iteration([EpisodeRef(3, 0), EpisodeRef(3, 4)], [EpisodeRef(3, 4)])
    assert b.unconditional() == b.accumulated == [EpisodeRef(0, 0), EpisodeRef(0, 2), EpisodeRef(2, 1),
                                                   EpisodeRef(3, 0), EpisodeRef(3, 4)]
    assert b.unconditional(1) == [EpisodeRef(3, 0), EpisodeRef(3, 4)]
    assert b.unconditional(2) == [EpisodeRef(2, 1), EpisodeRef(3, 0), EpisodeRef(3, 4)]  # iteration 1 held none
    assert b.unconditional(9) == b.accumulated
    with pytest.raises(ValueError, match=r"uncond_window.*>= 1.*got 0"):
        b.unconditional(0)


def test_mix_ratio_and_uniform_frames():
    uncond = [EpisodeRef(0, i) for i in range(10)]
    cond = [EpisodeRef(0, 1), EpisodeRef(0, 2)]
    lengths = {r: (5 if r.episode % 2 else 50) for r in uncond}
    sampler = BranchMixSampler(uncond, cond, lengths, ratio=0.4, seed=3)
    draws = [d for d, _ in zip(sampler, range(20000))]
    p_uncond = np.mean([not d.conditioned for d in draws])
    assert abs(p_uncond - 0.4 / 1.4) < 0.015
    # Episode-level: long and short uncond episodes drawn equally often.
    un = [d for d in draws if not d.conditioned]
    counts = np.bincount([d.episode.episode for d in un], minlength=10)
    assert counts.min() > 0.8 * counts.mean()
    # Frames uniform within an episode and within its length.
    ep0 = [d.frame for d in un if d.episode.episode == 0]
    assert max(ep0) < 50 and abs(np.mean(ep0) - 24.5) < 2.5
    assert all(d.episode in cond for d in draws if d.conditioned)
    # Only one branch populated: all draws from it.
    only = BranchMixSampler(uncond, [], lengths, ratio=0.4)
    assert all(not d.conditioned for d, _ in zip(only, range(100)))


def test_rejected_rankings():
    eps = [0, 1, 2, 3]
    assert validate_ranking([3, 1, 0, 2], eps) == [3, 1, 0, 2]
    with pytest.raises(ValueError, match=r"duplicates \[1\]"):
        validate_ranking([1, 1, 0, 2, 3], eps)
    with pytest.raises(ValueError, match=r"unknown ids \[7\]"):
        validate_ranking([0, 1, 2, 3, 7], eps)
    with pytest.raises(ValueError, match=r"missing ids \[3\]"):
        validate_ranking([0, 1, 2], eps)
    with pytest.raises(ValueError, match="integers"):
        validate_ranking(["a", 1, 2, 3], eps)


def test_file_source(tmp_path):
    s = summaries([0.1, 0.2, 0.3], [True] * 3)
    src = FileSource(str(tmp_path / "r_{iteration}.json"))
    with pytest.raises(FileNotFoundError, match="r_0.json"):
        src.rank(0, s, tmp_path)
    (tmp_path / "r_0.json").write_text(json.dumps({"order": [2, 0, 1], "success_overrides": {"1": False}}))
    r = src.rank(0, s, tmp_path)
    assert r.order == [2, 0, 1] and r.success_overrides == {1: False}
    (tmp_path / "r_1.json").write_text(json.dumps({"order": [2, 2, 1]}))
    with pytest.raises(ValueError, match="duplicates"):
        src.rank(1, s, tmp_path)
    (tmp_path / "r_2.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        src.rank(2, s, tmp_path)


def test_summary_reports_the_metric_over_successful_rollouts_too():
    """A never-grasped failure has height 0: the table shows the mean over all rollouts and over
    the successful ones, from the same per-iteration metrics."""
    from types import SimpleNamespace

    from lerobot_prefpi.steering.report import iteration_metrics, summary_table

    recs = [SimpleNamespace(episode=i, metrics={"max_height_grasped": h}) for i, h in enumerate([0.0, 0.12, 0.16])]
    success = {0: False, 1: True, 2: True}
    bufs = SimpleNamespace(accumulated=[1, 2], preferred=[2])
    m = iteration_metrics(0, recs, success, None, [2], bufs, None)
    assert m["metrics"]["max_height_grasped"]["mean"] == pytest.approx(0.28 / 3)
    assert m["metrics_successful"]["max_height_grasped"]["mean"] == pytest.approx(0.14)
    table = summary_table([m], "max_height_grasped").splitlines()
    assert "mean (succ.)" in table[0]
    assert table[1].split()[:6] == ["0", "67%", "0.0933", "0.0680", "0.1600", "0.1400"]


def test_summary_reports_a_shift_not_a_ratio_for_a_signed_metric_or_a_base_near_zero():
    from types import SimpleNamespace

    from lerobot_prefpi.steering.report import iteration_metrics, summary_table

    bufs = SimpleNamespace(accumulated=[], preferred=[])

    def metrics(k, values, evaluation=False):
        recs = [SimpleNamespace(episode=i, metrics={"d": v, "h": abs(v) + 0.1}) for i, v in enumerate(values)]
        m = iteration_metrics(k, recs, {i: True for i in range(len(values))}, None, [], bufs, None)
        m["evaluation"] = evaluation
        return m

    base, final = metrics(0, [-0.01, 0.0, 0.012]), metrics(1, [0.03, 0.05, 0.04], evaluation=True)
    signed = summary_table([base, final], "d", base_same_scenes=base).splitlines()[-1]
    assert "successful shift +0.0393, all shift +0.0393" in signed, signed
    positive = summary_table([base, final], "h", base_same_scenes=base).splitlines()[-1]
    assert "successful 1.30x, all 1.30x" in positive, positive
    # a height whose failure sits a fraction of a millimetre under 0 (a rounding, not a sign) keeps its ratio
    low, high = metrics(0, [-0.00014, 0.1, 0.12]), metrics(1, [0.14, 0.15, 0.16], evaluation=True)
    rounding = summary_table([low, high], "d", base_same_scenes=low).splitlines()[-1]
    assert "successful 2.05x, all 2.05x" in rounding, rounding


def test_the_iteration_line_names_the_loss_only_where_a_fine_tune_ran(caplog):
    import logging

    from lerobot_prefpi.steering.report import log_iteration

    line = {"iteration": 3, "success_rate": 0.97, "buffers": {"accumulated": 117, "preferred": 12}}
    with caplog.at_level(logging.INFO, logger="lerobot_prefpi.steering.report"):
        log_iteration(line | {"train": {"final_loss": 0.0512}})
        log_iteration(line | {"iteration": 4, "train": None})
        log_iteration(line | {"train": {"final_loss": float("nan")}})  # a fine-tune that diverged still says so
    first, final, diverged = (r.getMessage() for r in caplog.records)
    assert first == "iteration 3: success 97%, D_acc 117, D+ 12, loss 0.0512"
    assert diverged.endswith("loss nan")
    assert final == "iteration 4: success 97%, D_acc 117, D+ 12 (no fine-tune)" and "nan" not in final
