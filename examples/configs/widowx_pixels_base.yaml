# lerobot-train --config_path=examples/configs/widowx_pixels_base.yaml --dataset.root=<demos dir> --output_dir=<dir>
# The image job's base policy: LeRobot's diffusion policy with its vision encoder (a ResNet-18 trained from scratch,
# group norm, spatial softmax) on what a real WidowX 250 gives: the front camera (agentview) at 48 x 48 px and the
# joint state, one observation step (a ResNet-18 pass per image is most of a step's cost on a CPU). The demos'
# object poses (observation.environment_state) and their wrist camera are left out of its inputs. 16-step chunks of
# which 4 are executed, DDIM with 10 sampling steps, as the state job's base.
dataset:
  repo_id: local/widowx_height_pixels_demos
policy:
  type: diffusion
  device: cpu
  push_to_hub: false
  input_features:
    observation.state: {type: STATE, shape: [7]}
    observation.images.agentview: {type: VISUAL, shape: [3, 48, 48]}
  output_features:
    action: {type: ACTION, shape: [7]}
  horizon: 16
  n_action_steps: 4
  n_obs_steps: 1
  down_dims: [32, 64, 128]
  vision_backbone: resnet18
  pretrained_backbone_weights: null
  use_group_norm: true
  crop_shape: null
  spatial_softmax_num_keypoints: 32
  noise_scheduler_type: DDIM
  num_inference_steps: 10
  normalization_mapping: {VISUAL: MEAN_STD, STATE: MIN_MAX, ACTION: MIN_MAX}
  optimizer_lr: 0.001
  scheduler_warmup_steps: 200
batch_size: 32
steps: 4000
save_freq: 4000
log_freq: 500
num_workers: 2
