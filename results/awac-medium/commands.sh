#!/usr/bin/env bash
# AWAC at the paper's protocol on the built-in hopper-, walker2d- and halfcheetah-medium data (the
# files results/aca-vs-sac-protocol used): 500k offline updates, then 100k online steps; an
# evaluation of 10 episodes every 5000 offline updates and every 1000 online steps; a resumable
# checkpoint every 5000. Run from the repository root, one job per core; R is where the run
# directories go (outside the checkout). Seed 1 at commit 772a760 with --compile, fp32,
# --threads 1, AVX512.
set -euo pipefail
R=${R:-runs/awac-medium}
SEED=${SEED:-1}
for ENV in hopper walker2d halfcheetah; do
  # a run stopped by a signal writes a checkpoint; copy a committed one back to continue it
  # (hopper-medium seed 1 stopped once, at 219,386 of 500k offline updates, and was resumed;
  # walker2d- and halfcheetah-medium seed 1 stopped at 98,928 and 75,106):
  #   mkdir -p $R && cp -r results/awac-medium/runs/${ENV}-medium__awac__${SEED} $R/   (then add --resume)
  python baselines/awac.py --env $ENV --level medium --seed $SEED --offline-steps 500000 --total-steps 100000 \
      --offline-eval-every 5000 --eval-every 1000 --ckpt-every 5000 --threads 1 \
      --run-dir $R/${ENV}-medium__awac__${SEED} --compile
done
# the report (results/regenerate.sh):
#   python report.py results/awac-medium/runs --out results/awac-medium/report --table-methods AWAC --into results/awac-medium/README.md
