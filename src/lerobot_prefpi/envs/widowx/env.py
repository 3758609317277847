"""Gymnasium env ``lerobot_prefpi/WidowXCubePickPlace-v0``: a WidowX 250 picks a red cube and places
it on a plate (MuJoCo, Menagerie ``trossen_wx250s``).

Observations follow LeRobot's gym convention (``obs_type`` picks which keys are present):
    pixels             {"agentview": (H, W, 3) uint8, "wrist": (H, W, 3) uint8}
    agent_pos          (7,) float32: 6 arm joint angles [rad] + gripper opening [0 = closed, 1 = open]
    environment_state  (10,) float32: cube position [m] (3), cube quaternion w,x,y,z (4),
                       plate position [m] (3)
obs_type: "state" (agent_pos + environment_state), "pixels", "pixels_agent_pos",
"pixels_agent_pos_state".

Actions at 10 Hz (50 physics substeps of 2 ms):
    control_mode="joint"     (7,) absolute targets: 6 arm joints [rad] + gripper command [0, 1];
                             the arm joints map 1:1 to the real arm's servos.
    control_mode="ee_delta"  (5,) [dx, dy, dz, dyaw, gripper]: the first four in [-1, 1] scale
                             ``ee_max_delta`` [m] / ``ee_max_dyaw`` [rad] per step of a top-down
                             grasp-site target, solved to joint targets by damped-least-squares IK;
                             gripper command in [0, 1].
The gripper command is binary by default (``binary_gripper=True``): >= 0.5 opens the fingers fully,
< 0.5 closes them, like an open/close gripper. With ``binary_gripper=False`` it is the opening,
mapped linearly to the finger slide. (Why binary: a learned policy's gripper samples wobble around
1.0 while it approaches; linearly applied, that half-closes the fingers, the observed opening
drops, and a policy fine-tuned on its own rollouts reads that as "grasping" and closes early.)
Out-of-range actions are clipped (``info["action_clipped"]``); a non-finite action ends the episode
as a failure (``info["failure_reason"] = "non_finite_action"``) without being applied.

``info`` each step (what preference scorers read, see ``metrics.episode_metrics``):
    is_success (bool)     cube resting on the plate and released by the fingers
    cube_pos (3,) [m]     cube centre;  cube_height [m] its lowest point above the table top
    grasped (bool)        both fingers touch the cube
    ee_pos (3,) [m]       grasp site between the finger pads;  plate_pos (3,) [m]
    gripper [0, 1]        measured opening;  time [s] since reset
    action_clipped (bool), failure_reason (str, "" when none)
    episode_metrics (dict) ``metrics.episode_metrics`` of the episode so far (every step, so the
                           last step's info, or a vector env's final_info, holds the episode's).

Reward: 1.0 on a step where the task is solved, else 0.0.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from lerobot_prefpi.envs.widowx import constants as C
from lerobot_prefpi.envs.widowx import scene as S
from lerobot_prefpi.envs.widowx.ik import DLSIK, top_down_rotation
from lerobot_prefpi.envs.widowx.metrics import episode_metrics
from lerobot_prefpi.envs.widowx.rendering import CameraRenderer

# ee_delta target bounds [m]: keep the grasp site over the table and inside the arm's reach.
EE_TARGET_LOW = np.array([0.10, -0.35, 0.005])
EE_TARGET_HIGH = np.array([0.45, 0.35, 0.40])
EE_READY_POS = np.array([0.25, 0.0, 0.15])  # [m] ee_delta mode starts here, gripper pointing down


def gripper_to_finger(g: float) -> float:
    """Gripper opening [0, 1] -> left finger slide [m]."""
    return C.FINGER_CLOSED + float(g) * (C.FINGER_OPEN - C.FINGER_CLOSED)


def finger_to_gripper(x: float) -> float:
    """Left finger slide [m] -> gripper opening [0, 1] (not clipped)."""
    return (float(x) - C.FINGER_CLOSED) / (C.FINGER_OPEN - C.FINGER_CLOSED)


def joint_action_space() -> spaces.Box:
    """Box (7,): arm joint limits [rad] and gripper [0, 1]."""
    lo = [C.ARM_JOINT_LIMITS[j][0] for j in C.ARM_JOINTS] + [0.0]
    hi = [C.ARM_JOINT_LIMITS[j][1] for j in C.ARM_JOINTS] + [1.0]
    return spaces.Box(np.array(lo, np.float32), np.array(hi, np.float32), dtype=np.float32)


def observation_space(obs_type: str, height: int, width: int) -> spaces.Dict:
    """The Dict space of one observation for ``obs_type`` at camera size ``height`` x ``width``."""
    keys = C.OBS_KEYS[obs_type]
    d: dict[str, spaces.Space] = {}
    if "pixels" in keys:
        img = spaces.Box(0, 255, (height, width, 3), dtype=np.uint8)
        d["pixels"] = spaces.Dict({cam: img for cam in C.CAMERAS})
    if "agent_pos" in keys:
        d["agent_pos"] = spaces.Box(-np.inf, np.inf, (C.AGENT_POS_DIM,), dtype=np.float32)
    if "environment_state" in keys:
        d["environment_state"] = spaces.Box(-np.inf, np.inf, (C.ENV_STATE_DIM,), dtype=np.float32)
    return spaces.Dict(d)


class WidowXCubePickPlaceEnv(gym.Env):
    """WidowX 250 cube pick-and-place (see the module docstring for spaces, info and units).

    Args:
        obs_type: one of ``constants.OBS_TYPES``.
        observation_height, observation_width: camera image size [px].
        render_mode: "rgb_array" (``render()`` returns the ``render_views`` side by side) or None.
        visualization_height, visualization_width: each view's size in ``render()`` [px].
        render_views: the views ``render()`` shows (``constants.VIEWS``: ``side`` shows the carry
            height, ``agentview`` the scene from above the front, ``wrist`` the gripper);
            ``render_view_frames()`` returns them one by one.
        control_mode: "joint" or "ee_delta".
        binary_gripper: gripper command >= 0.5 = fully open, < 0.5 = closed (True), or the
            opening mapped linearly to the fingers (False).
        terminate_on_success: end the episode on the first successful step.
        init_joint_noise: std [rad] of Gaussian noise on the home pose at reset.
        scene_randomization: in [0, 1], scales the cube/plate position ranges about their centres
            and the cube yaw range (1 = the full workspace, 0 = fixed nominal poses; which side of
            the x axis the cube is on stays random). Small values suit CPU-sized demo sets.
        mirror_scene: cube and plate swap sides of the x axis at random (True), or the cube is
            always on the +y side (False).
        ee_max_delta, ee_max_dyaw: ee_delta scaling [m / step], [rad / step].
        instruction: the language task (the ``task`` and ``task_description`` attributes).

    ``reset(options=...)`` accepts ``cube_pos`` (x, y) [m], ``cube_yaw`` [rad] and ``plate_pos``
    (x, y) [m] to place the objects instead of sampling them; other option keys are ignored.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": C.CONTROL_FPS}

    def __init__(
        self,
        obs_type: str = "pixels_agent_pos",
        observation_height: int = 96,
        observation_width: int = 96,
        render_mode: str | None = "rgb_array",
        visualization_height: int = 256,
        visualization_width: int = 256,
        render_views: tuple[str, ...] | list[str] = C.RENDER_VIEWS,
        control_mode: str = "joint",
        binary_gripper: bool = True,
        terminate_on_success: bool = True,
        init_joint_noise: float = 0.02,
        scene_randomization: float = 1.0,
        mirror_scene: bool = True,
        ee_max_delta: float = 0.03,
        ee_max_dyaw: float = 0.2,
        instruction: str = C.TASK,
    ):
        if obs_type not in C.OBS_TYPES:
            raise ValueError(f"obs_type must be one of {C.OBS_TYPES}, got {obs_type!r}")
        if control_mode not in C.CONTROL_MODES:
            raise ValueError(f"control_mode must be one of {C.CONTROL_MODES}, got {control_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        for name, v in (("observation_height", observation_height), ("observation_width", observation_width),
                        ("visualization_height", visualization_height),
                        ("visualization_width", visualization_width)):
            if not (isinstance(v, int) and 8 <= v <= 2048):
                raise ValueError(f"{name} must be an int in [8, 2048] pixels, got {v!r}")
        if init_joint_noise < 0 or ee_max_delta <= 0 or ee_max_dyaw <= 0:
            raise ValueError(
                "init_joint_noise must be >= 0 and ee_max_delta, ee_max_dyaw > 0, got "
                f"{init_joint_noise=}, {ee_max_delta=}, {ee_max_dyaw=}"
            )
        self.obs_type, self.control_mode, self.render_mode = obs_type, control_mode, render_mode
        self.obs_height, self.obs_width = observation_height, observation_width
        self.vis_height, self.vis_width = visualization_height, visualization_width
        self.render_views = tuple(render_views)
        unknown = [v for v in self.render_views if v not in C.VIEWS]
        if not self.render_views or unknown:
            raise ValueError(f"render_views must be a non-empty subset of {list(C.VIEWS)}, got {list(render_views)}")
        self.terminate_on_success = terminate_on_success
        self.binary_gripper = bool(binary_gripper)
        self.init_joint_noise = init_joint_noise
        if not 0.0 <= scene_randomization <= 1.0:
            raise ValueError(f"scene_randomization must be in [0, 1], got {scene_randomization}")
        self.scene_randomization = float(scene_randomization)
        self.mirror_scene = bool(mirror_scene)
        self.ee_max_delta, self.ee_max_dyaw = ee_max_delta, ee_max_dyaw
        self.task = instruction  # LeRobot's eval reads `task_description`, then `task`
        self.task_description = instruction

        self.model = S.build_model(max(observation_height, observation_width, visualization_height,
                                       visualization_width))
        self.data = mujoco.MjData(self.model)
        self.n_substeps = round(1.0 / (C.CONTROL_FPS * self.model.opt.timestep))
        m = self.model
        self._arm_qadr = np.array([m.joint(j).qposadr[0] for j in C.ARM_JOINTS])
        self._finger_qadr = (m.joint("left_finger").qposadr[0], m.joint("right_finger").qposadr[0])
        self._cube_qadr = m.joint("cube").qposadr[0]
        self._cube_dadr = m.joint("cube").dofadr[0]
        self._cube_body = m.body(S.CUBE_BODY).id
        self._left_body, self._right_body = m.body(S.LEFT_FINGER_BODY).id, m.body(S.RIGHT_FINGER_BODY).id
        self._plate_mocap = m.body(S.PLATE_BODY).mocapid[0]
        self._ee_site = m.site(S.EE_SITE).id
        self._act = {name: m.actuator(name).id for name in C.JOINT_NAMES}
        self._arm_act = np.array([self._act[j] for j in C.ARM_JOINTS])

        self.observation_space = observation_space(obs_type, observation_height, observation_width)
        if control_mode == "joint":
            self.action_space = joint_action_space()
        else:
            self.action_space = spaces.Box(
                np.array([-1, -1, -1, -1, 0], np.float32), np.ones(5, np.float32), dtype=np.float32
            )
        self._renderer: CameraRenderer | None = None
        self._vis_renderer: CameraRenderer | None = None
        self._ik: DLSIK | None = None
        self._ee_target = np.zeros(3)
        self._ee_yaw = 0.0
        self._infos: list[dict] = []
        self._steps = 0
        self._done = False

    # --- gym API ------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        m, d, rng = self.model, self.data, self.np_random
        mujoco.mj_resetData(m, d)
        q = np.array(C.HOME_QPOS) + rng.normal(0.0, self.init_joint_noise, 6)
        d.qpos[self._arm_qadr] = q
        d.qpos[self._finger_qadr[0]], d.qpos[self._finger_qadr[1]] = C.FINGER_OPEN, -C.FINGER_OPEN
        d.ctrl[self._arm_act] = q
        d.ctrl[self._act[C.GRIPPER]] = C.FINGER_OPEN

        side = 1.0 if rng.random() < 0.5 or not self.mirror_scene else -1.0
        def draw(lo_hi):  # uniform over the range shrunk about its centre by scene_randomization
            c, h = (lo_hi[0] + lo_hi[1]) / 2, (lo_hi[1] - lo_hi[0]) / 2 * self.scene_randomization
            return rng.uniform(c - h, c + h)

        cube_xy = np.array([draw(C.WORKSPACE_X), side * draw(C.WORKSPACE_Y_ABS)])
        plate_xy = np.array([draw(C.WORKSPACE_X), -side * draw(C.WORKSPACE_Y_ABS)])
        cube_yaw = draw(C.CUBE_YAW_RANGE)
        cube_xy = np.asarray(options.pop("cube_pos", cube_xy), float)[:2]
        plate_xy = np.asarray(options.pop("plate_pos", plate_xy), float)[:2]
        cube_yaw = float(options.pop("cube_yaw", cube_yaw))
        # other keys (e.g. LeRobot's "lerobot_new_rollout" marker) are not ours: ignored
        d.mocap_pos[self._plate_mocap] = [plate_xy[0], plate_xy[1], C.PLATE_THICKNESS / 2]
        self.set_cube_pose([cube_xy[0], cube_xy[1], C.CUBE_SIZE / 2], yaw=cube_yaw)

        if self.control_mode == "ee_delta":  # start from a top-down "ready" pose above the table
            q0, self._ee_yaw = self.ik.seed(EE_READY_POS, np.pi / 2)
            q = self.ik.solve(EE_READY_POS, q0, top_down_rotation(self._ee_yaw)).q
            d.qpos[self._arm_qadr] = q
            d.ctrl[self._arm_act] = q
            mujoco.mj_forward(m, d)
        self._ee_target = d.site(self._ee_site).xpos.copy()
        self._steps, self._done = 0, False
        info = self._info(action_clipped=False, failure_reason="")
        self._infos = [info]
        return self._obs(), dict(info)

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        failure = ""
        clipped = False
        if not np.all(np.isfinite(action)):
            failure = "non_finite_action"
        else:
            lo, hi = self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64)
            clipped = bool(np.any(action < lo - 1e-6) or np.any(action > hi + 1e-6))
            action = np.clip(action, lo, hi)
            self._apply(action)
            bad = self._instability_count()
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
            # MuJoCo resets the state itself when it blows up: count that as a failure
            if self._instability_count() > bad or not np.all(np.isfinite(self.data.qpos)):
                failure = "physics_unstable"
        self._steps += 1
        info = self._info(action_clipped=clipped, failure_reason=failure)
        if not failure and info["cube_pos"][2] < C.FALLEN_Z:
            failure = info["failure_reason"] = "cube_fell"
        success = info["is_success"]
        terminated = bool(failure) or (success and self.terminate_on_success)
        self._infos.append(info)
        # the metrics of the episode so far, on every step: whoever ends the episode (termination
        # here, or a TimeLimit wrapper we cannot see) finds the final ones in the last info
        info["episode_metrics"] = episode_metrics(self._infos)
        self._done = terminated
        obs = self._obs() if failure != "physics_unstable" else self._zero_obs()
        return obs, float(success), terminated, False, dict(info)

    def render(self):
        """The ``render_views`` side by side, (vis_height, n * vis_width, 3) uint8."""
        views = self.render_view_frames()
        return None if views is None else np.concatenate([views[v] for v in self.render_views], axis=1)

    def render_view_frames(self) -> dict[str, np.ndarray] | None:
        """Each of the ``render_views``: view -> (vis_height, vis_width, 3) uint8."""
        if self.render_mode != "rgb_array":
            return None
        if self._vis_renderer is None:
            self._vis_renderer = CameraRenderer(self.model, self.vis_height, self.vis_width, self.render_views)
        return self._vis_renderer.render(self.data)

    def close(self):
        for r in (self._renderer, self._vis_renderer):
            if r is not None:
                r.close()
        self._renderer = self._vis_renderer = None

    # --- helpers (also used by tests and the scripted expert) ------------------------------------
    def set_cube_pose(self, pos, yaw: float = 0.0, quat=None, linvel=None) -> None:
        """Teleport the cube to ``pos`` (3,) [m] with ``yaw`` [rad] (or ``quat`` w,x,y,z) and
        linear velocity ``linvel`` (3,) [m/s]; recomputes the derived state."""
        d, a = self.data, self._cube_qadr
        d.qpos[a:a + 3] = pos
        d.qpos[a + 3:a + 7] = quat if quat is not None else [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        d.qvel[self._cube_dadr:self._cube_dadr + 6] = 0.0
        if linvel is not None:
            d.qvel[self._cube_dadr:self._cube_dadr + 3] = linvel
        mujoco.mj_forward(self.model, d)

    @property
    def cube_yaw(self) -> float:
        """Cube yaw [rad] about world z."""
        w, x, y, z = self.data.qpos[self._cube_qadr + 3:self._cube_qadr + 7]
        return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

    @property
    def arm_qpos(self) -> np.ndarray:
        """Measured arm joint angles (6,) [rad]."""
        return self.data.qpos[self._arm_qadr].copy()

    @property
    def arm_ctrl(self) -> np.ndarray:
        """Commanded arm joint targets (6,) [rad]."""
        return self.data.ctrl[self._arm_act].copy()

    @property
    def ik(self) -> DLSIK:
        if self._ik is None:
            self._ik = DLSIK(self.model)
        return self._ik

    def _apply(self, action: np.ndarray) -> None:
        d = self.data
        if self.control_mode == "joint":
            d.ctrl[self._arm_act] = action[:6]
            d.ctrl[self._act[C.GRIPPER]] = self._finger_target(action[6])
            return
        self._ee_target = np.clip(self._ee_target + action[:3] * self.ee_max_delta, EE_TARGET_LOW, EE_TARGET_HIGH)
        self._ee_yaw += float(action[3]) * self.ee_max_dyaw
        q = self.ik.solve(self._ee_target, self.arm_ctrl, top_down_rotation(self._ee_yaw), max_iters=20).q
        d.ctrl[self._arm_act] = q
        d.ctrl[self._act[C.GRIPPER]] = self._finger_target(action[4])

    def _finger_target(self, g: float) -> float:
        """Gripper command -> left finger slide target [m] (binary or linear, see the class doc)."""
        if self.binary_gripper:
            return C.FINGER_OPEN if g >= C.GRIPPER_BINARY_THRESHOLD else C.FINGER_CLOSED
        return gripper_to_finger(g)

    def _instability_count(self) -> int:
        w = self.data.warning
        return int(sum(w[k].number for k in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                             mujoco.mjtWarning.mjWARN_BADQACC)))

    def _contacts(self) -> tuple[bool, bool]:
        """(both fingers touch the cube, any finger touches the cube)."""
        d, m = self.data, self.model
        n = d.ncon
        if n == 0:
            return False, False
        b1 = m.geom_bodyid[d.contact.geom1[:n]]
        b2 = m.geom_bodyid[d.contact.geom2[:n]]
        other = np.concatenate([b2[b1 == self._cube_body], b1[b2 == self._cube_body]])
        left, right = bool(np.any(other == self._left_body)), bool(np.any(other == self._right_body))
        return left and right, left or right

    def _info(self, *, action_clipped: bool, failure_reason: str) -> dict[str, Any]:
        d = self.data
        a = self._cube_qadr
        cube_pos = d.qpos[a:a + 3].copy()
        rot = d.xmat[self._cube_body].reshape(3, 3)
        lowest = cube_pos[2] - (C.CUBE_SIZE / 2) * float(np.abs(rot[2]).sum())  # lowest corner z [m]
        plate_pos = d.mocap_pos[self._plate_mocap].copy()
        grasped, touched = self._contacts()
        speed = float(np.linalg.norm(d.qvel[self._cube_dadr:self._cube_dadr + 3]))
        on_plate = (
            np.linalg.norm(cube_pos[:2] - plate_pos[:2]) < C.PLATE_RADIUS - C.SUCCESS_XY_MARGIN
            and abs(lowest - C.PLATE_THICKNESS) < C.SUCCESS_Z_TOL
        )
        return {
            "is_success": bool(on_plate and not touched and speed < C.SUCCESS_MAX_SPEED),
            "cube_pos": cube_pos,
            "cube_height": float(lowest),
            "grasped": grasped,
            "ee_pos": d.site(self._ee_site).xpos.copy(),
            "plate_pos": plate_pos,
            "gripper": finger_to_gripper(d.qpos[self._finger_qadr[0]]),
            "time": float(d.time),
            "action_clipped": action_clipped,
            "failure_reason": failure_reason,
        }

    def _agent_pos(self) -> np.ndarray:
        g = finger_to_gripper(self.data.qpos[self._finger_qadr[0]])
        return np.concatenate([self.data.qpos[self._arm_qadr], [g]]).astype(np.float32)

    def _env_state(self) -> np.ndarray:
        a = self._cube_qadr
        plate = self.data.mocap_pos[self._plate_mocap]
        return np.concatenate([self.data.qpos[a:a + 7], plate]).astype(np.float32)

    def _obs(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        if "pixels" in self.observation_space.spaces:
            if self._renderer is None:
                self._renderer = CameraRenderer(self.model, self.obs_height, self.obs_width, C.CAMERAS)
            obs["pixels"] = self._renderer.render(self.data)
        if "agent_pos" in self.observation_space.spaces:
            obs["agent_pos"] = self._agent_pos()
        if "environment_state" in self.observation_space.spaces:
            obs["environment_state"] = self._env_state()
        return obs

    def _zero_obs(self) -> dict[str, Any]:
        """A valid observation when the physics state is not finite (the episode ends anyway)."""
        obs = self._obs_space_zeros(self.observation_space)
        return obs

    @staticmethod
    def _obs_space_zeros(space: spaces.Space):
        if isinstance(space, spaces.Dict):
            return {k: WidowXCubePickPlaceEnv._obs_space_zeros(v) for k, v in space.spaces.items()}
        return np.zeros(space.shape, space.dtype)
