"""Gymnasium-Robotics (Fetch, ...) beside the project's MuJoCo: registration and one compatibility fix.

gymnasium-robotics 1.4.x reads a joint's type as ``model.jnt_type[i]`` (a numpy int) and checks it
with ``joint_type in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)``. From MuJoCo 3.12
on, ``mjtJoint`` members are no longer ``int`` subclasses that a numpy int finds in a tuple, so
that assertion fails in every Fetch env's reset (measured: MuJoCo 3.3.7-3.11.0 work, 3.12.0,
3.17.0, 4.0.1 fail; the ``==`` comparisons in the same functions still work).

:func:`import_gymnasium_robotics` imports the package, registers its ids with gymnasium, and, only
when that check is broken on the installed MuJoCo, gives gymnasium-robotics' ``mujoco_utils``
module (nothing else) a view of ``mujoco`` whose ``mjtJoint`` members are the plain ints MuJoCo
stores in ``jnt_type`` (free 0, ball 1, slide 2, hinge 3). Every other attribute is MuJoCo's own.
"""

from __future__ import annotations

import types
from typing import Any

import numpy as np

_JOINT_TYPES = ("mjJNT_FREE", "mjJNT_BALL", "mjJNT_SLIDE", "mjJNT_HINGE")


class _MujocoWithIntJointTypes(types.ModuleType):
    """``mujoco`` as gymnasium-robotics' ``mujoco_utils`` sees it: ``mjtJoint`` members as ints."""

    def __init__(self, mujoco: types.ModuleType):
        super().__init__(mujoco.__name__)
        self._mujoco = mujoco
        self.mjtJoint = types.SimpleNamespace(**{n: int(getattr(mujoco.mjtJoint, n)) for n in _JOINT_TYPES})

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mujoco, name)


def joint_type_check_broken(mujoco: types.ModuleType) -> bool:
    """True when a numpy joint type is not found among ``mjtJoint`` members (MuJoCo >= 3.12)."""
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    return np.int32(int(hinge)) not in (hinge,)


def import_gymnasium_robotics() -> types.ModuleType:
    """``import gymnasium_robotics``, its ids registered, patched for the MuJoCo installed (above)."""
    import gymnasium as gym
    import gymnasium_robotics
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    gym.register_envs(gymnasium_robotics)
    if joint_type_check_broken(mujoco) and not isinstance(mujoco_utils.mujoco, _MujocoWithIntJointTypes):
        mujoco_utils.mujoco = _MujocoWithIntJointTypes(mujoco)
    return gymnasium_robotics
