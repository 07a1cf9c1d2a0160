#!/usr/bin/env bash
# The CPU-sized synthetic benchmark (conf/experiment/synthetic_benchmark_cpu.yaml) as two 1-thread
# lanes side by side, which keeps both cores busy also through the single-threaded parts of a step
# (collation, NMS, AP; not measured against one 2-thread run), then its report.
#   scripts/benchmark_cpu.sh [SWEEP_DIR]      (default outputs/train/multiruns/benchmark_cpu_<time>)
# The lanes are balanced by measured cost, 1 thread each on an idle 2-core CPU. A training of 3d,
# 3d3d, 3d2d3d, 2d3d2d3d (its Painter, the painting, the cascade and the evaluation of its 2d3d_x3
# variant included) takes ~5.5, 9.5, 20 and 37 min on the Zen 3 VM; 4.3, 7, 13 and 21 on the Zen 5 one
# (2026-12-24: the whole script 1 h 26 min):
#   lane a: 3d and 3d3d over seeds 0-2, 3d2d3d seeds 0, 1, then 2d3d2d3d seed 2      (Zen 3 ~2 h, Zen 5 1 h 25 min)
#   lane b: 3d2d3d seed 2, then 2d3d2d3d (+ its 2d3d_x3 variant) seeds 0, 1         (~1 h 35 min, 1 h 0 min)
# Both lanes write their jobs into the one SWEEP_DIR, which mtc-report reads (its rows follow the
# preset's row order; the job folders' prefixes a-e only keep the lanes' job numbers apart).
set -euo pipefail
sweep_dir=${1:-outputs/train/multiruns/benchmark_cpu_$(date +%Y-%m-%d_%H-%M-%S)}
rows="+experiment/rows/benchmark@_global_"
run() {  # run SUBDIR_PREFIX OVERRIDES...
    local prefix=$1; shift
    OMP_NUM_THREADS=1 mtc-train -m experiment=synthetic_benchmark_cpu "$@" \
        hydra.sweep.dir="$sweep_dir" "hydra.sweep.subdir=${prefix}\${hydra.job.num}"
}
mkdir -p "$sweep_dir"
rm -rf "$sweep_dir/.prepare"  # its own scratch run: a rerun into SWEEP_DIR starts it afresh
# Synthesise and cache the rooms once, before two lanes would race to do it.
mtc-train experiment=synthetic_benchmark_cpu "$rows=3d" trainer.max_steps=0 evaluate=false \
    hydra.run.dir="$sweep_dir/.prepare" > "$sweep_dir/prepare.log" 2>&1
( run a "$rows=3d,3d3d" seed=0,1,2 && run b "$rows=3d2d3d" seed=0,1 && run d "$rows=2d3d2d3d" seed=2 ) > "$sweep_dir/lane_a.log" 2>&1 &
lane_a=$!
( run c "$rows=3d2d3d" seed=2 && run e "$rows=2d3d2d3d" seed=0,1 ) > "$sweep_dir/lane_b.log" 2>&1 &
lane_b=$!
status=0
wait $lane_a || status=1
wait $lane_b || status=1
mtc-report "$sweep_dir"
exit $status
