"""A logged scalar of each run directory at chosen steps (from its tensorboard events), beside the
run's evaluation score at the same steps (from its evals.csv): one markdown table, a row per run.
It shows, e.g., whether a critic's values ran away before a score fell.

    python checks/run_scalars.py results/hopper-expert-table2/variants/*__awac* --tag losses/qf_values \\
        --steps 10000 20000 30000 40000 60000

A step is tensorboard's (offline updates for an offline phase; an offline+online script logs its
online steps after its offline ones) and the evaluation is the one of the run's first phase at that
step; a step with no logged value or no evaluation shows "-".
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import cli, runs  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args:
    run_dirs: tyro.conf.Positional[List[str]]
    """run directories (each with tensorboard events and evals.csv)"""
    tag: str = "losses/qf_values"
    """the tensorboard scalar to read"""
    steps: List[int] = field(default_factory=lambda: [10_000, 20_000, 40_000, 60_000])
    """the steps to show"""


def scalars(run_dir: Path, tag: str) -> dict:
    """step -> value of `tag` over all the run's event files (a resumed run writes one per start; a
    later start's value wins at a step both logged). Files are ordered by the start time in their
    names (events.out.tfevents.<unix time>.<host>...), which a copy or a checkout keeps."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def started(p: Path):
        t = p.name.split(".")[3]
        return (int(t) if t.isdigit() else 0, p.name)
    out = {}
    for f in sorted(run_dir.glob("events.out.tfevents.*"), key=started):
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags().get("scalars", []):
            out.update({e.step: e.value for e in acc.Scalars(tag)})
    return out


def evaluations(run_dir: Path) -> dict:
    """step -> normalised score of the run's first phase (offline for an offline+online script)."""
    rows = runs.read_evals(run_dir)
    return {r["step"]: r["score"] for r in rows if r["phase"] == rows[0]["phase"]}


def table(run_dirs, tag: str, steps) -> str:
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    head = "| run | " + " | ".join(f"{s // 1000}k" for s in steps) + " |"
    lines = [f"{tag} (evaluation score in brackets)", "", head, "|---|" + "---|" * len(steps)]
    for d, label in zip(map(Path, run_dirs), runs.run_labels(run_dirs)):
        vals, ev = scalars(d, tag), evaluations(d)
        cells = [f"{fmt(vals.get(s), '.4g')} ({fmt(ev.get(s), '.1f')})" for s in steps]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main():
    args = cli.cli(Args, description=__doc__)
    runs.require_evals(args.run_dirs)
    print(table(args.run_dirs, args.tag, list(args.steps)), end="")


if __name__ == "__main__":
    cli.run_main(main)
