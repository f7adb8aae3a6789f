"""The checkpoint format: versioned `.pt` files written atomically and validated on load, and
optimiser states carried between phases by role."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import torch

from .cli import UserError, one_line

CKPT_FORMAT = "aca-checkpoint"
CKPT_VERSION = 2  # 2: role names (log_temperature, log_lagrange; optimisers keyed by role); 1 is read and upgraded

PHASE_SCRIPTS = {  # what produced a phase, for error messages
    "offline": "sac_ml.py, baselines/cql.py or baselines/awac.py",
    "aligned": "align.py",
    "online": "aca_online.py or an online baseline",
}


def save_checkpoint(path: Path, phase: str, algo: str, meta: dict, **payload) -> None:
    """torch.save to a temporary file beside `path`, then rename: never a half-written file."""
    path = Path(path)
    blob = dict(format=CKPT_FORMAT, version=CKPT_VERSION, phase=phase, algo=algo, meta=meta, **payload)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(blob, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # a full disk, a vanished directory: torch raises either
        try:
            tmp.unlink(missing_ok=True)
        except OSError:  # no directory to remove it from
            pass
        raise UserError(f"cannot write checkpoint {path} ({type(e).__name__}: {one_line(e)[:200]}); free disk space "
                        f"or fix the directory, then --resume from the last checkpoint written") from None


def load_checkpoint(path, phases=None, algos=None, instead: str = "") -> dict:
    """Load and validate a checkpoint; every problem is a one-line `UserError`.

    `phases`/`algos`: what the caller accepts; `instead`: what to run when the phase is wrong.
    """
    path = Path(path)
    if path.is_dir():
        names = sorted(p.name for p in path.glob("*.pt"))
        raise UserError(f"checkpoint {path} is a directory; pass the checkpoint file in it"
                        + (f" ({', '.join(names)})" if names else " (it holds no .pt file)"))
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist; check the path (runs/<env>-<level>__<script>__<seed>/...)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        if "weights only" in str(e).lower() or "weights_only" in str(e):
            raise UserError(f"checkpoint {path} holds pickled objects other than tensors and plain data, which are "
                            "unsafe to load and which this project never writes; use a checkpoint this code wrote") from None
        raise UserError(f"checkpoint {path} is truncated or corrupt ({type(e).__name__}); "
                        "re-run the phase that wrote it, or --resume it") from None
    if not isinstance(blob, dict) or blob.get("format") != CKPT_FORMAT:
        raise UserError(f"{path} is not a checkpoint of this project (no '{CKPT_FORMAT}' header)")
    if blob.get("version") == 1:
        blob = upgrade_v1(blob)
    if blob.get("version") != CKPT_VERSION:
        raise UserError(f"checkpoint {path} has format version {blob.get('version')}, this code reads "
                        f"version {CKPT_VERSION}; re-run the phase that wrote it with this code")
    phase, algo = blob.get("phase"), blob.get("algo")
    if phases is not None and phase not in phases:
        raise UserError(f"{path} is a {phase!r} checkpoint (from {algo}), but this script needs "
                        f"{' or '.join(repr(p) for p in phases)}; {instead}".rstrip("; "))
    if algos is not None and algo not in algos:
        raise UserError(f"{path} was written by {algo!r}, but this script needs one from "
                        f"{', '.join(algos)}; {instead}".rstrip("; "))
    for key in ("meta", "actor_config", "actor"):
        if key not in blob:
            raise UserError(f"checkpoint {path} lacks {key!r}; re-run the phase that wrote it")
    if not isinstance(blob["actor"], dict) or not isinstance(blob["actor_config"], dict):
        raise UserError(f"checkpoint {path}: its actor is not a network's state; re-run the phase that wrote it")
    bad = non_finite(blob)
    if bad:
        raise UserError(f"checkpoint {path}: {bad} holds non-finite values (NaN or inf: a diverged or damaged run); "
                        "use an earlier checkpoint of that run, or re-run the phase that wrote it")
    return blob


NOT_NETWORKS = ("meta", "optimizers", "rng", "buffer", "evals", "offline_evals", "report", "priorities")


def non_finite(blob: dict) -> Optional[str]:
    """The name of the first network tensor of a checkpoint that holds NaN or inf ("the policy's
    mu.weight", "rf.w.0", "log_temperature"), or None: every network and learned scalar is checked,
    not the replay buffer, the optimiser states or the records."""
    for key, value in blob.items():
        if key in NOT_NETWORKS:
            continue
        tensors = value.items() if isinstance(value, dict) else [("", value)]
        for name, t in tensors:
            if torch.is_tensor(t) and t.is_floating_point() and not torch.isfinite(t).all():
                where = f"{key}.{name}" if name else key
                return f"the policy's {name}" if key == "actor" else where
    return None


OPTIMIZER_ROLES = ("actor", "critic", "temperature")  # what a transfer may carry, by role


def upgrade_v1(blob: dict) -> dict:
    """Version 1 named the temperature `log_alpha` and keyed optimisers by module names, and in a
    CQL checkpoint the optimiser `alpha` was the Lagrange multiplier's, not the temperature's.
    Rename everything by role: log_temperature, log_lagrange; optimisers actor, critic,
    temperature, z, lagrange, density."""
    blob = dict(blob)
    if "log_alpha" in blob:
        blob["log_temperature"] = blob.pop("log_alpha")
    if "log_cql_alpha" in blob:
        blob["log_lagrange"] = blob.pop("log_cql_alpha")
    if blob.get("algo") == "cql":
        names = {"qf": "critic", "temp": "temperature", "alpha": "lagrange"}
    else:
        names = {"qf": "critic", "rf": "critic", "zf": "z", "alpha": "temperature", "w": "density"}
    if isinstance(blob.get("optimizers"), dict):
        blob["optimizers"] = {names.get(k, k): v for k, v in blob["optimizers"].items()}
    blob["version"] = 2
    return blob


def carry_optimizers(opts: dict, states: dict, roles=OPTIMIZER_ROLES) -> list:
    """Load a previous phase's Adam states into `opts` (both keyed by role), keeping each
    optimiser's learning rate: restoring a saved optimiser would also restore the saved rates,
    and the rates are the command line's. Returns the roles carried, in order."""
    carried = []
    for role in roles:
        if role in opts and role in states:
            lrs = [g["lr"] for g in opts[role].param_groups]
            opts[role].load_state_dict(states[role])
            for g, lr in zip(opts[role].param_groups, lrs):
                g["lr"] = lr
            carried.append(role)
    return carried


def say_carried(carried: list, flag: str = "--carry-optimizers") -> None:
    """One line saying which optimiser states a transfer carried."""
    if carried:
        print(f"carried the offline Adam states of: {', '.join(carried)} (learning rates from the command line)",
              flush=True)
    else:
        print(f"fresh Adam states (pass {flag} to carry the offline ones, as the authors' code did)", flush=True)


def check_ckpt_env(blob: dict, path, env_id: str, obs_dim: Optional[int] = None, act_dim: Optional[int] = None) -> None:
    """A checkpoint runs only on the env family it was trained on (Walker2d and HalfCheetah share
    their dims, so dims alone cannot tell); versions of one env (Hopper-v4 / -v5) may differ.
    With `obs_dim` and `act_dim`, its policy's dims are checked against them first."""
    if obs_dim is not None:
        check_ckpt_dims(blob, path, obs_dim, act_dim, env_id)
    trained = (blob.get("meta") or {}).get("env_id")
    if trained and trained.split("-v")[0] != env_id.split("-v")[0]:
        raise UserError(f"checkpoint {path} was trained on {trained}, but this run is on {env_id}; use a checkpoint "
                        f"trained on {env_id.split('-v')[0]}, or drop --env / --dataset")


def check_ckpt_dims(blob: dict, path, obs_dim: int, act_dim: int, what: str) -> None:
    cfg = blob["actor_config"]
    if (cfg["obs_dim"], cfg["act_dim"]) != (obs_dim, act_dim):
        raise UserError(f"checkpoint {path} has obs/act dims {cfg['obs_dim']}/{cfg['act_dim']}, but {what} "
                        f"has {obs_dim}/{act_dim}; use a checkpoint trained on this env, or drop --env/--dataset")


def aligned_variants(blob: dict) -> list:
    """Labels of the ways an aligned checkpoint departs from the paper's alignment (Z refitted with
    the consistent target, Z refined from the offline one, offline Adam states carried), for the
    method name an online run reports, so that variants stay apart from the paper's runs."""
    rep = blob.get("report") or {}
    return [label for label, on in (
        ("consistent Z", rep.get("z_target") == "consistent"),
        (f"Z refined {rep.get('z_fit_steps')}", rep.get("z_source") == "offline checkpoint" and bool(rep.get("z_fit_steps"))),
        ("carried Adam", bool(blob.get("optimizers")))) if on]


def source_changed(aligned_path, blob) -> Optional[str]:
    """Where the offline.pt an aligned checkpoint was made from has changed since (continued or
    replaced), one line naming both files and the command that aligns again; None where it has not,
    or where it is not at its recorded path. The content hash is aligned.pt's own record, else that
    of align.json beside it (aligned checkpoints made before they recorded it)."""
    import json

    meta = blob.get("meta") or {}
    src, was = meta.get("offline_ckpt"), meta.get("offline_sha256")
    if was is None:
        try:
            rec = json.loads((Path(aligned_path).parent / "align.json").read_text())
            was = next((i.get("sha256") for i in rec.get("inputs") or [] if Path(i.get("path", "")) == Path(src or "")), None)
        except (OSError, ValueError, AttributeError, TypeError):
            was = None
    if not src or not was or not Path(src).is_file():
        return None
    from .runs import file_sha256

    if file_sha256(src) == was:
        return None
    return (f"{src} has changed since {aligned_path} was made from it (continued or replaced); this run starts from "
            f"the aligned checkpoint as it is; to align the new one: python align.py --ckpt {src} --overwrite")


def unfinished(blob) -> Optional[tuple]:
    """(step, total) of an offline checkpoint that stopped before its --total-steps; None where it
    finished (or does not say)."""
    total = blob.get("total_steps") or ((blob.get("meta") or {}).get("args") or {}).get("total_steps")
    step = blob.get("step", total)
    return (step, total) if total and step is not None and step < total else None


def require_finished(blob, path, allow_partial: bool, what: str) -> Optional[tuple]:
    """Refuse an unfinished offline checkpoint (one line, exit 2) unless `allow_partial`; returns
    (step, total) where an unfinished one is taken, for the run's method and record."""
    part = unfinished(blob)
    if part and not allow_partial:
        raise UserError(f"{path} stopped at step {part[0]} of {part[1]} (an unfinished offline run); --resume that run "
                        f"to its end, or pass --allow-partial to {what} from it as it is")
    return part


def say_if_unfinished(blob, path) -> None:
    """For the checks/ tools, which read any checkpoint: one line where it is an unfinished one."""
    part = unfinished(blob)
    if part:  # on stderr: the tools' stdout is their Markdown table
        import sys

        print(f"note: {path} is an unfinished offline checkpoint (step {part[0]} of {part[1]})", file=sys.stderr, flush=True)

