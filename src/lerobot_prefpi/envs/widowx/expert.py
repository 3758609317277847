"""Scripted expert for the WidowX cube pick-and-place: privileged poses, IK waypoints.

The expert reads the true cube and plate poses from the simulator at reset, lays out a grasp-site
path (approach above the cube, descend, settle, close, lift to the commanded transport height, carry along
a straight or sideways-bent path to above the plate, descend, settle, open, retreat), samples it at the
control rate for the commanded speed, and turns each waypoint into absolute joint targets with
warm-started damped-least-squares IK (gripper pointing down). Its knobs are the behaviours that
preferences steer: transport height (detour), speed, lateral offset of the path, and noise.

Example:
    env = gym.make("lerobot_prefpi/WidowXCubePickPlace-v0", obs_type="state")
    expert = ScriptedExpert(ExpertConfig(transport_height=0.15))
    obs, info = env.reset(seed=0)
    expert.reset(env, seed=0)
    while True:
        obs, r, term, trunc, info = env.step(expert.act())
        if term or trunc:
            break
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_prefpi.envs.widowx import constants as C

# [m] the cube settles this much below the grasp site once lifted (soft contacts and friction
# under the ~2.8 N grip; measured over 100 episodes, 0.002 spread): the carry target compensates.
GRASP_SAG = 0.004
CARRY_PATHS = ("box", "arc")


@dataclass
class ExpertConfig:
    """Behaviour of the scripted expert.

    transport_height [m]  height of the cube's bottom above the table while carried
    speed [m/s]           grasp-site speed along the path (descent / lift near the table: half)
    lateral_offset [m]    sideways bend of the carry path at its midpoint, > 0 to the left of travel
    joint_noise [rad]     std of Gaussian noise added to every joint target
    waypoint_noise [m]    std of Gaussian noise on the grasp / place positions (xy)
    approach_height [m]   clearance above the cube top before descending
    settle_steps          control steps to hold still, open, at the grasp pose before closing (the
                          arm catches up with its targets; a learned policy that closes a step or
                          two early still closes around the cube)
    grasp_steps, release_steps  control steps to hold while the gripper closes / opens
    place_settle_steps    control steps to hold still, closed, at the place pose before opening (the
                          mirror of ``settle_steps``: the data then shows "arrived over the plate,
                          still closed -> open" on several frames, so a learned policy that arrives
                          a little late or low still opens)
    place_clearance [m]   grasp-site target for the cube bottom above the plate top when the
                          gripper opens (the held cube sags ~``GRASP_SAG`` below it)
    carry_path            "box": lift straight up to the transport height, carry level, descend over
                          the plate. "arc": lift ``arc_clearance``, then one parabolic arc whose apex
                          is the transport height, ending ``arc_clearance`` above the place pose. On
                          an arc the height at each point of the carry reveals the episode's
                          transport height, so a state-based policy cannot drift between modes.
    arc_clearance [m]     vertical lift off the table / approach to the plate at both ends of an arc
    release_distance [m]  0: place the cube. > 0: toss it, opening the gripper while still carrying
                          at transport height and speed, this far (along the path) before the
                          point above the plate; the cube flies on (``throw_distance``)
    """

    transport_height: float = 0.10
    speed: float = 0.15
    lateral_offset: float = 0.0
    joint_noise: float = 0.0
    waypoint_noise: float = 0.0
    approach_height: float = 0.06
    settle_steps: int = 4
    grasp_steps: int = 5
    place_settle_steps: int = 4
    release_steps: int = 8
    place_clearance: float = 0.005
    release_distance: float = 0.0
    carry_path: str = "box"
    arc_clearance: float = 0.03

    def __post_init__(self):
        if self.carry_path not in CARRY_PATHS:
            raise ValueError(f"carry_path must be one of {CARRY_PATHS}, got {self.carry_path!r}")
        if not 0.0 <= self.transport_height <= 0.30:
            raise ValueError(f"transport_height must be in [0, 0.30] m, got {self.transport_height}")
        if not 0.01 <= self.speed <= 1.0:
            raise ValueError(f"speed must be in [0.01, 1.0] m/s, got {self.speed}")
        if abs(self.lateral_offset) > 0.15:
            raise ValueError(f"|lateral_offset| must be <= 0.15 m, got {self.lateral_offset}")
        for name in ("joint_noise", "waypoint_noise", "approach_height", "place_clearance",
                     "release_distance", "arc_clearance"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("settle_steps", "place_settle_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 control steps, got {getattr(self, name)}")
        for name in ("grasp_steps", "release_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 control step, got {getattr(self, name)}")


def _segment(p0: np.ndarray, p1: np.ndarray, step: float) -> list[np.ndarray]:
    """Points from p0 (exclusive) to p1 (inclusive) spaced at most ``step`` [m] apart."""
    n = max(1, math.ceil(float(np.linalg.norm(p1 - p0)) / step))
    return [p0 + (p1 - p0) * (k / n) for k in range(1, n + 1)]


class ScriptedExpert:
    """Plans at ``reset(env)`` and then returns one absolute joint action (7,) per ``act()``.

    Works with ``control_mode="joint"`` envs (the default), raw or wrapped by ``gym.make``.
    """

    def __init__(self, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()
        self._plan: list[np.ndarray] = []
        self._k = 0
        self._rng = np.random.default_rng(0)

    def reset(self, env, seed: int | None = None) -> None:
        """Lay out the episode's actions from the env's true state (call right after env.reset)."""
        sim = env.unwrapped
        if getattr(sim, "control_mode", "joint") != "joint":
            raise ValueError(f"ScriptedExpert needs control_mode='joint', got {sim.control_mode!r}")
        cfg = self.config
        self._rng = np.random.default_rng(seed)
        rng = self._rng
        info = sim._info(action_clipped=False, failure_reason="")
        cube = np.asarray(info["cube_pos"], float)
        plate = np.asarray(info["plate_pos"], float)
        ee0 = np.asarray(info["ee_pos"], float)
        dt = 1.0 / C.CONTROL_FPS
        fast, slow = cfg.speed * dt, 0.5 * cfg.speed * dt
        half = C.CUBE_SIZE / 2

        grasp = np.array([*cube[:2], half]) + np.r_[rng.normal(0, cfg.waypoint_noise, 2), 0.0]
        above = grasp + [0.0, 0.0, half + cfg.approach_height]
        carry_z = cfg.transport_height + half + GRASP_SAG
        lift = np.array([*grasp[:2], carry_z])
        place_xy = plate[:2] + rng.normal(0, cfg.waypoint_noise, 2)
        place = np.array([*place_xy, C.PLATE_THICKNESS + cfg.place_clearance + half])
        over_plate = np.array([*place_xy, carry_z])
        retreat = place + [0.0, 0.0, 0.08]

        # path: list of (grasp-site position, gripper opening)
        path: list[tuple[np.ndarray, float]] = []
        path += [(p, 1.0) for p in _segment(ee0, above, fast)]
        path += [(p, 1.0) for p in _segment(above, grasp, slow)]
        path += [(grasp, 1.0)] * cfg.settle_steps
        path += [(grasp, 0.0)] * cfg.grasp_steps
        if cfg.carry_path == "arc":  # lift a little, one arc peaking at the transport height, descend
            lift = grasp + [0.0, 0.0, cfg.arc_clearance]
            over_plate = place + [0.0, 0.0, cfg.arc_clearance]
            path += [(p, 0.0) for p in _segment(grasp, lift, slow)]
            carry = self._carry(lift, over_plate, fast, apex_z=max(carry_z, lift[2], over_plate[2]))
        else:
            path += [(p, 0.0) for p in _segment(grasp, lift, slow if carry_z < 0.06 else fast)]
            carry = self._carry(lift, over_plate, fast)
        if cfg.release_distance > 0:  # toss: open on the move, then rise away from the flying cube
            steps = np.linalg.norm(np.diff(np.vstack([lift, *carry]), axis=0), axis=1)
            to_go = np.cumsum(steps[::-1])[::-1] - steps  # path length left after each point
            path += [(p, 0.0 if d > cfg.release_distance else 1.0) for p, d in zip(carry, to_go, strict=True)]
            path += [(p, 1.0) for p in _segment(over_plate, over_plate + [0.0, 0.0, 0.06], fast)]
        else:
            path += [(p, 0.0) for p in carry]
            path += [(p, 0.0) for p in _segment(over_plate, place, slow)]
            path += [(place, 0.0)] * cfg.place_settle_steps
            path += [(place, 1.0)] * cfg.release_steps
            path += [(p, 1.0) for p in _segment(place, retreat, slow)]

        # wrist_rotate kept as at the grasp: the finger-axis yaw turns with the waist
        ik = sim.ik
        q_prev, yaw0 = ik.seed(grasp, sim.cube_yaw, symmetry=np.pi / 2)
        q_prev = ik.solve(grasp, q_prev, _rot(yaw0)).q
        waist0 = math.atan2(grasp[1], grasp[0])
        q = sim.arm_ctrl
        self._plan = []
        for p, g in path:
            yaw = yaw0 + math.atan2(p[1], p[0]) - waist0
            q = ik.solve(p, q, _rot(yaw), max_iters=40).q
            self._plan.append(np.r_[q, g])
        self._k = 0

    def _carry(self, p0: np.ndarray, p1: np.ndarray, step: float, apex_z: float | None = None) -> list[np.ndarray]:
        """Carry path: a quadratic Bezier whose midpoint is ``lateral_offset`` left of the chord;
        with ``apex_z`` also a vertical parabola through p0 and p1 that peaks at ``apex_z``."""
        off = self.config.lateral_offset
        chord = p1 - p0
        if apex_z is None and (abs(off) < 1e-9 or np.linalg.norm(chord[:2]) < 1e-9):
            return _segment(p0, p1, step)
        if np.linalg.norm(chord[:2]) > 1e-9:
            u = chord[:2] / np.linalg.norm(chord[:2])
            left = np.array([-u[1], u[0], 0.0])
        else:
            left = np.zeros(3)
        ctrl = 0.5 * (p0 + p1) + 2.0 * off * left  # Bezier midpoint = (p0 + 2 ctrl + p1) / 4
        rise = 0.0 if apex_z is None else 2.0 * (apex_z - 0.5 * (p0[2] + p1[2]))  # arc length, roughly
        length = np.linalg.norm(chord) + 2 * abs(off) + rise
        n = max(1, math.ceil(length / step))
        s = np.arange(1, n + 1)[:, None] / n
        pts = (1 - s) ** 2 * p0 + 2 * (1 - s) * s * ctrl + s**2 * p1
        if apex_z is not None:  # z(s): the parabola through both ends whose maximum is apex_z
            pts[:, 2] = _arc_heights(s[:, 0], p0[2], p1[2], apex_z)
        return list(pts)

    @property
    def n_planned(self) -> int:
        """Length of the planned action sequence (control steps)."""
        return len(self._plan)

    def act(self, observation=None) -> np.ndarray:
        """Next action (7,) float32; after the plan ends, the last action is repeated."""
        if not self._plan:
            raise RuntimeError("ScriptedExpert.act() before reset(env)")
        a = self._plan[min(self._k, len(self._plan) - 1)].copy()
        self._k += 1
        if self.config.joint_noise > 0:
            a[:6] += self._rng.normal(0.0, self.config.joint_noise, 6)
        return a.astype(np.float32)


def _arc_heights(s: np.ndarray, z0: float, z1: float, apex: float) -> np.ndarray:
    """z(s), s in [0, 1]: the parabola through (0, z0) and (1, z1) whose maximum is ``apex``."""
    if apex <= max(z0, z1) + 1e-9:
        return z0 + (z1 - z0) * s
    # z = z0 + b s - a s^2 with z(1) = z1 and max z = apex: b = z1 - z0 + a, apex = z0 + b^2 / (4a)
    d = z1 - z0
    h = apex - z0
    # b^2 = 4 a h  and  b = d + a  ->  a^2 + (2d - 4h) a + d^2 = 0, the root with s* = b / 2a in (0, 1)
    a = (4 * h - 2 * d + math.sqrt((4 * h - 2 * d) ** 2 - 4 * d * d)) / 2
    b = d + a
    return z0 + b * s - a * s * s


def _rot(yaw: float) -> np.ndarray:
    from lerobot_prefpi.envs.widowx.ik import top_down_rotation

    return top_down_rotation(yaw)
