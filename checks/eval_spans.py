"""A run's evaluations summed up over spans of steps (from its evals.csv): per span the mean score,
how many evaluations fall below a threshold, and the lowest; then the mean of the last few. One
markdown table, a row per run. It shows where a curve is steady and where it swings, which one
final evaluation cannot.

    python checks/eval_spans.py results/hopper-expert-table2/runs/hopper-expert__sac_from_cql__1 \\
        --spans 1000:27000 28000:60000 61000:100000 --below 90 --last 10

A span A:B holds the evaluations at steps A to B, both included, of the chosen phase.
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
    """run directories (each with an evals.csv)"""
    spans: List[str] = field(default_factory=lambda: ["1000:27000", "28000:60000", "61000:100000"])
    """spans of steps A:B (both included)"""
    below: float = 90.0
    """count the evaluations below this normalised score"""
    last: int = 10
    """the mean of this many last evaluations (0 = none)"""
    phase: str = "online"
    """the phase whose evaluations are read"""


def parse_span(text: str) -> tuple:
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise cli.UserError(f"--spans {text}: a span is two step numbers A:B, e.g. 1000:27000") from None
    if a > b:
        raise cli.UserError(f"--spans {text}: A must not exceed B")
    return a, b


def summary(scores: list, below: float) -> str:
    """'mean (k of n below X; min m)' of a span's scores, '-' for none."""
    if not scores:
        return "-"
    n_below = sum(s < below for s in scores)
    return f"{sum(scores) / len(scores):.1f} ({n_below} of {len(scores)} below {below:g}; min {min(scores):.1f})"


def table(run_dirs, spans, below: float, last: int, phase: str) -> str:
    head = "| run | " + " | ".join(f"{a // 1000}k-{b // 1000}k" for a, b in spans) + (f" | last {last} |" if last else " |")
    lines = [head, "|---|" + "---|" * (len(spans) + bool(last))]
    for d, label in zip(map(Path, run_dirs), runs.run_labels(run_dirs)):
        rows = [r for r in runs.read_evals(d) if r["phase"] == phase]
        if not rows:
            raise cli.UserError(f"{d}/evals.csv has no {phase} evaluations; pass --phase offline for an offline run")
        cells = [summary([r["score"] for r in rows if a <= r["step"] <= b], below) for a, b in spans]
        if last:
            tail = [r["score"] for r in rows[-last:]]
            cells.append(f"{sum(tail) / len(tail):.1f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main():
    args = cli.cli(Args, description=__doc__)
    runs.require_evals(args.run_dirs)
    print(table(args.run_dirs, [parse_span(s) for s in args.spans], args.below, args.last, args.phase), end="")


if __name__ == "__main__":
    cli.run_main(main)
