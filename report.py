"""Turn run directories into the paper's Table 2, Figure 2 and the transfer drop.

    python report.py runs/sweep --out runs/sweep-report

Reads every online run under the given directories (their summary.json and evals.csv, and the
offline run each one started from) and writes into --out:
  table2.md / table2.csv   final online normalised score (mean +- std over seeds) with, in
                           parentheses, the change against the last offline score; under each
                           dataset the paper's Table 2 row for it (D4RL's file), and where a
                           CQL method ran on one of Table 12's datasets, that row too (CQL
                           trained 1M updates longer, Appendix N); a totals row
  figure2.png              learning curves in Figure 2's grid (levels by rows, envs by columns):
                           offline updates left of the transfer, online steps right of it, mean
                           with a std band over seeds
  curves.csv               the numbers behind figure2.png
  transfer_drop.md / .csv  min normalised score over the first 20 online evaluations minus the
                           last offline score, per method and dataset (negative = a drop), and
                           the mean of the first 20 online evaluations as a share of the mean of
                           the last 10 offline ones
  runs.md / runs.csv       per run (dataset, method, seed): the last offline score, the minimum
                           and the mean of the first 20 online evaluations, the final score and
                           the delta
  diagnostics.md / .csv    per online run, its diagnostics.csv row at each of --diag-steps (k, alpha,
                           the critic's TD error, the action-gradient norms, the policy's drift
                           from pi0) beside its evaluation at that step
  aggregate.md / .csv      per method over all its runs: mean and std, and the interquartile
                           mean with a 95% stratified-bootstrap interval (rliable's definitions,
                           written out here: rliable 1.2 does not import beside pandas 3)

Rows are datasets by env, level and source (a Minari, a built-in and a D4RL hopper-medium stay
apart), and by data file where runs of one source name different files (a built-in level
re-pinned; an online run that read no data is counted on its offline run's file). A cell over one
seed says n=1 instead of a standard deviation of 0. Runs of one method on one dataset that ran
different online lengths (a short variant beside a full run) are not averaged together: there
each method names its length, e.g. "SAC->ACA (30,000 steps)".
"""

from __future__ import annotations

import csv
import functools
import json
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from aca_common.checkpoints import load_checkpoint
from aca_common.cli import UserError, cli, run_main
from aca_common.datasets import trained_data
from aca_common.envs import LEVELS
from aca_common.runs import read_evals
from aca_common import plots

import numpy as np
from tyro.conf import Positional

# The paper's Table 2 (D4RL's files): the score at 100k online steps and its change from the end of
# offline training, per (env, level) and method.
PAPER_METHODS = ("SAC->SAC", "CQL->SAC", "AWAC", "CQL->BR", "SAC->ACA")
PAPER_TABLE2 = {(env, level): dict(zip(PAPER_METHODS, cells)) for (env, level), cells in {
    ("halfcheetah", "random"): [(54.60, 37.31), (54.00, 28.70), (34.26, 18.94), (84.36, 59.06), (72.60, 55.31)],
    ("hopper", "random"): [(17.62, 9.69), (1.37, 0.72), (16.85, 3.03), (29.80, 29.15), (81.85, 73.92)],
    ("walker2d", "random"): [(3.86, 0.50), (3.91, 3.25), (4.15, -0.58), (10.05, 9.39), (12.42, 9.06)],
    ("halfcheetah", "medium"): [(75.20, 28.86), (69.52, 21.10), (50.48, 1.54), (82.95, 34.52), (66.58, 20.25)],
    ("hopper", "medium"): [(73.39, 19.08), (89.77, 16.30), (97.53, 24.48), (98.14, 24.67), (96.54, 42.24)],
    ("walker2d", "medium"): [(79.63, -1.53), (81.78, -0.70), (1.93, -0.54), (76.36, -6.11), (74.66, -6.50)],
    ("halfcheetah", "medium-replay"): [(68.90, 26.37), (63.91, 18.01), (46.84, 2.42), (78.36, 32.46), (59.03, 16.50)],
    ("hopper", "medium-replay"): [(74.04, 25.22), (92.01, -3.95), (95.98, 0.00), (97.25, 1.28), (85.54, 36.72)],
    ("walker2d", "medium-replay"): [(85.40, 23.21), (79.28, 0.89), (80.81, 2.97), (100.06, 21.68), (85.17, 22.98)],
    ("halfcheetah", "medium-expert"): [(82.15, -11.38), (87.85, 46.77), (68.75, 32.30), (91.80, 50.73), (93.74, 0.21)],
    ("hopper", "medium-expert"): [(65.44, -27.64), (80.46, -13.26), (73.13, 47.50), (78.51, -15.22), (98.02, 4.94)],
    ("walker2d", "medium-expert"): [(87.18, -20.95), (107.03, -2.63), (45.21, 4.45), (104.43, -5.22), (110.54, 2.42)],
    ("halfcheetah", "expert"): [(38.17, -55.42), (55.39, 6.86), (21.23, 14.83), (79.69, 31.16), (93.14, -0.46)],
    ("hopper", "expert"): [(28.20, -82.68), (67.88, -15.48), (57.97, -12.85), (68.55, -14.81), (110.21, -0.67)],
    ("walker2d", "expert"): [(67.76, -40.45), (81.92, -27.24), (110.68, 0.80), (110.65, 1.50), (109.59, 1.38)],
}.items()}

# The paper's Table 12 (Appendix N): CQL trained 1M updates beyond the protocol's 500k on three
# datasets, then CQL->SAC and CQL->BR from it (SAC->ACA as in Table 2), for the same cells.
PAPER_TABLE12 = {
    ("halfcheetah", "medium-expert"): {"CQL->SAC": (93.94, 28.75), "CQL->BR": (96.35, 31.17), "SAC->ACA": (93.74, 0.21)},
    ("halfcheetah", "expert"): {"CQL->SAC": (94.88, -0.98), "CQL->BR": (97.67, 1.82), "SAC->ACA": (93.14, -0.46)},
    ("hopper", "expert"): {"CQL->SAC": (94.56, -13.95), "CQL->BR": (79.32, -29.19), "SAC->ACA": (110.21, -0.67)},
}

METHOD_ORDER = ("SAC->SAC", "CQL->SAC", "AWAC", "CQL->BR", "SAC->ACA", "CQL->ACA", "SAC->ACA (BC only)",
                "SAC->ACA (R init by Q)", "SAC", "SAC->BR")


README_METHODS = ("SAC->ACA", "SAC->SAC")  # results_table.md's methods: the paper's central comparison


@dataclass
class Args:
    run_dirs: Positional[tuple[str, ...]] = ()
    """run directories, or folders holding them (searched recursively)"""
    out: str = "report"
    """output directory (refused where it holds a report of other run directories, unless --overwrite)"""
    first_evals: int = 20
    """online evaluations the transfer drop looks at"""
    offline_dirs: tuple[str, ...] = ()
    """folders holding offline runs moved from their recorded paths (the online run's own folder is tried first)"""
    diag_steps: tuple[int, ...] = (1000, 10000, 100000)
    """online steps at which diagnostics.md shows each run's diagnostics"""
    overwrite: bool = False
    """replace report files in --out that report.py did not write"""
    table_methods: tuple[str, ...] = README_METHODS
    """the methods of results_table.md (the front page's table)"""
    into: Optional[str] = None
    """also write results_table.md into this Markdown file, between its report.py results_table markers"""


def read_diagnostics(run_dir: Path) -> dict:
    """step -> {column: value} of an online run's diagnostics.csv (empty where it has none)."""
    f = run_dir / "diagnostics.csv"
    if not f.is_file():
        return {}
    out = {}
    with f.open() as fh:
        try:
            for r in csv.DictReader(fh):
                if r.get("phase", "online") == "online":
                    out[int(r["step"])] = {k: float(v) for k, v in r.items() if k not in ("phase", "step") and v != ""}
        except (KeyError, TypeError, ValueError, csv.Error):
            raise UserError(f"{f} is truncated or not a diagnostics.csv (a row lacks a step or has a non-number); "
                              "re-run or --resume that run, or move it out of the report's folders") from None
    return out


def read_summary(f: Path) -> dict:
    try:
        s = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        s = None
    if not isinstance(s, dict):
        raise UserError(f"{f} is truncated or not a run's summary (JSON object); re-run or --resume that run, or "
                          "move it out of the report's folders")
    return s


def collect(run_dirs, offline_dirs=()) -> list:
    """One record per finished online run: method, dataset, seed, scores and curves."""
    recs, seen, unfinished, no_curve, offline_runs, found = [], set(), [], [], [], []
    used_offline, twins = set(), []
    for root in run_dirs:
        root = Path(root)
        if not root.exists():
            raise UserError(f"{root} does not exist")
        found += [f.parent.resolve() for m in RUN_FILES for f in root.rglob(m)]  # every run dir, to list what is left out
        for ckpt in sorted(root.rglob("online.pt")):  # an online run without a summary has not finished
            if not (ckpt.parent / "summary.json").is_file():
                unfinished.append(ckpt.parent.resolve())
        for summ in sorted(root.rglob("summary.json")):
            d = summ.parent
            if d.resolve() in seen:  # overlapping folders name a run once
                continue
            seen.add(d.resolve())
            s = read_summary(summ)
            if "method" not in s or s.get("offline_normalized_score", "absent") == "absent":
                offline_runs.append(d.resolve())  # an offline run: reached through its online runs
                continue
            missing = [k for k in ("seed", "final_normalized_score") if k not in s]
            if missing:
                raise UserError(f"{summ} lacks {', '.join(missing)}; re-run or --resume that run, or move it out of "
                                  "the report's folders")
            ev = read_evals(d)
            online = [e for e in ev if e["phase"] == "online"]
            offline = [e for e in ev if e["phase"] == "offline"]  # AWAC keeps both phases in one dir
            od = None
            if s.get("offline_run_dir"):
                od = Path(s["offline_run_dir"])
                if not od.is_dir():  # copied elsewhere (results/): the offline run beside it, or in --offline-dirs
                    od = next((p / od.name for p in (d.parent, *map(Path, offline_dirs)) if (p / od.name).is_dir()),
                              d.parent / od.name)
            if not offline and od is not None:
                offline = [e for e in read_evals(od) if e["phase"] == "offline"]
                if not offline:
                    no_curve.append((d, Path(s["offline_run_dir"]).name))
            # the data file: the run's own record, else its offline run's (an online run that read no data)
            data = s.get("data") or (offline_data(od) if od is not None else None) or {}
            # one run copied to two places has the same summary; two runs of one method and seed (variants
            # from other checkpoints) differ in their scores
            key = (s["method"], s.get("dataset") or "", s.get("env"), s.get("level"), s["seed"], s.get("steps"),
                   s["final_normalized_score"], s.get("offline_normalized_score"))
            twin = next((r for r in recs if r["key"] == key), None)
            if twin is not None:  # the same run in two places (a copy under results/ and its run dir)
                print(f"counted once: {d} is the same run as {twin['run_dir']} ({key[0]}, {key[2]}-{key[3]}, seed "
                      f"{key[4]})", flush=True)
                twins.append(d.resolve())
                continue
            if od is not None:
                used_offline.add(od.resolve())
            source = s.get("dataset") or ""
            source = source[len("file:"):] if source.startswith("file:") else source  # one file, named two ways
            recs.append(dict(method=s["method"], source=source, file=data.get("file"),
                             env=s.get("env", "?"), level=s.get("level", "?"), seed=s["seed"],
                             final=s["final_normalized_score"], offline_score=s.get("offline_normalized_score"),
                             steps=s.get("steps"), scratch=s["method"].split(" [")[0] == "SAC",  # SAC from scratch, a changed flag or not
                             online=online, offline=offline, diag=read_diagnostics(d), run_dir=str(d), key=key))
    # one source built into two different files (a built-in level re-pinned) is two datasets: where
    # the summaries record different files for one source, each run's source names its file
    files = defaultdict(set)
    for r in recs:
        if r["file"]:
            files[(r["env"], r["level"], r["source"])].add(r["file"])
    for r in recs:
        if r["file"] and len(files[(r["env"], r["level"], r["source"])]) > 1:
            r["source"] = f"{r['source']} [{r['file']}]"
    # rows are (env, level, dataset source): a Minari, a built-in and a D4RL "hopper-medium" stay
    # apart, and a row names its source only where its env-level has more than one
    sources = defaultdict(set)
    for r in recs:
        if not r["scratch"]:
            sources[(r["env"], r["level"])].add(r["source"])
    for r in recs:
        r["dataset"] = label(r["env"], r["level"], r["source"], sources)
    # SAC from scratch uses no dataset: it stands in every row of its env
    scratch = [r for r in recs if r["scratch"]]
    recs = [r for r in recs if not r["scratch"]]
    for r in scratch:
        rows = [(lv, src) for (env, lv), srcs in sorted(sources.items()) if env == r["env"] for src in sorted(srcs)]
        for lv, src in rows or [(r["level"], "")]:
            recs.append(dict(r, level=lv, source=src, dataset=label(r["env"], lv, src, sources)))
    # runs of one method on one dataset that ran different online lengths (a short variant beside a
    # full one) are not averaged together: there each run's method names its length
    lengths = defaultdict(set)
    for r in recs:
        lengths[(r["dataset"], r["method"])].add(r["steps"])
    for r in recs:
        if len(lengths[(r["dataset"], r["method"])]) > 1:
            r["method"] += f" ({r['steps']:,} steps)" if r["steps"] is not None else " (steps not recorded)"
    for d, name in no_curve:
        print(f"no offline curve for {d}: its offline run {name} is neither at its recorded path, nor beside it, nor "
              "in --offline-dirs (which names where to look); its last offline score is the summary's", flush=True)
    counted = {Path(r["run_dir"]).resolve() for r in recs} | set(twins)  # a twin was named above
    for d in dict.fromkeys(found):  # every run dir found and not counted, with the reason
        if d in counted:
            continue
        if d in unfinished:
            why = "not finished: online.pt, no summary.json"
        elif d in offline_runs:
            why = ("an offline run: its curve and score stand in its online runs' rows" if d in used_offline
                   else "an offline run that no online run here names")
        elif (d / "summary.json").is_file():
            why = "its summary.json names no method and offline score"
        else:
            why = "not finished: no summary.json"
        print(f"left out ({why}): {d}", flush=True)
    if not recs:
        raise UserError(f"no finished online runs (summary.json with a method) under {', '.join(map(str, run_dirs))}")
    return recs


@functools.lru_cache(maxsize=None)  # online runs of one offline run share it: its checkpoint is read once
def offline_data(od: Path) -> Optional[dict]:
    """The data record of an offline run: its summary.json's or run.json's, else what its checkpoint's
    meta says it trained on (runs made before the records named their data); None where none says.
    Read-only for callers (cached)."""
    for name in ("summary.json", "run.json"):
        try:
            data = json.loads((od / name).read_text()).get("data")
        except (OSError, ValueError, AttributeError):
            continue
        if data:
            return data
    if (od / "offline.pt").is_file():
        try:
            return trained_data(load_checkpoint(od / "offline.pt")["meta"])
        except UserError:
            return None
    return None


def label(env: str, level: str, source: str, sources: dict) -> str:
    base = f"{env}-{level}"
    return base if len(sources.get((env, level), ())) <= 1 else f"{base} ({source or 'no dataset'})"


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the scores (rliable's aggregate_iqm)."""
    x = np.sort(np.asarray(x, dtype=float).ravel())
    n = len(x)
    lo = int(np.floor(0.25 * n))
    return float(x[lo:n - lo].mean())


def iqm_ci(per_task: list, reps: int = 2000, seed: int = 0) -> tuple:
    """IQM over all runs of all tasks with a 95% stratified-bootstrap interval: each bootstrap
    sample redraws the runs within every task (dataset) with replacement (rliable's
    StratifiedBootstrap, percentile interval)."""
    rng = np.random.default_rng(seed)
    point = iqm(np.concatenate(per_task))
    boots = [iqm(np.concatenate([t[rng.integers(0, len(t), len(t))] for t in per_task])) for _ in range(reps)]
    return point, float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def aggregate(recs, out: Path) -> str:
    """Per method, over every run it has: mean and std of the final scores, and their IQM with a
    95% stratified-bootstrap interval across datasets (the field's standard for few seeds)."""
    lines = ["| method | datasets | runs | final mean±std | final IQM [95% CI] | delta IQM [95% CI] |",
             "|---|---|---|---|---|---|"]
    rows = []
    for m in ordered({r["method"] for r in recs}):
        by_ds = defaultdict(list)
        for r in recs:
            if r["method"] == m:
                by_ds[r["dataset"]].append(r)
        finals = [np.array([r["final"] for r in rs]) for rs in by_ds.values()]
        deltas = [np.array([r["final"] - r["offline_score"] for r in rs if r["offline_score"] is not None])
                  for rs in by_ds.values()]
        deltas = [d for d in deltas if len(d)]
        allf = np.concatenate(finals)
        f_iqm = iqm_ci(finals)
        d_iqm = iqm_ci(deltas) if deltas else None
        n = len(allf)

        def fmt(t):
            return "-" if t is None else (f"{t[0]:.2f} (n=1)" if n == 1 else f"{t[0]:.2f} [{t[1]:.2f}, {t[2]:.2f}]")

        lines.append(f"| {m} | {len(by_ds)} | {n} | {allf.mean():.2f}{spread(allf)} | {fmt(f_iqm)} | {fmt(d_iqm)} |")
        rows.append(dict(method=m, datasets=len(by_ds), runs=n, final_mean=allf.mean(), final_std=allf.std(),
                         final_iqm=f_iqm[0], final_iqm_lo=f_iqm[1], final_iqm_hi=f_iqm[2],
                         delta_iqm=d_iqm[0] if d_iqm else "", delta_iqm_lo=d_iqm[1] if d_iqm else "",
                         delta_iqm_hi=d_iqm[2] if d_iqm else ""))
    md = "\n".join(lines) + "\n"
    (out / "aggregate.md").write_text(md)
    with (out / "aggregate.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return md


def method_rank(m: str) -> tuple:
    """Where a method sorts: the paper's methods in METHOD_ORDER, then the others by name."""
    return (METHOD_ORDER.index(m) if m in METHOD_ORDER else 99, m)


def ordered(methods):
    return sorted(methods, key=method_rank)


def table2(recs, out: Path) -> str:
    cells = defaultdict(list)
    for r in recs:
        cells[(r["dataset"], r["method"])].append(r)
    methods = ordered({r["method"] for r in recs})
    level_rank = {lv: i for i, lv in enumerate(LEVELS)}
    datasets = sorted({r["dataset"] for r in recs},
                      key=lambda d: (level_rank.get(d.split("-", 1)[1].split(" ")[0], 9), d))
    env_level = {r["dataset"]: (r["env"], r["level"]) for r in recs}
    lines = ["| dataset | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    rows_csv = []
    totals = {m: [0.0, 0.0, 0, 0] for m in methods}  # sum of finals, sum of deltas, cells, cells with a delta
    for ds in datasets:
        row = [ds]
        paper = PAPER_TABLE2.get(env_level[ds], {})
        for m in methods:
            rs = cells.get((ds, m), [])
            if not rs:
                row.append("-")
                continue
            final = np.array([r["final"] for r in rs])
            deltas = np.array([r["final"] - r["offline_score"] for r in rs if r["offline_score"] is not None])
            d10 = np.array([r["final"] - last10(r) for r in rs if last10(r) is not None])
            d_txt = f" ({deltas.mean():+.2f}" + (f" / {d10.mean():+.2f})" if len(d10) == len(rs) else ")") if len(deltas) else ""
            row.append(f"{final.mean():.2f}{spread(final)}{d_txt}")
            totals[m][0] += final.mean()
            totals[m][1] += deltas.mean() if len(deltas) else 0.0
            totals[m][2] += 1
            totals[m][3] += 1 if len(deltas) else 0
            p_final, p_delta = paper.get(m, ("", ""))
            rows_csv.append(dict(dataset=ds, method=m, seeds=len(rs), final_mean=final.mean(), final_std=final.std(),
                                 delta_mean=deltas.mean() if len(deltas) else "", delta_std=deltas.std() if len(deltas) else "",
                                 delta10_mean=d10.mean() if len(d10) == len(rs) else "",
                                 delta10_std=d10.std() if len(d10) == len(rs) else "",
                                 paper_final=p_final, paper_delta=p_delta))
        lines.append("| " + " | ".join(row) + " |")
        if paper:
            lines.append(f"| *paper ({env_level[ds][0]}-{env_level[ds][1]}, D4RL)* | " + " | ".join(
                f"*{paper[m][0]:.2f} ({paper[m][1]:+.2f})*" if m in paper else "-" for m in methods) + " |")
        longer = PAPER_TABLE12.get(env_level[ds], {})
        if any(m.startswith("CQL->") and (ds, m) in cells for m in longer):  # only where a CQL method ran on it
            lines.append("| *paper, CQL 1.5M updates (Table 12)* | " + " | ".join(
                f"*{longer[m][0]:.2f} ({longer[m][1]:+.2f})*" if m in longer else "-" for m in methods) + " |")
    lines.append("| **total** | " + " | ".join(
        (f"{t[0]:.2f}" + (f" ({t[1]:+.2f})" if t[3] else "")) if t[2] else "-" for t in totals.values()) + " |")
    md = TABLE2_CAPTION + "\n\n" + "\n".join(lines) + "\n"
    (out / "table2.md").write_text(md)
    with (out / "table2.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows_csv[0]))
        w.writeheader()
        w.writerows(rows_csv)
    return md


TABLE2_CAPTION = ("The score at the end of the online phase, mean±std over seeds, and in parentheses its change from "
                  "the last offline evaluation (Table 2's measure) / from the mean of the last 10 offline evaluations.")


def last10(r: dict, n: int = 10) -> Optional[float]:
    """The mean of a run's last `n` offline evaluations (None where its offline curve is not at hand)."""
    off = [e["score"] for e in r["offline"][-n:]]
    return float(np.mean(off)) if off else None


def spread(v) -> str:
    """'±std' over seeds, or ' (n=1)' where one seed leaves no spread to report."""
    return f"±{np.std(v):.2f}" if len(v) > 1 else " (n=1)"


def per_run(recs, out: Path, first: int) -> str:
    """One row per run: last offline, min and mean over the first `first` online evaluations, final, delta."""
    fields = ["dataset", "method", "seed", "last_offline", f"min_first_{first}", f"mean_first_{first}", "final",
              "delta", "drop", "last_10_offline", "delta_10", "transfer"]
    rows = []
    for r in recs:
        off = r["offline_score"]
        first_scores = [e["score"] for e in r["online"][:first]]
        mn = min(first_scores) if first_scores else None
        mean = float(np.mean(first_scores)) if first_scores else None
        off10 = last10(r)
        rows.append(dict(dataset=r["dataset"], method=r["method"], seed=r["seed"], last_offline=off,
                         **{f"min_first_{first}": mn, f"mean_first_{first}": mean}, final=r["final"],
                         delta=None if off is None else r["final"] - off,
                         drop=None if off is None or mn is None else mn - off,
                         last_10_offline=off10, delta_10=None if off10 is None else r["final"] - off10,
                         transfer=transfer_verdict(r, first)))
    rows.sort(key=lambda x: (x["dataset"], *method_rank(x["method"]), x["seed"]))

    def fmt(v, sign=False):
        return "-" if v is None else (f"{v:+.2f}" if sign else f"{v:.2f}")

    lines = [f"| dataset | method | seed | last offline | min of first {first} online | mean of first {first} online | "
             "final | delta | drop | last-10 offline mean | delta from it | transfer |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for x in rows:
        lines.append(f"| {x['dataset']} | {x['method']} | {x['seed']} | {fmt(x['last_offline'])} | "
                     f"{fmt(x[f'min_first_{first}'])} | {fmt(x[f'mean_first_{first}'])} | {fmt(x['final'])} | "
                     f"{fmt(x['delta'], True)} | {fmt(x['drop'], True)} | {fmt(x['last_10_offline'])} | "
                     f"{fmt(x['delta_10'], True)} | {x['transfer'] or '-'} |")
    md = "\n".join(lines) + "\n"
    (out / "runs.md").write_text(md)
    with (out / "runs.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    return md


# diagnostics.csv's columns in the order diagnostics.md shows them (a run has those of its script)
DIAG_COLUMNS = ("k", "alpha", "td_mean", "td_std", "barrier_frac", "grad_r_norm", "grad_prior_norm", "grad_q_norm",
                "drift", "online_frac")


def diagnostics(recs, out: Path, steps) -> str:
    """Per online run and step of `steps`: the evaluation's score there and the run's
    diagnostics.csv row at that step (columns it lacks stay empty)."""
    runs = sorted((r for r in recs if r["diag"]), key=lambda r: (r["dataset"], *method_rank(r["method"]), r["seed"]))
    cols = [c for c in DIAG_COLUMNS if any(c in row for r in runs for row in r["diag"].values())]
    rows = []
    for r in runs:
        score = {e["step"]: e["score"] for e in r["online"]}
        for st in steps:
            if st in r["diag"]:
                rows.append(dict(dataset=r["dataset"], method=r["method"], seed=r["seed"], step=st,
                                 score=score.get(st, ""), **{c: r["diag"][st].get(c, "") for c in cols}))
    lines = ["| dataset | method | seed | step | score | " + " | ".join(cols) + " |",
             "|---" * (5 + len(cols)) + "|"]
    for x in rows:
        cells = [f"{x[c]:.2f}" if isinstance(x[c], float) else str(x[c]) for c in ["score", *cols]]
        lines.append(f"| {x['dataset']} | {x['method']} | {x['seed']} | {x['step']} | " + " | ".join(cells) + " |")
    md = "\n".join(lines) + "\n"
    (out / "diagnostics.md").write_text(md)
    with (out / "diagnostics.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["dataset", "method", "seed", "step", "score", *cols])
        w.writeheader()
        w.writerows(rows)
    return md


def transfer_drop(recs, out: Path, first: int, last_offline: int = 10) -> str:
    """Per method and dataset: the drop, min over the first `first` online evaluations minus the
    last offline score, and the share, the mean of the first `first` online evaluations over the
    mean of the last `last_offline` offline ones (where the run's offline curve is at hand)."""
    drops, shares = defaultdict(list), defaultdict(list)
    for r in recs:
        if r["offline_score"] is None or not r["online"]:
            continue
        first_scores = [e["score"] for e in r["online"][:first]]
        drops[(r["dataset"], r["method"])].append(min(first_scores) - r["offline_score"])
        off = [e["score"] for e in r["offline"][-last_offline:]]
        if off and np.mean(off) > 0:
            shares[(r["dataset"], r["method"])].append(np.mean(first_scores) / np.mean(off))
    lines = [f"| dataset | method | seeds | drop (mean±std) | first-{first} mean / last-{last_offline} offline mean |",
             "|---|---|---|---|---|"]
    rows = []
    for (ds, m), v in sorted(drops.items()):
        v, sh = np.array(v), np.array(shares.get((ds, m), []))
        sh_txt = f"{sh.mean():.2f}{spread(sh)}" if len(sh) else "-"
        lines.append(f"| {ds} | {m} | {len(v)} | {v.mean():+.2f}{spread(v)} | {sh_txt} |")
        rows.append(dict(dataset=ds, method=m, seeds=len(v), drop_mean=v.mean(), drop_std=v.std(),
                         share_mean=sh.mean() if len(sh) else "", share_std=sh.std() if len(sh) else ""))
    md = "\n".join(lines) + "\n"
    (out / "transfer_drop.md").write_text(md)
    with (out / "transfer_drop.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["dataset", "method", "seeds", "drop_mean", "drop_std", "share_mean",
                                           "share_std"])
        w.writeheader()
        w.writerows(rows)
    return md


def figure2(recs, out: Path) -> Path:
    """Figure 2 as the paper draws it: a grid of panels, levels by rows and envs (with their dataset
    source where it varies) by columns, where the datasets fill that grid; otherwise the panels side
    by side, three to a row, in the same order. Each panel has the offline phase in its left half
    (offline updates) and the online phase in its right half (online steps), each on its own scale,
    the transfer between them. Every seed is a thin line and the mean of the seeds a bold one, so a
    collapse of one seed shows; no band is drawn. Each method has one colour in every figure
    (aca_common.plots.METHOD_COLORS: SAC->ACA green, SAC->SAC blue, CQL->BR purple, CQL->SAC pink,
    AWAC orange), its variants that colour in other line styles. One legend below the panels, with
    the seeds each method has."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpecFromSubplotSpec

    methods = ordered({r["method"] for r in recs})
    styles = plots.method_styles(methods)
    level_rank = {lv: i for i, lv in enumerate(LEVELS)}
    panels = {}  # (level, env column: the dataset less its level) -> its runs
    for r in recs:
        panels.setdefault((r["level"], r["dataset"].replace(f"-{r['level']}", "", 1)), []).append(r)
    panels = dict(sorted(panels.items(), key=lambda kv: (level_rank.get(kv[0][0], 9), kv[0])))  # the grid's order
    levels = list(dict.fromkeys(lv for lv, _ in panels))
    cols = sorted({col for _, col in panels})
    if len(panels) == len(levels) * len(cols):  # the full grid
        where = {(lv, col): (i, j) for i, lv in enumerate(levels) for j, col in enumerate(cols)}
        nrow, npcol = len(levels), len(cols)
    else:  # a sparse grid would be mostly empty panels
        npcol = min(3, len(panels))
        where = {key: divmod(n, npcol) for n, key in enumerate(panels)}
        nrow = -(-len(panels) // npcol)
    ncol = max(1, min(len(methods) + 1, 2 * npcol))  # legend entries per row, about 2.6 inches each
    legend_in = 0.22 * -(-(len(methods) + 1) // ncol) + 0.15  # inches below the panels for the legend
    height = 3.1 * nrow + legend_in
    fig = plt.figure(figsize=(5.2 * npcol, height))
    grid = fig.add_gridspec(nrow, npcol)
    used = set(where.values())
    seeds = defaultdict(set)  # method -> the numbers of seeds its panels have
    rows = []  # the numbers behind the figure, in curves.csv
    for key, panel in panels.items():
        i, j = where[key]
        halves = GridSpecFromSubplotSpec(1, 2, subplot_spec=grid[i, j], wspace=0.04)
        ax_off = fig.add_subplot(halves[0, 0])
        ax_on = fig.add_subplot(halves[0, 1], sharey=ax_off)
        ds = panel[0]["dataset"]
        for m in methods:
            rs = [r for r in panel if r["method"] == m]
            colour, ls = styles[m]
            for phase, ax in (("offline", ax_off), ("online", ax_on)):
                curves = [r[phase] for r in rs if r[phase]]
                if not curves:
                    continue
                n = min(len(c) for c in curves)
                steps = np.array([e["step"] for e in curves[0][:n]], dtype=float)
                ys = np.array([[e["score"] for e in c[:n]] for c in curves])
                mu, sd = ys.mean(0), ys.std(0)
                rows += [dict(dataset=ds, method=m, phase=phase, step=int(st), seeds=len(ys), mean=a, std=b)
                         for st, a, b in zip(steps, mu, sd)]
                for c in curves:  # each seed, its whole curve
                    ax.plot([e["step"] / 1000.0 for e in c], [e["score"] for e in c], color=colour, ls=ls, lw=0.6,
                            alpha=0.45)
                ax.plot(steps / 1000.0, mu, color=colour, ls=ls, lw=1.8)
                if phase == "online":
                    seeds[m].add(len(ys))
        ax_off.set_xlim(left=0)
        ax_on.set_xlim(left=0)
        ax_on.tick_params(labelleft=False)
        ax_on.axvline(0.0, color="k", lw=0.8, ls="--")  # the transfer
        ax_off.set_title(ds, fontsize=10, loc="left")
        if j == 0:
            ax_off.set_ylabel("normalised score")
        if (i + 1, j) not in used:  # the lowest panel of its column
            ax_off.set_xlabel("offline updates (k)")
            ax_on.set_xlabel("online steps (k)")
    def n_text(m):
        ns = sorted(seeds.get(m, ()))
        return "" if not ns else f" (n={ns[0]})" if len(ns) == 1 else f" (n={ns[0]}-{ns[-1]})"

    handles = [plt.Line2D([], [], color=styles[m][0], ls=styles[m][1], lw=1.8) for m in methods]
    handles.append(plt.Line2D([], [], color="k", lw=0.6, alpha=0.6))
    labels = [m + n_text(m) for m in methods] + ["bold: mean of n seeds; thin: each seed"]
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, legend_in / height, 1, 1))
    path = out / "figure2.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    with (out / "curves.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["dataset", "method", "phase", "step", "seeds", "mean", "std"])
        w.writeheader()
        w.writerows(rows)
    return path


# The rules the verdicts follow (docs/results.md states them for readers).
TRANSFER_BAR = 0.8   # the transfer: the first 20 online evaluations against the mean of the last 10 offline ones
CHANGE_BAND = 5.0    # the final score: a change within +-5 normalised points of the offline score is "level"


def transfer_verdict(r: dict, first: int = 20, bar: float = TRANSFER_BAR) -> Optional[str]:
    """One run's transfer by one rule, against the mean m of its last 10 offline evaluations: "kept"
    when the lowest of its first `first` online evaluations is at least bar * m; "dips" when it is
    lower but their mean is at least bar * m; "collapses" when their mean is lower. None where the
    run has no offline curve or online evaluations."""
    off, first_scores = last10(r), [e["score"] for e in r["online"][:first]]
    if off is None or not first_scores:
        return None
    if min(first_scores) >= bar * off:
        return "kept"
    return "dips" if np.mean(first_scores) >= bar * off else "collapses"


def change_class(delta: float, band: float = CHANGE_BAND) -> str:
    """Table 2's measure, the change of the final score from the last offline evaluation, in three
    classes: "gain" above +band, "drop" below -band, "level" within."""
    return "gain" if delta > band else "drop" if delta < -band else "level"


def study_of(run_dir: str) -> Optional[Path]:
    """The study a run belongs to: the README.md of the nearest folder above its run dir that has one."""
    for p in Path(run_dir).resolve().parents:
        if (p / "README.md").is_file():
            return p / "README.md"
    return None


def results_table(recs, out: Path, methods=README_METHODS, first: int = 20) -> str:
    """The front page's table, CORL's way: per dataset the paper's score and change beside ours
    (mean±std over seeds, the change from the last offline evaluation), n seeds, the transfer of
    each method by `transfer_verdict`, a verdict by `change_class` and a link to the study (where
    the rows come from more than one).
    The verdict: "as the paper" where each method's change falls in the paper's class; otherwise
    what differs ("SAC->ACA stays level, paper gains"; "both differ from the paper")."""
    cells = defaultdict(list)
    for r in recs:
        cells[(r["dataset"], r["method"])].append(r)
    env_level = {r["dataset"]: (r["env"], r["level"]) for r in recs}
    level_rank = {lv: i for i, lv in enumerate(LEVELS)}
    datasets = sorted({r["dataset"] for r in recs if r["method"] in methods},
                      key=lambda d: (level_rank.get(env_level[d][1], 9), d))
    head = (["dataset", "seeds"] + [f"{m} {w}" for m in methods for w in ("paper", "ours")]
            + [f"{m} transfer" for m in methods] + ["verdict (final score)", "study"])
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    verb = dict(gain="gains", level="stays level", drop="drops")
    links = set()
    for ds in datasets:
        paper = PAPER_TABLE2.get(env_level[ds], {})
        row, seeds, transfers, differs = [ds], [], [], []
        for m in methods:
            rs = cells.get((ds, m), [])
            p = paper.get(m)
            row.append(f"{p[0]:.2f} ({p[1]:+.2f})" if p else "-")
            if not rs:
                row.append("-")
                transfers.append("-")
                continue
            seeds.append(len(rs))
            final = np.array([r["final"] for r in rs])
            deltas = [r["final"] - r["offline_score"] for r in rs if r["offline_score"] is not None]
            row.append(f"{final.mean():.2f}{spread(final)}" + (f" ({np.mean(deltas):+.2f})" if deltas else ""))
            kinds = [transfer_verdict(r, first) for r in rs]
            counts = {k: kinds.count(k) for k in ("kept", "dips", "collapses") if k in kinds}
            transfers.append(", ".join(f"{k} {n}/{len(rs)}" for k, n in counts.items()) or "-")
            if p and deltas and change_class(np.mean(deltas)) != change_class(p[1]):
                differs.append(f"{m} {verb[change_class(np.mean(deltas))]}, paper {verb[change_class(p[1])]}")
        n, judged = len(differs), sum(1 for m in methods if paper.get(m) and cells.get((ds, m)))
        verdict = ("as the paper" if not n else differs[0] if n == 1 else "both differ from the paper" if n == judged == 2
                   else "all differ from the paper" if n == judged else f"{n} of {judged} differ")
        row.insert(1, "/".join(map(str, sorted(set(seeds)))))
        study = next((study_of(r["run_dir"]) for m in methods for r in cells.get((ds, m), [])), None)
        link = "-"
        if study is not None:
            try:
                link = f"[{study.parent.name}]({study.relative_to(Path.cwd().resolve())})"
            except ValueError:
                link = f"[{study.parent.name}]({study})"
        lines.append("| " + " | ".join(row + transfers + [verdict, link]) + " |")
        links.add(link)
    if len(links) == 1:  # one study: the table stands in it, without a column that names it on every row
        lines = [lines[0].rsplit(" | ", 1)[0] + " |", "|---" * (len(head) - 1) + "|"] + [
            ln.rsplit(" | ", 1)[0] + " |" for ln in lines[2:]]
    md = "\n".join(lines) + "\n"
    (out / "results_table.md").write_text(md)
    return md


BEGIN, END = "<!-- report.py results_table: begin -->", "<!-- report.py results_table: end -->"


def write_into(path: Path, table: str) -> None:
    """Put `table` between the BEGIN and END markers of the Markdown file `path` (the README)."""
    text = path.read_text() if path.is_file() else ""
    if BEGIN not in text or END not in text or text.index(BEGIN) > text.index(END):
        raise UserError(f"--into {path}: the file has no '{BEGIN}' ... '{END}' block to write the table into; "
                          "add the two marker lines where the table goes")
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    path.write_text(head + BEGIN + "\n" + table + END + tail)


OUTPUTS = ("table2.md", "table2.csv", "results_table.md", "transfer_drop.md", "transfer_drop.csv", "runs.md", "runs.csv", "figure2.png",
           "curves.csv", "aggregate.md", "aggregate.csv", "diagnostics.md", "diagnostics.csv")
MARKER = ".written-by-report"
RUN_FILES = ("run.json", "evals.csv", "summary.json", "offline.pt", "online.pt")  # a directory with one is a run dir  # lists what report.py wrote here, so that a re-run may replace it


def report_sources(marker: Path) -> Optional[list]:
    """The run directories (relative to the report) a report was made of, from its marker; None
    where there is no marker, or an older one that does not say."""
    try:
        rec = json.loads(marker.read_text())
    except (OSError, ValueError):
        return None
    return rec.get("run_dirs") if isinstance(rec, dict) else None


def main():
    args = cli(Args, description=__doc__)
    if not args.run_dirs:
        raise UserError("name the run directories to report on: python report.py runs/sweep --out runs/sweep-report")
    recs = collect(args.run_dirs, args.offline_dirs)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; pass a directory")
    sources = sorted(os.path.relpath(Path(d).resolve(), out.resolve()) for d in args.run_dirs)
    foreign = [f for f in OUTPUTS if (out / f).exists()] if not (out / MARKER).is_file() else []
    if foreign and not args.overwrite:
        raise UserError(f"{out} already holds {', '.join(foreign)} that report.py did not write; pass --overwrite "
                          "or another --out")
    before = report_sources(out / MARKER)
    if before is not None and before != sources and not args.overwrite:
        raise UserError(f"{out} holds the report of {', '.join(before)}, not of {', '.join(sources)}; pass --overwrite "
                          "to replace it, or another --out")
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text(json.dumps(dict(written_by="report.py", outputs=list(OUTPUTS), run_dirs=sources),
                                         indent=1) + "\n")
    print("Table 2 (final online score, change against the last offline score):\n" + table2(recs, out))
    print(f"Transfer drop (min over the first {args.first_evals} online evaluations - last offline; their mean as a "
          "share of the last 10 offline):\n"
          + transfer_drop(recs, out, args.first_evals))
    print("Per run:\n" + per_run(recs, out, args.first_evals))
    print(f"Diagnostics at online steps {', '.join(map(str, args.diag_steps))}:\n"
          + diagnostics(recs, out, args.diag_steps))
    print("Across datasets and seeds (IQM with 95% stratified-bootstrap intervals):\n" + aggregate(recs, out))
    table = results_table(recs, out, args.table_methods, args.first_evals)
    print(f"Results ({', '.join(args.table_methods)}; transfer: the first {args.first_evals} online evaluations against "
          f"{TRANSFER_BAR:g} x the last-10 offline mean; verdict: the change's class, +-{CHANGE_BAND:g} points, "
          "against the paper's):\n" + table)
    if args.into is not None:
        write_into(Path(args.into), table)
        print(f"wrote the results table into {args.into}")
    print(f"wrote {figure2(recs, out)}, curves.csv, table2.md/csv, results_table.md, transfer_drop.md/csv, "
          f"runs.md/csv, diagnostics.md/csv in {out}")


if __name__ == "__main__":
    run_main(main)
