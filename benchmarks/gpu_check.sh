#!/usr/bin/env bash
# The GPU check, one script (a few minutes on one GPU): every training script a few hundred steps
# on CUDA (each must finish with its result line), then the update throughput of SAC+ML, online
# ACA, CQL and CQL->BR on that card, ours against the plain CleanRL / CORL-style reference in the same run,
# fp32, --bf16 and --compile, the whole online loop, one evaluation, and from them the paper's protocol per
# dataset and seed. Writes everything under $OUT (default benchmarks/gpu_check_out/):
#   OUT=/tmp/gpu bash benchmarks/gpu_check.sh
# Commit $OUT/summary.txt and $OUT/throughput.json beside benchmarks/RESULTS.md.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-benchmarks/gpu_check_out}
mkdir -p "$OUT"
export ACA_NO_PROGRESS=1 PYTHONWARNINGS=ignore
D=$OUT/data
R=$OUT/runs
S=$OUT/summary.txt
: > "$S"
say() { echo "$*" | tee -a "$S"; }

say "date: $(date -u +%FT%TZ)  commit: $(git rev-parse --short HEAD 2>/dev/null || echo none)"
say "gpu: $(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo 'nvidia-smi missing')"
say "torch: $(python -c 'import torch; print(torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())')"

step() {  # one smoke step: its command, its wall time and its last line; a failure is named, not fatal
  local name=$1; shift
  local t0=$SECONDS
  if "$@" > "$OUT/$name.log" 2>&1; then
    say "ok   $name ($((SECONDS - t0)) s): $(grep -v '^next:' "$OUT/$name.log" | tail -n 1)"
  else
    say "FAIL $name ($((SECONDS - t0)) s, exit $?): $(tail -n 1 "$OUT/$name.log")"
  fi
}

N=${N:-300}
DEV=${DEV:-cuda}  # DEV=cpu N=40 SKIP_THROUGHPUT=1 checks the script itself on a machine without a GPU
E=(--eval-every 150 --eval-episodes 2 --device "$DEV")
step data python make_dataset.py --env hopper --levels medium --steps-per-level 20000 --out "$D"
step sac_ml python sac_ml.py --dataset "$D/hopper-medium.hdf5" --total-steps $N "${E[@]}" --run-dir "$R/sac_ml"
step sac_ml_bf16 python sac_ml.py --dataset "$D/hopper-medium.hdf5" --total-steps $N "${E[@]}" --bf16 --force-bf16 \
    --run-dir "$R/sac_ml_bf16"
step sac_ml_compile python sac_ml.py --dataset "$D/hopper-medium.hdf5" --total-steps $N "${E[@]}" --compile \
    --run-dir "$R/sac_ml_compile"
step align python align.py --ckpt "$R/sac_ml/offline.pt" --device "$DEV" --diag-samples 2000
step aca_online python aca_online.py --ckpt "$R/sac_ml/aligned.pt" --total-steps $N "${E[@]}" --run-dir "$R/aca"
step aca_online_compile python aca_online.py --ckpt "$R/sac_ml/aligned.pt" --total-steps $N "${E[@]}" --compile \
    --run-dir "$R/aca_compile"
step sac_from_sac_ml python baselines/sac.py --ckpt "$R/sac_ml/offline.pt" --total-steps $N "${E[@]}" --run-dir "$R/sac"
step cql python baselines/cql.py --dataset "$D/hopper-medium.hdf5" --total-steps $N "${E[@]}" --run-dir "$R/cql"
step cql_compile python baselines/cql.py --dataset "$D/hopper-medium.hdf5" --total-steps $N "${E[@]}" --compile \
    --run-dir "$R/cql_compile"
step cql_br python baselines/balanced_replay.py --ckpt "$R/cql/offline.pt" --total-steps $N "${E[@]}" --run-dir "$R/br"
step cql_br_compile python baselines/balanced_replay.py --ckpt "$R/cql/offline.pt" --total-steps $N "${E[@]}" --compile \
    --run-dir "$R/br_compile"
step awac python baselines/awac.py --dataset "$D/hopper-medium.hdf5" --offline-steps $N --total-steps $N "${E[@]}" --run-dir "$R/awac"
step sac_scratch python baselines/sac.py --env hopper --total-steps $N "${E[@]}" --run-dir "$R/scratch"

# throughput: every case on this card in one run (fp32 and --bf16), the online loop, an evaluation
t0=$SECONDS
if [ -n "${SKIP_THROUGHPUT:-}" ]; then
  say "throughput: skipped"
elif python benchmarks/throughput.py --device "$DEV" --which all --updates 300 --warmup 30 --repeats 3 \
     --loop-steps 500 --json > "$OUT/throughput.json" 2> "$OUT/throughput.err"; then
  python - "$OUT/throughput.json" <<'EOF' | tee -a "$S"
import json, sys
r = json.loads(open(sys.argv[1]).read().strip().splitlines()[-1])
print(f"throughput ({r['machine']}):")
for k in ("sac_ml", "sac_ml_joint", "sac_ml_bf16", "sac_ml_compile", "aca_online", "aca_online_bf16",
          "aca_online_compile", "cql", "cql_bf16", "cql_compile", "br", "br_compile"):
    if k in r:
        v = r[k]
        print(f"  {k:<16} ours {v['updates_per_s']:8.1f} upd/s   plain {v['plain_updates_per_s']:8.1f} upd/s   "
              f"ratio {v['speedup']:.2f}x")
for k in ("online_loop_env_steps_per_s", "online_loop_bf16_env_steps_per_s", "online_loop_compile_env_steps_per_s",
          "evaluation_10_episodes_s", "sample_ms"):
    if k in r:
        print(f"  {k}: {r[k]:.2f}")
for k in ("fp32", "bf16", "compile"):
    if f"protocol_estimate_{k}_s" in r:
        print(f"  paper protocol per dataset and seed ({k}): {r[f'protocol_estimate_{k}_s'] / 60:.1f} min")
EOF
  say "throughput: $((SECONDS - t0)) s"
else
  say "FAIL throughput ($((SECONDS - t0)) s): $(tail -n 1 "$OUT/throughput.err")"
fi
rm -rf "$D" "$R"  # the data and run dirs are rebuilt by the next check; the logs stay
