"""`lerobot-prefpi-sweep`: evaluate one PrefPI checkpoint at several guidance scales.

    lerobot-prefpi-sweep --policy.path=outputs/widowx_height/steer/iter_002/pretrained_model \
        --env.type=prefpi_widowx --env.obs_type=state --scales='[0,1,2,5,8]' --rollouts=20 \
        --metric=max_height_grasped --output_dir=outputs/sweep_height

Same seeds at every w; prints a table, writes sweep.json and sweep.png.
"""

import sys
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins

import lerobot_prefpi  # noqa: F401


@dataclass
class SweepConfig:
    policy: PreTrainedConfig | None = None  # --policy.path=<prefpi checkpoint>
    env: EnvConfig | None = None  # --env.type=prefpi_widowx, ...
    scales: list[float] = field(default_factory=lambda: [0.0, 1.0, 2.0, 5.0, 8.0])  # guidance scales w, e.g. '[0,1,5]'
    rollouts: int = 20  # rollouts per scale (the same env seeds at every w)
    n_envs: int = 4  # episodes rolled out in lockstep
    metric: str | None = None  # the episode metric to report; default: the target's (WidowX: max_height_grasped)
    seed: int = 5000  # env seed of rollout i: seed + i
    max_steps: int | None = None  # per-episode cap [control steps]; default: the env's
    output_dir: Path = Path("outputs/sweep")  # sweep.json, sweep.png and the rollouts per w
    device: str | None = None  # torch device (default: the checkpoint's)
    progress: bool = True  # progress bars

    def __post_init__(self):
        path = parser.get_path_arg("policy")
        if path:
            from lerobot_prefpi.policy.configuration_prefpi import read_config

            self.policy = read_config(path)
            self.policy.pretrained_path = Path(path)
        if self.policy is None or self.policy.pretrained_path is None:
            raise ValueError("give the checkpoint with --policy.path=<prefpi checkpoint dir>.")
        if self.env is None:
            raise ValueError("give the target with --env.type=... (e.g. prefpi_widowx).")
        if self.rollouts < 1 or self.n_envs < 1:
            raise ValueError(f"`rollouts` and `n_envs` must be >= 1, got {self.rollouts}, {self.n_envs}.")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


@parser.wrap()
def sweep(cfg: SweepConfig):
    from lerobot_prefpi.steering.sweep import guidance_sweep
    from lerobot_prefpi.steering.targets import closing_all, make_target

    with closing_all([make_target(cfg.env) for _ in range(cfg.n_envs)]) as targets:
        return guidance_sweep(cfg.policy.pretrained_path, targets, cfg.scales, cfg.rollouts, cfg.output_dir,
                              metric=cfg.metric or targets[0].default_metric, seed=cfg.seed, max_steps=cfg.max_steps,
                              device=cfg.device, progress=cfg.progress)


def main() -> None:
    from lerobot_prefpi.scripts import cli

    cli.init_quiet_logging()
    register_third_party_plugins()
    prog = "lerobot-prefpi-sweep"
    cli.check_choices(sys.argv[1:], {"env.type": lambda: EnvConfig.get_known_choices()}, prog)
    cli.check_policy_path(sys.argv[1:], prog)
    cli.run(sweep, prog)


if __name__ == "__main__":
    main()
