"""A sweep's jobs as they run, locally or in a SLURM task: each job's steps in order, skipping the
finished ones and resuming the interrupted ones, and the signals that reach its training processes.

sweep.py submits `Job()` to submitit; this module is importable (not sweep.py's __main__), so that
submitit pickles the job by reference and a requeue pickles nothing of a running step.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Optional

import submitit

from .runs import file_sha256

REPO_ROOT = Path(__file__).resolve().parents[1]

RUNNING: set = set()  # the training processes this sweep started, stopped with it
STOPPING: list = []  # set once a signal came: no new step starts


def signal_children(signum: int) -> None:
    """Send `signum` to every training process of this sweep and wait until each has ended (each
    writes a checkpoint and exits). It waits without reaping (waitid's WNOWAIT): the thread that
    started a process may be inside its wait() and reaps it there."""
    for p in list(RUNNING):
        p.send_signal(signum)
    for p in list(RUNNING):
        try:
            os.waitid(os.P_PID, p.pid, os.WEXITED | os.WNOWAIT)
        except ChildProcessError:  # already reaped
            pass


def stop_children(signum, frame) -> None:
    """SIGINT / SIGTERM / SIGHUP to the sweep reach its training processes too (each writes a
    checkpoint and exits; a hang-up reaches them as SIGTERM), so that a re-run of the sweep never
    starts a second writer beside one."""
    STOPPING.append(signum)
    signal_children(signal.SIGTERM if signum == signal.SIGHUP else signum)
    raise SystemExit(128 + signum)


def recorded_input(marker) -> Optional[str]:
    """The content hash of the checkpoint a finished step was made from, as its record names it
    (align.json beside an aligned.pt, run.json beside a summary.json); None where it names none."""
    marker = Path(marker)
    try:
        rec = json.loads((marker.parent / ("align.json" if marker.name == "aligned.pt" else "run.json")).read_text())
    except (OSError, ValueError):
        return None
    ins = rec.get("inputs") if isinstance(rec, dict) else None
    return ins[0].get("sha256") if ins else None


def input_changed(cmd: list, marker) -> Optional[str]:
    """Where a step's input checkpoint (its --ckpt) is no longer the one its finished run was made
    from (an offline run continued or replaced since), a line saying so; else None."""
    src = Path(cmd[cmd.index("--ckpt") + 1]) if "--ckpt" in cmd else None
    was = recorded_input(marker) if marker is not None and Path(marker).exists() else None
    if src is None or was is None or not src.is_file() or file_sha256(src) == was:
        return None
    return f"{src} has changed since {Path(marker).parent} was made from it"


def run_job(name: str, steps: list, log_dir: str) -> str:
    """Run a job's steps in order, skipping finished ones and resuming interrupted ones."""
    log = Path(log_dir) / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    repo = REPO_ROOT
    for cmd, marker, run_dir, ckpt_name in steps:
        # a step is done when its result exists and was made from its input as it is now: a step
        # after one that ran again (a longer offline phase, --resume-changed) is made again from it
        stale = input_changed(cmd, marker or (Path(run_dir) / "summary.json" if run_dir else None))
        if marker is not None and Path(marker).exists() and stale is None:  # None: made with other flags (--resume-changed)
            continue
        if STOPPING:
            raise RuntimeError(f"job {name}: not started (the sweep was stopped)")
        cmd = list(cmd)
        # an interrupted step continues from its last checkpoint (or, with none yet, starts over:
        # the scripts' --resume does either); align.py continues an interrupted Z fit the same way,
        # and an alignment made with other flags (--resume-changed) is made again; a step whose
        # input has changed since is made afresh
        if stale is not None or (marker is None and run_dir is None):
            cmd.append("--overwrite")
        elif run_dir is None or Path(run_dir).exists():
            cmd.append("--resume")
        with log.open("a") as fh:
            if stale is not None:
                fh.write(f"# {stale}: made again\n")
            fh.write(f"$ {shlex.join(cmd)}\n")
            fh.flush()
            proc = subprocess.Popen(cmd, cwd=str(repo), stdout=fh, stderr=subprocess.STDOUT, start_new_session=True,
                                    env={**os.environ, "ACA_NO_PROGRESS": "1"})  # signals reach it once, from us
            RUNNING.add(proc)
            try:
                rc = proc.wait()
            finally:
                RUNNING.discard(proc)
        if rc != 0:
            raise RuntimeError(f"job {name}: `{shlex.join(cmd)}` exited {rc}; see {log}")
    return name


class Job(submitit.helpers.Checkpointable):
    """One SLURM task: a pack of --runs-per-gpu jobs side by side (threads, each running its steps in
    order), sharing the task's GPU. At SLURM's SIGUSR2 before the time limit (or a preemption) the
    running training steps checkpoint and exit first, then submitit requeues the same task, which
    resumes them (each step continues from its checkpoint)."""

    def __call__(self, names, steps, log_dir):
        if len(names) == 1:
            return run_job(names[0], steps[0], log_dir)
        with ThreadPoolExecutor(max_workers=len(names)) as pool:
            futs = [pool.submit(run_job, n, st, log_dir) for n, st in zip(names, steps)]
            return ", ".join(f.result() for f in futs)

    def checkpoint(self, names, steps, log_dir):
        signal_children(signal.SIGUSR2)
        return super().checkpoint(names, steps, log_dir)
