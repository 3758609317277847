# lerobot-prefpi-demos --config_path=examples/configs/widowx_pixels_demos.yaml --root=<dir>
# The image job's demonstrations: the main job's (widowx_demos.yaml: one arc per carry peaking evenly between 6 and
# 14 cm, the cube and plate within 20% of their pose ranges, the cube on one side) with the two cameras a real
# WidowX 250 has (agentview, wrist) at 48 x 48 px, stored as images (decoded faster than videos on a CPU).
repo_id: local/widowx_height_pixels_demos
overwrite: true
num_episodes: 40
cameras: [agentview, wrist]
image_height: 48
image_width: 48
video: false
height:
  center: 0.10
  spread: 0.08
scene_randomization: 0.2
mirror_scene: false
carry_path: arc
