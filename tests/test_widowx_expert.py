"""Scripted expert and episode metrics of the WidowX task."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_prefpi.envs.widowx import constants as C
from lerobot_prefpi.envs.widowx.expert import ExpertConfig
from lerobot_prefpi.envs.widowx.metrics import METRIC_KEYS, episode_metrics
from widowx_helpers import make_env, run_expert


@pytest.fixture(scope="module")
def env():
    e = make_env()
    yield e
    e.close()


@pytest.mark.parametrize("height", [0.05, 0.10, 0.20])
def test_expert_succeeds_and_height_tracks_command(env, height):
    """>= 95% success on 20 seeds; the measured max carry height is within 1 cm of the command."""
    results = [episode_metrics(run_expert(env, seed, ExpertConfig(transport_height=height))) for seed in range(20)]
    success = np.mean([r["success"] for r in results])
    assert success >= 0.95, f"expert succeeded on {success:.0%} of 20 seeds at h = {height} m"
    heights = np.array([r["max_height_grasped"] for r in results if r["success"]])
    assert np.all(np.abs(heights - height) < 0.01), f"commanded {height} m, measured {heights}"


@pytest.mark.slow
@pytest.mark.parametrize("height", [0.02, 0.15, 0.30])
def test_expert_full_height_range_with_noise(env, height):
    cfg = ExpertConfig(transport_height=height, joint_noise=0.005, waypoint_noise=0.002)
    results = [episode_metrics(run_expert(env, 100 + s, cfg)) for s in range(20)]
    assert np.mean([r["success"] for r in results]) >= 0.95
    heights = np.array([r["max_height_grasped"] for r in results if r["success"]])
    assert np.all(np.abs(heights - height) < 0.015), heights


def test_measured_height_is_monotone_in_command(env):
    cmd = [0.03, 0.08, 0.15, 0.25]
    measured = [episode_metrics(run_expert(env, 11, ExpertConfig(transport_height=h)))["max_height_grasped"]
                for h in cmd]
    assert np.all(np.diff(measured) > 0.03), measured


@pytest.mark.parametrize("height", [0.06, 0.14])
def test_arc_carry_succeeds_and_peaks_at_the_command(env, height):
    cfg = ExpertConfig(transport_height=height, carry_path="arc")
    results = [episode_metrics(run_expert(env, seed, cfg)) for seed in range(5)]
    assert all(r["success"] for r in results)
    heights = np.array([r["max_height_grasped"] for r in results])
    assert np.all(np.abs(heights - height) < 0.01), heights


def test_arc_height_reveals_the_mode_along_the_carry(env):
    """On an arc the cube is higher at every point of the carry for a higher command (so the
    state tells a policy which mode it is in); on a box path all heights share the vertical lift."""
    def cube_z_at_progress(cfg, fractions=(0.25, 0.5, 0.75)):
        infos = run_expert(env, 3, cfg)
        pos = np.array([i["cube_pos"] for i in infos if i["grasped"]])
        xy = np.linalg.norm(pos[:, :2] - pos[0, :2], axis=1)
        return np.array([pos[np.argmin(np.abs(xy - f * xy.max())), 2] for f in fractions])

    low, high = (cube_z_at_progress(ExpertConfig(transport_height=h, carry_path="arc")) for h in (0.06, 0.14))
    assert np.all(high - low > 0.02), (low, high)
    with pytest.raises(ValueError, match=r"carry_path.*box.*arc.*'loop'"):
        ExpertConfig(carry_path="loop")


def test_lateral_offset_and_speed_steer_the_metrics(env):
    straight = episode_metrics(run_expert(env, 5, ExpertConfig()))
    left = episode_metrics(run_expert(env, 5, ExpertConfig(lateral_offset=0.06)))
    right = episode_metrics(run_expert(env, 5, ExpertConfig(lateral_offset=-0.06)))
    assert straight["success"] == left["success"] == right["success"] == 1.0
    assert straight["lateral_displacement"] < 0.015
    assert left["lateral_displacement_signed"] == pytest.approx(0.06, abs=0.02)
    assert right["lateral_displacement_signed"] == pytest.approx(-0.06, abs=0.02)
    fast = episode_metrics(run_expert(env, 5, ExpertConfig(speed=0.25)))
    slow = episode_metrics(run_expert(env, 5, ExpertConfig(speed=0.08)))
    assert fast["success"] == slow["success"] == 1.0
    assert fast["completion_time"] < 0.8 * straight["completion_time"] < 0.8 * slow["completion_time"]


def test_toss_release_gives_a_throw_distance(env):
    placed = episode_metrics(run_expert(env, 7, ExpertConfig(transport_height=0.05, speed=0.3)))
    tossed = episode_metrics(run_expert(env, 7, ExpertConfig(transport_height=0.05, speed=0.3,
                                                             release_distance=0.04)))
    assert placed["success"] == tossed["success"] == 1.0
    assert placed["throw_distance"] < 0.005 < 0.015 < tossed["throw_distance"]


def test_expert_with_noise_still_succeeds(env):
    cfg = ExpertConfig(joint_noise=0.01, waypoint_noise=0.003)
    ok = [episode_metrics(run_expert(env, s, cfg))["success"] for s in range(5)]
    assert np.mean(ok) >= 0.8, ok


@pytest.mark.parametrize("settle", [0, 4])
def test_place_settle_holds_closed_at_the_place_pose_then_opens(env, settle):
    """The plan ends the descent onto the plate with ``place_settle_steps`` identical closed actions,
    then ``release_steps`` open ones at the same joint targets; the episode still succeeds."""
    from lerobot_prefpi.envs.widowx.expert import ScriptedExpert

    cfg = ExpertConfig(place_settle_steps=settle, release_steps=6)
    env.reset(seed=4)
    expert = ScriptedExpert(cfg)
    expert.reset(env, seed=4)
    plan = np.array(expert._plan)
    opening = plan[:, 6]
    first_open = int(np.flatnonzero((opening[1:] > 0.5) & (opening[:-1] < 0.5))[-1]) + 1  # the release
    k = first_open
    while np.allclose(plan[k - 1, :6], plan[first_open, :6]) and plan[k - 1, 6] == 0.0:
        k -= 1
    assert first_open - k == settle + 1  # the descent's last point, then the dwell
    assert np.all(opening[first_open:first_open + 6] == 1.0)
    assert episode_metrics(run_expert(env, 4, cfg))["success"] == 1.0


def test_expert_config_validation_names_the_field():
    with pytest.raises(ValueError, match="transport_height"):
        ExpertConfig(transport_height=0.5)
    with pytest.raises(ValueError, match="speed"):
        ExpertConfig(speed=0.0)
    with pytest.raises(ValueError, match="grasp_steps"):
        ExpertConfig(grasp_steps=0)
    with pytest.raises(ValueError, match="place_settle_steps.*-1"):
        ExpertConfig(place_settle_steps=-1)


def test_episode_info_carries_the_scorer_quantities(env):
    infos = run_expert(env, 3, ExpertConfig(transport_height=0.12))
    for key in ("is_success", "cube_pos", "cube_height", "grasped", "ee_pos", "time"):
        assert key in infos[1], key
    assert np.shape(infos[1]["cube_pos"]) == (3,) and np.shape(infos[1]["ee_pos"]) == (3,)
    assert infos[1]["time"] == pytest.approx(1.0 / C.CONTROL_FPS)
    assert any(i["grasped"] for i in infos)
    assert infos[-1]["episode_metrics"] == episode_metrics(infos)
    assert set(METRIC_KEYS) == set(infos[-1]["episode_metrics"])


# --- episode_metrics on hand-made infos ---------------------------------------------------------


def _info(t, pos, height, grasped, success=False, plate=(0.0, 1.0, 0.0)):
    return {"time": t, "cube_pos": np.array(pos, float), "cube_height": height, "grasped": grasped,
            "is_success": success, "plate_pos": np.array(plate, float)}


def test_metrics_on_synthetic_episode():
    # cube starts at the origin, plate at (0, 1): travel along +y, "left" of travel is -x.
    infos = [
        _info(0.0, (0, 0, 0.02), 0.0, False),
        _info(0.1, (0, 0, 0.02), 0.0, True),
        _info(0.2, (-0.1, 0.5, 0.20), 0.18, True),
        _info(0.3, (0.05, 0.9, 0.10), 0.08, True),
        _info(0.4, (0.05, 1.2, 0.02), 0.0, False),  # released at (0.05, 0.9), slid 0.3 m
        _info(0.5, (0.05, 1.2, 0.02), 0.0, False, success=True),
        _info(0.6, (0.05, 1.2, 0.02), 0.0, False, success=True),
    ]
    m = episode_metrics(infos)
    assert m["success"] == 1.0
    assert m["completion_time"] == pytest.approx(0.5)
    assert m["episode_time"] == pytest.approx(0.6)
    assert m["max_height_grasped"] == pytest.approx(0.18)
    assert m["lateral_displacement"] == pytest.approx(0.1)
    assert m["lateral_displacement_signed"] == pytest.approx(0.1)  # x = -0.1 is left of +y travel
    assert m["throw_distance"] == pytest.approx(0.3)
    assert m["grasp_fraction"] == pytest.approx(3 / 7)


def test_metrics_never_grasped_and_errors():
    infos = [_info(0.1 * k, (0.3, 0.1, 0.02), 0.0, False) for k in range(4)]
    m = episode_metrics(infos)
    assert m["max_height_grasped"] == 0.0 and m["throw_distance"] == 0.0 and m["success"] == 0.0
    assert m["completion_time"] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="at least one"):
        episode_metrics([])
    with pytest.raises(ValueError, match="cube_height"):
        episode_metrics([{"time": 0.0, "cube_pos": [0, 0, 0], "grasped": False, "is_success": False}])
