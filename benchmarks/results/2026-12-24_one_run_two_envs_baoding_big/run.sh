#!/bin/bash
# One run on both cores (two envs collecting, one 6-member ensemble, two torch threads) on
# Baoding-Big for 120 wall minutes, against the pooled pair that is baoding-big; resumable.
. /work/venv/bin/activate
cd /work/wt_nenvs
export PYTHONPATH=/work/wt_nenvs
echo "commit $(git rev-parse HEAD) start $(date)"
python -m ptl_agents.cli train PTL-Baoding-Big-v0 --preset cpu_float32 --seed 5 --threads 2 \
  --set n_envs=2 --set model.ensemble_size=6 --set minutes=120 --set snapshot_minutes=10 \
  --set total_timesteps=100000000 --output /work/exp/nenvs2/run
echo "end $(date)"
