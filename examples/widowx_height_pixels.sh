#!/usr/bin/env bash
# The main job on what a real WidowX 250 gives: demos with the cameras (examples/configs/widowx_pixels_demos.yaml), a
# base diffusion policy with LeRobot's vision encoder on the front camera and the joints, no object pose
# (widowx_pixels_base.yaml), then the same steering recipe as the state job (widowx_steer.yaml) on the image env.
# The same stages, sizes (DEMOS=, BASE_STEPS=, ...) and resume as examples/widowx_height.sh; outputs in
# outputs/widowx_height_pixels.
VARIANT=pixels exec bash "$(dirname "${BASH_SOURCE[0]}")/widowx_height.sh" "$@"
