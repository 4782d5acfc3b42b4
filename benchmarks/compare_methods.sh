#!/usr/bin/env bash
# The comparison of the eight methods of thesis §5.2 at the cpu preset: 3 seeds each, zero-shot
# evaluation on every test suite, then the plots and the summary tables.
#
#     bash benchmarks/compare_methods.sh [OUT_DIR]      (default runs/compare-cpu)
#
# Environment: STEPS (training agent-steps per seed; default the preset's 200,000), EVAL_EVERY
# (iterations between evaluations; default the preset's), EPISODES (per test level; default the
# preset's 10; the thesis' protocol is 20), METHODS (default all eight, in the issue's order: DR,
# SFL, V-Uniform, V-SFL first), VSFL (the vsfl command), NICENESS (default 5).
# The 5 M-step comparison (benchmarks/RESULTS.md):
#     STEPS=5000000 EVAL_EVERY=61 EPISODES=20 bash benchmarks/compare_methods.sh runs/compare-5m
#
# Rerunning it resumes: `vsfl train` continues a run folder that holds the same run, and a
# finished one returns at once. The PLR family runs its seeds one after another (--lanes map) so
# that the replay coin branches for real (under vmap both branches would run). Each method's
# wall time goes to OUT_DIR/times.tsv.
set -euo pipefail
out=${1:-runs/compare-cpu}
vsfl=${VSFL:-vsfl}
niceness=${NICENESS:-5}
methods=(${METHODS:-dr sfl v-uniform v-sfl plr accel v-plr v-accel})
mkdir -p "$out"
for m in "${methods[@]}"; do
  args=(train --method "$m" --preset cpu --seeds 3 --out "$out/$m" --quiet)
  [[ -n "${STEPS:-}" ]] && args+=(--steps "$STEPS")
  [[ -n "${EVAL_EVERY:-}" ]] && args+=(--eval-every "$EVAL_EVERY")
  [[ -n "${EPISODES:-}" ]] && args+=(--eval-episodes "$EPISODES")
  case "$m" in plr|accel|v-plr|v-accel) args+=(--lanes map);; esac
  start=$(date +%s)
  nice -n "$niceness" "$vsfl" "${args[@]}"
  printf '%s\t%s\n' "$m" "$(( $(date +%s) - start ))" >> "$out/times.tsv"
done
runs=()
for m in "${methods[@]}"; do runs+=("$out/$m"); done
nice -n "$niceness" "$vsfl" plot "${runs[@]}" --out "$out/plots"
