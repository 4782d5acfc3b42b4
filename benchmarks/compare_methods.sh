#!/usr/bin/env bash
# The cpu-preset comparison of the eight methods of thesis §5.2 (issue 4): 3 seeds each, zero-shot
# evaluation on the test suites present, then the plots and the summary table.
#
#     bash benchmarks/compare_methods.sh [OUT_DIR]      (default runs/compare-cpu)
#
# Rerunning it resumes: a finished method is skipped, a started one continues from its checkpoint.
# The default pool is copied once into OUT_DIR/pool.jsonl, so that every V- method trains on the
# same levels while the shipped pool grows. Each method's wall time goes to OUT_DIR/times.tsv.
set -euo pipefail
out=${1:-runs/compare-cpu}
vsfl=${VSFL:-vsfl}
niceness=${NICENESS:-5}
suites=${SUITES:-vlm-shift,procedural-shift,procedural-rotate,handmade}
methods=(dr plr accel sfl v-uniform v-plr v-accel v-sfl)
mkdir -p "$out"
if [[ ! -f "$out/pool.jsonl" ]]; then
  cp src/vsfl/data/pools/default.jsonl "$out/pool.jsonl"
fi
for m in "${methods[@]}"; do
  if [[ -f "$out/$m/.finished" ]]; then continue; fi
  args=(train --method "$m" --preset cpu --seeds 3 --lanes map --eval-suites "$suites" --out "$out/$m" --quiet)
  if [[ "$m" == v-* ]]; then args+=(--pool "$out/pool.jsonl"); fi
  if [[ -d "$out/$m/checkpoints" ]]; then args=(train --out "$out/$m" --resume --quiet); fi
  start=$(date +%s)
  nice -n "$niceness" "$vsfl" "${args[@]}"
  printf '%s\t%s\n' "$m" "$(( $(date +%s) - start ))" >> "$out/times.tsv"
  touch "$out/$m/.finished"
done
nice -n "$niceness" "$vsfl" plot "${methods[@]/#/$out/}" --out "$out/plots"
