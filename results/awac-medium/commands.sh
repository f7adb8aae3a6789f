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
  # (seed 1 stopped once on each and was resumed: hopper at 219,386 of 500k offline updates,
  # walker2d at 98,928, halfcheetah at 75,106):
  #   mkdir -p $R && cp -r results/awac-medium/runs/${ENV}-medium__awac__${SEED} $R/   (then add --resume)
  python baselines/awac.py --env $ENV --level medium --seed $SEED --offline-steps 500000 --total-steps 100000 \
      --offline-eval-every 5000 --eval-every 1000 --ckpt-every 5000 --threads 1 \
      --run-dir $R/${ENV}-medium__awac__${SEED} --compile
done
# the one-change variant: the actor's weight decay 1e-4 (d3rlpy 1.1's default; it held the critic
# longest on hopper-expert), on hopper-medium, beside its hopper-expert run; seed 1 at
# commit 772a760 with --compile, fp32, --threads 1, AVX512; its run directory goes to variants/
V=${V:-runs/awac-medium-variants}
# (seed 1 stopped at 181,910 of 500k offline updates; to continue:)
#   mkdir -p $V && cp -r results/awac-medium/variants/hopper-medium__awac_wd1e-4__${SEED} $V/   (then add --resume)
python baselines/awac.py --env hopper --level medium --seed $SEED --offline-steps 500000 --total-steps 100000 \
    --offline-eval-every 5000 --eval-every 1000 --ckpt-every 5000 --threads 1 --actor-weight-decay 1e-4 \
    --run-dir $V/hopper-medium__awac_wd1e-4__${SEED} --compile
# the report (results/regenerate.sh):
#   python report.py results/awac-medium/runs --out results/awac-medium/report --table-methods AWAC --into results/awac-medium/README.md
