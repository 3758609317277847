"""Contract tests of the WidowX 250 cube pick-and-place env (real MuJoCo, CPU, fixed seeds)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lerobot_prefpi.envs.widowx import constants as C
from widowx_helpers import REPO_ROOT, make_env, run_expert, sub_env_python


@pytest.fixture
def raw_env():
    from lerobot_prefpi.envs.widowx.env import WidowXCubePickPlaceEnv

    env = WidowXCubePickPlaceEnv(obs_type="state", render_mode=None)
    yield env
    env.close()


def test_import_is_cheap_and_registers():
    code = (
        "import sys, gymnasium as gym, lerobot_prefpi;"
        "assert 'lerobot_prefpi/WidowXCubePickPlace-v0' in gym.registry;"
        "from lerobot.envs.configs import EnvConfig;"
        "assert 'prefpi_widowx' in EnvConfig.get_known_choices();"
        "bad = [m for m in ('mujoco', 'mujoco_menagerie', 'lerobot_prefpi.envs.widowx.env') if m in sys.modules];"
        "assert not bad, bad"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=sub_env_python(),
                       cwd=REPO_ROOT, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def test_constants_match_compiled_model(raw_env):
    m = raw_env.model
    for j in C.ARM_JOINTS:
        np.testing.assert_allclose(m.joint(j).range, C.ARM_JOINT_LIMITS[j], atol=1e-6, err_msg=j)
    np.testing.assert_allclose(m.joint("left_finger").range, (C.FINGER_CLOSED, C.FINGER_OPEN), atol=1e-6)
    assert raw_env.n_substeps * m.opt.timestep == pytest.approx(1.0 / C.CONTROL_FPS)
    cube = m.geom("cube")
    assert cube.size[0] * 2 == pytest.approx(C.CUBE_SIZE) and cube.friction[0] >= 0.3
    assert m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0
    assert all(m.body_gravcomp[m.body(n).id] == 1.0 for n in ("wx250s/upper_arm_link", "wx250s/gripper_link"))


@pytest.mark.parametrize("obs_type", ["state", "pixels_agent_pos_state"])
def test_gymnasium_check_env(obs_type):
    from gymnasium.utils.env_checker import check_env

    env = make_env(obs_type=obs_type, observation_height=48, observation_width=64, visualization_height=48,
                   visualization_width=64)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_reset_is_deterministic_per_seed():
    env = make_env(obs_type="pixels_agent_pos_state", observation_height=48, observation_width=48)
    obs_a, info_a = env.reset(seed=7)
    actions = [env.action_space.sample() for _ in range(3)]
    traj_a = [env.step(a)[0] for a in actions]
    obs_b, info_b = env.reset(seed=7)
    traj_b = [env.step(a)[0] for a in actions]
    for key in ("agent_pos", "environment_state"):
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
        for x, y in zip(traj_a, traj_b, strict=True):
            np.testing.assert_array_equal(x[key], y[key])
    for cam in C.CAMERAS:
        np.testing.assert_array_equal(obs_a["pixels"][cam], obs_b["pixels"][cam])
    obs_c, info_c = env.reset(seed=8)
    assert np.linalg.norm(info_c["cube_pos"][:2] - info_a["cube_pos"][:2]) > 1e-3
    assert np.linalg.norm(info_c["plate_pos"][:2] - info_a["plate_pos"][:2]) > 1e-3
    env.close()


def test_reset_randomises_cube_and_plate_in_workspace(raw_env):
    cubes, plates = [], []
    for seed in range(10):
        _, info = raw_env.reset(seed=seed)
        cubes.append(info["cube_pos"])
        plates.append(info["plate_pos"])
        assert C.WORKSPACE_X[0] <= info["cube_pos"][0] <= C.WORKSPACE_X[1]
        assert np.sign(info["cube_pos"][1]) == -np.sign(info["plate_pos"][1])
        assert info["cube_height"] == pytest.approx(0.0, abs=2e-3)
        assert not info["is_success"] and not info["grasped"]
    assert np.std(np.array(cubes)[:, 1]) > 0.05 and np.std(np.array(plates)[:, 0]) > 0.01


def test_no_dead_action_dimensions(raw_env):
    """Changing any single action dimension changes the robot's measured state."""
    raw_env.reset(seed=0)
    base = np.r_[np.array(C.HOME_QPOS), 0.3].astype(np.float32)  # gripper closed; +0.4 opens it
    results = []
    for dim in range(C.ACTION_DIM):
        raw_env.reset(seed=0)
        a = base.copy()
        a[dim] += 0.3 if dim < 6 else 0.4
        for _ in range(3):
            obs, *_ = raw_env.step(a)
        results.append(obs["agent_pos"])
    raw_env.reset(seed=0)
    for _ in range(3):
        ref, *_ = raw_env.step(base)
    for dim, obs in enumerate(results):
        moved = np.abs(obs - ref["agent_pos"])
        assert moved[dim] > 0.1, f"action dim {dim} ({C.JOINT_NAMES[dim]}) moved its joint by only {moved[dim]:.4f}"


@pytest.mark.parametrize("binary", [True, False])
def test_gripper_command_is_binary_by_default_or_linear(binary):
    """Binary: a command wobbling below 1 (0.8) keeps the fingers fully open, 0.4 closes them;
    linear: 0.8 leaves them part-closed, in proportion."""
    from lerobot_prefpi.envs.widowx.env import WidowXCubePickPlaceEnv

    env = WidowXCubePickPlaceEnv(obs_type="state", render_mode=None, binary_gripper=binary)
    opening = {}
    for g in (1.0, 0.8, 0.4):
        env.reset(seed=0)
        a = np.r_[np.array(C.HOME_QPOS), g].astype(np.float32)
        for _ in range(5):
            obs, *_ = env.step(a)
        opening[g] = float(obs["agent_pos"][6])
    env.close()
    assert opening[1.0] > 0.95
    if binary:
        assert abs(opening[0.8] - opening[1.0]) < 0.01, opening
        assert opening[0.4] < 0.05, opening
    else:
        assert 0.7 < opening[0.8] < 0.9, opening
        assert 0.3 < opening[0.4] < 0.5, opening


def test_rendered_frames_have_configured_shape_from_both_cameras():
    env = make_env(obs_type="pixels_agent_pos", observation_height=72, observation_width=88,
                   visualization_height=60, visualization_width=80)
    obs, _ = env.reset(seed=3)
    assert set(obs["pixels"]) == set(C.CAMERAS)
    for cam in C.CAMERAS:
        img = obs["pixels"][cam]
        assert img.shape == (72, 88, 3) and img.dtype == np.uint8
        assert img.std() > 5, f"{cam} frame is flat"
    assert not np.array_equal(obs["pixels"]["agentview"], obs["pixels"]["wrist"])
    red = (obs["pixels"]["agentview"][..., 0] > 150) & (obs["pixels"]["agentview"][..., 1] < 80)
    assert red.sum() > 3, "the red cube is not visible in the agentview camera"
    assert env.render().shape == (60, 2 * 80, 3)  # the default render views: side + agentview
    env.close()


def test_success_when_cube_rests_on_plate_released(raw_env):
    _, info = raw_env.reset(seed=1)
    plate = info["plate_pos"]
    raw_env.set_cube_pose([plate[0], plate[1], C.PLATE_THICKNESS + C.CUBE_SIZE / 2 + 0.002])
    a = np.r_[np.array(C.HOME_QPOS), 1.0]
    for _ in range(5):
        _, reward, term, _, info = raw_env.step(a)
        if term:
            break
    assert info["is_success"] and term and reward == 1.0
    assert info["episode_metrics"]["success"] == 1.0


@pytest.mark.parametrize("offset", [C.PLATE_RADIUS + 0.03, C.PLATE_RADIUS - C.SUCCESS_XY_MARGIN + 0.01])
def test_no_success_when_cube_beside_plate(raw_env, offset):
    _, info = raw_env.reset(seed=1)
    plate = info["plate_pos"]
    raw_env.set_cube_pose([plate[0] + offset, plate[1], C.CUBE_SIZE / 2 + 0.02])
    a = np.r_[np.array(C.HOME_QPOS), 1.0]
    for _ in range(10):
        _, reward, term, _, info = raw_env.step(a)
        assert not info["is_success"] and reward == 0.0 and not term


def test_no_success_when_cube_dropped_during_transport():
    env = make_env()
    holder = {}

    def drop_mid_carry(k, action):
        info = env.unwrapped._info(action_clipped=False, failure_reason="")
        if info["grasped"] and info["cube_height"] > 0.08:
            holder["dropped"] = True
        if holder.get("dropped"):
            action = action.copy()
            action[6] = 1.0
        return action

    infos = run_expert(env, seed=2, override=drop_mid_carry, max_steps=150)
    assert holder.get("dropped"), "the override never triggered"
    assert not any(i["is_success"] for i in infos)
    assert infos[-1]["cube_height"] < 0.01 and not infos[-1]["grasped"]
    d = np.linalg.norm(infos[-1]["cube_pos"][:2] - infos[-1]["plate_pos"][:2])
    assert d > C.PLATE_RADIUS, f"the dropped cube landed on the plate ({d:.3f} m from centre)"
    env.close()


def test_no_success_while_cube_is_held_over_plate():
    env = make_env()
    held = []

    def never_release(k, action):
        action = action.copy()
        if env.unwrapped._info(action_clipped=False, failure_reason="")["grasped"]:
            held.append(k)
        if held:
            action[6] = 0.0
        return action

    infos = run_expert(env, seed=4, override=never_release, max_steps=130)
    assert len(held) > 20
    assert not any(i["is_success"] for i in infos)
    assert infos[-1]["grasped"]
    env.close()


def test_non_finite_action_ends_episode_as_failure_and_out_of_range_is_clipped(raw_env):
    raw_env.reset(seed=0)
    a = np.r_[np.array(C.HOME_QPOS), 5.0].astype(np.float32)
    _, _, term, _, info = raw_env.step(a)
    assert info["action_clipped"] and not term and 0.0 <= info["gripper"] <= 1.02
    a[2] = np.nan
    _, reward, term, trunc, info = raw_env.step(a)
    assert term and not trunc and reward == 0.0
    assert info["failure_reason"] == "non_finite_action" and info["episode_metrics"]["success"] == 0.0
    with pytest.raises(RuntimeError, match="reset"):
        raw_env.step(a)
    with pytest.raises(ValueError, match="shape"):
        raw_env.reset(seed=0)
        raw_env.step(np.zeros(3))


def test_invalid_arguments_name_the_field():
    from lerobot_prefpi.envs.widowx.env import WidowXCubePickPlaceEnv

    with pytest.raises(ValueError, match="obs_type"):
        WidowXCubePickPlaceEnv(obs_type="rgb")
    with pytest.raises(ValueError, match="observation_height"):
        WidowXCubePickPlaceEnv(observation_height=0)
    with pytest.raises(ValueError, match="control_mode"):
        WidowXCubePickPlaceEnv(control_mode="torque")


def test_ee_delta_mode_moves_grasp_site_as_commanded():
    env = make_env(control_mode="ee_delta")
    _, info0 = env.reset(seed=0)
    assert env.action_space.shape == (5,)
    for _ in range(6):
        _, _, _, _, info = env.step(np.array([1.0, 0.0, -0.5, 0.0, 1.0], np.float32))
    moved = info["ee_pos"] - info0["ee_pos"]
    assert moved[0] > 0.08 and moved[2] < -0.04 and abs(moved[1]) < 0.02, moved
    env.close()


def test_missing_menagerie_model_error_says_how_to_fix(monkeypatch, tmp_path):
    from lerobot_prefpi.envs.widowx import scene

    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    with pytest.raises(RuntimeError, match="MENAGERIE_ROOT") as e:
        scene.load_robot_spec()
    assert "internet" in str(e.value) and "trossen_wx250s" in str(e.value)


def test_a_missing_menagerie_model_ends_a_cli_in_one_line(monkeypatch, tmp_path, capsys):
    from lerobot_prefpi.envs.widowx import scene
    from lerobot_prefpi.scripts import cli

    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    monkeypatch.delenv("PREFPI_DEBUG", raising=False)
    with pytest.raises(SystemExit) as e:
        cli.run(scene.load_robot_spec, "lerobot-prefpi-steer")
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lerobot-prefpi-steer: error: Could not load the MuJoCo Menagerie")


def test_physics_blow_up_ends_episode_as_failure(raw_env, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    raw_env.reset(seed=0)
    raw_env.data.qvel[:] = 1e12  # MuJoCo resets such a state by itself; we must not hide it
    obs, reward, term, _, info = raw_env.step(np.r_[np.array(C.HOME_QPOS), 1.0].astype(np.float32))
    assert term and reward == 0.0 and info["failure_reason"] == "physics_unstable"
    assert raw_env.observation_space.contains(obs)


def test_scene_randomization_scales_the_pose_ranges():
    import gymnasium as gym
    import numpy as np
    import pytest

    from lerobot_prefpi.envs import WIDOWX_GYM_ID

    def poses(s, seeds):
        env = gym.make(WIDOWX_GYM_ID, obs_type="state", render_mode=None, scene_randomization=s)
        out = []
        for seed in seeds:
            _, info = env.reset(seed=seed)
            out.append(np.abs(np.asarray(info["cube_pos"][:2])))  # |y|: the side stays random
        env.close()
        return np.array(out)

    full, fixed, narrow = poses(1.0, range(6)), poses(0.0, range(6)), poses(0.2, range(6))
    assert np.ptp(fixed, axis=0).max() < 1e-6  # same nominal pose every seed
    assert np.ptp(full, axis=0).min() > 4 * np.ptp(narrow, axis=0).max() > 0
    with pytest.raises(ValueError, match="scene_randomization"):
        gym.make(WIDOWX_GYM_ID, obs_type="state", render_mode=None, scene_randomization=1.5)


def test_side_view_shows_the_carry_height_and_render_views_are_chosen():
    env = make_env(obs_type="state", visualization_height=64, visualization_width=80)
    env.reset(seed=0)
    assert env.render().shape == (64, 2 * 80, 3)  # side + agentview, side by side
    views = env.unwrapped.render_view_frames()
    assert list(views) == ["side", "agentview"] and views["side"].shape == (64, 80, 3)

    def red_row(img):  # mean image row of the red cube's pixels
        r, g, b = (img[..., i].astype(int) for i in range(3))
        rows, _ = np.nonzero((r > 150) & (g < 80) & (b < 80))
        return rows.mean()

    rows = []
    for z in (0.05, 0.20):
        env.unwrapped.set_cube_pose([0.28, 0.0, z])
        rows.append(red_row(env.unwrapped.render_view_frames()["side"]))
    assert rows[1] < rows[0] - 10  # 15 cm higher: clearly higher in the side view
    env.close()
    only = make_env(obs_type="state", visualization_height=32, visualization_width=32, render_views=("wrist",))
    only.reset(seed=0)
    assert only.render().shape == (32, 32, 3)
    only.close()
    with pytest.raises(ValueError, match="render_views must be a non-empty subset"):
        make_env(obs_type="state", render_views=("top",))
