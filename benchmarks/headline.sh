#!/usr/bin/env bash
# The headline in one command: PrefPI, IFBC, DPO, DSRL and FDPP from the main job's base policy, every run reading the one
# steering recipe (examples/configs/widowx_steer.yaml; the baselines with their --method and no guidance weights),
# on the evaluation seeds by default. K iterations x N rollouts ranked by a scripted scorer, the final policies
# rolled out N more times, the base on the same scenes. Parts (each preference the recipe must serve):
#   up     higher carries preferred (height): prefpi, ifbc, dpo, dsrl, fdpp
#   lower  lower carries preferred (the inverted control): prefpi
#   time   faster completion preferred: prefpi, ifbc, dpo, dsrl, fdpp
#   left   farther left (direction: the signed lateral displacement, goal a 4 cm shift): prefpi
#   right  farther right (direction, lower=true): prefpi
# Every (part, method, seed) is its own resumable run of benchmarks/steer_widowx.py under $OUT (a killed run resumes,
# a finished one is skipped), JOBS of them side by side (one thread each); then each part's table and goal check,
# also written to $OUT/table_<part>.txt.
#   bash examples/widowx_height.sh                # the base policy, once
#   JOBS=2 bash benchmarks/headline.sh            # every part, three seeds, 4 x 50: a day of a 2-core CPU
#   PARTS=up SEEDS="0" ITERATIONS=2 ROLLOUTS=20 SEED_SET=tuning bash benchmarks/headline.sh   # small
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
OUT="${OUT:-outputs/headline}"
POLICY="${POLICY:-outputs/widowx_height/base/checkpoints/last/pretrained_model}"
RECIPE="${RECIPE:-examples/configs/widowx_steer.yaml}"
SEEDS="${SEEDS:-0 1 2}"
SEED_SET="${SEED_SET:-evaluation}"
PARTS="${PARTS:-up lower time left right}"
ITERATIONS="${ITERATIONS:-4}"
ROLLOUTS="${ROLLOUTS:-50}"
JOBS="${JOBS:-1}"
if [ "$JOBS" -gt 1 ]; then export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"; fi
[ -f "$POLICY/model.safetensors" ] || { echo "headline: no base policy at POLICY=$POLICY (run bash examples/widowx_height.sh)" >&2; exit 2; }
case $SEED_SET in tuning|evaluation) ;; *) echo "headline: SEED_SET is '$SEED_SET'; expected tuning or evaluation" >&2; exit 2 ;; esac

part_args() {  # part_args PART: steer_widowx.py's options that pick the preference and its goal
  case $1 in
    up) ;;
    lower) echo --lower-is-better ;;
    time) echo --preference time --metric completion_time ;;
    left) echo --preference direction --metric lateral_displacement_signed --goal-shift 0.04 ;;
    right) echo --preference direction --metric lateral_displacement_signed --goal-shift 0.04 --lower-is-better ;;
    *) echo "headline: PARTS has '$1'; expected up, lower, time, left or right" >&2; return 2 ;;
  esac
}
bench() {  # bench PART [steer_widowx.py options...]
  local part=$1; shift
  # shellcheck disable=SC2046
  .venv/bin/python benchmarks/steer_widowx.py $(part_args "$part") --recipe "$RECIPE" --seed-set "$SEED_SET" \
    --iterations "$ITERATIONS" --rollouts "$ROLLOUTS" --out "$OUT" "$@"
}
run_one() {  # run_one PART METHOD SEED: one resumable run, its output in a log beside it
  local log="$OUT/logs/$1_$2_seed$3.log"
  if bench "$1" --methods "$2" --seeds "$3" --policy "$POLICY" > "$log" 2>&1; then echo "headline: $1 $2 seed $3 done"
  else echo "headline: $1 $2 seed $3 failed, see $log" >&2; return 1; fi
}

runs=()
for part in $PARTS; do
  part_args "$part" > /dev/null
  methods="prefpi ifbc dpo dsrl fdpp"; case $part in lower|left|right) methods=prefpi ;; esac
  for method in $methods; do for seed in $SEEDS; do runs+=("$part $method $seed"); done; done
done
mkdir -p "$OUT/logs"
echo "headline: ${#runs[@]} runs ($SEED_SET seeds), $JOBS side by side, under $OUT"
status=0
for r in "${runs[@]}"; do
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || status=1; done
  # shellcheck disable=SC2086
  run_one $r &
done
while [ "$(jobs -rp | wc -l)" -gt 0 ]; do wait -n || status=1; done
for part in $PARTS; do
  # shellcheck disable=SC2086
  bench "$part" --table-only --seeds $SEEDS | tee "$OUT/table_$part.txt"
done
exit $status
