#!/usr/bin/env bash
# The CPU-sized synthetic benchmark (conf/experiment/synthetic_benchmark_cpu.yaml, or its 1000-step
# variant synthetic_benchmark_cpu_long) as two 1-thread lanes side by side, which keeps both cores
# busy also through the single-threaded parts of a step (collation, NMS, AP; not measured against
# one 2-thread run), then its report.
#   scripts/benchmark_cpu.sh [SWEEP_DIR [EXPERIMENT [OVERRIDE...]]]
#     SWEEP_DIR   default outputs/train/multiruns/<EXPERIMENT>_<time>
#     EXPERIMENT  synthetic_benchmark_cpu (default, 300 steps per stage) or synthetic_benchmark_cpu_long
#     OVERRIDE    extra overrides for every training (e.g. recipe.optimizer.betas=[0.9,0.99])
# Each training writes SWEEP_DIR/<cascade>_seed<S>. Run again with the same arguments, the script
# skips the trainings whose status.json says completed and whose evaluation/metrics.json exists, and
# starts the others afresh (a killed training's folder is removed first), so a benchmark longer than
# a sitting is stopped with Ctrl-C and resumed later. mtc-report reads SWEEP_DIR (its rows follow the
# preset's row order).
# The lanes are balanced by measured cost, 1 thread each on an idle 2-core CPU. A training of 3d,
# 3d3d, 3d2d3d, 2d3d2d3d (its Painter, the painting, the cascade and the evaluation of its 2d3d_x3
# variant included) takes 4.3, 7, 13 and 21 min at 300 steps on the Zen 5 VM (the whole benchmark:
# 1 h 26 min on 2026-12-24 with the older lane split; ~5.5, 9.5, 20 and 37 min on the Zen 3 VM):
#   lane a: 3d and 3d3d over seeds 0-2, 3d2d3d seed 0, then 2d3d2d3d seed 2
#   lane b: 3d2d3d seeds 1, 2, then 2d3d2d3d (+ its 2d3d_x3 variant) seeds 0, 1
set -euo pipefail
experiment=${2:-synthetic_benchmark_cpu}
sweep_dir=${1:-outputs/train/multiruns/${experiment}_$(date +%Y-%m-%d_%H-%M-%S)}
extra=("${@:3}")
rows="+experiment/rows/benchmark@_global_"

train() {  # train CASCADE SEED: one training, skipped when its folder holds a completed one
    local cascade=$1 seed=$2
    local name="${cascade}_seed${seed}"
    local job_dir="$sweep_dir/$name"
    # mtc-report's rule for a completed job: status.json says so and the evaluation is there.
    if grep -qs '"status": *"completed"' "$job_dir/status.json" && [ -s "$job_dir/evaluation/metrics.json" ]; then
        echo "$job_dir: completed before, skipped"
        return 0
    fi
    rm -rf "$job_dir"
    # -m with one job: the job's .hydra/hydra.yaml keeps the preset's sweep (the report's row order).
    OMP_NUM_THREADS=1 mtc-train -m "experiment=$experiment" "$rows=$cascade" "seed=$seed" "${extra[@]}" \
        hydra.sweep.dir="$sweep_dir" "hydra.sweep.subdir=$name" ||
        { echo "$job_dir: failed (its status.json says why)"; return 1; }
}
lane() {  # lane CASCADE:SEED ...: the trainings one after another; a failed one does not stop the lane
    local status=0 job
    for job in "$@"; do
        train "${job%%:*}" "${job##*:}" || status=1
    done
    return $status
}

mkdir -p "$sweep_dir"
rm -rf "$sweep_dir/.prepare"  # its own scratch run: a rerun into SWEEP_DIR starts it afresh
# Synthesise and cache the rooms once, before two lanes would race to do it.
mtc-train "experiment=$experiment" "$rows=3d" "${extra[@]}" trainer.max_steps=0 evaluate=false \
    hydra.run.dir="$sweep_dir/.prepare" > "$sweep_dir/prepare.log" 2>&1
set -m  # each lane in a process group of its own, which the trap below stops as a whole
lane 3d:0 3d:1 3d:2 3d3d:0 3d3d:1 3d3d:2 3d2d3d:0 2d3d2d3d:2 >> "$sweep_dir/lane_a.log" 2>&1 &
lane_a=$!
lane 3d2d3d:1 3d2d3d:2 2d3d2d3d:0 2d3d2d3d:1 >> "$sweep_dir/lane_b.log" 2>&1 &
lane_b=$!
trap 'kill -- -$lane_a -$lane_b 2>/dev/null; exit 130' INT TERM
status=0
wait $lane_a || status=1
wait $lane_b || status=1
mtc-report "$sweep_dir"
exit $status
