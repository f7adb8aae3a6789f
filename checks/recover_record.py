"""Recover a run's record where the run wrote none (runs made before run.json existed), or where its
run.json names no data (online runs made before the records named their offline phase's data):
writes `run.recovered.json` beside the run's files, marked `"recovered": true`, with what its own
files still say and nothing else:

  script, flags     the summary.json's (every flag as parsed), else the checkpoint's meta
  inputs            the checkpoint the run started from, by the path it recorded, with the content
                    hash of the copy found beside the run (the offline run's folder next to it)
  data              the dataset record of the offline phase's checkpoint (source, file, transitions)
  checkpoints       each .pt file in the directory with its phase, algorithm, step and content hash
  ran               for SAC->SAC, CQL->SAC and CQL->BR without "[alpha0=...]" in their method: the
                    temperature they started from, the input checkpoint's, which their code carried
                    over whatever --init-alpha said (their recorded init_alpha 1.0 did not run)
  committed_in      the git commit that added the run's files to this repository: when the results
                    were committed, not the code they ran at (the study's commands.sh says that)

    python checks/recover_record.py results/hopper-protocol/runs/*

A directory whose run.json names its data (and, for those three methods, what ran) is left alone; an existing run.recovered.json is
rewritten only with --overwrite.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from aca_common import checkpoints, cli, datasets, runs  # noqa: E402
from tyro.conf import Positional  # noqa: E402

RECORD = "run.recovered.json"


@dataclass
class Args:
    run_dirs: Positional[tuple[str, ...]] = ()
    """run directories to recover records for"""
    overwrite: bool = False
    """rewrite an existing run.recovered.json"""


def committed_in(d: Path):
    """The commit that first added a file of `d` to the repository, or None outside git."""
    files = sorted(p.name for p in d.iterdir() if p.is_file() and p.name != RECORD)
    out = subprocess.run(["git", "-C", str(d), "log", "--diff-filter=A", "--format=%H", "--", *files],
                         capture_output=True, text=True).stdout.split()
    return out[-1] if out else None


def local_copy(path: str, d: Path):
    """A recorded input path's copy beside the run: <the run's parent>/<its folder>/<its file>."""
    p = Path(path)
    for cand in (p, d.parent / p.parent.name / p.name, d.parent.parent / "runs" / p.parent.name / p.name):
        if cand.is_file():
            return cand
    return None


def recover(d: Path) -> dict:
    summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
    ckpts = {}
    meta = {}
    for f in sorted(d.glob("*.pt")):
        blob = checkpoints.load_checkpoint(f)
        ckpts[f.name] = dict(phase=blob.get("phase"), algo=blob.get("algo"), step=blob.get("step"),
                             sha256=runs.file_sha256(f))
        meta = meta or dict(blob.get("meta") or {})
    flags = summary.get("args") or meta.get("args")
    rec = dict(recovered=True, recovered_by="checks/recover_record.py",
               script=(summary.get("script") or meta.get("script") or "").removesuffix(".py") or None,
               flags=flags, checkpoints=ckpts, committed_in=committed_in(d))
    inputs = []
    src = (flags or {}).get("ckpt")
    if src:
        copy = local_copy(src, d)
        inputs.append(dict(path=src, found_at=str(copy) if copy else None,
                           sha256=runs.file_sha256(copy) if copy else None))
    rec["inputs"] = inputs
    data = summary.get("data")
    if not data:  # the data of the checkpoint the run trained on (its own, or its offline phase's)
        if not meta and inputs and inputs[0]["found_at"]:
            meta = dict(checkpoints.load_checkpoint(inputs[0]["found_at"]).get("meta") or {})
        data = datasets.trained_data(meta)
    rec["data"] = data
    method = summary.get("method") or ""
    if carries_temperature(method) and inputs and inputs[0]["found_at"]:
        start = checkpoints.load_checkpoint(inputs[0]["found_at"])
        rec["ran"] = dict(init_alpha=start["log_temperature"].exp().item())
    return rec


def carries_temperature(method: str) -> bool:
    """A transfer that kept the offline temperature: SAC->SAC, CQL->SAC, CQL->BR without a restart."""
    return method.split(" [")[0] in ("SAC->SAC", "CQL->SAC", "CQL->BR") and "alpha0=" not in method


def main():
    args = cli.cli(Args, description=__doc__)
    if not args.run_dirs:
        raise cli.UserError("name the run directories: python checks/recover_record.py results/hopper-protocol/runs/*")
    for name in args.run_dirs:
        d = Path(name)
        if not d.is_dir() or not any((d / f).is_file() for f in ("summary.json", "evals.csv", "offline.pt", "online.pt")):
            print(f"{d}: not a run directory (no summary.json, evals.csv or checkpoint); skipped", flush=True)
            continue
        run_json = d / "run.json"
        if run_json.is_file():
            old = json.loads(run_json.read_text())
            summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
            if old.get("data") and (old.get("ran") or not carries_temperature(summary.get("method") or "")):
                print(f"{d}: its run.json names its data and what ran; nothing to recover", flush=True)
                continue
        if (d / RECORD).is_file() and not args.overwrite:
            raise cli.UserError(f"{d / RECORD} exists; pass --overwrite to rewrite it")
        rec = recover(d)
        (d / RECORD).write_text(json.dumps(rec, indent=2) + "\n")
        print(f"{d / RECORD}: {rec['script']}, data {(rec['data'] or {}).get('file')}, "
              f"{len(rec['checkpoints'])} checkpoint(s), {len(rec['inputs'])} input(s)", flush=True)


if __name__ == "__main__":
    cli.run_main(main)
