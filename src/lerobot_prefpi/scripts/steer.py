"""`lerobot-prefpi-steer`: steer a pretrained policy with rankings of its own rollouts (PrefPI).

Examples:

    # WidowX sim, scripted preference for higher transport, 3 iterations of 40 rollouts
    lerobot-prefpi-steer --policy.path=outputs/base/checkpoints/last/pretrained_model \
        --env.type=prefpi_widowx --env.obs_type=state \
        --preference.type=height --iterations=3 --rollouts=40 --output_dir=outputs/steer_height

    # faster completion preferred, fewer training steps, guidance w = 3
    lerobot-prefpi-steer --policy.path=... --env.type=prefpi_widowx --env.obs_type=state \
        --preference.type=time --train.steps=1000 --guidance.scale=3 --output_dir=outputs/steer_time

    # rankings produced elsewhere (one JSON per iteration), datasets pushed to the Hub
    lerobot-prefpi-steer --policy.path=... --env.type=prefpi_widowx \
        --preference.type=file --preference.path='rankings/iter_{iteration:03d}.json' --preference.wait_s=3600 \
        --dataset.repo_id=me/widowx_prefpi --dataset.push_to_hub=true --output_dir=outputs/steer_file

    # any gymnasium env, e.g. Gymnasium-Robotics Fetch (goal-dict observations)
    lerobot-prefpi-steer --policy.path=... --gym.id=FetchPickAndPlace-v4 --gym.package=gymnasium_robotics \
        --gym.obs_map='{"observation": "agent_pos", "desired_goal": "environment_state"}' \
        --preference.type=metric --preference.metric=return --output_dir=outputs/steer_fetch

    # continue a killed run where it stopped (never re-asks for a ranking)
    lerobot-prefpi-steer ... --output_dir=outputs/steer_height --resume=true
"""



import sys

from lerobot.configs import parser
from lerobot.utils.import_utils import register_third_party_plugins

import lerobot_prefpi  # noqa: F401  (registers prefpi, prefpi_widowx)
from lerobot_prefpi.scripts import cli
from lerobot_prefpi.steering.config import CONDITION_PATHS, METHODS, MIXES, SteerConfig

PROG = "lerobot-prefpi-steer"


def choices() -> dict:
    """Flags whose value must be one of a known set (checked before parsing: one line if not)."""
    from lerobot.envs.configs import EnvConfig
    from lerobot.robots.config import RobotConfig

    from lerobot_prefpi.policy.guidance import GuidanceConfig
    from lerobot_prefpi.steering.preferences import PreferenceConfig

    return {"env.type": lambda: EnvConfig.get_known_choices(), "robot.type": lambda: RobotConfig.get_known_choices(),
            "preference.type": lambda: PreferenceConfig.get_known_choices(),
            "guidance.type": lambda: GuidanceConfig.get_known_choices(), "method": lambda: METHODS,
            "mix": lambda: MIXES, "condition_path": lambda: CONDITION_PATHS}


@parser.wrap()
def steer(cfg: SteerConfig):
    from lerobot_prefpi.steering.loop import SteeringRun
    from lerobot_prefpi.steering.targets import closing_all, make_targets

    with closing_all(make_targets(cfg)) as targets:
        return SteeringRun(cfg, targets, cfg.preference.build()).run()


def main() -> None:
    cli.init_quiet_logging()
    register_third_party_plugins()
    cli.check_choices(sys.argv[1:], choices(), PROG)
    cli.check_policy_path(sys.argv[1:], PROG)
    cli.run(steer, PROG)


if __name__ == "__main__":
    main()
