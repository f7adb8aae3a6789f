#!/usr/bin/env bash
# Every committed report from the committed run directories, run from the repository root:
#   bash results/regenerate.sh
# (report.py replaces only the files it wrote itself; each study's commands.sh says how its runs ran).
set -euo pipefail
cd "$(dirname "$0")/.."
r() { python report.py "$@" > /dev/null; }
# the front page's table and one Table 2 over every protocol dataset
r results/hopper-protocol/runs/hopper-expert__* results/aca-vs-sac-protocol/runs results/hopper-expert-table2/runs \
    results/awac-medium/runs --out results/report --into README.md
r results/aca-vs-sac-protocol/runs --out results/aca-vs-sac-protocol/report --into results/aca-vs-sac-protocol/README.md
r results/aca-vs-sac-protocol/variants --offline-dirs results/aca-vs-sac-protocol/runs --out results/aca-vs-sac-protocol/variants/report
r results/hopper-protocol/runs --out results/hopper-protocol/report --into results/hopper-protocol/README.md
r results/hopper-protocol/variants --offline-dirs results/hopper-protocol/runs --out results/hopper-protocol/variants/report
r results/hopper-expert-table2/runs results/hopper-protocol/runs/hopper-expert__* --out results/hopper-expert-table2/report \
    --table-methods 'CQL->SAC' 'CQL->BR' AWAC --into results/hopper-expert-table2/README.md
r results/hopper-expert-table2/variants/hopper-expert__*cql* --offline-dirs results/hopper-expert-table2/runs \
    --out results/hopper-expert-table2/variants/report_cql
r results/awac-medium/runs --out results/awac-medium/report --table-methods AWAC --into results/awac-medium/README.md
r results/hopper-study/runs --out results/hopper-study/report
# the short study's report predates its two 20k-step runs (beta 15, SAC->SAC 20k), which it leaves out
r $(ls -d results/hopper-medium-short/hopper-medium__* | grep -v -e beta15 -e _20k) --out results/hopper-medium-short/report
