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

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

from aca_common.cli import UserError, cli, run_main
from aca_common.envs import check_env_level
from aca_common.runs import BY_CONTENT, SAFE_ON_RESUME
from aca_common import jobs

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
    """evaluation interval of every online phase, and of the offline ones unless --offline-eval-every"""
    offline_eval_every: Optional[int] = None
    """evaluation interval of every offline phase (SAC+ML, CQL, AWAC's offline part; unset: --eval-every)"""
    eval_episodes: int = 10
    """evaluation episodes"""
    z_steps: int = 100_000
    """align.py's Z fit for CQL checkpoints (CQL-ACA)"""
    dataset_template: Optional[str] = None
    """dataset per env/level, e.g. 'data/{env}-{level}.hdf5' or 'builtin:{env}-{level}' (unset: --env/--level)"""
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
    """GPUs per SLURM job (--device cuda asks for 1 when this is 0)"""
    slurm_account: Optional[str] = None
    """SLURM account (--account)"""
    slurm_qos: Optional[str] = None
    """SLURM quality of service (--qos)"""
    slurm_mem: Optional[str] = None
    """memory per SLURM job, e.g. 16G (--mem)"""
    slurm_additional_parameters: tuple[str, ...] = ()
    """further sbatch options as key=value, e.g. constraint=a100 mail-type=END"""
    slurm_array_parallelism: int = 16
    """SLURM array jobs running at once"""
    runs_per_gpu: int = 1
    """jobs packed into one array task, side by side on its GPU (a small run leaves most of a GPU idle)"""
    slurm_signal_delay: Optional[int] = None
    """seconds before --slurm-time at which SLURM sends SIGUSR2 (checkpoint, then requeue; unset: a quarter of the limit, at most 120)"""
    slurm_max_requeues: int = 20
    """times a job that reaches --slurm-time is requeued to continue (submitit's max_num_timeout)"""
    track: bool = False
    """pass --track to every training phase, with the sweep's root folder name as W&B group"""
    device: str = "cpu"
    """--device passed to every phase"""
    threads: int = 1
    """--threads passed to every phase"""
    cql_bf16: bool = False
    """pass --bf16 to baselines/cql.py (its fastest option; see benchmarks/RESULTS.md)"""
    bf16: bool = False
    """pass --bf16 to every phase that has it: sac_ml.py, baselines/cql.py, aca_online.py"""
    force_bf16: bool = False
    """pass --bf16 even where bf16 is not native (an AVX2-only CPU: about 12x slower than fp32)"""
    compile: bool = False
    """pass --compile to every training phase (sac_ml.py, baselines/cql.py, baselines/awac.py, aca_online.py, baselines/sac.py, baselines/balanced_replay.py)"""
    resume_changed: bool = False
    """continue finished steps that were made with other flags (a longer --online-steps, ...) with this sweep's flags"""
    dry_run: bool = False
    """print the commands and exit"""
    extra: tuple[str, ...] = field(default_factory=tuple)
    """extra flags passed to every training phase (e.g. --check-every 100)"""


def build_jobs(args: Args) -> list:
    """[(name, [(command, done_marker, run_dir, ckpt_name), ...]), ...]: one job per offline run."""
    if not args.methods:
        raise UserError(f"--methods names no method; choose from {', '.join(METHODS)}")
    for flag, values in (("--envs", args.envs), ("--levels", args.levels), ("--seeds", args.seeds),
                         ("--methods", args.methods)):
        if not values:
            raise UserError(f"{flag} names nothing; give at least one")
        twice = sorted({v for v in values if values.count(v) > 1}, key=str)
        if twice:  # two jobs would race for one run directory
            raise UserError(f"{flag} names {', '.join(map(str, twice))} twice; give each once")
    for seed in args.seeds:
        if not 0 <= seed < 2 ** 32:
            raise UserError(f"--seeds must be in [0, 2^32), got {seed}")
    for m in args.methods:
        if m not in METHODS:
            raise UserError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    for env in args.envs:
        for level in args.levels:
            check_env_level(env, level)
    py = [sys.executable]
    force = ["--force-bf16"] if args.force_bf16 else []
    comp = ["--compile"] if args.compile else []
    common = ["--eval-episodes", str(args.eval_episodes), "--device", args.device, "--threads", str(args.threads),
              *args.extra]
    on_ev, off_every = ["--eval-every", str(args.eval_every)], offline_eval_every(args)
    if args.track:
        common += ["--track", "--wandb-group", Path(args.root).name]
    root = Path(args.root)
    jobs = []
    for env in args.envs:
        for seed in args.seeds:
            if "SAC" in args.methods:  # from scratch: one run per env and seed, whatever the level
                d = root / env / f"sac_scratch__{seed}"
                cmd = py + ["baselines/sac.py", "--env", env, "--seed", str(seed), "--total-steps",
                            str(args.online_steps), "--run-dir", str(d), *on_ev, *common, *comp]
                jobs.append((f"{env}-sac-scratch-{seed}", [(cmd, d / "summary.json", d, "online.pt")]))
            for level in args.levels:
                data = ["--env", env, "--level", level]
                if args.dataset_template:
                    try:
                        data += ["--dataset", args.dataset_template.format(env=env, level=level)]
                    except (KeyError, IndexError, ValueError) as e:
                        raise UserError(f"--dataset-template {args.dataset_template!r}: {type(e).__name__} {e}; "
                                          "it may name only {env} and {level}") from None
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
                                    "--total-steps", str(args.online_steps), "--run-dir", str(od), *on_ev,
                                    "--offline-eval-every", str(off_every), *common, *comp]
                        steps.append((cmd, od / "summary.json", od, "online.pt"))
                        jobs.append((f"{env}-{level}-awac-{seed}", steps))
                        continue
                    script = "sac_ml.py" if off == "sac_ml" else "baselines/cql.py"
                    fast = ["--bf16"] + force if args.bf16 or (off == "cql" and args.cql_bf16) else []
                    fast += comp
                    steps.append((py + [script, *data, *s, "--total-steps", str(args.offline_steps),
                                        "--run-dir", str(od), "--eval-every", str(off_every), *common, *fast],
                                       od / "summary.json", od, "offline.pt"))
                    ckpt = od / "offline.pt"
                    online = ["--total-steps", str(args.online_steps), *s, *on_ev, *common]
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
                                        *(["--bf16"] + force if args.bf16 else []), *comp]
                        elif tag == "sac":
                            cmd = py + ["baselines/sac.py", "--ckpt", str(ckpt), *comp]
                        else:
                            cmd = py + ["baselines/balanced_replay.py", "--ckpt", str(ckpt), *comp]
                        steps.append((cmd + online + ["--run-dir", str(rd)], rd / "summary.json", rd, "online.pt"))
                    jobs.append((f"{env}-{level}-{off}-{seed}", steps))
    return jobs


# What a finished step's record may differ in from the sweep's command and still count as done:
# the flags that change no result (threads, device, logging), and paths compared by content.
NOT_COMPARED = (set(SAFE_ON_RESUME) - {"total_steps"}) | set(BY_CONTENT)


def recorded_flags(marker: Path) -> Optional[dict]:
    """The flags a finished step was made with: its run record (run.json, or align.json beside
    an aligned.pt), else its summary.json's `args`; None where neither says."""
    marker = Path(marker)
    for f in ((marker.parent / "align.json",) if marker.name == "aligned.pt" else
              (marker.parent / "run.json", marker.parent / "summary.json")):
        try:
            rec = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        flags = rec.get("flags") if f.name != "summary.json" else rec.get("args")
        if isinstance(flags, dict):
            return flags
    return None


def flags_changed_since(cmd: list, marker) -> list:
    """'--flag recorded -> asked' for each flag of a step's command that its finished run was made
    with another value of (a longer --online-steps, another --eval-every, ...); [] when none, or
    when the run has no record to compare with."""
    rec = recorded_flags(marker)
    if rec is None:
        return []
    out, i = [], 2  # python, script, then flags
    while i < len(cmd):
        tok = cmd[i]
        if not tok.startswith("--"):
            i += 1
            continue
        name = tok[2:].replace("-", "_")
        has_value = i + 1 < len(cmd) and not cmd[i + 1].startswith("--")
        asked = cmd[i + 1] if has_value else True
        i += 2 if has_value else 1
        if name in NOT_COMPARED or name not in rec:
            continue
        was = rec[name]
        same = str(was) == str(asked)  # a bare flag is asked as True, as the record stores it
        if not same:
            try:
                same = float(was) == float(asked)
            except (TypeError, ValueError):
                pass
        if not same:
            out.append(f"--{name.replace('_', '-')} {was} -> {asked}")
    return out


# Measured on one CPU core of this project's machine, for --dry-run's estimate: updates (offline) or
# environment steps (online, one update each) per second, eager, on an AVX-512 core (benchmarks/RESULTS.md,
# run 5); on an AVX2 core scaled by run 8's rates against run 6's (AVX2 against AVX-512, eager), and with
# --compile by the compiled update's rate against the eager one (run 10, benchmarks/step_designs.py's
# second set; SAC and AWAC, not measured there, at ACA's and SAC+ML's).
RATES = {"sac_ml.py": 80.0, "baselines/cql.py": 12.0, "baselines/awac.py": 90.0, "aca_online.py": 95.0,
         "baselines/sac.py": 95.0, "baselines/balanced_replay.py": 60.0, "align.py": None}
AVX2_FACTOR = {"sac_ml.py": 29.5 / 52.3, "baselines/cql.py": 3.5 / 9.5, "baselines/awac.py": 29.5 / 52.3,
               "aca_online.py": 34.4 / 70.9, "baselines/sac.py": 34.4 / 70.9, "baselines/balanced_replay.py": 34.4 / 70.9}
COMPILE_FACTOR = {"sac_ml.py": 0.75, "baselines/cql.py": 0.93, "baselines/awac.py": 0.75, "aca_online.py": 0.79,
                  "baselines/sac.py": 0.79, "baselines/balanced_replay.py": 0.83}
EVAL_S = 1.5  # one 10-episode evaluation


def rate(script: str, args: Args) -> float:
    """RATES for this machine's CPU capability (torch's: AVX512 or AVX2) and --compile."""
    import torch

    r = RATES[script]
    if not torch.backends.cpu.get_cpu_capability().startswith("AVX512"):
        r *= AVX2_FACTOR[script]
    return r * (COMPILE_FACTOR[script] if args.compile else 1.0)


def offline_eval_every(args: Args) -> int:
    """The evaluation interval of the offline phases."""
    return args.eval_every if args.offline_eval_every is None else args.offline_eval_every


def check_phase_flags(grid: list) -> None:
    """--dry-run: each phase's script parses and range-checks its command's flags (and exits, running
    nothing: ACA_CHECK_ONLY), once per script and set of flags, so that a bad flag is found now and
    not in the real run; the first refusal is this sweep's, one line."""
    seen = set()
    for _, steps in grid:
        for cmd, _, _, _ in steps:
            key = (cmd[1], tuple(t for t in cmd[2:] if t.startswith("--")))
            if key in seen:
                continue
            seen.add(key)
            p = subprocess.run(cmd, cwd=str(Path(__file__).resolve().parent), capture_output=True, text=True,
                               env={**os.environ, "ACA_CHECK_ONLY": "1"})
            if p.returncode != 0:
                why = (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1].removeprefix("error: ")
                raise UserError(f"{cmd[1]} refuses this sweep's flags: {why}")


def estimate_hours(steps: list, args: Args) -> float:
    """Hours of one job from the measured rates (CPU; a GPU is faster), evaluations included."""
    total = 0.0
    for cmd, _, _, _ in steps:
        script = cmd[1]
        if script == "align.py":  # Z is fitted only for a CQL checkpoint (SAC+ML's has its own)
            from_cql = "--ckpt" in cmd and Path(cmd[cmd.index("--ckpt") + 1]).parent.name.startswith("cql__")
            total += 60.0 + (args.z_steps / 300.0 if from_cql else 0.0)
            continue
        off, on = offline_eval_every(args), args.eval_every
        n_off = args.offline_steps if script in ("sac_ml.py", "baselines/cql.py", "baselines/awac.py") else 0
        n_on = args.online_steps if script not in ("sac_ml.py", "baselines/cql.py") else 0
        n = n_off + n_on
        evals = 0.0  # a phase with an interval of 0 evaluates once, at its end
        if n_off:
            evals += n_off / off if off else 1
        if n_on:
            evals += n_on / on if on else 1
        total += n / rate(script, args) + evals * EVAL_S * args.eval_episodes / 10
    return total / 3600.0


def slurm_parameters(args: Args, after: Optional[str] = None) -> dict:
    """sbatch options for every job of the sweep (submitit's SlurmExecutor names); `after`: the
    array jobs (colon-separated ids) a wave of phase jobs waits for."""
    # a later phase runs only once its own job's previous phase ended well (afterok; a requeued job has
    # not ended); where that phase failed, SLURM cancels it rather than leaving it pending
    extra = {"dependency": f"afterok:{after}", "kill_on_invalid_dep": "yes"} if after else {}
    for kv in args.slurm_additional_parameters:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise UserError(f"--slurm-additional-parameters takes key=value, got {kv!r}")
        extra[k.replace("-", "_")] = v
    gpus = args.slurm_gpus or (1 if args.device.startswith("cuda") else 0)
    params = dict(time=args.slurm_time, cpus_per_task=args.slurm_cpus, job_name="aca-sweep",
                  array_parallelism=args.slurm_array_parallelism, additional_parameters=extra,
                  signal_delay_s=signal_delay(args),  # SIGUSR2 before the limit: checkpoint, then requeue
                  setup=[f"export PYTHONPATH={shlex.quote(str(jobs.REPO_ROOT))}${{PYTHONPATH:+:$PYTHONPATH}}"])
    for key, v in (("partition", args.slurm_partition), ("account", args.slurm_account), ("qos", args.slurm_qos),
                   ("mem", args.slurm_mem), ("gpus_per_node", gpus or None)):
        if v is not None:
            params[key] = v
    return params


def sbatch_test(args: Args) -> str:
    """--dry-run on SLURM: the cluster's own sbatch checks the job script this sweep would submit
    (`sbatch --test-only`: the partition, account, time, CPUs and GPUs asked for), submitting
    nothing; its answer, or a one-line refusal."""
    import tempfile

    from submitit.slurm import slurm

    if shutil.which("sbatch") is None:
        raise UserError("--executor slurm: no SLURM cluster found here (sbatch missing); use --executor local")
    with tempfile.TemporaryDirectory() as d:
        script = Path(d) / "job.sh"
        script.write_text(slurm._make_sbatch_string(command="true", folder=d, **slurm_parameters(args)))
        p = subprocess.run(["sbatch", "--test-only", str(script)], capture_output=True, text=True)
    said = " ".join((p.stderr + p.stdout).split())
    if p.returncode != 0:
        raise UserError(f"sbatch refuses this sweep's job script: {said}")
    return said


def signal_delay(args: Args) -> int:
    """Seconds before --slurm-time at which SLURM sends SIGUSR2: --slurm-signal-delay, else a quarter
    of the limit, at most 120 s (a 2-minute limit gets it at 90 s, not at its start)."""
    if args.slurm_signal_delay is not None:
        if not 0 < args.slurm_signal_delay < args.slurm_time * 60:
            raise UserError(f"--slurm-signal-delay must be in (0, --slurm-time x 60 = {args.slurm_time * 60}) s, got "
                              f"{args.slurm_signal_delay}")
        return args.slurm_signal_delay
    return max(1, min(120, args.slurm_time * 60 // 4))


def still_queued(state: str) -> bool:
    """A SLURM job state that means the job will still run (so a re-run must not submit it again)."""
    return state.split()[0].upper() in ("PENDING", "RUNNING", "REQUEUED", "CONFIGURING", "COMPLETING",
                                        "SUSPENDED", "RESIZING")


def split_by_phase(steps: list, args: Args) -> bool:
    """Whether a job is submitted one phase per job: its estimated length exceeds --slurm-time
    and it has more than one phase (a single phase longer than the limit is requeued and
    continues, see `submit`)."""
    return estimate_hours(steps, args) * 60 > args.slurm_time and len(steps) > 1


def parts(todo: list, args: Args) -> list:
    """Each job as the parts it is submitted in: whole, or one part per phase (`split_by_phase`),
    so that no part needs more than one time limit."""
    return [[(f"{name}.{k}", [st]) for k, st in enumerate(steps)] if split_by_phase(steps, args)
            else [(name, steps)] for name, steps in todo]


def wave_after(split: list, k: int, submitted: dict, names=None) -> Optional[str]:
    """The SLURM ids (colon-separated) that the k-th parts named `names` (all of wave k: None)
    wait for: each one's own job's (k-1)-th part, as its array task id (77_3), whether submitted by
    this run or still queued from an earlier one; not the whole previous array."""
    ids = {str(submitted[job[k - 1][0]]) for job in split
           if k and len(job) > k and (names is None or job[k][0] in names)}
    return ":".join(sorted(ids)) or None


def submit(args: Args, todo: list, log_dir: str) -> list:
    """Submit the jobs as SLURM arrays (or submitit's local executor), each task a `jobs.Job`: at its
    time limit it gets SIGUSR2 (--slurm-signal-delay before it), its training steps checkpoint, and
    the task is requeued and continues where it stopped (every step resumes from its checkpoint), at
    most --slurm-max-requeues times. A job split by phase (`parts`) goes in waves: wave k holds the
    k-th part of every job; each part of a later wave is its own submission that waits for its own
    job's previous part to end well (`wave_after`; SLURM's afterok: a part whose input phase failed,
    or ran out of requeues, is cancelled and never runs on an unfinished input). Parts still queued
    from an earlier run of the same sweep are not submitted again. Returns one line per failed
    submission: (its parts' names, the line naming its jobs, their run dirs, its log and SLURM's state)."""
    import submitit

    folder = Path(args.root) / "submitit"
    queued_file = folder / "queued.json"
    queued = json.loads(queued_file.read_text()) if queued_file.is_file() else {}
    slurm = args.executor == "slurm"
    if slurm:
        if shutil.which("sbatch") is None:
            raise UserError("--executor slurm: no SLURM cluster found here (sbatch missing); use --executor local")
        ex = submitit.SlurmExecutor(folder=folder, max_num_timeout=args.slurm_max_requeues)
        waiting = {n: i for n, i in queued.items() if still_queued(submitit.SlurmJob(folder, i).state)}
    else:
        ex = submitit.LocalExecutor(folder=folder)
        ex.update_parameters(timeout_min=args.slurm_time)
        waiting = {}
    for n, i in waiting.items():
        print(f"{n}: still queued as SLURM job {i}; not submitted again", flush=True)
    split = parts(todo, args)
    for job in split:
        if len(job) > 1:
            print(f"{job[0][0].rsplit('.', 1)[0]}: over --slurm-time {args.slurm_time} min, submitted as "
                  f"{len(job)} phase jobs", flush=True)
    failed, pending, submitted = [], [], dict(waiting)
    for k in range(max((len(job) for job in split), default=0)):
        wave = [job[k] for job in split if len(job) > k and job[k][0] not in waiting]
        if not wave:
            continue
        packs = [wave[i:i + args.runs_per_gpu] for i in range(0, len(wave), args.runs_per_gpu)]
        if slurm and k > 0:  # each pack waits for its own jobs' previous parts
            subs = []
            for pk in packs:
                ex.update_parameters(**slurm_parameters(args, wave_after(split, k, submitted, {n for n, _ in pk})))
                subs.append(ex.submit(jobs.Job(), [n for n, _ in pk], [st for _, st in pk], log_dir))
        else:
            if slurm:
                ex.update_parameters(**slurm_parameters(args))
            subs = ex.map_array(jobs.Job(), [[n for n, _ in pk] for pk in packs], [[st for _, st in pk] for pk in packs],
                                [log_dir] * len(packs))
        submitted.update({n: j.job_id for pk, j in zip(packs, subs) for n, _ in pk})
        folder.mkdir(parents=True, exist_ok=True)
        queued_file.write_text(json.dumps(submitted, indent=1))
        pending += [(pk, j) for pk, j in zip(packs, subs)]
        if not slurm:  # locally, a wave ends before the next starts
            failed += wait(pending, log_dir)
            pending = []
    return failed + wait(pending, log_dir)


def wait(pending: list, log_dir: str) -> list:
    """Wait for submitted jobs (each a pack of the sweep's jobs); (names, line) per failure, the line naming the
    sweep's jobs, their run dirs, the logs and SLURM's final state (sacct's where accounting is on),
    and, for a job that ran out of requeues, the command that continues it."""
    failed = []
    for pk, job in pending:
        names = " + ".join(n for n, _ in pk)
        try:
            print(f"done: {job.result()}", flush=True)
        except Exception as e:  # submitit wraps the job's exception
            state = slurm_state(job)
            dirs = sorted({str(d or Path(m).parent) for _, st in pk for _, m, d, _ in st if d or m})
            why = failure_reason(e)
            if "TIMEOUT" in state or "timed-out" in str(e).lower():
                why = f"ran out of requeues (--slurm-max-requeues); run the same sweep again to continue it ({why})"
            elif state.startswith("CANCELLED") and any("." in n for n, _ in pk):
                why = f"not run: the phase before it did not finish ({why})"
            failed.append(([n for n, _ in pk], f"job {names} (SLURM {job.job_id}, {state}): {why}; run dirs "
                           f"{', '.join(dirs)}; logs {', '.join(str(Path(log_dir) / (n + '.log')) for n, _ in pk)} and "
                           f"{job.paths.stderr}"))
        else:
            requeues = slurm_requeues(job)
            if requeues:
                print(f"requeued {requeues} time(s): {names} (SLURM {job.job_id})", flush=True)
    return failed


def failure_reason(e: Exception) -> str:
    """The line of a failed job's error that says why: the training step's own (run_job's "exited N;
    see LOG"), submitit's, else the error's last line."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    for ln in reversed(lines):
        for kind in ("RuntimeError: ", "UncompletedJobError: "):
            if kind in ln:
                return ln.split(kind, 1)[1]
    return next((ln for ln in reversed(lines) if not ln.startswith("- ")), type(e).__name__)


def slurm_state(job) -> str:
    """A finished job's state: sacct's (accounting, asked again for a few seconds while it still
    shows the job running: its record can lag the job's end), else submitit's."""
    if shutil.which("sacct"):
        state = ""
        for _ in range(20):
            p = subprocess.run(["sacct", "-n", "-X", "-P", "-j", str(job.job_id), "-o", "State"], capture_output=True,
                               text=True)
            state = p.stdout.split()[0] if p.returncode == 0 and p.stdout.strip() else ""
            if state and not still_queued(state):
                return state
            time.sleep(0.5)
        if state:
            return state
    try:
        return job.state
    except Exception:  # noqa: BLE001 - submitit without a scheduler to ask
        return "unknown"


def slurm_requeues(job) -> int:
    """How often SLURM requeued a job (scontrol's Restarts, while the controller still holds the job;
    0 where it does not, or without SLURM)."""
    if not shutil.which("scontrol") or not str(job.job_id)[:1].isdigit():
        return 0
    p = subprocess.run(["scontrol", "-o", "show", "job", str(job.job_id)], capture_output=True, text=True)
    counts = [int(t.split("=", 1)[1]) for t in p.stdout.split() if t.startswith("Restarts=") and t[9:].isdigit()]
    return max(counts, default=0)


def main():
    args = cli(Args, description=__doc__)
    args.root = str(Path(args.root).resolve())  # done-ness, logs and runs all under one absolute root
    if args.dataset_template and not args.dataset_template.startswith(("builtin:", "d4rl:", "minari:")):
        args.dataset_template = str(Path(args.dataset_template).resolve())
    all_jobs = build_jobs(args)
    stale = [(n, cmd, m, d) for n, st in all_jobs for cmd, m, _, _ in st if Path(m).exists()
             for d in [flags_changed_since(cmd, m)] if d]
    for n, cmd, m, d in stale:
        print(f"{n}: {Path(m).parent} was made with other flags ({'; '.join(d)})", flush=True)
    moved = [(n, m, why) for n, st in all_jobs for cmd, m, _, _ in st for why in [jobs.input_changed(cmd, m)] if why]
    for n, _, why in moved:
        print(f"{n}: {why}", flush=True)
    if (stale or moved) and not args.resume_changed:
        raise UserError(f"{len(stale) + len(moved)} finished step(s) under {args.root} were made with other flags "
                          "or from another input than this sweep's (listed above); pass --resume-changed to continue "
                          "them with these flags and make the later steps again from their inputs, or use a new --root")
    redo = {str(m) for _, _, m, _ in stale} | {str(m) for _, m, _ in moved}
    all_jobs = [(n, [(cmd, None if str(m) in redo else m, d, c) for cmd, m, d, c in st]) for n, st in all_jobs]
    todo = [(n, st) for n, st in all_jobs if not all(m is not None and Path(m).exists() for _, m, _, _ in st)]
    # longest first: a CQL job (its offline phase is several times slower) started last would leave
    # the other workers idle at the end of the grid
    todo.sort(key=lambda job: "-cql-" not in job[0])
    print(f"{len(all_jobs)} jobs, {len(all_jobs) - len(todo)} already done, {len(todo)} to run", flush=True)
    if args.dry_run:
        check_phase_flags(all_jobs)
        if args.executor == "slurm":
            print(f"# sbatch --test-only: {sbatch_test(args)}", flush=True)
        hours = [estimate_hours(st, args) for _, st in todo]
        for (name, steps), h in zip(todo, hours):
            where = ("one CPU core's measured rates; no GPU rates are measured yet (benchmarks/gpu_check.sh prints "
                     "yours), a GPU is faster" if args.device.startswith("cuda") else "measured rates")
            print(f"# job {name}: about {h:.1f} h on one CPU core ({where})"
                  + (f"; over --slurm-time, submitted as {len(steps)} phase jobs" if split_by_phase(steps, args)
                     else ""))
            for cmd, marker, _, _ in steps:
                print(("# done: " if marker is not None and Path(marker).exists() else "") + shlex.join(cmd))
        print(f"# {len(todo)} jobs, about {sum(hours):.1f} CPU-core hours in all; the longest {max(hours, default=0):.1f} h"
              + (f" (over --slurm-time {args.slurm_time} min: submitted one phase per job, and a phase over the limit is "
                 "requeued and continues)" if max(hours, default=0) * 60 > args.slurm_time else ""))
        return
    log_dir = str(Path(args.root) / "logs")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(jobs.REPO_ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    t0 = time.time()
    failed = []
    if args.executor == "local":
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, jobs.stop_children)
        with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
            futs = {pool.submit(jobs.run_job, n, st, log_dir): n for n, st in todo}
            for f, n in futs.items():
                try:
                    print(f"done: {f.result()}", flush=True)
                except RuntimeError as e:
                    failed.append((n, str(e)))
        bad = {n for n, _ in failed}
    else:
        lines = submit(args, todo, log_dir)
        bad = {n.rsplit(".", 1)[0] if n not in dict(todo) else n for names, _ in lines for n in names}
        failed = [line for _, line in lines]
        for line in failed:
            print(f"failed: {line}", flush=True)
    print(f"sweep finished in {time.time() - t0:.0f} s; {len(todo) - len(bad)} of {len(todo)} jobs ok, "
          f"{len(bad)} failed", flush=True)
    if failed:
        raise UserError("; ".join(f for _, f in failed) if args.executor == "local" else
                          f"{len(bad)} job(s) failed (listed above): {failed[0]}")


if __name__ == "__main__":
    run_main(main)
