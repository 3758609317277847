"""Does the Gymnasium-Robotics joint-type fix change any physics? Roll out Fetch envs with fixed
random actions and save the observations; run it under two MuJoCo versions and compare.

    # MuJoCo of the default install (4.x: the fix applies)
    MUJOCO_GL=egl .venv/bin/python experiments/fetch_mujoco_check.py --out /tmp/fetch_new.npz
    # MuJoCo 3.11 (no fix needed): an overlay venv that sees the project's packages, with only mujoco swapped
    python3.12 -m venv /tmp/v311 && echo "$(.venv/bin/python -c 'import site; print(site.getsitepackages()[0])')" \\
        > "$(/tmp/v311/bin/python -c 'import site; print(site.getsitepackages()[0])')/zz_project.pth"
    /tmp/v311/bin/python -m pip install --no-deps mujoco==3.11.0
    MUJOCO_GL=egl /tmp/v311/bin/python experiments/fetch_mujoco_check.py --out /tmp/fetch_old.npz
    .venv/bin/python experiments/fetch_mujoco_check.py --compare /tmp/fetch_new.npz /tmp/fetch_old.npz
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
ENVS = ("FetchPickAndPlace-v4", "FetchPush-v4", "FetchReach-v4", "FetchSlide-v4")


def roll(out: Path, episodes: int, steps: int) -> None:
    import gymnasium as gym
    import mujoco

    from lerobot_prefpi.envs.gym_robotics import import_gymnasium_robotics, joint_type_check_broken

    import_gymnasium_robotics()
    arrays = {}
    for env_id in ENVS:
        env = gym.make(env_id)
        rng = np.random.default_rng(0)
        for ep in range(episodes):
            obs, _ = env.reset(seed=ep)
            traj = [obs["observation"]]
            for _ in range(steps):
                obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
                traj.append(obs["observation"])
            arrays[f"{env_id}_{ep}"] = np.array(traj)
        env.close()
    np.savez(out, **arrays)
    print(f"MuJoCo {mujoco.__version__}, fix applied: {joint_type_check_broken(mujoco)}; wrote {out}")


def compare(a: Path, b: Path) -> None:
    x, y = np.load(a), np.load(b)
    for key in x.files:
        d = np.abs(x[key] - y[key])
        print(f"{key:26s} max |diff| {d.max() * 1000:.3f} mm (at the reset {d[0].max() * 1000:.3f} mm)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path)
    p.add_argument("--compare", type=Path, nargs=2)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--steps", type=int, default=50)
    args = p.parse_args()
    if args.compare:
        compare(*args.compare)
    else:
        roll(args.out, args.episodes, args.steps)


if __name__ == "__main__":
    main()
