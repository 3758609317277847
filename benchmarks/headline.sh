#!/usr/bin/env bash
# Issue 13's headline in one command: PrefPI with the main job's steering settings, IFBC and DPO, all from the main
# job's base policy, over three seeds; K iterations x N rollouts ranked by the scripted scorer, the final policies
# rolled out N more times (PrefPI's base too, on the same scenes). Three parts:
#   up     the height preference (higher preferred): prefpi, ifbc, dpo
#   lower  the inverted control (lower carries preferred): prefpi
#   time   the speed preference (faster completion preferred): prefpi, ifbc, dpo
# Every (part, method, seed) is its own resumable run of benchmarks/steer_widowx.py under $OUT (a killed run resumes,
# a finished one is skipped), JOBS of them side by side (one thread each); then each part's table and goal check,
# also written to $OUT/table_<part>.txt.
#   bash examples/widowx_height.sh                # the base policy, once
#   JOBS=4 bash benchmarks/headline.sh            # 2-core CPU: 2.5 h for all three parts (4-8 runs side by side)
#   PARTS=up SEEDS="0" ITERATIONS=2 ROLLOUTS=20 bash benchmarks/headline.sh   # small
# The settings below are examples/widowx_height.sh's steering line (tests/test_main_job.py keeps them equal).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
OUT="${OUT:-outputs/headline}"
POLICY="${POLICY:-outputs/widowx_height/base/checkpoints/last/pretrained_model}"
SEEDS="${SEEDS:-0 1 2}"
PARTS="${PARTS:-up lower time}"
ITERATIONS="${ITERATIONS:-4}"
ROLLOUTS="${ROLLOUTS:-50}"
JOBS="${JOBS:-1}"
GUIDANCE="${GUIDANCE:-20}"
if [ "$JOBS" -gt 1 ]; then export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"; fi
[ -f "$POLICY/model.safetensors" ] || { echo "headline: no base policy at POLICY=$POLICY (run bash examples/widowx_height.sh)" >&2; exit 2; }

PREFPI=(--guidance.stop=0.85 --guidance.join_hold=4 --guidance_gate_below=0.9 --guidance_near_within=0.15
        '--guidance_near_dims=[0,1,7,8]' --guidance.gate_off_scale=0 '--guidance.unguided_dims=[6]'
        --uncond_window=1 --train.reference_cond_weight=1 --train.reference_state_above=0.9
        --train.reference_hold_before_s=1.0 --eval_base=true)
ALL=(--train.ema_decay=0.995 --train.reference_weight=10)

part_args() {  # part_args PART: steer_widowx.py's options that pick the preference
  case $1 in
    up) ;;
    lower) echo --lower-is-better ;;
    time) echo --preference time --metric completion_time ;;
    *) echo "headline: PARTS has '$1'; expected up, lower or time" >&2; return 2 ;;
  esac
}
bench() {  # bench PART [steer_widowx.py options...]
  local part=$1; shift
  # shellcheck disable=SC2046
  .venv/bin/python benchmarks/steer_widowx.py $(part_args "$part") --iterations "$ITERATIONS" --rollouts "$ROLLOUTS" \
    --w "$GUIDANCE" "${PREFPI[@]/#/--prefpi-extra=}" "${ALL[@]/#/--extra=}" --out "$OUT" "$@"
}
run_one() {  # run_one PART METHOD SEED: one resumable run, its output in a log beside it
  local log="$OUT/logs/$1_$2_seed$3.log"
  if bench "$1" --methods "$2" --seeds "$3" --policy "$POLICY" > "$log" 2>&1; then echo "headline: $1 $2 seed $3 done"
  else echo "headline: $1 $2 seed $3 failed, see $log" >&2; return 1; fi
}

runs=()
for part in $PARTS; do
  part_args "$part" > /dev/null
  methods="prefpi ifbc dpo"; [ "$part" = lower ] && methods=prefpi
  for method in $methods; do for seed in $SEEDS; do runs+=("$part $method $seed"); done; done
done
mkdir -p "$OUT/logs"
echo "headline: ${#runs[@]} runs, $JOBS side by side, under $OUT"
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
