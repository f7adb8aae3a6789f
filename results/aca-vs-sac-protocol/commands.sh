#!/usr/bin/env bash
# SAC->ACA against SAC->SAC at the paper's protocol beyond hopper-expert: hopper-medium on the
# D4RL-targeted medium pin (agents/hopper/levels.json: the 200k snapshot, 1431 sampled return against
# D4RL's 1422), then walker2d-expert and halfcheetah-expert, then the two medium levels, as the cores
# allow. Each dataset: 500k offline SAC+ML updates, alignment, 100k online steps of each method from
# the same offline checkpoint, fresh Adam states, an evaluation of 10 episodes every 1000 online
# steps (every 5000 offline). fp32 on a CPU without native bf16 (AVX2); say which CPU each run used.
# Run from the repository root, one job per core; R is where the run directories go.
set -euo pipefail
R=${R:-runs/aca-vs-sac-protocol}
ENV=${ENV:-hopper}       # hopper | walker2d | halfcheetah
LEVEL=${LEVEL:-medium}   # medium | expert
SEED=${SEED:-1}
OFF=$R/${ENV}-${LEVEL}__sac_ml__${SEED}
# the built-in data at this commit's pins (make_dataset.py --describe prints a built file's scores)
# halfcheetah-expert seed 1: the offline phase runs at commit 402d5fb with --compile (its expert level
# is the same file at later commits: the medium re-pin changes only medium, medium-replay and
# medium-expert), with --resume from its committed checkpoint where a machine was lost:
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/halfcheetah-expert__sac_ml__1 $R/
# walker2d-medium seed 1: the offline phase runs at commit f76ffd9 with --compile, with --resume from its
#   committed checkpoint where a machine was lost (build the data first: make_dataset.py --env walker2d --levels medium --cache):
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/walker2d-medium__sac_ml__1 $R/
# halfcheetah-medium seed 1: the offline phase runs at commit 6f12d2e with --compile, with --resume from its
#   committed checkpoint where a machine was lost (build the data first: make_dataset.py --env halfcheetah --levels medium --cache):
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/halfcheetah-medium__sac_ml__1 $R/
# hopper-medium seed 2: the offline phase runs at commit 6f12d2e with --compile (SEED=2; the same data as seed 1,
#   content hash 13ce6ba1f9; build it first: make_dataset.py --env hopper --levels medium --cache), with --resume
#   from its committed checkpoint where a machine was lost:
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/hopper-medium__sac_ml__2 $R/
# walker2d-medium seed 2: the offline phase runs at commit 6f12d2e with --compile (SEED=2 ENV=walker2d; the same data as
#   seed 1, content hash 09645ec6a7), with --resume from its committed checkpoint where a machine was lost:
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/walker2d-medium__sac_ml__2 $R/
# halfcheetah-medium seed 2: the offline phase runs at commit 6f12d2e with --compile (SEED=2 ENV=halfcheetah; the same
#   data as seed 1, content hash 16d76cd5bd), with --resume from its committed checkpoint where a machine was lost:
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/halfcheetah-medium__sac_ml__2 $R/
# walker2d-expert seed 2: the offline phase runs at commit 6f12d2e with --compile (SEED=2 ENV=walker2d LEVEL=expert; the
#   same data as seed 1, content hash 9a7b2dfdb9), with --resume from its committed checkpoint where a machine was lost:
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/walker2d-expert__sac_ml__2 $R/
# halfcheetah-expert seed 2: the offline phase runs at commit 6f12d2e with --compile (SEED=2 ENV=halfcheetah LEVEL=expert;
#   the same data as seed 1, content hash 184d38ada4), with --resume from its committed checkpoint where a machine was lost:
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/halfcheetah-expert__sac_ml__2 $R/
# walker2d-expert seed 1: ran at commit 6fc39dc with --compile (500k, finished, aligned); its online
# phases start from the committed offline.pt and aligned.pt, after
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/walker2d-expert__sac_ml__1 $R/
# hopper-medium-expert and walker2d-medium-expert seed 1 (ENV=hopper|walker2d LEVEL=medium-expert): every phase at
#   commit 772a760 with --compile (offline too), fp32, --threads 1, an AMD EPYC with torch CPU capability AVX512
#   (fp32 rather than its faster bf16: a run continued on an AVX2 machine, where bf16 is about 12x slower, keeps one
#   precision), from a worktree of that commit; the data built first with
#   make_dataset.py --env $ENV --levels medium-expert --cache (hopper-medium-expert-cffeb4d39e.hdf5, 59.3;
#   walker2d-medium-expert-ce267faece.hdf5, 71.4); the offline run is resumed from its committed checkpoint where a
#   machine was lost:
#   mkdir -p $R && cp -r results/aca-vs-sac-protocol/runs/${ENV}-medium-expert__sac_ml__1 $R/   # then add --resume
#   python sac_ml.py ... --compile   (the same command as below, with --compile)
#   SAC->SAC on both was stopped with its machine (at 70k on hopper, 30k on walker2d) and continued exactly with
#   python baselines/sac.py --ckpt $OFF/offline.pt --seed 1 --run-dir $R/${ENV}-medium-expert__sac_from_sac_ml__1 --threads 1 --compile --resume
# halfcheetah-medium-expert and hopper-random seed 1: the same, at commit 772a760 with --compile, fp32,
#   --threads 1, AVX512; the data built on first use (halfcheetah-medium-expert-b5b30b3022.hdf5, 60.5;
#   hopper-random-532a7fec33.hdf5, 1.2); each continues from its committed checkpoint with --resume, as above
# walker2d-random and halfcheetah-random seed 1: the same, at commit 772a760 with --compile, fp32, --threads 1,
#   AVX512; the data built on first use (walker2d-random-be2f66db4a.hdf5, 0.0; halfcheetah-random-670b023967.hdf5, -0.0)
# hopper-medium-replay and walker2d-medium-replay seed 1: the same, commit 772a760, --compile, fp32, --threads 1, AVX512;
#   the data built on first use (hopper-medium-replay-87f3a1f76f.hdf5, 11.0; walker2d-medium-replay-73b5f9b66f.hdf5,
#   13.0); each offline run stopped once at 150k of 500k and continued from that checkpoint with --resume
# halfcheetah-medium-replay seed 1: the same, commit 772a760, --compile, fp32, --threads 1, AVX512; the data
#   built on first use (halfcheetah-medium-replay-25bb565c00.hdf5, 202k transitions, 25.8); its offline run's
#   committed checkpoint (172,844 of 500k, written on SIGTERM) continued once with --resume, as above
# seed 2 of the nine, medium-expert first, then random and medium-replay, at the same commit and flags:
#   hopper-medium-expert's SAC+ML stopped at 47,079 of 500k (its committed checkpoint, runs/hopper-medium-expert__sac_ml__2,
#   continues with --resume after copying it to $R)
# hopper-medium-replay seed 1, two one-change variants (ACA's final 1.26), at commit 772a760 with --compile, fp32,
#   --threads 1, AVX512; ENV=hopper LEVEL=medium-replay SEED=1, V=results/aca-vs-sac-protocol/variants:
#   python aca_online.py --ckpt $OFF/aligned.pt --seed 2 --run-dir $V/hopper-medium-replay__aca_online_seed2__2 --threads 1 --compile
#   python aca_online.py --ckpt $OFF/aligned.pt --seed 1 --k-min 0 --run-dir $V/hopper-medium-replay__aca_online_k_min0__1 --threads 1 --compile
#   python checks/eval_spans.py results/aca-vs-sac-protocol/runs/hopper-medium-replay__aca_online__1 \
#       $V/hopper-medium-replay__aca_online_seed2__2 $V/hopper-medium-replay__aca_online_k_min0__1 \
#       results/aca-vs-sac-protocol/runs/hopper-medium-replay__sac_from_sac_ml__1 \
#       --spans 1000:20000 51000:90000 91000:100000 --below 10
# walker2d-random seed 1, two one-change variants (ACA's gain six times the paper's), at commit 772a760 with
#   --compile, fp32, --threads 1, AVX512; ENV=walker2d LEVEL=random SEED=1, V=results/aca-vs-sac-protocol/variants:
#   python aca_online.py --ckpt $OFF/aligned.pt --seed 2 --run-dir $V/walker2d-random__aca_online_seed2__2 --threads 1 --compile
#   python baselines/sac.py --env walker2d --level random --seed 1 --total-steps 100000 --eval-every 1000 \
#       --run-dir $V/walker2d-random__sac__1 --threads 1 --compile
#   python checks/eval_spans.py results/aca-vs-sac-protocol/runs/walker2d-random__aca_online__1 \
#       $V/walker2d-random__aca_online_seed2__2 $V/walker2d-random__sac__1 --spans 1000:50000 51000:90000 91000:100000
python sac_ml.py --env $ENV --level $LEVEL --seed $SEED --total-steps 500000 --eval-every 5000 \
    --eval-episodes 10 --ckpt-every 25000 --run-dir $OFF --threads 1
# hopper-medium seed 1: the offline phase ran eagerly at commit 355d233; alignment and both online
# methods at commit 2f9ab61 with --compile (the same losses as eager, tests/test_compile.py; its own
# noise stream), both methods alike
# halfcheetah-expert seed 1: alignment and both online methods at commit 402d5fb with --compile, as its
# offline phase
# walker2d-medium seed 1: alignment and both online methods at commit 6f12d2e with --compile (the same
# arithmetic as f76ffd9's offline phase; later commits changed only diagnostics plumbing and balanced replay)
# halfcheetah-medium seed 1: alignment and both online methods at commit 6f12d2e with --compile, as its offline phase
# hopper-medium seed 2: alignment and both online methods at commit 6f12d2e with --compile, as its offline phase
# walker2d-medium seed 2: alignment and both online methods at commit 6f12d2e with --compile, as its offline phase
# halfcheetah-medium seed 2: alignment and both online methods at commit 6f12d2e with --compile, as its offline phase
# walker2d-expert seed 2: alignment and both online methods at commit 6f12d2e with --compile, as its offline phase
# halfcheetah-expert seed 2: alignment and both online methods at commit 6f12d2e with --compile, as its offline phase
python align.py --ckpt $OFF/offline.pt --seed $SEED --threads 1
python aca_online.py --ckpt $OFF/aligned.pt --seed $SEED --run-dir $R/${ENV}-${LEVEL}__aca_online__${SEED} --threads 1 --compile
python baselines/sac.py --ckpt $OFF/offline.pt --seed $SEED --run-dir $R/${ENV}-${LEVEL}__sac_from_sac_ml__${SEED} --threads 1 --compile
# the diagnostics the hopper-medium comparison with the old data needs: the offline policy's
# fragility beside the earlier medium data's (fragility_hopper-medium.md)
python checks/policy_fragility.py $OFF/offline.pt results/hopper-protocol/runs/hopper-medium__sac_ml__1/offline.pt \
    > results/aca-vs-sac-protocol/fragility_${ENV}-${LEVEL}.md
# the offline critics at the transfer (critic_calibration.md; the dataset columns skipped: --data-states 0)
#    python checks/critic_calibration.py results/aca-vs-sac-protocol/runs/walker2d-expert__sac_ml__1/offline.pt \
#        results/aca-vs-sac-protocol/runs/halfcheetah-expert__sac_ml__1/offline.pt \
#        results/aca-vs-sac-protocol/runs/hopper-medium__sac_ml__1/offline.pt --data-states 0
# walker2d-expert: the offline policy's fragility at the drifts its ACA run reached, beside hopper-expert's
#    python checks/policy_fragility.py $OFF/offline.pt results/hopper-protocol/runs/hopper-expert__sac_ml__1/offline.pt \
#        --drifts 0 0.16 0.64 1.44 2.25 > results/aca-vs-sac-protocol/fragility_walker2d-expert.md
# walker2d-expert: short ACA variants, one change each, from the same aligned.pt, 30k online steps
#    (the spread starts at 8k), at commit 6fc39dc with --compile; a changed setting names the method:
#    A=$OFF/aligned.pt; V=runs/aca-vs-sac-protocol-variants
#    python aca_online.py --ckpt $A --seed 1 --total-steps 30000 --actor-lr 1e-8 --run-dir $V/walker2d-expert__aca_online_actor_lr1e-8__1 --threads 1 --compile
#    python align.py --ckpt $OFF/offline.pt --seed 1 --threads 1 --carry-optimizers --run-dir $V/aligned_carried
#    python aca_online.py --ckpt $V/aligned_carried/aligned.pt --seed 1 --total-steps 30000 --run-dir $V/walker2d-expert__aca_online_carried__1 --threads 1 --compile
#    python aca_online.py --ckpt $A --seed 1 --total-steps 30000 --alpha-lr 1e-7 --run-dir $V/walker2d-expert__aca_online_alpha_lr1e-7__1 --threads 1 --compile
#    python aca_online.py --ckpt $A --seed 2 --total-steps 30000 --run-dir $V/walker2d-expert__aca_online_seed2__2 --threads 1 --compile
#    python aca_online.py --ckpt $A --seed 1 --total-steps 30000 --actor-lr 3e-5 --run-dir $V/walker2d-expert__aca_online_actor_lr3e-5__1 --threads 1 --compile
#    python aca_online.py --ckpt $A --seed 1 --total-steps 30000 --critic-lr 3e-5 --run-dir $V/walker2d-expert__aca_online_critic_lr3e-5__1 --threads 1 --compile
# walker2d-medium: SAC->SAC with the offline Adam states carried (the authors' d3rlpy load_model), 30k online
#    steps, at commit 6f12d2e with --compile (ENV=walker2d LEVEL=medium; V as above):
#    python baselines/sac.py --ckpt $OFF/offline.pt --seed 1 --total-steps 30000 --carry-optimizers --run-dir $V/walker2d-medium__sac_from_sac_ml_carried__1 --threads 1 --compile
# walker2d-medium and hopper-medium: SAC->SAC with the temperature restarted at 1 (the offline one is ~exp(-142)), 30k
#    online steps, at commit 99b868a with --compile (ENV=walker2d or hopper, LEVEL=medium, SEED=1; V as above):
#    python baselines/sac.py --ckpt $OFF/offline.pt --seed 1 --total-steps 30000 --init-alpha 1 --run-dir $V/${ENV}-${LEVEL}__sac_from_sac_ml_alpha0_1__1 --threads 1 --compile
#    python checks/eval_spans.py runs/walker2d-medium__sac_from_sac_ml__1 variants/walker2d-medium__sac_from_sac_ml_carried__1 \
#        variants/walker2d-medium__sac_from_sac_ml_alpha0_1__1 --spans 1000:10000 1000:27000 28000:30000 --below 14
# halfcheetah-medium: SAC->SAC with one change each, 100k online steps from seed 1's offline checkpoint, at commit
#    6f12d2e with --compile (ENV=halfcheetah LEVEL=medium SEED=1; V as above), and their spans (README):
#    python baselines/sac.py --ckpt $OFF/offline.pt --seed 1 --critic-lr 1e-3 --run-dir $V/halfcheetah-medium__sac_from_sac_ml_critic_lr1e-3__1 --threads 1 --compile
#    python baselines/sac.py --ckpt $OFF/offline.pt --seed 1 --carry-optimizers --run-dir $V/halfcheetah-medium__sac_from_sac_ml_carried__1 --threads 1 --compile
#    P=results/aca-vs-sac-protocol; python checks/eval_spans.py $P/runs/halfcheetah-medium__sac_from_sac_ml__1 \
#        $P/variants/halfcheetah-medium__sac_from_sac_ml_critic_lr1e-3__1 $P/variants/halfcheetah-medium__sac_from_sac_ml_carried__1 --below 40
# walker2d-expert seed 2: ACA with R 10x slower, 100k online steps from seed 2's aligned.pt, at commit 6f12d2e with
#    --compile (ENV=walker2d LEVEL=expert SEED=2; V as above), and its spans beside the protocol's run (README):
#    python aca_online.py --ckpt $OFF/aligned.pt --seed 2 --critic-lr 3e-5 --run-dir $V/walker2d-expert__aca_online_critic_lr3e-5__2 --threads 1 --compile
#    python checks/eval_spans.py $P/runs/walker2d-expert__aca_online__2 $P/variants/walker2d-expert__aca_online_critic_lr3e-5__2 --below 90
#    the same on seed 1 (SEED=1; the run dir walker2d-expert__aca_online_critic_lr3e-5_100k__1, beside the 30k one):
#    python aca_online.py --ckpt $OFF/aligned.pt --seed 1 --critic-lr 3e-5 --run-dir $V/walker2d-expert__aca_online_critic_lr3e-5_100k__1 --threads 1 --compile
# halfcheetah-medium: the spans of the online evaluations and of the offline ones (README):
#    P=results/aca-vs-sac-protocol; python checks/eval_spans.py $P/runs/halfcheetah-medium__aca_online__1 \
#        $P/runs/halfcheetah-medium__sac_from_sac_ml__1 --below 40
#    python checks/eval_spans.py $P/runs/halfcheetah-medium__sac_ml__1 --phase offline --spans 30000:130000 100000:500000 --below 40
# halfcheetah-medium seed 2: the spans of the online evaluations beside seed 1's, and of the offline ones (README):
#    P=results/aca-vs-sac-protocol; python checks/eval_spans.py $P/runs/halfcheetah-medium__aca_online__2 \
#        $P/runs/halfcheetah-medium__sac_from_sac_ml__2 $P/runs/halfcheetah-medium__aca_online__1 $P/runs/halfcheetah-medium__sac_from_sac_ml__1 --below 40
#    python checks/eval_spans.py $P/runs/halfcheetah-medium__sac_ml__2 $P/runs/halfcheetah-medium__sac_ml__1 --phase offline \
#        --spans 100000:500000 490000:500000 --below 40
# halfcheetah-expert seed 2: the spans of the online evaluations beside seed 1's, and of the offline ones (README):
#    P=results/aca-vs-sac-protocol; python checks/eval_spans.py $P/runs/halfcheetah-expert__aca_online__2 \
#        $P/runs/halfcheetah-expert__sac_from_sac_ml__2 $P/runs/halfcheetah-expert__aca_online__1 $P/runs/halfcheetah-expert__sac_from_sac_ml__1 --below 80
#    python checks/eval_spans.py $P/runs/halfcheetah-expert__sac_ml__2 $P/runs/halfcheetah-expert__sac_ml__1 --phase offline \
#        --spans 100000:500000 490000:500000 --below 80
# walker2d-expert seed 2: the spans of the online evaluations beside seed 1's, and of the offline ones (README):
#    P=results/aca-vs-sac-protocol; python checks/eval_spans.py $P/runs/walker2d-expert__aca_online__2 \
#        $P/runs/walker2d-expert__sac_from_sac_ml__2 $P/runs/walker2d-expert__aca_online__1 $P/runs/walker2d-expert__sac_from_sac_ml__1 --below 90
#    python checks/eval_spans.py $P/runs/walker2d-expert__sac_ml__2 $P/runs/walker2d-expert__sac_ml__1 --phase offline \
#        --spans 100000:500000 490000:500000 --below 90
# walker2d-medium seed 2: the spans of the online evaluations beside seed 1's (README):
#    P=results/aca-vs-sac-protocol; python checks/eval_spans.py $P/runs/walker2d-medium__aca_online__2 \
#        $P/runs/walker2d-medium__sac_from_sac_ml__2 $P/runs/walker2d-medium__aca_online__1 $P/runs/walker2d-medium__sac_from_sac_ml__1 --below 30
#    python checks/eval_spans.py $P/runs/walker2d-medium__sac_ml__2 $P/runs/walker2d-medium__sac_ml__1 --phase offline \
#        --spans 100000:500000 490000:500000 --below 30
# walker2d-medium: the spans of the online evaluations (README):
#    P=results/aca-vs-sac-protocol; python checks/eval_spans.py $P/runs/walker2d-medium__aca_online__1 \
#        $P/runs/walker2d-medium__sac_from_sac_ml__1 $P/variants/walker2d-medium__sac_from_sac_ml_carried__1
#    python report.py results/aca-vs-sac-protocol/variants --offline-dirs results/aca-vs-sac-protocol/runs --out results/aca-vs-sac-protocol/variants/report
# SAC->SAC's actor step against the offline critic held fixed (frozen_critic_ascent.md; README):
#    P=results; python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/walker2d-medium__sac_ml__1/offline.pt \
#        $P/aca-vs-sac-protocol/runs/hopper-medium__sac_ml__1/offline.pt $P/aca-vs-sac-protocol/runs/halfcheetah-medium__sac_ml__1/offline.pt \
#        $P/aca-vs-sac-protocol/runs/walker2d-expert__sac_ml__1/offline.pt $P/hopper-protocol/runs/hopper-expert__sac_ml__1/offline.pt \
#        $P/hopper-expert-table2/runs/hopper-expert__cql__1/offline.pt | grep '^|' > $P/aca-vs-sac-protocol/frozen_critic_ascent.md
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/halfcheetah-expert__sac_ml__1/offline.pt | grep '^| half' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/hopper-medium__sac_ml__2/offline.pt | grep '^| hopper' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # seed 2 (the AVX2 machine)
#    python checks/frozen_critic_ascent.py $P/hopper-protocol/runs/hopper-expert__sac_ml__2/offline.pt | grep '^| hopper' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # seed 2 (the AVX2 machine)
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/walker2d-medium__sac_ml__2/offline.pt | grep '^| walker' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # seed 2 (the AVX2 machine)
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/halfcheetah-medium__sac_ml__2/offline.pt | grep '^| half' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # seed 2 (the AVX2 machine)
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/walker2d-expert__sac_ml__2/offline.pt | grep '^| walker' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # seed 2 (the AVX2 machine)
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/halfcheetah-expert__sac_ml__2/offline.pt | grep '^| half' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # seed 2 (the AVX2 machine)
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/hopper-medium-expert__sac_ml__1/offline.pt \
#        $P/aca-vs-sac-protocol/runs/walker2d-medium-expert__sac_ml__1/offline.pt | grep '^| [hw]' \
#        >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # medium-expert (AVX512)
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/halfcheetah-medium-expert__sac_ml__1/offline.pt \
#        | grep '^| half' >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # (AVX512)
#    python checks/frozen_critic_ascent.py $P/aca-vs-sac-protocol/runs/walker2d-medium-replay__sac_ml__1/offline.pt \
#        | grep '^| walker' >> $P/aca-vs-sac-protocol/frozen_critic_ascent.md   # medium-replay (AVX512)
# the committed copy (no replay buffers; the offline SAC+ML runs' tensorboard events too, .gitignore lets them in) and the report
#    for d in $R/*__*; do mkdir -p results/aca-vs-sac-protocol/runs/$(basename $d); \
#      cp $d/{evals.csv,diagnostics.csv,summary.json,run.json,offline.pt,aligned.pt,align_report.json,align.json,align_figure1.png} \
#         results/aca-vs-sac-protocol/runs/$(basename $d)/ 2>/dev/null || true; done
#    python report.py results/aca-vs-sac-protocol/runs --out results/aca-vs-sac-protocol/report
