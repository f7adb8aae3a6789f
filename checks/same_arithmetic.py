"""Is the arithmetic of every training script bitwise that of another commit? For a change that
should move code and nothing else.

    python checks/same_arithmetic.py --old HEAD~1            # this working tree against HEAD~1
    python checks/same_arithmetic.py --old 772a760 --only sac_ml aca_online

Each case runs the script from the command line, eager on the CPU, for a few updates on a small
dataset that this check writes (Hopper's dimensions), once in a clean checkout of `--old` and
once in this working tree, each into its own run directory. Then every tensor in every
checkpoint it wrote (networks, Adam's moments and steps, the temperature, the replay buffer,
RNG states) and every scalar it logged (`losses/*`, `charts/*` but the timing ones, the
evaluations, the diagnostics) must be equal bit for bit. A case may give the old tree another
command, used where the old tree lacks the new command's script (a trainer that moved). Prints one line per case and exits 1 if any
differs.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    old: str = "HEAD"
    """the commit to compare against (its files, in a temporary worktree)"""
    only: list[str] = field(default_factory=list)
    """run only the cases whose name starts with one of these (default: all)"""
    updates: int = 5
    """updates of each training phase"""
    keep: bool = False
    """keep the temporary directory (printed) for a closer look"""


def write_data(path: Path, n=1200, obs_dim=11, act_dim=3, ep_len=100, seed=0) -> Path:
    """A small D4RL-layout file with Hopper-v4's dimensions (its returns mean nothing)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
    term, tout = np.zeros(n, bool), np.zeros(n, bool)
    tout[ep_len - 1::ep_len] = True
    term[ep_len // 2] = True
    rew = rng.normal(size=n).astype(np.float32) + np.repeat(np.arange(n // ep_len), ep_len)  # episodes differ in return
    with h5py.File(path, "w") as f:
        for k, v in dict(observations=obs[:-1], actions=rng.uniform(-0.99, 0.99, size=(n, act_dim)).astype(np.float32),
                         rewards=rew, terminals=term, timeouts=tout, next_observations=obs[1:]).items():
            f.create_dataset(k, data=v)
    return path


def cases(u: int):
    """(name, new argv, old argv or None for the same[, what only the old run logs]) in run order;
    {data}, {run:<case>}[/<dir>] and {ckpt:<case>/<file>} are filled in per tree."""
    ds = ["--env", "hopper", "--level", "medium", "--dataset", "{data}"]
    off = ["--total-steps", str(u), "--eval-every", "0", "--eval-episodes", "1", "--batch-size", "64", "--threads", "1"]
    on = ["--total-steps", str(64 + u), "--eval-every", "0", "--eval-episodes", "1", "--batch-size", "64", "--threads", "1"]
    out = []
    for order in ("authors", "paper", "joint"):
        out.append((f"sac_ml_{order}", ["sac_ml.py", *ds, *off, "--update-order", order, "--run-dir", "{run:sac_ml_" + order + "}"], None))
    out.append(("sac_ml_lambda_paper", ["sac_ml.py", *ds, *off, "--lambda-form", "paper", "--z-target", "code",
                                        "--run-dir", "{run:sac_ml_lambda_paper}"], None))
    out.append(("cql", ["baselines/cql.py", *ds, *off, "--run-dir", "{run:cql}"], None))
    out.append(("align", ["align.py", "--ckpt", "{ckpt:sac_ml_authors/offline.pt}", "--threads", "1", "--no-figure",
                          "--run-dir", "{run:align}"], None))
    out.append(("align_cql", ["align.py", "--ckpt", "{ckpt:cql/offline.pt}", "--threads", "1", "--no-figure",
                              "--z-steps", str(u), "--batch-size", "64", "--run-dir", "{run:align_cql}"], None))
    aligned = "{ckpt:align/aligned.pt}"
    for abl in ("none", "bc-only", "r-init-by-q"):
        out.append((f"aca_online_{abl}", ["aca_online.py", "--ckpt", aligned, *on[:-2], "--threads", "1", "--ablation", abl,
                                          "--top-n", "3", "--run-dir", "{run:aca_online_" + abl + "}"], None))
    out.append(("aca_online_no_offline_data", ["aca_online.py", "--ckpt", aligned, *on, "--no-offline-data",
                                               "--run-dir", "{run:aca_online_no_offline_data}"], None))
    out.append(("aca_online_from_cql", ["aca_online.py", "--ckpt", "{ckpt:align_cql/aligned.pt}", *on, "--top-n", "3",
                                        "--run-dir", "{run:aca_online_from_cql}"], None))
    out.append(("sac_scratch", ["baselines/sac.py", "--env", "hopper", *on, "--run-dir", "{run:sac_scratch}"], None))
    agent = ["--env", "hopper", "--level", "medium", *on, "--random-steps", "64", "--snapshot-every", "32",
             "--snapshot-dir", "{run:agent}/snapshots", "--run-dir", "{run:agent}"]
    out.append(("agent", ["agents/train_agent.py", *agent], ["baselines/sac.py", *agent], ("diagnostics",)))
    out.append(("sac_from_sac_ml", ["baselines/sac.py", "--ckpt", "{ckpt:sac_ml_authors/offline.pt}", *on,
                                    "--run-dir", "{run:sac_from_sac_ml}"], None))
    out.append(("sac_from_cql", ["baselines/sac.py", "--ckpt", "{ckpt:cql/offline.pt}", *on, "--run-dir", "{run:sac_from_cql}"], None))
    out.append(("balanced_replay", ["baselines/balanced_replay.py", "--ckpt", "{ckpt:cql/offline.pt}", *on,
                                    "--run-dir", "{run:balanced_replay}"], None))
    out.append(("awac", ["baselines/awac.py", *ds, "--offline-steps", str(u), *on, "--run-dir", "{run:awac}"], None))
    return out


def fill(argv, data: Path, runs: Path):
    out = []
    for a in argv:
        if a == "{data}":
            a = str(data)
        elif a.startswith("{run:"):
            name, _, rest = a[5:].partition("}")
            a = str(runs / name) + rest
        elif a.startswith("{ckpt:"):
            a = str(runs / a[6:-1])
        out.append(a)
    return out


def tensors(obj, prefix=""):
    """Every tensor and ndarray inside a checkpoint, by path."""
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, np.ndarray) and obj.dtype != object:
        yield prefix, torch.from_numpy(obj.copy())
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from tensors(v, f"{prefix}/{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from tensors(v, f"{prefix}[{i}]")


TIMING = ("SPS", "updates_per_s", "wall")


def scalars(run: Path) -> dict:
    """The logged scalars (tensorboard) and the rows of evals.csv and diagnostics.csv but timings."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = {}
    for ev in run.glob("events.out.tfevents.*"):
        acc = EventAccumulator(str(ev), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            if not any(t in tag for t in TIMING):
                out[tag] = [(e.step, e.value) for e in acc.Scalars(tag)]
    for name in ("evals.csv", "diagnostics.csv"):
        if (run / name).exists():
            with open(run / name) as f:
                rows = list(csv.DictReader(f))
            out[name] = [{k: v for k, v in r.items() if not any(t in k for t in TIMING)} for r in rows]
    return out


def compare(old: Path, new: Path, only_old=()) -> list[str]:
    diffs = []
    for p_old in sorted(old.rglob("*.pt")):
        p_new = new / p_old.relative_to(old)
        if not p_new.exists():
            diffs.append(f"{p_new.relative_to(new)} missing")
            continue
        a = dict(tensors(torch.load(p_old, map_location="cpu", weights_only=False)))
        b = dict(tensors(torch.load(p_new, map_location="cpu", weights_only=False)))
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                diffs.append(f"{p_old.name}{k}: only in the {'new' if k in b else 'old'} checkpoint")
            elif a[k].dtype != b[k].dtype or a[k].shape != b[k].shape or not torch.equal(a[k], b[k]):
                if not (a[k].dtype.is_floating_point and torch.equal(a[k].isnan(), b[k].isnan())
                        and torch.equal(a[k].nan_to_num(), b[k].nan_to_num())):
                    diffs.append(f"{p_old.name}{k} differs")
    s_old, s_new = scalars(old), scalars(new)
    for k in sorted(set(s_old) | set(s_new)):
        if k not in s_new and any(k.startswith(o) for o in only_old):
            continue
        if s_old.get(k) != s_new.get(k):
            diffs.append(f"logged {k} differs")
    return diffs


def main():
    args = tyro.cli(Args, description=__doc__)
    tmp = Path(tempfile.mkdtemp(prefix="same_arithmetic_"))
    old_tree = tmp / "old-tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old_tree), args.old], check=True,
                   capture_output=True)
    data = write_data(tmp / "hopper-small.hdf5")
    env = dict(os.environ, ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")
    failed = 0
    try:
        todo = cases(args.updates)
        wanted = {n for n, *_ in todo if not args.only or any(n.startswith(o) for o in args.only)}
        for name, new_argv, *_ in reversed(todo):  # and the cases whose checkpoints they start from
            if name in wanted:
                wanted |= {a[6:].split("/")[0] for a in new_argv if a.startswith("{ckpt:")}
        for name, new_argv, old_argv, *only_old in todo:
            if name not in wanted:
                continue
            results = []
            if old_argv is not None and (old_tree / new_argv[0]).is_file():
                old_argv = None  # the old tree already has the new command
            for tree, argv, runs in ((old_tree, old_argv or new_argv, tmp / "old-runs"), (ROOT, new_argv, tmp / "new-runs")):
                cmd = [sys.executable, *fill(argv, data, runs)]
                cmd[1] = str(tree / cmd[1])
                p = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
                results.append(p)
            if any(p.returncode for p in results):
                failed += 1
                for label, p in zip(("old", "new"), results):
                    if p.returncode:
                        print(f"{name}: the {label} tree's run failed ({p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
                continue
            run_dir = Path(fill([new_argv[new_argv.index("--run-dir") + 1]], data, Path("."))[0])
            diffs = compare(tmp / "old-runs" / run_dir, tmp / "new-runs" / run_dir, *only_old)
            failed += bool(diffs)
            print(f"{name}: " + ("bitwise the same" if not diffs else f"{len(diffs)} differences: " + "; ".join(diffs[:6])),
                  flush=True)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old_tree)], capture_output=True)
        if not args.keep:
            subprocess.run(["rm", "-rf", str(tmp)])
        else:
            print(f"kept {tmp}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
