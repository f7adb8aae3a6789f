#!/usr/bin/env bash
# SAC+ML fp32 vs --bf16 on built-in hopper-medium, 50k offline iterations, seeds 1-3.
# Two chains run side by side (one per core): fp32 seeds 1,2,3 and bf16 seeds 1,2,3.
# Re-running resumes: a finished run (summary.json) is skipped, a started one continues from its checkpoint.
set -u
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
chain() {  # $1: fp32 | bf16
    for seed in 1 2 3; do
        dir=runs/sac-ml-bf16-check/hopper-medium/sac_ml_$1__$seed
        [ -f "$dir/summary.json" ] && continue
        extra=(); [ "$1" = bf16 ] && extra=(--bf16)
        if [ -f "$dir/offline.pt" ]; then extra+=(--resume); fi
        $PY sac_ml.py --env hopper --level medium --seed $seed --total-steps 50000 --eval-every 1000 \
            --ckpt-every 5000 --run-dir "$dir" "${extra[@]}" > "$dir.log" 2>&1 || echo "failed: $dir" >&2
    done
}
mkdir -p runs/sac-ml-bf16-check/hopper-medium
chain fp32 & chain bf16 & wait
