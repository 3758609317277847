#!/usr/bin/env bash
# The bundled default main job, end to end on a CPU (no Hub; datasets stay local). Each stage is one LeRobot-style
# command reading its recipe from examples/configs/ (any setting can be overridden there flag by flag, as usual):
#   1. scripted-expert demonstrations on the WidowX 250 sim            examples/configs/widowx_demos.yaml
#   2. a small base diffusion policy trained by LeRobot's trainer         examples/configs/widowx_base.yaml
#      (lerobot-prefpi-train: lerobot-train with the state-only demos served from memory)
#   3. PrefPI steering the carry upward with the scripted height scorer, then the final policy and the base rolled
#      out on the same scenes; a summary table and plots                 examples/configs/widowx_steer.yaml
# Re-running skips the stages that already finished; a killed steering run resumes.
# Sizes from the environment, e.g. DEMOS=20 BASE_STEPS=2000 ITERATIONS=2 ROLLOUTS=10 FT_STEPS=100 bash examples/widowx_height.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# VARIANT=pixels (examples/widowx_height_pixels.sh): what a real arm gives, a camera and the joints, no object pose
VARIANT="${VARIANT:-state}"
CONFIGS=examples/configs
case $VARIANT in
  state) RECIPE=widowx; ENV_FLAGS=(); OUT="${OUT:-outputs/widowx_height}" ;;
  pixels) RECIPE=widowx_pixels; OUT="${OUT:-outputs/widowx_height_pixels}"
    ENV_FLAGS=(--env.obs_type=pixels_agent_pos --env.observation_height=48 --env.observation_width=48) ;;
  *) echo "widowx_height.sh: VARIANT is '$VARIANT'; expected state or pixels" >&2; exit 2 ;;
esac
export MENAGERIE_ROOT="${MENAGERIE_ROOT:-$(cd .. && pwd)/shared/menagerie}"
[ -d "$MENAGERIE_ROOT/trossen_wx250s" ] || unset MENAGERIE_ROOT   # then mujoco_menagerie downloads it once
export MUJOCO_GL="${MUJOCO_GL:-egl}" WANDB_MODE=disabled HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}"
BIN=.venv/bin
BASE="$OUT/base/checkpoints/last/pretrained_model"
sizes() {  # sizes VAR=--flag ...: the flags of the size variables that are set
  for pair in "$@"; do local var=${pair%%=*} flag=${pair#*=}; [ -n "${!var:-}" ] && echo "$flag=${!var}"; done; true
}
step() { printf '\n\033[1m== %s\033[0m\n' "$*"; }
declare -a STAGES=()
timed() {  # timed NAME CMD...: run CMD, remember how long it took
  local name=$1; shift; local t0=$SECONDS
  "$@"
  STAGES+=("$(printf '%-40s %6d s' "$name" $((SECONDS - t0)))")
}
# the trainer's output without its ~140-line config dump (kept, with everything else, in the log file $1)
without_config_dump() {
  tee "$1" | perl -e '$| = 1; my ($buf, $skip) = ("", 0);
    while (sysread(STDIN, my $chunk, 4096)) { $buf .= $chunk;
      while ($buf =~ s/^([^\r\n]*[\r\n])//) { my $l = $1;
        $skip = 1 if $l =~ /_train\.py:\d+ \{/;
        if ($skip) { $skip = 0 if $l =~ /\}\}\s*$/; next }
        print $l } }
    print $buf;'
}

demos() {
  if [ -f "$OUT/demos/meta/info.json" ]; then echo "already there"; return; fi
  # shellcheck disable=SC2046
  $BIN/lerobot-prefpi-demos --config_path=$CONFIGS/${RECIPE}_demos.yaml --root="$OUT/demos" $(sizes DEMOS=--num_episodes)
}
base() {
  if [ -f "$BASE/model.safetensors" ]; then echo "already there"; return; fi
  rm -rf "$OUT/base"
  # lerobot-prefpi-train is LeRobot's lerobot-train (same flags, checkpoints, logs) reading the state-only demos
  # once into memory: LeRobot's per-item reads cost more than the 1.1 M-parameter UNet's step on two cores. With
  # loader workers (--num_workers), Python's resource_tracker can warn about a semaphore they held when they are
  # torn down at exit ("leaked semaphore objects"): harmless, and only that warning is silenced.
  # shellcheck disable=SC2046
  PYTHONWARNINGS="${PYTHONWARNINGS:+$PYTHONWARNINGS,}ignore:resource_tracker:UserWarning" \
    $BIN/lerobot-prefpi-train --config_path=$CONFIGS/${RECIPE}_base.yaml --dataset.root="$OUT/demos" --output_dir="$OUT/base" \
    $(sizes BASE_STEPS=--steps BASE_STEPS=--save_freq) 2>&1 | without_config_dump "$OUT/base_train.log"
  echo "the trainer's full log (its configuration included): $OUT/base_train.log"
}
steer() {
  local resume=false; [ -f "$OUT/steer/state.json" ] && resume=true
  # shellcheck disable=SC2046
  $BIN/lerobot-prefpi-steer --config_path=$CONFIGS/widowx_steer.yaml --policy.path="$BASE" --output_dir="$OUT/steer" \
    "${ENV_FLAGS[@]}" --resume=$resume $(sizes ITERATIONS=--iterations ROLLOUTS=--rollouts ROLLOUTS=--eval_rollouts FT_STEPS=--train.steps)
}

step "1/3 scripted demonstrations ($CONFIGS/${RECIPE}_demos.yaml) -> $OUT/demos"
timed "1 demonstrations" demos
step "2/3 base diffusion policy with lerobot-prefpi-train ($CONFIGS/${RECIPE}_base.yaml) -> $OUT/base"
timed "2 base policy (lerobot-prefpi-train)" base
step "3/3 PrefPI, higher carries preferred ($CONFIGS/widowx_steer.yaml) -> $OUT/steer"
timed "3 PrefPI steering" steer

echo; echo "plots: $OUT/steer/learning_curve.png $OUT/steer/trajectories.png; per-iteration data: $OUT/steer/iter_*/"
echo; echo "time per stage (this run; a stage found finished counts ~0):"
printf '  %s\n' "${STAGES[@]}"
echo "  $(printf '%-40s %6d s' 'total' "$SECONDS")"
