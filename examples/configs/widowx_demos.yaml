# lerobot-prefpi-demos --config_path=examples/configs/widowx_demos.yaml --root=<dir>
# The main job's demonstrations: the scripted expert on the WidowX 250 sim, state observations, one arc per
# carry peaking evenly between 6 and 14 cm, the cube and plate within 20% of their pose ranges, the cube always
# starting on the same side.
repo_id: local/widowx_height_demos
overwrite: true
num_episodes: 40
cameras: []
height:
  center: 0.10
  spread: 0.08
scene_randomization: 0.2
mirror_scene: false
carry_path: arc
