# lerobot-prefpi-train --config_path=examples/configs/widowx_base.yaml --dataset.root=<demos dir> --output_dir=<dir>
# (or LeRobot's own lerobot-train with the same flags)
# The main job's base policy: LeRobot's diffusion policy, a 1.1 M-parameter UNet (down_dims 32/64/128) on the
# state observations, 16-step chunks of which 4 are executed, DDIM with 10 sampling steps, MIN_MAX
# normalisation (the env state's cube quaternion widened to [-1, 1] by lerobot-prefpi-demos), 4000 steps at
# batch 64 on the CPU.
dataset:
  repo_id: local/widowx_height_demos
policy:
  type: diffusion
  device: cpu
  push_to_hub: false
  horizon: 16
  n_action_steps: 4
  n_obs_steps: 2
  down_dims: [32, 64, 128]
  noise_scheduler_type: DDIM
  num_inference_steps: 10
  normalization_mapping: {VISUAL: MEAN_STD, STATE: MIN_MAX, ACTION: MIN_MAX, ENV: MIN_MAX}
  optimizer_lr: 0.001
  scheduler_warmup_steps: 200
batch_size: 64
steps: 4000
save_freq: 4000
log_freq: 1000
# 0: the main job trains with lerobot-prefpi-train, which serves these state-only demos from memory (loader workers
# gain nothing there); with plain lerobot-train, --num_workers=2 (benchmarks/bench_base_train.py)
num_workers: 0
