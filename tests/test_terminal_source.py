"""The terminal preference source, driven through its input stream (alone and inside the driver)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

import lerobot_prefpi  # noqa: F401
from lerobot_prefpi.ranking import RolloutSummary, select_top_successful
from lerobot_prefpi.ranking_ui import core
from lerobot_prefpi.ranking_ui.terminal import TerminalSource
from test_ranking_ui import fake_iteration


def summaries(d: Path) -> list[RolloutSummary]:
    from lerobot_prefpi.ranking_ui.episodes import read_rollouts

    return [RolloutSummary(r.episode, r.success, r.metrics, r.length) for r in read_rollouts(d)]


def rank(d: Path, text: str, **kw):
    out = io.StringIO()
    src = TerminalSource(input_stream=io.StringIO(text), output_stream=out, top_fraction=0.4, **kw)
    return src.rank(2, summaries(d), d), out.getvalue()


def test_reprompts_on_bad_input_then_accepts_a_pick_with_marks(tmp_path):
    d = fake_iteration(tmp_path / "iter_002")  # success T T F T None -> 3 successful -> pick 2
    ranking, out = rank(d, "\n".join([
        "fail 9",            # unknown episode
        "3 1",               # a partial order: refused, with the 'pick' hint
        "pick 0 2",          # 2 failed
        "pick 0 1 3",        # wrong count
        "frobnicate",        # unknown command
        "ok 4; pick 4 1",    # marks apply first: 4 successful -> ceil(1.6) = 2
        "n",                 # not confirmed
        "pick 3 0",
        "",                  # confirmed (default yes)
    ]) + "\n")
    assert "unknown episodes [9]" in out
    assert "To pick the preferred subset instead, type: pick 3 1" in out
    assert "episodes [2] are marked failed" in out and "pick exactly 2" in out and "unknown command 'frobnicate'" in out
    assert "4 successful now: pick 2." in out and "not submitted" in out
    assert ranking.order == [3, 0, 1, 4, 2] and ranking.success_overrides == {4: True} and ranking.source == "terminal"
    success = {s.episode: s.success for s in summaries(d)}
    assert select_top_successful(ranking, success, 0.4) == [3, 0]
    # listed: every rollout with its video files (encoded) and metrics
    for ep in range(5):
        for view in ("agentview", "wrist", "render"):
            p = d / "videos" / f"ep_{ep:04d}.{view}.mp4"
            assert f"{view}: {p}" in out and p.stat().st_size > 0
    assert "max_height_grasped" in out and "no detector" in out
    assert json.loads(core.pending_path(d).read_text())["order"] == [3, 0, 1, 4, 2]
    # asked again for the same iteration (the driver crashed before ranking.json): no question
    again, out2 = rank(d, "")
    assert again.order == ranking.order and "already submitted" in out2


def test_full_order_metrics_hidden_no_videos(tmp_path):
    d = fake_iteration(tmp_path, cams=(), render=False)
    ranking, out = rank(d, "fail 1, 3\n4,3,2,1,0\n", show_metrics=False, videos=False, confirm=False)
    assert ranking.order == [4, 3, 2, 1, 0] and ranking.success_overrides == {1: False, 3: False}
    assert "max_height_grasped" not in out and not (d / "videos").exists()
    assert "the driver will prefer: [0]" in out  # 1 successful left (0) -> ceil(0.4) = 1


def test_end_of_input_is_an_error_that_says_what_to_do(tmp_path):
    d = fake_iteration(tmp_path, cams=(), render=False)
    with pytest.raises(EOFError, match="preference.type=web/file"):
        rank(d, "pick 0\n", videos=False)  # 'pick 0' is one short of 2; then EOF
    assert not core.pending_path(d).exists()


def test_in_the_driver(tmp_path):
    """--preference.type=terminal in the steering loop: the typed selection is what the driver selects."""
    from helpers import widowx_base_policy
    from test_steering_e2e import make_cfg, run

    base = widowx_base_policy(tmp_path / "widowx")
    out = tmp_path / "run"
    cfg = make_cfg(base, out)
    cfg.iterations, cfg.rollouts = 1, 4
    cfg.env.episode_length = 6
    typed = io.StringIO("ok 0 1 3\npick 3 1\ny\n")  # the random policy fails; the person judges by eye
    src = TerminalSource(input_stream=typed, output_stream=io.StringIO(), top_fraction=cfg.top_fraction)
    run(cfg, src)
    d = out / "iter_000"
    assert json.loads((d / "selection.json").read_text())["preferred"] == [3, 1]
    assert json.loads((d / "ranking.json").read_text())["order"] == [3, 1, 0, 2]
    assert (d / "videos" / "ep_0000.side.mp4").is_file() and (d / "videos" / "ep_0000.agentview.mp4").is_file()
