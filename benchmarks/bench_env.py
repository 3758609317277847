"""Throughput of the WidowX 250 MuJoCo env on this machine (CPU rendering, EGL/Mesa by default).

Measures, in one run:
  1. observations/s of ``env.step`` with both cameras at each image size (one process);
  2. physics only: raw ``mj_step`` calls/s, and ``env.step``/s with state observations
     (each env step is 0.1 s of simulated time = 50 physics steps);
  3. gymnasium ``AsyncVectorEnv`` scaling (total obs/s for 1, 2, ... worker processes).

    MUJOCO_GL=egl MENAGERIE_ROOT=../shared/menagerie .venv/bin/python benchmarks/bench_env.py
    .venv/bin/python benchmarks/bench_env.py --sizes 96 128 --steps 300 --vec-envs 1 2 --vec-size 128
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import lerobot_prefpi.envs  # noqa: E402,F401
from lerobot_prefpi.envs import WIDOWX_GYM_ID  # noqa: E402
from lerobot_prefpi.envs.widowx import constants as C  # noqa: E402


def _hold_action(n: int = 1) -> np.ndarray:
    """Home pose with a slow waist sweep, so the scene changes from frame to frame."""
    return np.tile(np.r_[np.array(C.HOME_QPOS), 1.0].astype(np.float32), (n, 1))


def bench_single(size: int, steps: int, obs_type: str = "pixels_agent_pos") -> float:
    """env.step/s in one process (2 cameras at ``size`` px, or state only)."""
    env = gym.make(WIDOWX_GYM_ID, obs_type=obs_type, observation_height=size, observation_width=size,
                   render_mode=None, max_episode_steps=10_000, terminate_on_success=False)
    env.reset(seed=0)
    a = _hold_action()[0]
    for _ in range(5):  # warm-up (GL context, caches)
        env.step(a)
    t = time.perf_counter()
    for k in range(steps):
        a[0] = 0.5 * np.sin(k / 20)
        env.step(a)
    rate = steps / (time.perf_counter() - t)
    env.close()
    return rate


def bench_mj_step(n: int) -> float:
    """Raw mujoco.mj_step calls/s on the scene model (arm moving, cube resting)."""
    import mujoco

    env = gym.make(WIDOWX_GYM_ID, obs_type="state", render_mode=None).unwrapped
    env.reset(seed=0)
    m, d = env.model, env.data
    d.ctrl[:6] = np.array(C.HOME_QPOS) + 0.3
    mujoco.mj_step(m, d, nstep=100)
    t = time.perf_counter()
    mujoco.mj_step(m, d, nstep=n)
    rate = n / (time.perf_counter() - t)
    env.close()
    return rate


def bench_vector(n_envs: int, size: int, steps: int) -> float:
    """Total obs/s of an AsyncVectorEnv (forkserver workers, as LeRobot uses)."""
    def make():

        return gym.make(WIDOWX_GYM_ID, obs_type="pixels_agent_pos", observation_height=size,
                        observation_width=size, render_mode=None, max_episode_steps=10_000,
                        terminate_on_success=False)

    vec = gym.vector.AsyncVectorEnv([make] * n_envs, context="forkserver")
    vec.reset(seed=list(range(n_envs)))
    a = _hold_action(n_envs)
    for _ in range(5):
        vec.step(a)
    t = time.perf_counter()
    for k in range(steps):
        a[:, 0] = 0.5 * np.sin(k / 20)
        vec.step(a)
    rate = n_envs * steps / (time.perf_counter() - t)
    vec.close()
    return rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[96, 128, 256], help="camera sizes [px]")
    p.add_argument("--steps", type=int, default=200, help="env steps per measurement")
    p.add_argument("--vec-envs", type=int, nargs="+", default=[1, 2], help="AsyncVectorEnv worker counts")
    p.add_argument("--vec-size", type=int, default=128, help="camera size [px] for the vector runs")
    args = p.parse_args()

    rows: list[tuple[str, str]] = []
    print(f"MUJOCO_GL={os.environ['MUJOCO_GL']}, {os.cpu_count()} CPU cores, {args.steps} steps each")
    for size in args.sizes:
        rows.append((f"env.step, 2 cameras {size}x{size} px", f"{bench_single(size, args.steps):8.1f} obs/s"))
        print(rows[-1])
    rows.append(("env.step, state only (50 substeps)", f"{bench_single(96, args.steps * 5, 'state'):8.1f} steps/s"))
    print(rows[-1])
    rows.append(("mujoco.mj_step (physics only, 2 ms)", f"{bench_mj_step(20_000):8.0f} steps/s"))
    print(rows[-1])
    base = None
    for n in args.vec_envs:
        rate = bench_vector(n, args.vec_size, args.steps)
        base = base or rate
        rows.append((f"AsyncVectorEnv x{n}, 2 cameras {args.vec_size} px", f"{rate:8.1f} obs/s ({rate / base:.2f}x)"))
        print(rows[-1])

    width = max(len(r[0]) for r in rows)
    print("\n| measurement" + " " * (width - 11) + " | rate |")
    print("|" + "-" * (width + 2) + "|------|")
    for name, value in rows:
        print(f"| {name:<{width}} | {value.strip()} |")


if __name__ == "__main__":
    main()
