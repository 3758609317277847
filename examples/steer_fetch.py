"""Steer a policy on Gymnasium-Robotics' FetchPickAndPlace through the generic gym route.

Fetch observations are goal dicts ({"observation", "achieved_goal", "desired_goal"}); the
observation mapping turns them into LeRobot's convention:

    --gym.obs_map='{"observation": "agent_pos", "desired_goal": "environment_state"}'

This example, end to end on a CPU:
  1. scripted-expert demonstrations (recorded through the same GymTarget + obs mapping the driver
     uses, written as a LeRobot v3 dataset);
  2. a small base diffusion policy with `lerobot-train`;
  3. `lerobot-prefpi-steer --gym.id=FetchPickAndPlace-v4 ...` with a scripted scorer: the episode
     return (Fetch's sparse reward is -1 per step away from the goal, so higher return = the
     object reaches the goal sooner).

    bash scripts/setup.sh            # the default install has gymnasium-robotics
    MUJOCO_GL=egl .venv/bin/python examples/steer_fetch.py --out outputs/fetch [--demos 60 --base-steps 2000]
    # tiny, to see it run (~2 min on 2 CPU cores):
    MUJOCO_GL=egl .venv/bin/python examples/steer_fetch.py --out outputs/fetch_tiny --demos 20 --base-steps 200 \
        --iterations 1 --rollouts 10 --ft-steps 30

Re-running skips the stages that finished (demos, base); a killed steering run resumes.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

GYM_ID = "FetchPickAndPlace-v4"
OBS_MAP = '{"observation": "agent_pos", "desired_goal": "environment_state"}'
TASK = "Pick up the block and move it to the target."


class FetchExpert:
    """Scripted pick-and-place for Fetch on the *mapped* observation (agent_pos = Fetch's 25-D
    observation: grip xyz [0:3], object xyz [3:6]; environment_state = goal xyz)."""

    def __init__(self, noise: float = 0.0, seed: int = 0):
        self.noise, self.rng = noise, np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.phase: dict[int, int] = {}
        self.closing: dict[int, int] = {}

    def __call__(self, batch: dict) -> np.ndarray:
        obs, goal = batch["agent_pos"], batch["environment_state"]
        actions = np.zeros((obs.shape[0], 4), np.float32)
        for j in range(obs.shape[0]):
            grip, obj = obs[j, 0:3], obs[j, 3:6]
            phase = self.phase.get(j, 0)
            if phase == 0:  # above the object, open
                target, g = obj + [0, 0, 0.05], 1.0
                if np.linalg.norm(grip - target) < 0.01:
                    phase = 1
            if phase == 1:  # down to it
                target, g = obj + [0, 0, -0.005], 1.0
                if np.linalg.norm(grip - obj) < 0.01:
                    phase, self.closing[j] = 2, 0
            if phase == 2:  # close
                target, g = obj, -1.0
                self.closing[j] = self.closing.get(j, 0) + 1
                if self.closing[j] >= 4:
                    phase = 3
            if phase == 3:  # carry to the goal
                target, g = goal[j], -1.0
            self.phase[j] = phase
            delta = np.clip(10.0 * (target - grip) + self.noise * self.rng.normal(size=3), -1, 1)
            actions[j] = [*delta, g]
        return actions


def make_targets(n: int):
    """The same targets the driver builds from the --gym.* flags below."""
    import json

    from lerobot_prefpi.steering.config import GymTargetConfig
    from lerobot_prefpi.steering.targets import make_gym_targets

    return make_gym_targets(GymTargetConfig(id=GYM_ID, package="gymnasium_robotics", obs_map=json.loads(OBS_MAP),
                                            task=TASK, fps=25), n)


def record_demos(out: Path, n: int) -> Path:
    from lerobot_prefpi.steering.datasets import write_iteration_dataset
    from lerobot_prefpi.steering.rollout import rollout_episodes

    targets = make_targets(5)
    expert = FetchExpert(noise=0.3)
    recs = rollout_episodes(targets, expert, n, out / "demo_rollouts", seed=0, max_steps=50, reset_act=expert.reset,
                            desc="expert demos")
    ok = [r for r in recs if r.success]
    print(f"expert: {len(ok)}/{len(recs)} successful; keeping the successful ones")
    for i, r in enumerate(ok):
        r.episode = i
    root = out / "demos"
    write_iteration_dataset(ok, root, repo_id="local/fetch_demos", task=TASK, fps=25,
                            rows={r.episode: {"seed": r.seed} for r in ok})
    return root


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs/fetch"))
    p.add_argument("--demos", type=int, default=60)
    p.add_argument("--base-steps", type=int, default=2000)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--rollouts", type=int, default=30)
    p.add_argument("--ft-steps", type=int, default=300)
    args = p.parse_args()
    bin_dir = Path(sys.executable).parent
    demos = args.out / "demos"
    if not (demos / "meta" / "info.json").is_file():
        record_demos(args.out, args.demos)
    base = args.out / "base" / "checkpoints" / "last" / "pretrained_model"
    if not (base / "model.safetensors").is_file():
        subprocess.run([str(bin_dir / "lerobot-train"), "--policy.type=diffusion", "--policy.device=cpu",
                        "--policy.push_to_hub=false", "--dataset.repo_id=local/fetch_demos",
                        f"--dataset.root={demos}", "--policy.horizon=16", "--policy.n_action_steps=8",
                        "--policy.n_obs_steps=2", "--policy.down_dims=[64,128,256]",
                        "--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=10",
                        "--batch_size=64", f"--steps={args.base_steps}", f"--save_freq={args.base_steps}",
                        "--num_workers=0", f"--output_dir={args.out / 'base'}"], check=True)
    steer = args.out / "steer"
    subprocess.run([str(bin_dir / "lerobot-prefpi-steer"), f"--policy.path={base}", f"--gym.id={GYM_ID}",
                    "--gym.package=gymnasium_robotics", f"--gym.obs_map={OBS_MAP}", f"--gym.task={TASK}",
                    "--gym.fps=25", "--preference.type=metric", "--preference.metric=return",
                    f"--iterations={args.iterations}", f"--rollouts={args.rollouts}", "--n_envs=5",
                    f"--train.steps={args.ft_steps}", "--train.batch_size=64", f"--output_dir={steer}",
                    f"--resume={str((steer / 'state.json').is_file()).lower()}"], check=True)


if __name__ == "__main__":
    main()
