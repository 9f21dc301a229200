#!/usr/bin/env bash
# Screening of stage-5 candidates against paper_plus at the fast path's screening budget
# (BENCHMARKS.md, "Stage 5 against its teacher"): each candidate is RLConfig overrides on top
# of the frozen-trunk runs' settings (tools/frozen_runs.sh: the k4 arm is the baseline), on
# runs/ft_nets' P, R and S, 3 seeds. Two lanes side by side (one run each, 2 cores).
# Resumable: rerun after a kill (each run checkpoints; finished ones are skipped).
# usage: tools/screen_runs.sh LANE_SPEC... where LANE_SPEC = "name:arm:override override,..."
#        e.g. tools/screen_runs.sh "tau0.3:il_safety:anchor_tau=0.3"
set -e
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
export SDL_VIDEODRIVER=offscreen
COMMON="frames=6000 epoch_frames=750 checkpoint_frames=750 policy_eval_frames=750 learning_starts=300 target_update_interval=150 eval_every=1500 eval_runs=2 eval_seconds=60 frozen_layers=4"
for spec in "$@"; do
  name=${spec%%:*}; rest=${spec#*:}; arm=${rest%%:*}; over=${rest#*:}
  mkdir -p runs/screen/$name
  # P's evaluation is the same for every candidate (same P, S, starts): shared, not rerun
  [ -f runs/ft_learn/p_eval.json ] && cp -n runs/ft_learn/p_eval.json runs/screen/$name/p_eval.json
  echo "=== $name ($arm: $over) $(date)"
  python tools/run_arms.py runs/ft_nets --out runs/screen/$name --arms $arm \
    --seeds ${SEEDS:-0 1 2} --jobs 1 --no-progress --results results/screen/$name $COMMON ${over//,/ }
done
echo "=== done $(date)"
