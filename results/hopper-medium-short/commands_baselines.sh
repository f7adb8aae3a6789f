#!/usr/bin/env bash
# short real runs of each baseline on the built-in hopper-medium data (after the ACA run, pid $1)
cd /work/main
export ACA_NO_PROGRESS=1 PYTHONWARNINGS=ignore
PY=.venv/bin/python
D=/root/.cache/aca/datasets/hopper-medium-f62ab36568.hdf5
while kill -0 $1 2>/dev/null; do sleep 5; done
set -x
$PY baselines/sac.py --ckpt runs/hopper-medium__sac_ml__1/offline.pt --dataset $D --total-steps 5000
$PY baselines/cql.py --env hopper --level medium --dataset $D --total-steps 2000 --eval-every 500 --run-dir runs/hopper-medium__cql__1
$PY baselines/sac.py --ckpt runs/hopper-medium__cql__1/offline.pt --dataset $D --total-steps 3000
$PY baselines/balanced_replay.py --ckpt runs/hopper-medium__cql__1/offline.pt --dataset $D --total-steps 3000
$PY baselines/awac.py --env hopper --level medium --dataset $D --offline-steps 3000 --total-steps 3000 --run-dir runs/hopper-medium__awac__1
$PY baselines/sac.py --env hopper --total-steps 5000
