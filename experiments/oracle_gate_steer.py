"""A steering run whose every rollout is guided through `guidance_variants.py`'s diagnostic gate.

A diagnostic, not a product option: the gate reads the WidowX sim's own state (the observed gripper
opening, the cube's pose, the plate's), which a real robot does not observe. It asks whether the
carry height compounds over iterations when each iteration's rollouts are guided hard only where the
preference lives, so that they keep the grasp and the place (docs/experiments.md, 2026-12-19: one
fine-tune's policy, guided, tops out 1-1.5 cm above its D+'s highest carry).
The gripper part alone (``--gate-gripper-below`` without the others) became a driver option,
``lerobot-prefpi-steer --guidance_gate_below=0.9`` (the policy's state gate), removed since with the other
hand-set regions for the learned guidance weights (``--weights.learned``); it is at commit bcb55e7.

    .venv/bin/python experiments/oracle_gate_steer.py --gate-gripper-below 0.9 --gate-cube-above 0.06 \\
        --gate-plate-beyond 0.10 --guided-dims 1,2,3,4,5 -- \\
        --policy.path=outputs/widowx_height/base/checkpoints/last/pretrained_model --env.type=prefpi_widowx ...

With ``--place-branch cond|uncond`` (and ``--gate-gripper-below``, ``--gate-plate-beyond``) the policy keeps
its own guidance everywhere except for the place: while the fingers are closed and the cube is within
``--gate-plate-beyond`` of the plate, that branch alone. With ``uncond`` this was the driver's near zone at
commit bcb55e7, ``--guidance_near_within=0.10 '--guidance_near_dims=[0,1,7,8]' --guidance.gate_off_scale=0``
(the same rollouts at evaluation: docs/experiments.md, 2026-12-20, the near zone).

Everything after ``--`` goes to ``lerobot-prefpi-steer`` unchanged (resumable with its
``--resume=true``); the patch applies to every rollout of the run (the final evaluation and
``--eval_base`` included; pi_0's two branches are equal, so its rollouts do not change) and to
none of the fine-tunes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from guidance_variants import add_gate_arguments, patch_sampling, widowx_process_env  # noqa: E402


def main() -> None:
    argv = sys.argv[1:]
    if "--" not in argv and {"-h", "--help"} & set(argv):
        argv = [*argv, "--"]  # the gate options' help
    if "--" not in argv:
        sys.exit("usage: oracle_gate_steer.py [gate options] -- [lerobot-prefpi-steer options]")
    split = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_gate_arguments(p)
    args = p.parse_args(argv[:split])
    if args.place_branch is not None and args.gate_plate_beyond is None:
        sys.exit("oracle_gate_steer.py: --place-branch goes with --gate-plate-beyond "
                 "(the place: the cube within that distance of the plate)")
    if args.gate_gripper_below is None:
        sys.exit("oracle_gate_steer.py: --gate-gripper-below is required "
                 "(the gate is: fingers closed, then the other --gate-* flags)")
    widowx_process_env()
    print("oracle gate:", patch_sampling(None, args.guided_dims, args.gate_gripper_below, None, args.gate_cube_above,
                                         args.gate_plate_beyond, args.place_branch), flush=True)
    from lerobot_prefpi.scripts.steer import main as steer_main

    sys.argv = ["lerobot-prefpi-steer", *argv[split + 1:]]
    steer_main()


if __name__ == "__main__":
    main()
