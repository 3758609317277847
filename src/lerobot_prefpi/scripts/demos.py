"""Record scripted-expert demonstrations of the WidowX 250 cube pick-and-place task (sim).

Writes a LeRobot v3 dataset that ``lerobot-train`` trains on directly. Behaviour priors are spread
evenly over ``[center - spread/2, center + spread/2]`` across the episodes; failed expert episodes
are left out (retried with the next seed) and counted.

Examples:

    # 50 episodes, two 96 px cameras as videos, transport heights evenly in [7, 13] cm
    lerobot-prefpi-demos --repo_id=local/widowx_demos --root=outputs/demos/widowx \\
        --num_episodes=50 --height.center=0.10 --height.spread=0.06

    # state only, faster and slower carries, small joint noise, PNG images instead of videos
    lerobot-prefpi-demos --repo_id=local/widowx_state --root=outputs/demos/state --cameras='[]' \\
        --speed.center=0.15 --speed.spread=0.1 --joint_noise=0.005

    # then train a LeRobot diffusion policy on it
    lerobot-train --policy.type=diffusion --dataset.repo_id=local/widowx_demos \\
        --dataset.root=outputs/demos/widowx --policy.push_to_hub=false

From Python: ``from lerobot_prefpi.scripts.demos import DemosConfig, record_demos``.
"""


from lerobot.configs import parser

from lerobot_prefpi.envs.widowx.demos import DemosConfig, DemosResult, Spread, record_demos

__all__ = ["DemosConfig", "DemosResult", "Spread", "record_demos", "main"]


@parser.wrap()
def demos_main(cfg: DemosConfig) -> DemosResult:
    result = record_demos(cfg)
    print(
        f"saved {result.num_saved} episodes to {result.root} "
        f"({result.num_failed} failed expert episodes discarded; seeds {result.seeds[0]}..{result.seeds[-1]})"
    )
    return result


def main() -> None:
    from lerobot_prefpi.scripts import cli

    cli.init_quiet_logging()
    cli.run(demos_main, "lerobot-prefpi-demos")


if __name__ == "__main__":
    main()
