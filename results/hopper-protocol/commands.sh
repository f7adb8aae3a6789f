#!/usr/bin/env bash
# The full-protocol hopper study, exactly as run: built-in hopper-medium and hopper-expert
# (1M transitions each), the default fp32 path, --threads 1, one job per core.
# Run from the repository root; R is where the run directories go (outside the checkout).
set -euo pipefail
R=${R:-runs/hopper-protocol}
LEVEL=${LEVEL:-medium}   # medium | expert
SEED=${SEED:-1}
OFF=$R/hopper-${LEVEL}__sac_ml__${SEED}

# 1. offline SAC+ML, 500k updates, an evaluation (10 episodes) every 5000 (run at commit dbf290c)
python sac_ml.py --env hopper --level $LEVEL --seed $SEED --total-steps 500000 --eval-every 5000 \
    --eval-episodes 10 --ckpt-every 25000 --run-dir $OFF --threads 1
# 2. alignment, then the two online phases from the same checkpoints, 100k steps, an evaluation
#    every 1000 (fresh Adam states in both; run at commit 3f18a51)
python align.py --ckpt $OFF/offline.pt --seed $SEED --threads 1
python aca_online.py --ckpt $OFF/aligned.pt --seed $SEED --run-dir $R/hopper-${LEVEL}__aca_online__${SEED} --threads 1
python baselines/sac.py --ckpt $OFF/offline.pt --seed $SEED --run-dir $R/hopper-${LEVEL}__sac_from_sac_ml__${SEED} --threads 1

# 3. the committed copy (no replay buffers: online.pt stays out) and the report
#    mkdir -p results/hopper-protocol/runs && rsync -a --exclude online.pt --exclude 'events.out.*' $R/ results/hopper-protocol/runs/
#    python report.py results/hopper-protocol/runs --out results/hopper-protocol/report
