"""One-line errors (exit status 2 for bad input, 3 for a diverged run), the command line, and
torch's set-up (seeds, threads, device)."""

from __future__ import annotations

import sys
import textwrap
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, make_dataclass
from typing import Callable, Optional

import numpy as np
import torch

class UserError(Exception):
    """Bad input from the user: printed as one line, exit status 2, no traceback."""


class Interrupted(Exception):
    """A signal stopped work that leaves nothing to resume (a first-use dataset build): one line, and
    exit status 128 + the signal."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


class AlreadyDone(Exception):
    """Nothing to do (e.g. --resume on a finished run): one line, exit status 0."""


class NonFiniteError(Exception):
    """Training diverged (a non-finite loss or parameter): one line, exit status 3."""


@dataclass(kw_only=True)
class RunFlags:
    """The run flags every training script shares (where it runs, how it logs); a script's `Args`
    adds its own flags to these (`class Args(cli.RunFlags)`)."""

    resume: bool = False
    """continue the run in --run-dir from its last checkpoint"""
    overwrite: bool = False
    """replace a run already in --run-dir"""
    device: str = "cpu"
    """torch device (cpu, cuda, cuda:1, ...)"""
    threads: int = 1
    """torch CPU threads (set explicitly: spin-waiting threads collapse on a busy machine)"""
    capture_video: bool = False
    """record one evaluation episode to <run dir>/videos/ at the first and the last evaluation (headless: MUJOCO_GL=egl)"""
    track: bool = False
    """log to Weights & Biases (needs wandb)"""
    wandb_project_name: str = "aca"
    """W&B project (with --track)"""
    wandb_entity: Optional[str] = None
    """W&B entity, a team or user (with --track)"""
    wandb_group: Optional[str] = None
    """W&B group (with --track; sweep.py passes one per sweep)"""


# What every numeric flag of every script must satisfy, by its name; checked before any work starts.
AT_LEAST_1 = {"batch_size", "buffer_size", "eval_episodes", "threads", "total_steps", "steps_per_level", "workers",
              "n_action_samples", "offline_steps", "online_steps", "diag_samples", "ref_episodes", "snapshot_every",
              "n_prior", "offline_cap", "online_cap", "z_steps", "check_every", "first_evals", "slurm_time", "measure_episodes",
              "slurm_cpus", "runs_per_gpu", "episodes", "diag_states"}
AT_LEAST_0 = {"eval_every", "slurm_max_requeues", "ckpt_every", "refine_steps", "random_steps", "top_n", "slurm_gpus", "omega", "k0",
              "k_min", "conservative_weight", "lagrange_threshold", "loop_steps"}
LOG_STD_MAX = 2.0  # every script's Actor clamps log_std to [--log-std-min, 2]
POSITIVE = {"init_alpha", "init_lagrange", "init_temperature", "k_decay_k", "beta", "actor_grad_clip", "temperature", "lam"}
UNIT = {"gamma": (0.0, 1.0), "rho": (0.0, 1.0)}  # closed intervals


def check_flags(args) -> None:
    """One line, exit 2, for the first numeric flag out of its range."""
    for name, v in vars(args).items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        flag = "--" + name.replace("_", "-")
        bad = None
        if name in AT_LEAST_1 and v < 1:
            bad = ">= 1"
        elif (name in AT_LEAST_0 or name.endswith("_lr")) and v < 0:
            bad = ">= 0"
        elif name in POSITIVE and not v > 0:
            bad = "> 0"
        elif name in UNIT and not UNIT[name][0] <= v <= UNIT[name][1]:
            bad = "in [0, 1]"
        elif name == "tau" and not 0 < v <= 1:
            bad = "in (0, 1]"
        elif name == "f" and not 0 < v < 1:
            bad = "in (0, 1)"
        elif name == "seed" and not 0 <= v < 2 ** 32:
            bad = "in [0, 2^32)"
        elif name == "log_std_min" and not v < LOG_STD_MAX:
            bad = f"below the policy's log_std maximum {LOG_STD_MAX}"
        elif v != v or v in (float("inf"), float("-inf")):
            bad = "finite"
        if bad:
            raise UserError(f"{flag} must be {bad}, got {v}")


# The run flags a training script's --help lists apart from the method's settings: where and how it
# runs (device, precision, compile), its run directory, checkpoints and logging. RunFlags's own, and
# these where a script declares them (with its own default).
RUN_FLAG_NAMES = {"run_dir", "ckpt_every", "check_every", "compile", "bf16", "force_bf16", "download", "allow_partial",
                  "figure"}


def cli(args_cls, description: Optional[str] = None):
    """Parse `args_cls` (a dataclass) with tyro, then check every numeric flag's range. A training
    script's Args (a RunFlags) shows its flags in two groups, the method's and the run's."""
    import tyro

    if issubclass(args_cls, RunFlags):
        two = two_groups(args_cls)
        parsed = tyro.cli(two, description=description)
        args = args_cls(**vars(parsed.method), **vars(parsed.run))
    else:
        args = tyro.cli(args_cls, description=description)
    check_flags(args)
    check_bf16(args)
    import os

    if os.environ.get("ACA_CHECK_ONLY") == "1":  # sweep.py --dry-run: the flags parse and are in range; nothing runs
        print("flags ok", flush=True)
        sys.exit(0)
    if getattr(args, "capture_video", False):  # headless rendering, chosen before MuJoCo loads
        import os

        os.environ.setdefault("MUJOCO_GL", "egl")
    return args


def field_docs(cls) -> dict:
    """Each dataclass field's docstring (the string literal under it), over the class and its bases."""
    import ast
    import inspect

    docs = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for a, b in zip(body, body[1:]):
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
                docs[a.target.id] = inspect.cleandoc(b.value.value)
    return docs


def two_groups(args_cls):
    """`args_cls`'s fields as two nested dataclasses without flag prefixes, so that tyro's --help shows
    them apart: the method's settings (the paper's hyper-parameters first, in the script's order) and
    the run flags. The flags, their defaults and their docstrings stay the same."""
    import typing

    import tyro

    hints, docs = typing.get_type_hints(args_cls, include_extras=True), field_docs(args_cls)
    parts = dict(method=[], run=[])
    run_names = {f.name for f in fields(RunFlags)} | RUN_FLAG_NAMES
    for f in fields(args_cls):
        spec = (field(default=f.default) if f.default is not MISSING else
                field(default_factory=f.default_factory) if f.default_factory is not MISSING else field())
        typ = typing.Annotated[hints[f.name], tyro.conf.arg(help=docs.get(f.name, ""))]
        parts["run" if f.name in run_names else "method"].append((f.name, typ, spec))
    method = make_dataclass("method", parts["method"], kw_only=True)
    method.__doc__ = "the method: its input, the paper's hyper-parameters, the data and the protocol"
    run = make_dataclass("run", parts["run"], kw_only=True)
    run.__doc__ = "the run: where and how it runs (device, threads, precision, compile), its directory, checkpoints, logging"
    omit = tyro.conf.OmitArgPrefixes
    return make_dataclass(args_cls.__name__, [("method", typing.Annotated[method, omit]),
                                              ("run", typing.Annotated[run, omit], field(default_factory=run))])


def _cpuinfo(field: str) -> Optional[str]:
    """The value of the first `field: value` line of /proc/cpuinfo, or None where there is none."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.lower().startswith(field):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), or the platform's processor string."""
    import platform

    return _cpuinfo("model name") or platform.processor() or "unknown"


def native_bf16(device: str) -> bool:
    """Whether bf16 matmuls run natively where `device` is: a CUDA GPU that supports bf16; a CPU
    with AVX-512 (torch's capability AVX512) or the avx512_bf16 / amx_bf16 instructions. Elsewhere
    (an AVX2-only CPU) torch emulates bf16, about 12x slower than fp32 (benchmarks/RESULTS.md)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if dev.type != "cpu":
        return True  # other accelerators: their own business
    return torch.backends.cpu.get_cpu_capability().startswith("AVX512") or bool(
        {"avx512_bf16", "amx_bf16"} & set((_cpuinfo("flags") or "").split()))


def check_bf16(args) -> None:
    """--bf16 (or --cql-bf16) only where bf16 is native, unless --force-bf16: one line, exit 2."""
    asked = [f for f in ("bf16", "cql_bf16") if getattr(args, f, False)]
    if not asked or getattr(args, "force_bf16", False) or getattr(args, "executor", "local") != "local":
        return  # (a sweep submitted to a cluster: each job checks where it runs)
    device = getattr(args, "device", "cpu")
    try:
        ok = native_bf16(device)
    except RuntimeError:
        return  # a bad --device: setup_torch says so in its own line
    if not ok:
        where = ("this GPU" if torch.device(device).type == "cuda" else
                 f"this CPU ({cpu_model()}, torch CPU capability {torch.backends.cpu.get_cpu_capability()})")
        raise UserError(f"--{asked[0].replace('_', '-')}: {where} has no native bf16, where it runs about 12x slower "
                        "than fp32; drop it (or pass --force-bf16 to run it anyway)")


def one_line(message: object) -> str:
    """A message on one line: a library's multi-line exception text folded at its whitespace."""
    return " ".join(str(message).split())


def run_main(main: Callable[[], None]) -> None:
    """Call `main()`; a `UserError` becomes `error: ...` (one line) on stderr and exit status 2."""
    try:
        main()
    except UserError as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        sys.exit(2)
    except AlreadyDone as e:
        print(str(e), flush=True)
        sys.exit(0)
    except Interrupted as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        sys.exit(128 + e.signum)
    except NonFiniteError as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        sys.exit(3)
    except KeyboardInterrupt:
        print("error: interrupted before a checkpoint could be written; --resume starts again from the last one",
              file=sys.stderr)
        sys.exit(130)
    except RuntimeError as e:
        if "state_dict" not in str(e):
            raise
        print(f"error: a checkpoint's network does not match this script's ({one_line(e)[:300]}); use a checkpoint "
              "this project's scripts wrote, unchanged", file=sys.stderr)
        sys.exit(2)
    except OSError as e:  # a read-only directory, a path under a file, a full disk: say which, no traceback
        print(f"error: {one_line(e.strerror or e)}: {e.filename or ''}; check the path and its permissions",
              file=sys.stderr)
        sys.exit(2)


def setup_torch(seed: int, threads: int, device: str) -> torch.device:
    """Seed every RNG, set torch's thread count explicitly, and check the device."""
    if threads < 1:
        raise UserError(f"--threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
    np.random.seed(seed)
    torch.manual_seed(seed)
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise UserError(f"--device {device!r} is not a torch device; use cpu, cuda or cuda:N") from None
    if dev.type not in ("cpu", "cuda"):
        raise UserError(f"--device {device}: training runs on cpu or cuda; use --device cpu or --device cuda")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {device} asked for, but CUDA is not available here; use --device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise UserError(f"--device {device}: this machine has {torch.cuda.device_count()} GPU(s); use cuda:0 .. "
                        f"cuda:{torch.cuda.device_count() - 1}")
    return dev


def transfer_variants(args, partial=None) -> list:
    """Labels of how an online run departs from the protocol's transfer (the offline Adam states
    carried, the temperature restarted, an unfinished offline checkpoint: `partial` = (step, total)),
    for its method name."""
    return (["carried Adam"] if args.carry_optimizers else []) + (
        [f"alpha0={args.init_alpha:g}"] if args.init_alpha is not None else []) + (
        [f"offline {partial[0]} of {partial[1]} steps"] if partial else [])


def changed_flags(args, names) -> list:
    """'name=value' for each flag in `names` whose value differs from its default in `args`'s
    dataclass (to label a run that changed them)."""
    defaults = {f.name: f.default for f in fields(args)}
    return [f"{n}={getattr(args, n):g}" for n in names if getattr(args, n) != defaults[n]]
