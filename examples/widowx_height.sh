#!/usr/bin/env bash
# The bundled default main job, end to end on a CPU (no Hub; datasets stay local):
#   1. scripted-expert demonstrations on the WidowX 250 sim (transport heights spread around 10 cm)
#   2. a small base diffusion policy trained on them with LeRobot's own `lerobot-train`
#   3. PrefPI iterations steering the transport height upward with the scripted height scorer,
#      then rollouts of the final policy, and of the base policy on the same env seeds
#   4. summary table + plots (outputs/widowx_height/steer/{learning_curve,trajectories}.png) and the
#      time each stage took
# Re-running skips the stages that already finished; a killed steering run resumes.
# Sizes can be overridden from the environment, e.g. BASE_STEPS=6000 ITERATIONS=5 bash examples/widowx_height.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
OUT="${OUT:-outputs/widowx_height}"
DEMOS="${DEMOS:-40}"
BASE_STEPS="${BASE_STEPS:-4000}"
ITERATIONS="${ITERATIONS:-4}"
ROLLOUTS="${ROLLOUTS:-30}"
FT_STEPS="${FT_STEPS:-300}"
GUIDANCE="${GUIDANCE:-20}"   # w, guided only while carrying (docs/benchmarks.md, issue 13, tenth and thirteenth sessions)
STOP="${STOP:-0.85}"   # ... and only over the first 85% of the denoising steps (later: the preferred branch alone)
JOIN_HOLD="${JOIN_HOLD:-4}"   # each new action chunk's first 4 entries held to the previous chunk's plan (twelfth session)
UNCOND_WINDOW="${UNCOND_WINDOW:-1}"   # the unconditional branch on the last policy's successful rollouts (thirteenth session)
NEAR="${NEAR:-0.15}"   # no guidance while the cube is within this of the plate [m]: the place is the pinned branch's
SCENE="${SCENE:-0.2}"   # cube/plate pose randomisation (1 = full workspace); small suits a CPU-sized demo set
# and the cube always starts on the same side (--mirror_scene=false).
export MENAGERIE_ROOT="${MENAGERIE_ROOT:-$(cd .. && pwd)/shared/menagerie}"
[ -d "$MENAGERIE_ROOT/trossen_wx250s" ] || unset MENAGERIE_ROOT   # then mujoco_menagerie downloads it once
export MUJOCO_GL="${MUJOCO_GL:-egl}" WANDB_MODE=disabled HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}"
BIN=.venv/bin
step() { printf '\n\033[1m== %s\033[0m\n' "$*"; }
declare -a STAGES=()
timed() {  # timed NAME CMD...: run CMD, remember how long it took
  local name=$1; shift; local t0=$SECONDS
  "$@"
  STAGES+=("$(printf '%-60s %6d s' "$name" $((SECONDS - t0)))")
}
# lerobot-train's output without its ~140-line config dump (kept, with everything else, in the log
# file given as $1); progress bars pass through as they are drawn
without_config_dump() {
  tee "$1" | perl -e '$| = 1; my ($buf, $skip) = ("", 0);
    while (sysread(STDIN, my $chunk, 4096)) { $buf .= $chunk;
      while ($buf =~ s/^([^\r\n]*[\r\n])//) { my $l = $1;
        $skip = 1 if $l =~ /_train\.py:\d+ \{/;
        if ($skip) { $skip = 0 if $l =~ /\}\}\s*$/; next }
        print $l } }
    print $buf;'
}

step "1/3 scripted demonstrations: $DEMOS episodes, state observations, arcs peaking at 6-14 cm, scene randomisation $SCENE -> $OUT/demos"
demos() {
  if [ -f "$OUT/demos/meta/info.json" ]; then echo "already there"; return; fi
  $BIN/lerobot-prefpi-demos --repo_id=local/widowx_height_demos --root="$OUT/demos" --overwrite=true \
    --num_episodes="$DEMOS" --cameras='[]' --height.center=0.10 --height.spread=0.08 \
    --scene_randomization="$SCENE" --mirror_scene=false --carry_path=arc
}
timed "1 demonstrations ($DEMOS episodes)" demos

step "2/3 base diffusion policy with lerobot-train: $BASE_STEPS steps -> $OUT/base"
BASE="$OUT/base/checkpoints/last/pretrained_model"
base() {
  if [ -f "$BASE/model.safetensors" ]; then echo "already there"; return; fi
  rm -rf "$OUT/base"
  # A 1.1 M-parameter UNet (down_dims 32/64/128) at batch 64: LeRobot's data loading costs as much as
  # the model step on two cores, so two loader workers feed one single-threaded training process
  # (benchmarks/base_learning_curve.py; docs/benchmarks.md "The main job"). When the loader's
  # workers are torn down at exit, Python's resource_tracker can warn about a semaphore they held
  # ("leaked semaphore objects"): harmless, and only that warning is silenced.
  PYTHONWARNINGS="${PYTHONWARNINGS:+$PYTHONWARNINGS,}ignore:resource_tracker:UserWarning" \
  OMP_NUM_THREADS=1 $BIN/lerobot-train --policy.type=diffusion --policy.device=cpu --policy.push_to_hub=false \
    --dataset.repo_id=local/widowx_height_demos --dataset.root="$OUT/demos" \
    --policy.horizon=16 --policy.n_action_steps=4 --policy.n_obs_steps=2 '--policy.down_dims=[32,64,128]' \
    --policy.noise_scheduler_type=DDIM --policy.num_inference_steps=10 \
    '--policy.normalization_mapping={"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ACTION": "MIN_MAX", "ENV": "MIN_MAX"}' \
    --policy.optimizer_lr=1e-3 --policy.scheduler_warmup_steps=200 \
    --batch_size=64 --steps="$BASE_STEPS" --save_freq="$BASE_STEPS" --log_freq=1000 --num_workers=2 \
    --output_dir="$OUT/base" 2>&1 | without_config_dump "$OUT/base_train.log"
  echo "lerobot-train's full log (its configuration included): $OUT/base_train.log"
}
timed "2 base policy (lerobot-train, $BASE_STEPS steps)" base

step "3/3 PrefPI: $ITERATIONS iterations x $ROLLOUTS rollouts, preference = higher transport, w = $GUIDANCE on the arm while carrying (fingers closed, cube > $NEAR m from the plate) over the first $STOP of the denoising steps (the later ones: the preferred branch alone; outside the carry, and for the gripper command, the unconditional branch), each action chunk starting on the previous one's plan (its first $JOIN_HOLD entries held), the unconditional branch trained on the last $UNCOND_WINDOW iteration(s)' successful rollouts and the preferred one on D+, both held near the base in the approach and the place (EMA 0.995, reference penalty 10 on the unconditional branch, 1 on the preferred, on the frames with the gripper open and the second before it opens), then $ROLLOUTS rollouts of the final policy and $ROLLOUTS of the base on the same scenes -> $OUT/steer"
steer() {
  local resume=false; [ -f "$OUT/steer/state.json" ] && resume=true
  $BIN/lerobot-prefpi-steer --policy.path="$BASE" --env.type=prefpi_widowx --env.obs_type=state \
    --env.scene_randomization="$SCENE" --env.mirror_scene=false \
    --preference.type=height --iterations="$ITERATIONS" --rollouts="$ROLLOUTS" --n_envs=6 \
    --train.steps="$FT_STEPS" --train.batch_size=64 --train.lr=3e-5 --guidance.scale="$GUIDANCE" --guidance.stop="$STOP" \
    --guidance.join_hold="$JOIN_HOLD" \
    --guidance_gate_below=0.9 --guidance_near_within="$NEAR" '--guidance_near_dims=[0,1,7,8]' --guidance.gate_off_scale=0 \
    '--guidance.unguided_dims=[6]' \
    --uncond_window="$UNCOND_WINDOW" --train.ema_decay=0.995 --train.reference_weight=10 --train.reference_cond_weight=1 \
    --train.reference_state_above=0.9 --train.reference_hold_before_s=1.0 \
    --eval_rollouts="$ROLLOUTS" --eval_base=true \
    --output_dir="$OUT/steer" --resume=$resume
}
timed "3 PrefPI ($ITERATIONS x $ROLLOUTS rollouts + fine-tunes, $ROLLOUTS final, $ROLLOUTS base)" steer

echo; echo "plots: $OUT/steer/learning_curve.png $OUT/steer/trajectories.png; per-iteration data: $OUT/steer/iter_*/"
echo; echo "time per stage (this run; a stage found finished counts ~0):"
printf '  %s\n' "${STAGES[@]}"
echo "  $(printf '%-60s %6d s' 'total' "$SECONDS")"
