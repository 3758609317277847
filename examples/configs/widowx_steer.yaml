# lerobot-prefpi-steer --config_path=examples/configs/widowx_steer.yaml --policy.path=<base> --output_dir=<dir>
# The steering recipe of the main job and of benchmarks/headline.sh (every method; the baselines override
# --method and leave the guidance weights off). No setting in it names a task phase, an observation or action
# index, or a distance: where to guide is learned from each iteration's ranked rollouts (--weights.learned).
env:
  type: prefpi_widowx
  obs_type: state
  scene_randomization: 0.2
  mirror_scene: false
preference:
  type: height
iterations: 4
rollouts: 30
n_envs: 6
eval_rollouts: 30
eval_base: true
# the deployed guidance: w = 20 over the first 85% of the denoising steps, per state and action dimension
# w(s, d) = 1 + (w - 1) m(s, d) with m learned from the rankings
guidance:
  type: cfg
  scale: 20
  stop: 0.85
# each chunk starts on the previous one's plan: its first 4 entries held to it
sampler:
  join_hold: 4
weights:
  learned: true
# the unconditional branch on the last policy's successful rollouts, the preferred one on the last ranking's
# D+ (a buffer of one iteration's selection): the two differ by that ranking alone, not by older policies
uncond_window: 1
buffer_size: 12
# the fine-tune per iteration; both branches held to pi_0 (DPOK's penalty) on the frames the learned weights
# leave unguided (each frame by 1 - max_d m); EMA weights deployed
train:
  steps: 300
  batch_size: 64
  lr: 3.0e-5
  ema_decay: 0.995
  reference_weight: 10
  reference_learned: true
