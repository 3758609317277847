"""benchmarks/carry_profile.py: a steering run's carry per iteration, read off its rollouts' json."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import carry_profile  # noqa: E402


def _episode(d: Path, episode: int, z: list[float], held: list[bool], success: bool = True) -> None:
    (d / "rollouts").mkdir(parents=True, exist_ok=True)
    (d / "rollouts" / f"ep_{episode:04d}.json").write_text(json.dumps(
        {"episode": episode, "success": success, "trajectory": {"cube_height": z, "grasped": held}}))


def test_profile_splits_successful_and_preferred_and_measures_the_held_frames(tmp_path):
    it0, it1 = tmp_path / "iter_000", tmp_path / "iter_001"
    # held frames 1..4: z 0.02, 0.06, 0.10, 0.06 -> max 0.10, mean 0.06, second differences 0.00, -0.08 -> jerk 0.04
    _episode(it0, 0, [0.0, 0.02, 0.06, 0.10, 0.06, 0.2], [False, True, True, True, True, False])
    _episode(it0, 1, [0.0, 0.04, 0.04, 0.04], [False, True, True, True])  # flat: jerk 0
    _episode(it0, 2, [0.0, 0.5, 0.5, 0.5], [False, True, True, True], success=False)  # failed: left out
    _episode(it0, 3, [0.0, 0.3], [False, True])  # held < 3 frames: left out
    (it0 / "selection.json").write_text(json.dumps({"preferred": [0]}))
    _episode(it1, 0, [0.0, 0.01, 0.02, 0.03], [False, True, True, True])  # the final evaluation: no selection
    rows = carry_profile.run_profile(tmp_path)
    by = {(r["iteration"], r["group"]): r for r in rows}
    assert set(by) == {(0, "successful"), (0, "D+"), (1, "successful")}
    assert by[0, "successful"]["n"] == 2 and by[0, "D+"]["n"] == 1
    assert by[0, "D+"]["max"] == pytest.approx(0.10) and by[0, "D+"]["mean"] == pytest.approx(0.06)
    assert by[0, "D+"]["jerk"] == pytest.approx(0.04) and by[0, "D+"]["held"] == 4
    assert by[0, "successful"]["max"] == pytest.approx(0.07) and by[0, "successful"]["jerk"] == pytest.approx(0.02)
    assert by[1, "successful"]["jerk"] == pytest.approx(0.0, abs=1e-12)


def test_carry_stats_of_a_rollout_that_never_held_the_cube_is_none():
    assert carry_profile.carry_stats({"trajectory": {"cube_height": list(np.zeros(5)), "grasped": [False] * 5}}) is None


def test_chunk_joins_split_the_arms_second_difference_at_the_joins_between_chunks():
    # chunks of 4: a ramp inside each chunk (no second difference) with a jump of 0.1 where a chunk starts
    t = np.arange(12)
    arm = 0.01 * t + 0.1 * (t // 4)
    actions = np.stack([arm, 2 * arm, np.full(12, 0.7)], axis=1)  # two arm joints and the gripper (left out)
    held = np.ones(12, bool)
    out = carry_profile.chunk_joins(actions, held, chunk=4)
    # joins: frames 3, 4, 7, 8, 11 (t or t + 1 starts a chunk; 11 has no t + 1): |d2| = 0.1 (joint 0), 0.2 (joint 1)
    assert out["join"] == pytest.approx(0.15) and out["inside"] == pytest.approx(0.0, abs=1e-12)
    assert carry_profile.chunk_joins(actions, np.zeros(12, bool), chunk=4) is None  # never held


def test_profile_reads_the_chunk_from_the_policy_and_adds_the_join_columns(tmp_path):
    it0 = tmp_path / "iter_000"
    _episode(it0, 0, [0.0] + [0.05] * 11, [False] + [True] * 11)
    t = np.arange(12)
    np.savez(it0 / "rollouts" / "ep_0000.npz", action=np.stack([0.1 * (t // 3), np.zeros(12)], axis=1))
    (it0 / "pretrained_model").mkdir()
    (it0 / "pretrained_model" / "config.json").write_text(json.dumps({"backbone": {"n_action_steps": 3}}))
    (row,) = carry_profile.run_profile(tmp_path)
    assert row["join"] == pytest.approx(0.1) and row["inside"] == pytest.approx(0.0, abs=1e-12)
    (row,) = carry_profile.run_profile(tmp_path, chunk=4)  # a wrong chunk blurs the split
    assert row["inside"] > 0
