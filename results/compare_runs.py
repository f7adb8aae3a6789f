"""Compare fp32 and --bf16 runs of the same seeds (results/*-bf16-check): a Markdown table per seed of
the final score, the mean of the last 10 evaluations and the mean of all, then the mean and spread
over seeds, then the mean over seeds of each window of 10 evaluations, from each run's evals.csv.

    python results/compare_runs.py results/sac-ml-bf16-check/runs/hopper-medium sac_ml offline
    python results/compare_runs.py results/aca-online-bf16-check/runs/hopper-medium aca online
"""

import csv
import statistics as st
import sys
from pathlib import Path


def scores(run: Path, phase: str) -> list:
    return [float(r["normalized_score"]) for r in csv.DictReader(open(run / "evals.csv")) if r["phase"] == phase]


def main(root: str, prefix: str, phase: str) -> None:
    root = Path(root)
    seeds = sorted({p.name.split("__")[1] for p in root.glob(f"{prefix}_*__*") if p.is_dir()}, key=int)
    print(f"| seed | fp32: final | last 10 evals | all evals | bf16: final | last 10 evals | all evals |")
    print("|---|---|---|---|---|---|---|")
    per = {"fp32": [], "bf16": []}
    for seed in seeds:
        cells = [seed]
        for kind in ("fp32", "bf16"):
            run = root / f"{prefix}_{kind}__{seed}"
            if not (run / "summary.json").is_file():
                cells += ["(running)"] * 3
                continue
            sc = scores(run, phase)
            row = (sc[-1], st.mean(sc[-10:]), st.mean(sc))
            per[kind].append(row)
            cells += [f"{x:.1f}" for x in row]
        print("| " + " | ".join(cells) + " |")
    cells = ["mean ± sd"]
    for kind in ("fp32", "bf16"):
        for j in range(3):
            v = [r[j] for r in per[kind]]
            cells.append(f"{st.mean(v):.1f} ± {st.stdev(v):.1f}" if len(v) > 1 else "-")
    print("| " + " | ".join(cells) + " |")
    # the curve in windows of 10 evaluations (after the one at step 0), mean over seeds
    curves = {k: [scores(root / f"{prefix}_{k}__{sd}", phase) for sd in seeds
                  if (root / f"{prefix}_{k}__{sd}" / "summary.json").is_file()] for k in ("fp32", "bf16")}
    n = min(len(c) for cs in curves.values() for c in cs)
    wins = [(a, min(a + 10, n)) for a in range(1, n, 10)]
    print()
    print("| evaluations | " + " | ".join(f"{a}-{b - 1}" for a, b in wins) + " |")
    print("|---|" + "---|" * len(wins))
    for k, cs in curves.items():
        print(f"| {k} (mean of {len(cs)} seeds) | " +
              " | ".join(f"{st.mean(st.mean(c[a:b]) for c in cs):.1f}" for a, b in wins) + " |")


if __name__ == "__main__":
    main(*sys.argv[1:4])
