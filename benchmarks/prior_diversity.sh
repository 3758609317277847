#!/usr/bin/env bash
# The prior-diversity ablation: how far PrefPI gets from bases trained on demos with a narrower or wider spread of
# carry heights. For each SPREAD: the main job's demos with --height.spread=SPREAD, a base from
# examples/configs/widowx_base.yaml (train seed BASE_SEED), then PrefPI with the recipe on the evaluation seeds
# (benchmarks/steer_widowx.py); then one table, a line per spread. Every stage is skipped when its output exists (a
# killed run resumes).
#   bash benchmarks/prior_diversity.sh                                 # spreads 0.04 0.08 0.12, seed 0, 4 x 30
#   SPREADS="0.04 0.12" SEEDS="0 1 2" bash benchmarks/prior_diversity.sh
# Sizes from the environment: DEMOS=, BASE_STEPS=, ITERATIONS=, ROLLOUTS=.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
OUT="${OUT:-outputs/prior_diversity}"
SPREADS="${SPREADS:-0.04 0.08 0.12}"
SEEDS="${SEEDS:-0}"
BASE_SEED="${BASE_SEED:-2}"
ITERATIONS="${ITERATIONS:-4}"
ROLLOUTS="${ROLLOUTS:-30}"
export MENAGERIE_ROOT="${MENAGERIE_ROOT:-$(cd .. && pwd)/shared/menagerie}"
[ -d "$MENAGERIE_ROOT/trossen_wx250s" ] || unset MENAGERIE_ROOT
export MUJOCO_GL="${MUJOCO_GL:-egl}" WANDB_MODE=disabled HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}"
BIN=.venv/bin
for spread in $SPREADS; do
  dir="$OUT/spread_$spread"
  mkdir -p "$dir"
  trap 'echo "prior_diversity: spread $spread failed; its logs: $dir/*.log" >&2' ERR
  [ -f "$dir/demos/meta/info.json" ] || $BIN/lerobot-prefpi-demos --config_path=examples/configs/widowx_demos.yaml \
    --root="$dir/demos" --height.spread="$spread" ${DEMOS:+--num_episodes=$DEMOS} > "$dir/demos.log" 2>&1
  base="$dir/base/checkpoints/last/pretrained_model"
  if [ ! -f "$base/model.safetensors" ]; then
    rm -rf "$dir/base"
    $BIN/lerobot-prefpi-train --config_path=examples/configs/widowx_base.yaml --dataset.root="$dir/demos" \
      --output_dir="$dir/base" --seed="$BASE_SEED" ${BASE_STEPS:+--steps=$BASE_STEPS --save_freq=$BASE_STEPS} \
      > "$dir/base.log" 2>&1
  fi
  # shellcheck disable=SC2086
  $BIN/python benchmarks/steer_widowx.py --recipe examples/configs/widowx_steer.yaml --seed-set evaluation \
    --iterations "$ITERATIONS" --rollouts "$ROLLOUTS" --out "$dir/steer" --methods prefpi --seeds $SEEDS \
    --policy "$base" --demos "$dir/demos" > "$dir/steer.log" 2>&1
  echo "prior_diversity: spread $spread done ($dir)"
done
echo; echo "== PrefPI from each prior: height spread of the demos -> the final policy against its base, same scenes =="
$BIN/python - "$OUT" $SPREADS <<'PY'
import json, sys
from pathlib import Path
out, spreads = Path(sys.argv[1]), sys.argv[2:]
print(f"{'spread':>7} {'base success':>12} {'base carry':>11} {'final success':>13} {'final carry':>12} {'ratio':>7}")
for spread in spreads:
    for summary in sorted((out / f"spread_{spread}" / "steer").glob("*/headline.json")):
        s = json.loads(summary.read_text())["prefpi"]
        base, final = s["base_same_scenes_mean"], s["metric_mean"][-1]
        print(f"{spread:>7} {100 * s['base_same_scenes_success']:>11.0f}% {100 * base:>9.1f} cm "
              f"{100 * s['success'][-1]:>12.0f}% {100 * final:>9.1f} cm {s['ratio_same_scenes']:>6.2f}x")
PY
