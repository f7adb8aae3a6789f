"""Is this code's update slower than an earlier commit's? Paired runs, with their noise.

    python benchmarks/old_new.py --old dbf290c --which sac_ml --pairs 6

Checks `--old` out into a temporary git worktree, then runs `benchmarks/throughput.py --json`
(that update only, no online loop, no evaluation) in the old tree and in this one, one after the
other (the old first in odd pairs, the new first in even ones), `--pairs` times, each run in its
own process; the old commit needs a benchmarks/throughput.py with --json. Per pair: our update's
ms and the plain reference's ms (the same update written plainly, around each tree's own policy;
its time also shows how busy the machine was). Over the pairs: the mean and median change of our
ms (new against old, in %) and of the ratio to the plain reference, each with its standard
deviation and the 95% interval of the mean (Student's t), so that a slowdown can be told from
run-to-run noise: an interval that holds 0 is no slowdown the pairs can see.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from aca_common import cli  # noqa: E402

# two-sided 95% quantiles of Student's t for 1-20 degrees of freedom (beyond: 2.09, that of 20, a little wide)
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
       11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093, 20: 2.086}


@dataclass
class Args:
    old: str
    """the earlier commit (any git revision) to compare against"""
    which: Literal["sac_ml", "sac_ml_joint", "sac_ml_bf16", "aca_online", "aca_online_bf16", "cql", "cql_bf16"] = "sac_ml"
    """which update to time (as benchmarks/throughput.py --which)"""
    pairs: int = 6
    """old/new pairs of runs"""
    updates: int = 200
    """timed updates per implementation and round"""
    repeats: int = 3
    """timing rounds per run (the best counts)"""
    threads: int = 1
    """torch CPU threads of each run"""


def run_throughput(tree: Path, args: Args) -> dict:
    """One benchmarks/throughput.py run in `tree`, its JSON result for `args.which`."""
    script = tree / "benchmarks" / "throughput.py"
    help_text = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True).stdout
    no_loop = "--loop-steps" if "--loop-steps" in help_text else "--online-steps"  # the flag's earlier name
    cmd = [sys.executable, str(script), "--which", args.which, "--updates", str(args.updates), "--repeats",
           str(args.repeats), "--threads", str(args.threads), no_loop, "0", "--no-eval-cost", "--json"]
    p = subprocess.run(cmd, cwd=str(tree), capture_output=True, text=True)
    if p.returncode != 0:
        raise cli.UserError(f"benchmarks/throughput.py failed in {tree}: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(p.stdout.strip().splitlines()[-1])[args.which]


def interval(xs: list) -> tuple:
    """Mean, standard deviation and the half-width of the 95% interval of the mean."""
    m, sd = statistics.mean(xs), statistics.stdev(xs)
    return m, sd, T95.get(len(xs) - 1, 2.086) * sd / len(xs) ** 0.5


def main():
    args = cli.cli(Args, description=__doc__)
    if args.pairs < 2:
        raise cli.UserError(f"--pairs {args.pairs}: the noise needs at least 2 pairs")
    rev = subprocess.run(["git", "rev-parse", "--verify", f"{args.old}^{{commit}}"], cwd=str(ROOT),
                         capture_output=True, text=True)
    if rev.returncode != 0:
        raise cli.UserError(f"--old {args.old} is not a commit of this repository; pass a revision `git log` shows")
    tmp = Path(tempfile.mkdtemp(prefix="aca-old-")) / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(tmp), rev.stdout.strip()], cwd=str(ROOT), check=True,
                   capture_output=True)
    rows = []
    try:
        print(f"{args.which}: old = {args.old} ({rev.stdout.strip()[:7]}), new = this tree; ms per update")
        print(f"{'pair':>4}{'old ours':>10}{'old plain':>11}{'new ours':>10}{'new plain':>11}{'change':>9}"
              f"{'old ratio':>11}{'new ratio':>11}")
        for i in range(args.pairs):
            if i % 2 == 0:  # alternate which tree runs first, so that an order effect cancels over the pairs
                old, new = run_throughput(tmp, args), run_throughput(ROOT, args)
            else:
                new, old = run_throughput(ROOT, args), run_throughput(tmp, args)
            rows.append((old, new))
            print(f"{i + 1:>4}{old['ms_per_update']:>10.2f}{old['plain_ms_per_update']:>11.2f}{new['ms_per_update']:>10.2f}"
                  f"{new['plain_ms_per_update']:>11.2f}{100 * (new['ms_per_update'] / old['ms_per_update'] - 1):>8.1f}%"
                  f"{old['speedup']:>10.2f}x{new['speedup']:>10.2f}x", flush=True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tmp)], cwd=str(ROOT), capture_output=True)
    change = [100 * (n["ms_per_update"] / o["ms_per_update"] - 1) for o, n in rows]
    ratio = [n["speedup"] - o["speedup"] for o, n in rows]
    for what, xs, unit in (("our ms, new against old", change, "%"), ("ratio to the plain reference, new - old", ratio, "")):
        m, sd, hw = interval(xs)
        med = statistics.median(xs)
        verdict = "holds 0: no change the pairs can tell from their noise" if abs(m) <= hw else (
            "slower" if (m > 0) == (unit == "%") else "faster")
        print(f"{what}: mean {m:+.2f}{unit}, median {med:+.2f}{unit}, sd {sd:.2f}{unit}, 95% interval {m - hw:+.2f}{unit} to {m + hw:+.2f}{unit} "
              f"over {len(xs)} pairs ({verdict})")


if __name__ == "__main__":
    cli.run_main(main)
