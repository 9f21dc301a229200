#!/usr/bin/env bash
# Networks first: the two steer-torchrl commands in BENCHMARKS.md ("The frozen trunk: learning at equal frames"), into runs/ft_nets.
# Resumable: rerun after a kill (each run checkpoints; finished ones are skipped).
# Learning at equal frames: frozen_layers 0/2/4 (+ utd 1 at 4), IL+Safety and Random+Safety, 3 seeds.
set -e
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
export SDL_VIDEODRIVER=offscreen
COMMON="frames=6000 epoch_frames=750 checkpoint_frames=750 policy_eval_frames=750 learning_starts=300 target_update_interval=150 eval_every=1500 eval_runs=2 eval_seconds=60"
for spec in "k4:frozen_layers=4" "k0:frozen_layers=0" "k4_utd1:frozen_layers=4 utd=1" "k2:frozen_layers=2"; do
  name=${spec%%:*}; over=${spec#*:}
  mkdir -p runs/ft_learn/$name
  [ -f runs/ft_learn/p_eval.json ] && cp -n runs/ft_learn/p_eval.json runs/ft_learn/$name/p_eval.json
  echo "=== $name $(date)"
  python tools/run_arms.py runs/ft_nets --out runs/ft_learn/$name --arms il_safety random_safety \
    --seeds 0 1 2 --jobs 2 --no-progress --results results/frozen/$name $COMMON $over
  [ -f runs/ft_learn/p_eval.json ] || cp runs/ft_learn/$name/p_eval.json runs/ft_learn/p_eval.json
done
echo "=== done $(date)"
