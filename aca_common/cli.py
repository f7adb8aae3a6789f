"""One-line errors (exit status 2 for bad input, 3 for a diverged run), the command line, and
torch's set-up (seeds, threads, device)."""

from __future__ import annotations

import sys
from dataclasses import dataclass, fields
from typing import Callable, Optional

import numpy as np
import torch

class UserError(Exception):
    """Bad input from the user: printed as one line, exit status 2, no traceback."""


class AlreadyDone(Exception):
    """Nothing to do (e.g. --resume on a finished run): one line, exit status 0."""


class NonFiniteError(Exception):
    """Training diverged (a non-finite loss or parameter): one line, exit status 3."""


@dataclass(kw_only=True)
class RunFlags:
    """The run flags every training script shares (where it runs, how it logs); a script's `Args`
    adds its own flags to these (`class Args(C.RunFlags)`)."""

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
              "slurm_cpus"}
AT_LEAST_0 = {"eval_every", "ckpt_every", "refine_steps", "random_steps", "top_n", "slurm_gpus", "omega", "k0",
              "k_min", "conservative_weight", "alpha_threshold", "loop_steps"}
POSITIVE = {"init_alpha", "init_temperature", "k_decay_k", "beta", "actor_grad_clip", "temperature", "lam"}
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
        elif v != v or v in (float("inf"), float("-inf")):
            bad = "finite"
        if bad:
            raise UserError(f"{flag} must be {bad}, got {v}")


def cli(args_cls, description: Optional[str] = None):
    """Parse `args_cls` (a dataclass) with tyro, then check every numeric flag's range."""
    import tyro

    args = tyro.cli(args_cls, description=description)
    check_flags(args)
    if getattr(args, "capture_video", False):  # headless rendering, chosen before MuJoCo loads
        import os

        os.environ.setdefault("MUJOCO_GL", "egl")
    return args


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
    except NonFiniteError as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        sys.exit(3)
    except KeyboardInterrupt:
        print("error: interrupted before a checkpoint could be written; --resume starts again from the last one",
              file=sys.stderr)
        sys.exit(130)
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
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {device} asked for, but CUDA is not available here; use --device cpu")
    return dev


def changed_flags(args, names) -> list:
    """'name=value' for each flag in `names` whose value differs from its default in `args`'s
    dataclass (to label a run that changed them)."""
    defaults = {f.name: f.default for f in fields(args)}
    return [f"{n}={getattr(args, n):g}" for n in names if getattr(args, n) != defaults[n]]
