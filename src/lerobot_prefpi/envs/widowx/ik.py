"""Damped-least-squares inverse kinematics for the WidowX 250 grasp site.

Solves for the 6 arm joints so that the ``ee`` site reaches a target position and, optionally,
a target orientation, by iterating ``dq = J^T (J J^T + lambda^2 I)^-1 e`` on a scratch ``MjData``
(the simulation state is never touched). Warm-started from the previous solution it converges in
a few iterations (~0.2 ms a call). Formulation: Buss, "Introduction to inverse kinematics with
Jacobian transpose, pseudoinverse and damped least squares methods" (2004).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_prefpi.envs.widowx import constants as C
from lerobot_prefpi.envs.widowx.scene import EE_SITE


def top_down_rotation(yaw: float) -> np.ndarray:
    """World rotation (3, 3) of the gripper frame for a vertical, downward grasp.

    The gripper's approach axis (its local x) points down (world -z); its finger axis (local y)
    lies horizontal at angle ``yaw`` [rad] from world x.
    """
    x = np.array([0.0, 0.0, -1.0])
    y = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return np.column_stack([x, y, np.cross(x, y)])


@dataclass
class IKResult:
    q: np.ndarray  # (6,) arm joint angles [rad]
    pos_err: float  # [m] remaining position error
    rot_err: float  # [rad] remaining orientation error (0 when no orientation was asked for)
    iterations: int


class DLSIK:
    """DLS IK on a private copy of the model's kinematic state.

    Args:
        model: the compiled scene (``scene.build_model``).
        damping: lambda of the DLS step.
        max_step: per-iteration joint step cap [rad].
        max_forearm_roll: |forearm_roll| bound [rad] inside the solver; keeps it off the
            "flipped wrist" branch (roll = pi, wrist_angle mirrored) that reaches the same pose.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        damping: float = 0.03,
        max_step: float = 0.25,
        max_forearm_roll: float = 1.0,
    ):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = model.site(EE_SITE).id
        self.qadr = np.array([model.joint(j).qposadr[0] for j in C.ARM_JOINTS])
        self.dadr = np.array([model.joint(j).dofadr[0] for j in C.ARM_JOINTS])
        self.lo = np.array([C.ARM_JOINT_LIMITS[j][0] for j in C.ARM_JOINTS])
        self.hi = np.array([C.ARM_JOINT_LIMITS[j][1] for j in C.ARM_JOINTS])
        roll = C.ARM_JOINTS.index("forearm_roll")
        self.lo[roll], self.hi[roll] = -max_forearm_roll, max_forearm_roll
        self.damping = damping
        self.max_step = max_step
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def seed(self, target_pos: np.ndarray, yaw: float, symmetry: float = np.pi) -> tuple[np.ndarray, float]:
        """A top-down starting guess for ``solve`` and the grasp yaw to use with it.

        The finger axis is symmetric under yaw -> yaw + ``symmetry`` (pi for any object, pi/2 for
        a cube); of those yaws we return the one closest to the arm's natural yaw at this waist
        angle, so ``wrist_rotate`` stays small. Returns (q (6,) [rad], yaw [rad]).
        """
        waist = float(np.arctan2(target_pos[1], target_pos[0]))
        natural = waist + np.pi / 2  # finger-axis yaw with wrist_rotate = 0, gripper down
        yaw = natural + float((yaw - natural + symmetry / 2) % symmetry - symmetry / 2)
        return np.array([waist, 0.2, 0.3, 0.0, np.pi / 2 - 0.5, -(yaw - natural)]), yaw

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position (3,) [m] and rotation (3, 3) for arm joints ``q`` (6,) [rad]."""
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        site = self.data.site(self.site_id)
        return site.xpos.copy(), site.xmat.reshape(3, 3).copy()

    def solve(
        self,
        target_pos: np.ndarray,
        q0: np.ndarray,
        target_rot: np.ndarray | None = None,
        *,
        max_iters: int = 60,
        pos_tol: float = 1e-4,
        rot_tol: float = 1e-3,
        rot_weight: float = 0.3,
    ) -> IKResult:
        """Joint angles (6,) [rad] putting the ``ee`` site at ``target_pos`` (3,) [m].

        ``target_rot`` (3, 3) adds an orientation objective weighted by ``rot_weight`` [m/rad].
        """
        q = np.clip(np.asarray(q0, float).copy(), self.lo, self.hi)
        err_p = err_r = np.inf
        for it in range(1, max_iters + 1):
            pos, rot = self.forward(q)
            e_pos = np.asarray(target_pos, float) - pos
            err_p = float(np.linalg.norm(e_pos))
            if target_rot is not None:
                # rotation error as an axis-angle vector in the world frame
                e_rot = np.zeros(3)
                quat_err = np.zeros(4)
                mujoco.mju_mat2Quat(quat_err, (target_rot @ rot.T).reshape(-1))
                mujoco.mju_quat2Vel(e_rot, quat_err, 1.0)
                err_r = float(np.linalg.norm(e_rot))
            else:
                e_rot, err_r = None, 0.0
            if err_p < pos_tol and err_r < rot_tol:
                break
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jp, self._jr, self.site_id)
            if e_rot is None:
                jac, err = self._jp[:, self.dadr], e_pos
            else:
                jac = np.vstack([self._jp[:, self.dadr], rot_weight * self._jr[:, self.dadr]])
                err = np.concatenate([e_pos, rot_weight * e_rot])
            jjt = jac @ jac.T + (self.damping**2) * np.eye(jac.shape[0])
            dq = jac.T @ np.linalg.solve(jjt, err)
            scale = np.max(np.abs(dq)) / self.max_step
            if scale > 1.0:
                dq /= scale
            q = np.clip(q + dq, self.lo, self.hi)
        return IKResult(q=q, pos_err=err_p, rot_err=err_r, iterations=it)
