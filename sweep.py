"""Run a grid of datasets x seeds x methods, locally or on SLURM (through submitit).

Each method is a chain of phase commands; methods that share an offline phase share its run
(SAC->ACA, SAC->SAC and the ablations share one SAC+ML run per dataset and seed; CQL->SAC, CQL->BR
and CQL->ACA share one CQL run). A job is one offline run and every chain that hangs off it, run
in order; jobs run side by side. A step whose result exists (summary.json, or aligned.pt for
align.py) is skipped, and an interrupted step is resumed from its checkpoint, so re-running the same
command continues an interrupted sweep where it stopped.

    python sweep.py --envs hopper --levels medium expert --seeds 1 2 3 \\
        --methods SAC-ACA SAC-SAC CQL-SAC CQL-BR AWAC --offline-steps 50000 --online-steps 30000 --workers 2
    python sweep.py ... --executor slurm --slurm-partition gpu --slurm-time 600 --device cuda
    python report.py runs/sweep --out results/

Methods (the paper's Table 1, plus the ablations of section 6.5 and ACA from CQL, section 6.3):
  SAC-ACA, SAC-SAC, CQL-SAC, CQL-BR, AWAC, SAC (from scratch), ACA-BC-only, ACA-R-init-by-Q, CQL-ACA
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import aca_common as C

METHODS = ("SAC-ACA", "SAC-SAC", "CQL-SAC", "CQL-BR", "AWAC", "SAC", "ACA-BC-only", "ACA-R-init-by-Q", "CQL-ACA")
OFFLINE_OF = {"SAC-ACA": "sac_ml", "SAC-SAC": "sac_ml", "ACA-BC-only": "sac_ml", "ACA-R-init-by-Q": "sac_ml",
              "CQL-SAC": "cql", "CQL-BR": "cql", "CQL-ACA": "cql", "AWAC": "awac", "SAC": "scratch"}


@dataclass
class Args:
    envs: tuple[str, ...] = ("hopper",)
    """environments"""
    levels: tuple[str, ...] = ("medium",)
    """dataset levels"""
    seeds: tuple[int, ...] = (1,)
    """seeds"""
    methods: tuple[str, ...] = ("SAC-ACA", "SAC-SAC", "CQL-SAC", "CQL-BR", "AWAC")
    """methods (see the module help)"""
    offline_steps: int = 500_000
    """offline iterations of every offline phase"""
    online_steps: int = 100_000
    """online environment steps of every online phase"""
    eval_every: int = 1000
    """evaluation interval of every phase"""
    eval_episodes: int = 10
    """evaluation episodes"""
    z_steps: int = 100_000
    """align.py's Z fit for CQL checkpoints (CQL-ACA)"""
    dataset_template: Optional[str] = None
    """dataset per env/level, e.g. 'data/{env}-{level}.hdf5' or 'builtin:{env}-{level}' (default: --env/--level)"""
    root: str = "runs/sweep"
    """where run directories go: ROOT/<env>-<level>/<phase>__<seed>"""
    workers: int = 1
    """local jobs side by side (each uses --threads torch threads)"""
    executor: Literal["local", "slurm", "submitit-local"] = "local"
    """local processes, SLURM through submitit, or submitit's local executor (what the tests use)"""
    slurm_partition: Optional[str] = None
    """SLURM partition"""
    slurm_time: int = 720
    """SLURM time limit per job, minutes"""
    slurm_cpus: int = 2
    """CPUs per SLURM job"""
    slurm_gpus: int = 0
    """GPUs per SLURM job"""
    device: str = "cpu"
    """--device passed to every phase"""
    threads: int = 1
    """--threads passed to every phase"""
    cql_bf16: bool = False
    """pass --bf16 to baselines/cql.py (its fastest option; see benchmarks/RESULTS.md)"""
    bf16: bool = False
    """pass --bf16 to every phase that has it: sac_ml.py, baselines/cql.py, aca_online.py"""
    dry_run: bool = False
    """print the commands and exit"""
    extra: tuple[str, ...] = field(default_factory=tuple)
    """extra flags passed to every training phase (e.g. --check-every 100)"""


def build_jobs(args: Args) -> list:
    """[(name, [(command, done_marker, run_dir, ckpt_name), ...]), ...]: one job per offline run."""
    for m in args.methods:
        if m not in METHODS:
            raise C.UserError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    for env in args.envs:
        for level in args.levels:
            C.check_env_level(env, level)
    py = [sys.executable]
    common = ["--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
              "--device", args.device, "--threads", str(args.threads), *args.extra]
    root = Path(args.root)
    jobs = []
    for env in args.envs:
        for seed in args.seeds:
            if "SAC" in args.methods:  # from scratch: one run per env and seed, whatever the level
                d = root / env / f"sac_scratch__{seed}"
                cmd = py + ["baselines/sac.py", "--env", env, "--seed", str(seed), "--total-steps",
                            str(args.online_steps), "--run-dir", str(d), *common]
                jobs.append((f"{env}-sac-scratch-{seed}", [(cmd, d / "summary.json", d, "online.pt")]))
            for level in args.levels:
                data = ["--env", env, "--level", level]
                if args.dataset_template:
                    data += ["--dataset", args.dataset_template.format(env=env, level=level)]
                base = root / f"{env}-{level}"
                s = ["--seed", str(seed)]
                groups = {}
                for m in args.methods:
                    groups.setdefault(OFFLINE_OF[m], []).append(m)
                for off, methods in groups.items():
                    if off == "scratch":
                        continue
                    steps = []
                    od = base / f"{off}__{seed}"
                    if off == "awac":
                        cmd = py + ["baselines/awac.py", *data, *s, "--offline-steps", str(args.offline_steps),
                                    "--total-steps", str(args.online_steps), "--run-dir", str(od), *common]
                        steps.append((cmd, od / "summary.json", od, "online.pt"))
                        jobs.append((f"{env}-{level}-awac-{seed}", steps))
                        continue
                    script = "sac_ml.py" if off == "sac_ml" else "baselines/cql.py"
                    fast = ["--bf16"] if args.bf16 or (off == "cql" and args.cql_bf16) else []
                    steps.append((py + [script, *data, *s, "--total-steps", str(args.offline_steps),
                                        "--run-dir", str(od), *common, *fast], od / "summary.json", od, "offline.pt"))
                    ckpt = od / "offline.pt"
                    online = ["--total-steps", str(args.online_steps), *s, *common]
                    if any(m in methods for m in ("SAC-ACA", "ACA-BC-only", "ACA-R-init-by-Q", "CQL-ACA")):
                        al = py + ["align.py", "--ckpt", str(ckpt), "--seed", str(seed), "--device", args.device,
                                   "--threads", str(args.threads), "--z-steps", str(args.z_steps)]
                        steps.append((al, od / "aligned.pt", None, None))
                    for m in methods:
                        tag = {"SAC-ACA": "aca", "CQL-ACA": "aca", "ACA-BC-only": "aca_bc_only",
                               "ACA-R-init-by-Q": "aca_r_init_by_q", "SAC-SAC": "sac", "CQL-SAC": "sac",
                               "CQL-BR": "br"}[m]
                        rd = base / f"{off}_{tag}__{seed}"
                        if tag.startswith("aca"):
                            abl = {"aca": "none", "aca_bc_only": "bc-only", "aca_r_init_by_q": "r-init-by-q"}[tag]
                            cmd = py + ["aca_online.py", "--ckpt", str(od / "aligned.pt"), "--ablation", abl,
                                        *(["--bf16"] if args.bf16 else [])]
                        elif tag == "sac":
                            cmd = py + ["baselines/sac.py", "--ckpt", str(ckpt)]
                        else:
                            cmd = py + ["baselines/balanced_replay.py", "--ckpt", str(ckpt)]
                        steps.append((cmd + online + ["--run-dir", str(rd)], rd / "summary.json", rd, "online.pt"))
                    jobs.append((f"{env}-{level}-{off}-{seed}", steps))
    return jobs


RUNNING: set = set()  # the training processes this sweep started, stopped with it
STOPPING: list = []  # set once a signal came: no new step starts


def stop_children(signum, frame) -> None:
    """SIGINT / SIGTERM to the sweep reach its training processes too (each writes a checkpoint
    and exits), so that a re-run of the sweep never starts a second writer beside one."""
    STOPPING.append(signum)
    for p in list(RUNNING):
        if p.poll() is None:
            p.send_signal(signum)
    for p in list(RUNNING):
        p.wait()
    raise SystemExit(128 + signum)


def run_job(name: str, steps: list, log_dir: str) -> str:
    """Run a job's steps in order, skipping finished ones and resuming interrupted ones."""
    log = Path(log_dir) / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    repo = Path(__file__).resolve().parent
    for cmd, marker, run_dir, ckpt_name in steps:
        if Path(marker).exists():
            continue
        if STOPPING:
            raise RuntimeError(f"job {name}: not started (the sweep was stopped)")
        cmd = list(cmd)
        # an interrupted step continues from its last checkpoint (or, with none yet, starts over:
        # the scripts' --resume does either); align.py continues an interrupted Z fit the same way
        if run_dir is None or Path(run_dir).exists():
            cmd.append("--resume")
        with log.open("a") as fh:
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


def main():
    args = C.cli(Args, description=__doc__)
    args.root = str(Path(args.root).resolve())  # done-ness, logs and runs all under one absolute root
    if args.dataset_template and not args.dataset_template.startswith(("builtin:", "d4rl:", "minari:")):
        args.dataset_template = str(Path(args.dataset_template).resolve())
    jobs = build_jobs(args)
    todo = [(n, st) for n, st in jobs if not all(Path(m).exists() for _, m, _, _ in st)]
    # longest first: a CQL job (its offline phase is several times slower) started last would leave
    # the other workers idle at the end of the grid
    todo.sort(key=lambda job: "-cql-" not in job[0])
    print(f"{len(jobs)} jobs, {len(jobs) - len(todo)} already done, {len(todo)} to run", flush=True)
    if args.dry_run:
        for name, steps in todo:
            for cmd, marker, _, _ in steps:
                print(("# done: " if Path(marker).exists() else "") + shlex.join(cmd))
        return
    log_dir = str(Path(args.root) / "logs")
    t0 = time.time()
    failed = []
    if args.executor == "local":
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, stop_children)
        with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
            futs = {pool.submit(run_job, n, st, log_dir): n for n, st in todo}
            for f, n in futs.items():
                try:
                    print(f"done: {f.result()}", flush=True)
                except RuntimeError as e:
                    failed.append(str(e))
    else:
        try:
            import submitit
        except ImportError:
            raise C.UserError("--executor slurm needs submitit: pip install submitit") from None
        folder = Path(args.root) / "submitit"
        if args.executor == "slurm":
            ex = submitit.AutoExecutor(folder=folder)
            if ex.cluster != "slurm":
                raise C.UserError("--executor slurm: no SLURM cluster found here (sbatch missing); "
                                  "use --executor local")
            ex.update_parameters(slurm_partition=args.slurm_partition, timeout_min=args.slurm_time,
                                 cpus_per_task=args.slurm_cpus, gpus_per_node=args.slurm_gpus or None,
                                 name="aca-sweep")
        else:
            ex = submitit.LocalExecutor(folder=folder)
            ex.update_parameters(timeout_min=args.slurm_time)
        subs = [(n, ex.submit(run_job, n, st, log_dir)) for n, st in todo]
        for n, job in subs:
            try:
                print(f"done: {job.result()}", flush=True)
            except Exception as e:  # submitit wraps the job's exception
                failed.append(f"job {n}: {str(e).strip().splitlines()[-1]}")
    print(f"sweep finished in {time.time() - t0:.0f} s; {len(todo) - len(failed)} jobs ok, {len(failed)} failed",
          flush=True)
    if failed:
        raise C.UserError("; ".join(failed))


if __name__ == "__main__":
    C.run_main(main)
