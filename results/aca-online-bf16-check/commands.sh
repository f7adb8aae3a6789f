#!/usr/bin/env bash
# Online ACA fp32 vs --bf16 from the same aligned checkpoints: the fp32 SAC+ML runs of
# results/sac-ml-bf16-check (50k iterations, hopper-medium, seeds 1 and 2), aligned once each,
# then 10k online steps with evaluations every 500. Two chains side by side (fp32, bf16).
# Re-running skips finished runs and resumes started ones.
set -u
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
OFF=runs/sac-ml-bf16-check/hopper-medium
mkdir -p runs/aca-online-bf16-check/hopper-medium
for seed in 1 2; do
    [ -f "$OFF/sac_ml_fp32__$seed/aligned.pt" ] && continue
    t0=$(date +%s.%N)
    $PY align.py --ckpt "$OFF/sac_ml_fp32__$seed/offline.pt" --seed $seed
    echo "align seed $seed: $(echo "$(date +%s.%N) - $t0" | bc) s" >> runs/aca-online-bf16-check/align_times.txt
done
chain() {  # $1: fp32 | bf16
    for seed in 1 2; do
        dir=runs/aca-online-bf16-check/hopper-medium/aca_$1__$seed
        [ -f "$dir/summary.json" ] && continue
        extra=(); [ "$1" = bf16 ] && extra=(--bf16)
        if [ -f "$dir/online.pt" ]; then extra+=(--resume); fi
        $PY aca_online.py --ckpt "$OFF/sac_ml_fp32__$seed/aligned.pt" --seed $seed --total-steps 10000 \
            --eval-every 500 --ckpt-every 5000 --run-dir "$dir" "${extra[@]}" > "$dir.log" 2>&1 || echo "failed: $dir" >&2
    done
}
mkdir -p runs/aca-online-bf16-check/hopper-medium
chain fp32 & chain bf16 & wait
