#!/usr/bin/env bash
# Table 2's hopper-expert row with all five methods at the paper's protocol, on the built-in
# hopper-expert data (the same file results/hopper-protocol used: the agent's 240k snapshot, 1M
# transitions). SAC->ACA and SAC->SAC are results/hopper-protocol's runs (seeds 1, 2); this study
# adds CQL->SAC, CQL->BR and AWAC. Run from the repository root, one job per core; R is where the
# run directories go (outside the checkout). fp32 throughout: the CPU these ran on has no native
# bf16 (torch.backends.cpu.get_cpu_capability() == "AVX2"), where --bf16 is about 12x slower.
set -euo pipefail
R=${R:-runs/hopper-expert-table2}
SEED=${SEED:-1}
CQL=$R/hopper-expert__cql__${SEED}

# 1. offline CQL, 500k updates, an evaluation (10 episodes) every 5000, a checkpoint every 5000.
#    Seed 1 started at commit 9f825c0 (2026-12-17), ran eagerly to update 37,871 and continues
#    from there with --compile (commit 5270234 or later; README: why the continuation is another
#    sample), with --resume from the committed checkpoint (a run stopped by SIGTERM writes one;
#    copy it back first):
#      mkdir -p $R && cp -r results/hopper-expert-table2/runs/hopper-expert__cql__${SEED} $R/
#    (an all-eager continuation: copy eager/hopper-expert__cql__1_at_37871/ to $CQL instead and drop --compile)
python baselines/cql.py --env hopper --level expert --seed $SEED --total-steps 500000 --eval-every 5000 \
    --eval-episodes 10 --ckpt-every 5000 --threads 1 --run-dir $CQL --resume --compile
# 2. CQL->SAC and CQL->BR from the same checkpoint, 100k online steps, an evaluation every 1000,
#    fresh Adam states (the rule for every transfer); commit each run's evals.csv, diagnostics.csv,
#    summary.json, run.json and tensorboard events (the critic's losses/qf_values: critic_calibration.md)
python baselines/sac.py --ckpt $CQL/offline.pt --seed $SEED --run-dir $R/hopper-expert__sac_from_cql__${SEED} --threads 1
python baselines/balanced_replay.py --ckpt $CQL/offline.pt --seed $SEED --run-dir $R/hopper-expert__br_from_cql__${SEED} --threads 1
# 2a. the offline critics at the transfer, SAC+ML's beside CQL's (critic_calibration.md)
#    python checks/critic_calibration.py results/hopper-protocol/runs/hopper-expert__sac_ml__1/offline.pt \
#        results/hopper-protocol/runs/hopper-expert__sac_ml__2/offline.pt $CQL/offline.pt
# 2b. CQL's offline policy's fragility (checks/policy_fragility.py) beside SAC+ML's, at the drifts its online runs reach
#    python checks/policy_fragility.py $CQL/offline.pt results/hopper-protocol/runs/hopper-expert__sac_ml__1/offline.pt \
#        --drifts 0 0.16 0.64 1.44 2.25 4 > results/hopper-expert-table2/fragility_cql.md
# 2c. CQL->SAC and CQL->BR, short variants from the same CQL checkpoint, one change each, at commit
#    6f12d2e (the same arithmetic as a0f7392 where no flag changes), eager, fp32; a changed setting names the method:
#    V=runs/hopper-expert-table2-variants
#    python baselines/sac.py --ckpt $CQL/offline.pt --seed 2 --total-steps 60000 --run-dir $V/hopper-expert__sac_from_cql_seed2__2 --threads 1
#    python baselines/sac.py --ckpt $CQL/offline.pt --seed 1 --total-steps 40000 --carry-optimizers --run-dir $V/hopper-expert__sac_from_cql_carried__1 --threads 1
#    python baselines/balanced_replay.py --ckpt $CQL/offline.pt --seed 1 --total-steps 40000 --init-alpha 1 --run-dir $V/hopper-expert__br_from_cql_alpha1__1 --threads 1
#    python baselines/balanced_replay.py --ckpt $CQL/offline.pt --seed 1 --total-steps 40000 --carry-optimizers --run-dir $V/hopper-expert__br_from_cql_carried__1 --threads 1
#    python report.py results/hopper-expert-table2/variants/hopper-expert__*cql* --offline-dirs results/hopper-expert-table2/runs --out results/hopper-expert-table2/variants/report_cql
#    the spans of the README's variant table:
#    T=results/hopper-expert-table2; python checks/eval_spans.py $T/runs/hopper-expert__sac_from_cql__1 $T/variants/hopper-expert__sac_from_cql_seed2__2 \
#        $T/variants/hopper-expert__sac_from_cql_carried__1 $T/runs/hopper-expert__br_from_cql__1 $T/variants/hopper-expert__br_from_cql_alpha1__1 \
#        $T/variants/hopper-expert__br_from_cql_carried__1 --spans 1000:27000 28000:40000 --last 0
# 3. AWAC: 500k offline updates, then 100k online steps; evaluations as the other methods: every 5000
#    offline iterations, every 1000 online steps
python baselines/awac.py --env hopper --level expert --seed $SEED --offline-steps 500000 --total-steps 100000 \
    --offline-eval-every 5000 --eval-every 1000 --ckpt-every 5000 --threads 1 --run-dir $R/hopper-expert__awac__${SEED} --compile
#    Seed 1 ran at commit 7ef5838 (the same arithmetic at 6ddef16, which adds --actor-weight-decay,
#    default 0); stopped by SIGTERM and resumed with --resume, from the committed offline.pt where a machine was lost.
# 3a. AWAC with d3rlpy 1.1's default actor weight decay (1e-4), the rest at the protocol: the comparison
#    with the paper's AWAC cell (README: why); seed 1 at commit 50aa1eb
python baselines/awac.py --env hopper --level expert --seed $SEED --offline-steps 500000 --total-steps 100000 \
    --offline-eval-every 5000 --eval-every 1000 --ckpt-every 5000 --threads 1 --actor-weight-decay 1e-4 \
    --run-dir $R/hopper-expert__awac_wd1e-4__${SEED} --compile
# 3b. AWAC offline, short variants (60k updates), one change each, at commit 6ddef16 (README: why its critic runs away);
#    each also takes 1000 online steps, unused; the table: python checks/run_scalars.py
#    results/hopper-expert-table2/runs/hopper-expert__awac__1 results/hopper-expert-table2/variants/hopper-expert__awac* \
#    --steps 10000 20000 30000 40000 50000 60000
V=${V:-runs/hopper-expert-table2-variants}
A="--env hopper --level expert --offline-steps 60000 --total-steps 1000 --offline-eval-every 5000 --eval-every 1000 --ckpt-every 5000 --threads 1 --compile"
python baselines/awac.py $A --seed 2 --run-dir $V/hopper-expert__awac__2
python baselines/awac.py $A --seed 1 --actor-weight-decay 1e-4 --run-dir $V/hopper-expert__awac_wd1e-4__1
python baselines/awac.py $A --seed 1 --batch-size 1024 --run-dir $V/hopper-expert__awac_batch1024__1
# 3c. Is it this implementation? d3rlpy 1.1.1's own AWAC on the same data at the same settings (an
#    environment of its own: checks/d3rlpy_awac.py's docstring), seeds 1 (60k) and 2 (45k), and this
#    repository's AWAC eagerly (no --compile), seed 1, 45k, at commit 50aa1eb; the AVX512 machine
python checks/d3rlpy_awac.py --env hopper --level expert --steps 60000 --seed 1 --out $V/d3rlpy_awac__1
python checks/d3rlpy_awac.py --env hopper --level expert --steps 45000 --seed 2 --out $V/d3rlpy_awac__2
python baselines/awac.py --env hopper --level expert --seed 1 --offline-steps 45000 --total-steps 1000 --offline-eval-every 5000 \
    --eval-every 1000 --ckpt-every 5000 --threads 1 --run-dir $V/hopper-expert__awac_eager__1
#    (the d3rlpy logs are copied as d3rlpy_logs/; python checks/run_scalars.py reads this repository's runs only)
# 4. the committed copy (no replay buffers) and the report, with the ACA study's runs beside them
#    (hopper-protocol's hopper-expert runs only: its hopper-medium runs are on other data)
#    python report.py results/hopper-expert-table2/runs results/hopper-protocol/runs/hopper-expert__* --out results/hopper-expert-table2/report
#    and the spans of CQL->SAC's and CQL->BR's evaluations (README):
#    python checks/eval_spans.py results/hopper-expert-table2/runs/hopper-expert__{sac,br}_from_cql__1 \
#        --spans 1000:27000 28000:60000 61000:100000 28000:100000 49000:100000
