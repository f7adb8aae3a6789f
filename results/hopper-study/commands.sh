#!/usr/bin/env bash
# The hopper study, exactly as run (2026-12-13, 2-core CPU, torch 2.13, about 2 hours):
# hopper medium and expert (built-in data), seeds 1-3, SAC->ACA, SAC->SAC, CQL->SAC, CQL->BR, AWAC,
# reduced protocol: 5,000 offline iterations and 5,000 online steps per phase, an evaluation
# (10 episodes) every 250 steps. Run from the repository root.
set -euo pipefail
python sweep.py --envs hopper --levels medium expert --seeds 1 2 3 \
    --methods SAC-ACA SAC-SAC CQL-SAC CQL-BR AWAC --offline-steps 5000 --online-steps 5000 \
    --eval-every 250 --workers 2 --root runs/study-hopper --extra=--ckpt-every=2500
# keep everything but the checkpoints and tensorboard events (evals.csv, summary.json, align reports)
mkdir -p results/hopper-study/runs
tar -C runs/study-hopper --exclude='*.pt' --exclude='events.out.*' --exclude='submitit' -cf - . | tar -C results/hopper-study/runs -xf -
python report.py results/hopper-study/runs --out results/hopper-study/report
