"""`lerobot-prefpi-serve`: LeRobot's async-inference policy server, with ``prefpi`` checkpoints allowed.

A steered policy runs on a GPU machine while the robot client streams observations (LeRobot's
async inference). LeRobot's server only accepts the policy types in
``lerobot.async_inference.constants.SUPPORTED_POLICIES``; this entry point adds ``prefpi`` to that
list and runs LeRobot's own server (same flags, same gRPC protocol, same client):

    # on the GPU machine
    lerobot-prefpi-serve --host=0.0.0.0 --port=8080 --fps=10

    # on the robot's machine: LeRobot's own client, policy type prefpi
    python -m lerobot.async_inference.robot_client --server_address=gpu-box:8080 --policy_type=prefpi \\
        --pretrained_name_or_path=outputs/steer/iter_002/pretrained_model --robot.type=... --task="..."

The server loads the checkpoint with ``PrefPIPolicy.from_pretrained`` and its processors, so every
action chunk is sampled with the checkpoint's guidance (``policy.guidance`` in its config.json).
"""

from __future__ import annotations

import lerobot_prefpi  # noqa: F401  (registers the prefpi config type)


def allow_prefpi() -> None:
    """Add ``prefpi`` to LeRobot's list of servable policy types (the list object its server checks)."""
    from lerobot.async_inference import constants

    if "prefpi" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("prefpi")


def main() -> None:
    from lerobot.async_inference.policy_server import serve
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    allow_prefpi()
    serve()


if __name__ == "__main__":
    main()
