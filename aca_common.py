"""Shared plumbing for every script of this project (not an algorithm).

What lives here, and nothing else:
  * command-line errors (`UserError` -> one line on stderr, exit status 2) and `cli()`;
  * the squashed-Gaussian policy, which is the interface between phases;
  * the versioned, validated `.pt` checkpoint format (atomic writes);
  * datasets: D4RL HDF5 files, Minari datasets, and the project's own built-in datasets
    (built from committed behaviour agents), all returned as one `Dataset`;
  * a replay buffer, batched evaluation, normalised scores;
  * run directories (tensorboard, evals.csv, summary.json) and the progress bar.

Critics, losses and update loops stay inline in the scripts, CleanRL-style.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import Callable, Optional

# Passive OpenMP waiting: with spin-waiting, two torch threads beside another busy process
# run orders of magnitude slower. Must be set before torch starts its thread pool.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402


REPO_ROOT = Path(__file__).resolve().parent
AGENTS_DIR = Path(os.environ.get("ACA_AGENTS_DIR", REPO_ROOT / "agents"))  # committed behaviour agents
CKPT_FORMAT = "aca-checkpoint"
CKPT_VERSION = 2  # 2: role names (log_temperature, log_lagrange; optimisers keyed by role); 1 is read and upgraded


# ----------------------------------------------------------------------------------------------
# Errors and the command line
# ----------------------------------------------------------------------------------------------
class UserError(Exception):
    """Bad input from the user: printed as one line, exit status 2, no traceback."""


class NonFiniteError(Exception):
    """Training diverged (a non-finite loss or parameter): one line, exit status 3."""


def cli(args_cls, description: Optional[str] = None):
    """Parse `args_cls` (a dataclass) with tyro."""
    import tyro

    return tyro.cli(args_cls, description=description)


def run_main(main: Callable[[], None]) -> None:
    """Call `main()`; a `UserError` becomes `error: ...` on stderr and exit status 2."""
    try:
        main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)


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


# ----------------------------------------------------------------------------------------------
# Environments and normalised scores
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EnvInfo:
    env_id: str  # gymnasium env that evaluates D4RL data
    obs_dim: int
    act_dim: int
    ref_min: float  # D4RL reference returns (random / expert)
    ref_max: float


ENVS = {
    "hopper": EnvInfo("Hopper-v4", 11, 3, -20.272305, 3234.3),
    "halfcheetah": EnvInfo("HalfCheetah-v4", 17, 6, -280.178953, 12135.0),
    "walker2d": EnvInfo("Walker2d-v4", 17, 6, 1.629008, 4592.3),
}
LEVELS = ("random", "medium", "medium-replay", "medium-expert", "expert")


def check_env_level(env: str, level: str) -> EnvInfo:
    if env not in ENVS:
        raise UserError(f"unknown env {env!r}; choose one of {', '.join(ENVS)}")
    if level not in LEVELS:
        raise UserError(f"unknown level {level!r}; choose one of {', '.join(LEVELS)}")
    return ENVS[env]


def normalized_score(ret: float, ref_min: float, ref_max: float) -> float:
    """D4RL's normalised score: 100 * (R - R_random) / (R_expert - R_random)."""
    return 100.0 * (ret - ref_min) / (ref_max - ref_min)


def gym_module():
    """gymnasium, imported with its 'v4 is out of date' note silenced (D4RL data is evaluated on v4)."""
    import gymnasium as gym

    warnings.filterwarnings("ignore", message=".*is out of date.*")
    return gym


def make_env(env_id: str):
    gym = gym_module()
    try:
        return gym.make(env_id)
    except Exception as e:  # unknown id, missing mujoco, ...
        raise UserError(f"cannot make gymnasium env {env_id!r}: {e}") from None


# ----------------------------------------------------------------------------------------------
# The squashed-Gaussian policy (the interface between phases)
# ----------------------------------------------------------------------------------------------
LOG_2 = math.log(2.0)
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def squashed_log_prob(mu: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log pi(tanh(u)) for pre-tanh u under N(mu, exp(log_std)^2), summed over action dims.

    The tanh correction uses the stable form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
    """
    z = (u - mu) * torch.exp(-log_std)
    gauss = (-0.5 * z.pow(2) - log_std - LOG_SQRT_2PI).sum(-1)
    return gauss - (2.0 * (LOG_2 - u - F.softplus(-2.0 * u))).sum(-1)


class SquashedGaussian:
    """pi(.|s) for a batch of states: a = tanh(u), u ~ N(mu, exp(log_std)^2). Made by
    `SquashedGaussianActor.dist(obs)`; keep one per state batch and parameter snapshot, so that
    every sample and log-prob of an update shares one forward of the network."""

    def __init__(self, mu: torch.Tensor, log_std: torch.Tensor):
        self.mu, self.log_std = mu, log_std

    def sample(self, noise: Optional[torch.Tensor] = None, with_u: bool = False):
        """Reparameterised a = tanh(mu + sigma * eps) and log pi(a|s) (computed from the raw u);
        `with_u` also returns u, so that another policy can score the same action exactly."""
        if noise is None:
            noise = torch.randn_like(self.mu)
        u = self.mu + self.log_std.exp() * noise
        a, logp = torch.tanh(u), squashed_log_prob(self.mu, self.log_std, u)
        return (a, logp, u) if with_u else (a, logp)

    def log_prob_u(self, u: torch.Tensor) -> torch.Tensor:
        """log pi(tanh(u)|s) from the pre-tanh u (no atanh: exact and differentiable in u)."""
        return squashed_log_prob(self.mu, self.log_std, u)

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) of *given* actions in [-1, 1] (dataset actions, or another policy's)."""
        u = torch.atanh(actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6))
        return squashed_log_prob(self.mu, self.log_std, u)


class SquashedGaussianActor(nn.Module):
    """tanh-squashed Gaussian policy: trunk [obs, 256, 256] ReLU, heads for mean and log_std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256,
                 log_std_min: float = -20.0, log_std_max: float = 2.0):
        super().__init__()
        self.config = dict(obs_dim=obs_dim, act_dim=act_dim, hidden=hidden,
                           log_std_min=log_std_min, log_std_max=log_std_max)
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor):
        h = self.trunk(obs)
        return self.mu(h), self.log_std(h).clamp(self.log_std_min, self.log_std_max)

    def dist(self, obs: torch.Tensor) -> SquashedGaussian:
        """pi(.|obs): one forward, any number of samples and log-probs."""
        return SquashedGaussian(*self(obs))

    def sample(self, obs: torch.Tensor, noise: Optional[torch.Tensor] = None, with_u: bool = False):
        """`dist(obs).sample(...)`: a ~ pi(.|obs) reparameterised, and log pi(a|obs)."""
        return self.dist(obs).sample(noise, with_u)

    def log_prob_u(self, obs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """`dist(obs).log_prob_u(u)`."""
        return self.dist(obs).log_prob_u(u)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """`dist(obs).log_prob(actions)`."""
        return self.dist(obs).log_prob(actions)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        mu, log_std = self(obs)
        if deterministic:
            return torch.tanh(mu)
        return torch.tanh(mu + log_std.exp() * torch.randn_like(mu))


def actor_from_state(config: dict, state: dict, device="cpu") -> SquashedGaussianActor:
    actor = SquashedGaussianActor(**config).to(device)
    actor.load_state_dict(state)
    return actor


# ----------------------------------------------------------------------------------------------
# Checkpoints: versioned, validated on load, written atomically
# ----------------------------------------------------------------------------------------------
PHASE_SCRIPTS = {  # what produced a phase, for error messages
    "offline": "sac_ml.py, baselines/cql.py or baselines/awac.py",
    "aligned": "align.py",
    "online": "aca_online.py or an online baseline",
}


def save_checkpoint(path: Path, phase: str, algo: str, meta: dict, **payload) -> None:
    """torch.save to a temporary file beside `path`, then rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = dict(format=CKPT_FORMAT, version=CKPT_VERSION, phase=phase, algo=algo, meta=meta, **payload)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def load_checkpoint(path, phases=None, algos=None, instead: str = "") -> dict:
    """Load and validate a checkpoint; every problem is a one-line `UserError`.

    `phases`/`algos`: what the caller accepts; `instead`: what to run when the phase is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist; check the path (runs/<env>-<level>__<script>__<seed>/...)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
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
    return blob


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


def check_ckpt_dims(blob: dict, path, obs_dim: int, act_dim: int, what: str) -> None:
    cfg = blob["actor_config"]
    if (cfg["obs_dim"], cfg["act_dim"]) != (obs_dim, act_dim):
        raise UserError(f"checkpoint {path} has obs/act dims {cfg['obs_dim']}/{cfg['act_dim']}, but {what} "
                        f"has {obs_dim}/{act_dim}; use a checkpoint trained on this env, or drop --env/--dataset")


# ----------------------------------------------------------------------------------------------
# Datasets
# ----------------------------------------------------------------------------------------------
D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")


@dataclass
class Dataset:
    """Transitions with episode boundaries. `terminals` is a true termination only; a time
    limit is in `timeouts` and is NOT terminal (we bootstrap through it)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    env_id: str
    source: str  # e.g. "builtin:hopper-medium"
    path: str
    ref_min: float  # D4RL reference returns for the env
    ref_max: float
    own_ref_min: Optional[float] = None  # the dataset's own references, when it carries them
    own_ref_max: Optional[float] = None
    env_name: str = ""
    level: str = ""

    def __len__(self):
        return len(self.rewards)

    @property
    def obs_dim(self):
        return self.observations.shape[1]

    @property
    def act_dim(self):
        return self.actions.shape[1]

    def episode_bounds(self) -> list:
        """(start, end) index pairs, end exclusive: an episode ends at a terminal, a timeout,
        or where the next row does not continue this one."""
        n = len(self)
        brk = self.terminals | self.timeouts
        if n > 1:
            brk[:-1] |= np.any(self.next_observations[:-1] != self.observations[1:], axis=1)
        ends = np.flatnonzero(brk) + 1
        if len(ends) == 0 or ends[-1] != n:
            ends = np.append(ends, n)
        starts = np.concatenate([[0], ends[:-1]])
        return list(zip(starts.tolist(), ends.tolist()))

    def episode_returns(self) -> np.ndarray:
        return np.array([self.rewards[s:e].sum() for s, e in self.episode_bounds()])

    def top_episodes(self, n: int) -> np.ndarray:
        """Row indices of the n episodes with the highest returns (online prefill)."""
        if n <= 0:
            return np.zeros(0, dtype=np.int64)
        bounds = self.episode_bounds()
        order = np.argsort(-self.episode_returns(), kind="stable")[:n]
        return np.concatenate([np.arange(*bounds[i]) for i in order])

    def score(self, ret: float) -> float:
        return normalized_score(ret, self.ref_min, self.ref_max)

    def own_score(self, ret: float) -> Optional[float]:
        """Normalised by the dataset's own reference returns (built-in, Minari), if it has them."""
        if self.own_ref_min is None or self.own_ref_max is None:
            return None
        return normalized_score(ret, self.own_ref_min, self.own_ref_max)

    def describe(self) -> dict:
        return dict(source=self.source, path=self.path, env_id=self.env_id, transitions=len(self),
                    ref_min=self.ref_min, ref_max=self.ref_max,
                    own_ref_min=self.own_ref_min, own_ref_max=self.own_ref_max)


def validate_dataset(ds: Dataset, expect: Optional[EnvInfo] = None) -> Dataset:
    """Shapes, dtypes and finiteness; every problem is a one-line UserError naming the file."""
    n = len(ds.rewards)
    where = ds.path or ds.source
    if n == 0:
        raise UserError(f"dataset {where} holds no transitions")
    for name in ("observations", "actions", "next_observations"):
        arr = getattr(ds, name)
        if arr.ndim != 2 or arr.shape[0] != n:
            raise UserError(f"dataset {where}: {name!r} has shape {arr.shape}, expected ({n}, dim)")
    for name in ("rewards", "terminals", "timeouts"):
        if getattr(ds, name).shape != (n,):
            raise UserError(f"dataset {where}: {name!r} has shape {getattr(ds, name).shape}, expected ({n},)")
    if ds.next_observations.shape[1] != ds.obs_dim:
        raise UserError(f"dataset {where}: next_observations dim {ds.next_observations.shape[1]} != "
                        f"observations dim {ds.obs_dim}")
    if expect is not None and (ds.obs_dim, ds.act_dim) != (expect.obs_dim, expect.act_dim):
        raise UserError(f"dataset {where} has obs/act dims {ds.obs_dim}/{ds.act_dim}, but {expect.env_id} "
                        f"has {expect.obs_dim}/{expect.act_dim}; pass the --env the data was made on")
    for name in ("observations", "actions", "rewards", "next_observations"):
        arr = getattr(ds, name)
        bad = ~np.isfinite(arr.reshape(n, -1)).all(axis=1)
        if bad.any():
            raise UserError(f"dataset {where}: {int(bad.sum())} rows of {name!r} are not finite "
                            f"(first at row {int(np.argmax(bad))}); repair or rebuild the file")
    if np.abs(ds.actions).max() > 1.0 + 1e-4:
        raise UserError(f"dataset {where}: actions outside [-1, 1] (max |a| = {np.abs(ds.actions).max():.3g}); "
                        "this project expects MuJoCo actions scaled to [-1, 1]")
    return ds


def d4rl_dir() -> Path:
    return Path(os.environ.get("D4RL_DATASET_DIR", Path.home() / ".d4rl" / "datasets"))


def d4rl_filename(env: str, level: str) -> str:
    return f"{env}_{level.replace('-', '_')}-v2.hdf5"


def builtin_dir() -> Path:
    return Path(os.environ.get("ACA_DATA_DIR", Path.home() / ".cache" / "aca" / "datasets"))


def read_d4rl_hdf5(path, env_name: Optional[str] = None, level: str = "", source: str = "",
                   fallback_env: Optional[str] = None) -> Dataset:
    """Read a D4RL-layout HDF5 file (ours or D4RL's). Uses `next_observations` where present;
    otherwise builds s' from the next row and drops timeout rows (as d4rl.qlearning_dataset)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise UserError(f"dataset file {path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise UserError(f"dataset file {path} is not a readable HDF5 file ({e})") from None
    with f:
        missing = [k for k in D4RL_KEYS if k not in f]
        if missing:
            raise UserError(f"dataset {path} lacks key(s) {', '.join(missing)}; a D4RL file needs "
                            f"{', '.join(D4RL_KEYS)}")
        arr = {k: f[k][()] for k in D4RL_KEYS}
        nxt = f["next_observations"][()] if "next_observations" in f else None
        attrs = dict(f["metadata"].attrs) if "metadata" in f else {}
        md = {k: v[()] for k, v in f["metadata"].items() if isinstance(v, h5py.Dataset)} if "metadata" in f else {}
    md.update(attrs)
    env_id = _as_str(md.get("env_id")) if "env_id" in md else None
    if env_name is None:
        env_name = _as_str(md.get("env_name")) if "env_name" in md else (_guess_env(path.name) or fallback_env)
    if env_name not in ENVS:
        raise UserError(f"cannot tell which env {path} was made on; pass --env {{{','.join(ENVS)}}}")
    info = ENVS[env_name]
    obs = arr["observations"].astype(np.float32)
    n = len(obs)
    for k in ("actions", "rewards", "terminals", "timeouts"):
        if len(arr[k]) != n:
            raise UserError(f"dataset {path}: {k!r} has {len(arr[k])} rows but observations has {n}")
    if obs.ndim != 2:
        raise UserError(f"dataset {path}: 'observations' has shape {obs.shape}, expected (N, {info.obs_dim})")
    term = arr["terminals"].astype(bool).reshape(-1)
    tout = arr["timeouts"].astype(bool).reshape(-1)
    act = arr["actions"].astype(np.float32)
    rew = arr["rewards"].astype(np.float32)
    if rew.ndim == 2 and rew.shape[1] == 1:  # some files store (N, 1)
        rew = rew[:, 0]
    if nxt is None:  # s' from the next row; rows whose successor is unknown are dropped
        keep = ~tout
        keep[-1] = False
        idx = np.flatnonzero(keep)
        nxt, obs, act, rew, term = obs[idx + 1], obs[idx], act[idx], rew[idx], term[idx]
        tout = np.isin(idx + 1, np.flatnonzero(~keep))  # the row before a dropped one ends its episode
    ds = Dataset(obs, act, rew, nxt.astype(np.float32), term, tout, env_id=env_id or info.env_id,
                 source=source or f"file:{path}", path=str(path), ref_min=info.ref_min, ref_max=info.ref_max,
                 own_ref_min=_opt_float(md.get("ref_min_score")), own_ref_max=_opt_float(md.get("ref_max_score")),
                 env_name=env_name, level=level or _as_str(md.get("level", "")))
    return validate_dataset(ds, info)


def _as_str(x) -> str:
    if isinstance(x, bytes):
        return x.decode()
    if isinstance(x, np.ndarray):
        return _as_str(x.item())
    return str(x)


def _opt_float(x) -> Optional[float]:
    return None if x is None else float(np.asarray(x).item())


def _guess_env(name: str) -> Optional[str]:
    for env in ENVS:
        if name.lower().startswith(env):
            return env
    return None


def read_minari(dataset_id: str, download: bool = False, env_name: Optional[str] = None) -> Dataset:
    """Read a Minari dataset (`$MINARI_DATASETS_PATH` or ~/.minari/datasets) with minari's API."""
    try:
        import minari
    except ImportError as e:
        raise UserError(f"minari is not importable ({e}); pip install -r requirements.txt") from None
    try:
        mds = minari.load_dataset(dataset_id, download=download)
    except FileNotFoundError:
        raise UserError(f"Minari dataset {dataset_id!r} is not on disk under "
                        f"{os.environ.get('MINARI_DATASETS_PATH', '~/.minari/datasets')}; add --download "
                        "where a network exists, or use builtin:<env>-<level>") from None
    except Exception as e:
        raise UserError(f"cannot load Minari dataset {dataset_id!r}: {type(e).__name__}: {e}") from None
    cols = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    for ep in mds.iterate_episodes():
        o = np.asarray(ep.observations, dtype=np.float32)
        cols["observations"].append(o[:-1])
        cols["next_observations"].append(o[1:])
        cols["actions"].append(np.asarray(ep.actions, dtype=np.float32))
        cols["rewards"].append(np.asarray(ep.rewards, dtype=np.float32))
        cols["terminals"].append(np.asarray(ep.terminations, dtype=bool))
        tr = np.asarray(ep.truncations, dtype=bool).copy()
        tr[-1] |= not ep.terminations[-1]  # an episode that stops without terminating is truncated
        cols["timeouts"].append(tr)
    if not cols["rewards"]:
        raise UserError(f"Minari dataset {dataset_id!r} holds no episodes")
    arr = {k: np.concatenate(v) for k, v in cols.items()}
    spec = mds.spec.env_spec
    env_id = spec.id if spec is not None else None
    if env_name is None:
        env_name = _guess_env((env_id or "").lower()) or _guess_env(dataset_id.split("/")[-2] if "/" in dataset_id else "")
    if env_name not in ENVS and env_id is None:
        raise UserError(f"cannot tell which env Minari dataset {dataset_id!r} evaluates on; pass --env")
    info = ENVS.get(env_name)
    md = mds.storage.metadata
    ds = Dataset(**arr, env_id=env_id or info.env_id, source=f"minari:{dataset_id}", path=str(mds.spec.data_path),
                 ref_min=info.ref_min if info else float("nan"), ref_max=info.ref_max if info else float("nan"),
                 own_ref_min=_opt_float(md.get("ref_min_score")), own_ref_max=_opt_float(md.get("ref_max_score")),
                 env_name=env_name or "", level=dataset_id.split("/")[-1])
    return validate_dataset(ds, info)


def resolve_dataset(env: str = "hopper", level: str = "medium", dataset: Optional[str] = None,
                    download: bool = False, quiet: bool = False) -> Dataset:
    """The dataset a script trains on, from --env/--level or an explicit --dataset:

    * a path to a D4RL-format .hdf5 file, or `d4rl:<env>-<level>-v2` (looked up in
      $D4RL_DATASET_DIR or ~/.d4rl/datasets under D4RL's file names);
    * `minari:<id>` (from $MINARI_DATASETS_PATH or ~/.minari/datasets; --download fetches);
    * `builtin:<env>-<level>` (built from the committed behaviour agents on first use, cached in
      $ACA_DATA_DIR or ~/.cache/aca/datasets);
    * no --dataset: a local D4RL file for env/level if present, else built-in.
    """
    if dataset is None:
        check_env_level(env, level)
        p = d4rl_dir() / d4rl_filename(env, level)
        ds = read_d4rl_hdf5(p, env, level, source=f"d4rl:{env}-{level}-v2") if p.is_file() else \
            load_builtin(env, level)
    elif dataset.startswith("d4rl:"):
        name = dataset[5:].removesuffix("-v2")
        env_, _, level_ = name.partition("-")
        check_env_level(env_, level_)
        p = d4rl_dir() / d4rl_filename(env_, level_)
        if not p.is_file():
            raise UserError(f"{dataset}: no file {p}; put D4RL's file there or set $D4RL_DATASET_DIR")
        ds = read_d4rl_hdf5(p, env_, level_, source=dataset)
    elif dataset.startswith("minari:"):
        ds = read_minari(dataset[7:], download=download)
    elif dataset.startswith("builtin:"):
        env_, _, level_ = dataset[8:].partition("-")
        ds = load_builtin(env_, level_)
    elif dataset.endswith((".hdf5", ".h5")) or Path(dataset).exists():
        ds = read_d4rl_hdf5(dataset, None, source=f"file:{dataset}", fallback_env=env)
        ds.level = ds.level or level
    else:
        raise UserError(f"unknown dataset {dataset!r}; use a .hdf5 path, d4rl:<env>-<level>-v2, "
                        "minari:<id> or builtin:<env>-<level>")
    if not quiet:
        print(f"dataset: {ds.source} ({ds.path}, {len(ds)} transitions, evaluated on {ds.env_id})", flush=True)
    return ds


# ---- built-in datasets: D4RL's procedure with the project's own behaviour agents -------------
def load_manifest(snapshots_dir) -> dict:
    """A snapshot dir's manifest.json, with the level pins of levels.json beside it (if any):
    {"medium": "<file>", "expert": "<file>"} fixes those choices once training is done."""
    d = Path(snapshots_dir)
    man = json.loads((d / "manifest.json").read_text())
    if (d / "levels.json").is_file():
        man["pinned"] = json.loads((d / "levels.json").read_text())
    return man


def agent_manifest(env: str) -> dict:
    """The committed behaviour-agent snapshots of `env` (agents/<env>/manifest.json)."""
    f = AGENTS_DIR / env / "manifest.json"
    if not f.is_file():
        raise UserError(f"no behaviour agent for {env} is committed (agents/{env}/manifest.json); build one with "
                        f"`python baselines/sac.py --env {env} --total-steps 1000000 --random-steps 5000 "
                        f"--snapshot-dir agents/{env}`")
    return load_manifest(f.parent)


def builtin_path(env: str, level: str) -> Path:
    """Cache file of builtin:<env>-<level>. Its name carries a hash of what decides the level's
    content (the snapshots it is rolled out from, their bytes, its size), so a retrained agent or
    a new pin never serves data built from another one, and new snapshots of an agent still in
    training do not invalidate levels they do not change."""
    import hashlib

    picks = pick_snapshots(agent_manifest(env))
    base = {"random": [], "medium": [picks["medium"]], "expert": [picks["expert"]],
            "medium-replay": picks["replay"], "medium-expert": [picks["medium"], picks["expert"]]}[level]
    h = hashlib.sha256(f"{level}:{level_size(env, level, None)}".encode())
    for snap in base:
        h.update(snap["file"].encode())
        h.update((AGENTS_DIR / env / snap["file"]).read_bytes())
    # every level's metadata carries the expert's reference return
    h.update(picks["expert"]["file"].encode())
    h.update((AGENTS_DIR / env / picks["expert"]["file"]).read_bytes())
    return builtin_dir() / f"{env}-{level}-{h.hexdigest()[:10]}.hdf5"


def load_builtin(env: str, level: str) -> Dataset:
    check_env_level(env, level)
    path = builtin_path(env, level)
    if not path.is_file():
        print(f"building builtin:{env}-{level} into {path} (first use; later runs reuse it)", flush=True)
        if level == "medium-expert":  # D4RL's medium-expert is medium followed by expert
            parts = [load_builtin(env, "medium"), load_builtin(env, "expert")]
            concat_levels(parts, path)
        else:
            build_level(env, level, path, snapshots=AGENTS_DIR / env)
    return read_d4rl_hdf5(path, env, level, source=f"builtin:{env}-{level}")


D4RL_SIZES = {"random": 1_000_000, "medium": 1_000_000, "expert": 1_000_000,
              "medium-replay": {"hopper": 402_000, "halfcheetah": 202_000, "walker2d": 302_000}}


def level_size(env: str, level: str, steps_per_level: Optional[int]) -> int:
    if level == "medium-expert":
        return 2 * level_size(env, "medium", steps_per_level)
    if steps_per_level is not None:
        return steps_per_level
    size = D4RL_SIZES[level]
    return size[env] if isinstance(size, dict) else size


def pick_snapshots(manifest: dict) -> dict:
    """expert = best evaluated snapshot; medium = the one closest to a third of expert's return
    (above the random return); replay = every snapshot up to medium. A "pinned" entry
    (levels.json) fixes medium and/or expert by file name."""
    snaps = sorted(manifest["snapshots"], key=lambda s: s["step"])
    if not snaps:
        raise UserError("behaviour-agent manifest lists no snapshots")
    by_file = {s["file"]: s for s in snaps}
    pins = manifest.get("pinned", {})
    for lv, f in pins.items():
        if f not in by_file:
            raise UserError(f"levels.json pins {lv} to {f}, which the manifest does not list")
    r_rand = manifest.get("random_return", 0.0)
    expert = by_file[pins["expert"]] if "expert" in pins else max(snaps, key=lambda s: s["eval_return"])
    target = r_rand + (expert["eval_return"] - r_rand) / 3.0
    before = [s for s in snaps if s["step"] <= expert["step"]]
    medium = by_file[pins["medium"]] if "medium" in pins else min(before, key=lambda s: abs(s["eval_return"] - target))
    replay = [s for s in snaps if s["step"] <= medium["step"]]
    return dict(expert=expert, medium=medium, replay=replay)


def rollout(policy, env_id: str, steps: int, seed: int, num_envs: int = 16, random_actions: bool = False,
            max_episode_steps: int = 1000) -> dict:
    """Collect exactly `steps` transitions with actions SAMPLED from the stochastic policy (as D4RL),
    in `num_envs` envs stepped together (one batched policy forward per step). Records qpos/qvel and
    the action log-probs; `timeouts` marks the 1000-step limit, `terminals` a true termination."""
    gym = gym_module()
    envs = [gym.make(env_id, max_episode_steps=max_episode_steps) for _ in range(num_envs)]
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
    per_env = [dict(o=[], a=[], r=[], no=[], d=[], t=[], qp=[], qv=[], lp=[]) for _ in envs]
    total = 0
    act_dim = envs[0].action_space.shape[0]
    while total < steps:
        if random_actions:
            act = rng.uniform(-1, 1, size=(num_envs, act_dim)).astype(np.float32)
            logp = np.full(num_envs, -act_dim * math.log(2.0), dtype=np.float32)
        else:
            with torch.no_grad():
                o = torch.as_tensor(obs)
                mu, log_std = policy(o)
                u = mu + log_std.exp() * torch.randn(mu.shape, generator=gen)
                act_t = torch.tanh(u)
                logp = squashed_log_prob(mu, log_std, u).numpy()
                act = act_t.numpy()
        for i, e in enumerate(envs):
            buf = per_env[i]
            data = e.unwrapped.data
            buf["qp"].append(data.qpos.copy())
            buf["qv"].append(data.qvel.copy())
            nobs, r, term, trunc, _ = e.step(act[i])
            buf["o"].append(obs[i].copy())
            buf["a"].append(act[i])
            buf["r"].append(r)
            buf["no"].append(nobs.astype(np.float32))
            buf["d"].append(term)
            buf["t"].append(trunc and not term)
            buf["lp"].append(logp[i])
            if term or trunc:
                nobs, _ = e.reset()
            obs[i] = nobs
        total += num_envs
    for e in envs:
        e.close()
    # interleave per-env streams episode-wise: concatenate env 0's steps, then env 1's, ...;
    # a cut stream's last row is marked a timeout so episodes never run into each other
    out = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
                           "qpos", "qvel", "logp")}
    for buf in per_env:
        if buf["d"] and not buf["d"][-1]:
            buf["t"][-1] = True
        for k, src in (("observations", "o"), ("actions", "a"), ("rewards", "r"), ("next_observations", "no"),
                       ("terminals", "d"), ("timeouts", "t"), ("qpos", "qp"), ("qvel", "qv"), ("logp", "lp")):
            out[k].append(np.asarray(buf[src]))
    out = {k: np.concatenate(v)[:steps] for k, v in out.items()}
    if len(out["timeouts"]):
        out["timeouts"][-1] |= not out["terminals"][-1]
    return out


def load_snapshot_policy(env: str, snap: dict, snapshots_dir: Path) -> SquashedGaussianActor:
    f = Path(snapshots_dir) / snap["file"]
    try:
        blob = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserError(f"behaviour snapshot {f} cannot be read ({type(e).__name__}); re-train or re-checkout it") from None
    actor = actor_from_state(blob["actor_config"], blob["actor"])
    actor.eval()
    return actor


def reference_returns(env: str, snapshots_dir: Path, episodes: int = 20, seed: int = 10_000) -> tuple:
    """(random-policy return, expert-policy return), each averaged over `episodes` episodes."""
    man = load_manifest(snapshots_dir)
    expert = load_snapshot_policy(env, pick_snapshots(man)["expert"], snapshots_dir)
    env_id = ENVS[env].env_id
    r_rand = evaluate(None, env_id, episodes, seed, random_actions=True)[0].mean()
    r_exp = evaluate(expert, env_id, episodes, seed)[0].mean()
    return float(r_rand), float(r_exp)


def build_level(env: str, level: str, out_path, snapshots=None, steps_per_level: Optional[int] = None,
                seed: int = 0, refs: Optional[tuple] = None) -> Path:
    """Write one D4RL-layout HDF5 file for env/level built from the behaviour snapshots."""
    import h5py

    info = check_env_level(env, level)
    snapshots = Path(snapshots) if snapshots is not None else AGENTS_DIR / env
    if not (snapshots / "manifest.json").is_file():
        raise UserError(f"no manifest.json in snapshot dir {snapshots}; train with `python baselines/sac.py "
                        f"--env {env} --random-steps 5000 --snapshot-dir {snapshots}`")
    man = load_manifest(snapshots)
    picks = pick_snapshots(man)
    n = level_size(env, level, steps_per_level)
    if level == "random":
        parts = [(None, n, True)]
    elif level in ("medium", "expert"):
        parts = [(picks[level], n, False)]
    elif level == "medium-expert":
        parts = [(picks["medium"], n // 2, False), (picks["expert"], n - n // 2, False)]
    else:  # medium-replay: the training run up to medium; snapshot i stands for steps [s_i, s_i+1)
        replay = picks["replay"]
        steps = [s["step"] for s in replay]
        spans = [(None, man.get("random_steps", 0))] if man.get("random_steps", 0) else []
        for i, snap in enumerate(replay[:-1]):
            lo = max(steps[i], man.get("random_steps", 0))
            spans.append((snap, max(steps[i + 1] - lo, 0)))
        spans = [sp for sp in spans if sp[1] > 0] or [(replay[-1], 1)]
        total = sum(c for _, c in spans)
        counts = [int(c / total * n) for _, c in spans]
        counts[-1] += n - sum(counts)
        parts = [(snap, c, snap is None) for (snap, _), c in zip(spans, counts) if c > 0]
    chunks = []
    for j, (snap, count, rand) in enumerate(parts):
        pol = None if rand else load_snapshot_policy(env, snap, snapshots)
        chunks.append(rollout(pol, info.env_id, count, seed=seed + 1000 * j, random_actions=rand))
    data = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    if refs is None:
        refs = tuple(man["reference_returns"]) if "reference_returns" in man else reference_returns(env, snapshots)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        kw = dict(compression="gzip")
        f.create_dataset("observations", data=data["observations"].astype(np.float32), **kw)
        f.create_dataset("actions", data=data["actions"].astype(np.float32), **kw)
        f.create_dataset("rewards", data=data["rewards"].astype(np.float32), **kw)
        f.create_dataset("next_observations", data=data["next_observations"].astype(np.float32), **kw)
        f.create_dataset("terminals", data=data["terminals"].astype(bool), **kw)
        f.create_dataset("timeouts", data=data["timeouts"].astype(bool), **kw)
        f.create_dataset("infos/qpos", data=data["qpos"].astype(np.float32), **kw)
        f.create_dataset("infos/qvel", data=data["qvel"].astype(np.float32), **kw)
        f.create_dataset("infos/action_log_probs", data=data["logp"].astype(np.float32), **kw)
        md = f.create_group("metadata")
        md.attrs["env_id"] = info.env_id
        md.attrs["env_name"] = env
        md.attrs["level"] = level
        md.attrs["ref_min_score"] = refs[0]
        md.attrs["ref_max_score"] = refs[1]
        md.attrs["provenance"] = json.dumps(dict(
            builder="aca make_dataset", snapshots=[None if s is None else s["file"] for s, _, _ in parts],
            steps=[c for _, c, _ in parts], seed=seed, d4rl_procedure=True, actions="sampled from stochastic policy"))
    os.replace(tmp, out_path)
    return out_path


def concat_levels(parts: list, out_path) -> Path:
    """medium-expert = medium followed by expert (D4RL), from two built files; metadata merged."""
    import h5py

    out_path = Path(out_path)
    tmp = out_path.with_name(f".{out_path.name}.tmp{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        srcs = [h5py.File(p.path, "r") for p in parts]
        try:
            for key in D4RL_KEYS + ("next_observations", "infos/qpos", "infos/qvel", "infos/action_log_probs"):
                f.create_dataset(key, data=np.concatenate([g[key][()] for g in srcs]), compression="gzip")
            md = f.create_group("metadata")
            for k, v in srcs[0]["metadata"].attrs.items():
                md.attrs[k] = v
            md.attrs["level"] = "medium-expert"
            md.attrs["provenance"] = json.dumps(dict(concatenation_of=[p.path for p in parts], d4rl_procedure=True))
        finally:
            for g in srcs:
                g.close()
    os.replace(tmp, out_path)
    return out_path


# ----------------------------------------------------------------------------------------------
# Replay buffer
# ----------------------------------------------------------------------------------------------
def diagnostic_states(ds: "Dataset", device, n: int = 2048, seed: int = 0) -> torch.Tensor:
    """A fixed sample of the dataset's states (the same for every run on that dataset), on which
    the online phases measure how far the policy drifted from where it started."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(ds), generator=g)[:n]
    return torch.as_tensor(ds.observations[idx.numpy()], device=device)


class ReplayBuffer:
    """Ring buffer of tensors on `device`; `sample` draws uniform indices with replacement
    on the device (no host sync). `done` is a true termination only."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, device):
        self.capacity, self.device = int(capacity), torch.device(device)
        z = lambda *s: torch.zeros(self.capacity, *s, device=self.device)  # noqa: E731
        self.obs, self.act, self.rew, self.next_obs, self.done = z(obs_dim), z(act_dim), z(), z(obs_dim), z()
        self.ptr = 0
        self.size = 0

    def add_batch(self, obs, act, rew, next_obs, done) -> None:
        n = len(rew)
        if n == 0:
            return
        idx = (torch.arange(n) + self.ptr) % self.capacity
        idx = idx.to(self.device)
        for buf, x in ((self.obs, obs), (self.act, act), (self.rew, rew), (self.next_obs, next_obs), (self.done, done)):
            buf[idx] = torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def add(self, obs, act, rew, next_obs, done) -> None:
        self.add_batch(np.asarray(obs)[None], np.asarray(act)[None], np.asarray([rew]), np.asarray(next_obs)[None],
                       np.asarray([float(done)]))

    def add_dataset(self, ds: Dataset, rows=None) -> None:
        rows = slice(None) if rows is None else rows
        self.add_batch(ds.observations[rows], ds.actions[rows], ds.rewards[rows], ds.next_observations[rows],
                       ds.terminals[rows].astype(np.float32))

    def sample(self, batch_size: int, generator: Optional[torch.Generator] = None):
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
        return self.obs[idx], self.act[idx], self.rew[idx], self.next_obs[idx], self.done[idx]

    def state_dict(self) -> dict:
        n = self.size  # clone: torch.save of a slice would write the whole capacity's storage
        return dict(obs=self.obs[:n].clone().cpu(), act=self.act[:n].clone().cpu(), rew=self.rew[:n].clone().cpu(),
                    next_obs=self.next_obs[:n].clone().cpu(), done=self.done[:n].clone().cpu(), ptr=self.ptr, size=n)

    def load_state_dict(self, s: dict) -> None:
        n = s["size"]
        for k in ("obs", "act", "rew", "next_obs", "done"):
            getattr(self, k)[:n] = s[k].to(self.device)
        self.ptr, self.size = s["ptr"], n


# ----------------------------------------------------------------------------------------------
# Evaluation: all episodes as one batch (one policy forward per step for every live env)
# ----------------------------------------------------------------------------------------------
_EVAL_ENVS: dict = {}  # env_id -> environments reused by evaluate()


def evaluate(actor, env_id: str, episodes: int = 10, seed: int = 0, device="cpu",
             random_actions: bool = False, deterministic: bool = True):
    """Returns (returns, lengths) of `episodes` episodes run side by side with the deterministic
    action tanh(mu) (or `deterministic=False` to sample). The environments are made once per
    process and reused (each episode starts from reset(seed=seed + i), so reuse changes nothing)."""
    gym = gym_module()
    pool = _EVAL_ENVS.setdefault(env_id, [])
    pool.extend(gym.make(env_id) for _ in range(episodes - len(pool)))
    envs = pool[:episodes]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
    alive = np.ones(episodes, dtype=bool)
    rets = np.zeros(episodes)
    lens = np.zeros(episodes, dtype=int)
    rng = np.random.default_rng(seed)
    was_training = actor.training if actor is not None else False
    if actor is not None:
        actor.eval()
    while alive.any():
        ids = np.flatnonzero(alive)
        if random_actions:
            act = rng.uniform(-1, 1, size=(len(ids),) + envs[0].action_space.shape)
        else:
            with torch.no_grad():
                act = actor.act(torch.as_tensor(obs[ids], device=device), deterministic).cpu().numpy()
        for j, i in enumerate(ids):
            o, r, term, trunc, _ = envs[i].step(act[j])
            rets[i] += r
            lens[i] += 1
            obs[i] = o
            if term or trunc:
                alive[i] = False
    if actor is not None and was_training:
        actor.train()
    return rets, lens


# ----------------------------------------------------------------------------------------------
# Run directories: tensorboard, evals.csv, summary.json, progress bar
# ----------------------------------------------------------------------------------------------
EVAL_FIELDS = ("phase", "step", "return_mean", "return_std", "normalized_score")
RUN_MARKERS = ("summary.json", "evals.csv", "offline.pt", "aligned.pt", "online.pt")


def default_run_dir(env: str, level: str, script: str, seed: int, dataset: Optional[str] = None) -> Path:
    tag = f"{env}-{level}"
    if dataset:
        tag = dataset.split(":", 1)[-1].replace("/", "_").replace(".hdf5", "")
        tag = Path(tag).name
    return Path("runs") / f"{tag}__{script}__{seed}"


class Run:
    """A run directory. Refuses to reuse a directory that already holds a run unless
    `resume` (continue it) or `overwrite` (explicitly replace it) is set."""

    def __init__(self, run_dir, args, script: str, resume: bool = False, overwrite: bool = False,
                 track: bool = False, extra_markers=(), ckpts=()):
        """`ckpts`: the checkpoint file names this script resumes from. With `resume` and none of
        them written yet (a run stopped before its first checkpoint), the run starts again from
        step 0 and says so; `resuming` tells the script which happened."""
        self.dir = Path(run_dir)
        self.script = script
        held = [m for m in RUN_MARKERS + tuple(extra_markers) if (self.dir / m).exists()]
        if held and not resume:
            if not overwrite:
                raise UserError(f"run dir {self.dir} already holds a run ({', '.join(held)}); pass --resume to "
                                "continue it, --overwrite to replace it, or another --run-dir")
            print(f"--overwrite: removing the previous run in {self.dir}", flush=True)
            shutil.rmtree(self.dir)
        if resume and not self.dir.is_dir():
            raise UserError(f"--resume: run dir {self.dir} does not exist: no run to resume; drop --resume, or check --run-dir")
        self.resuming = bool(resume and any((self.dir / c).is_file() for c in ckpts))
        if resume and not self.resuming:
            print(f"--resume: {self.dir} has no checkpoint yet (the run stopped before its first one); "
                  "starting again from step 0", flush=True)
            for f in ("evals.csv", "diagnostics.csv"):
                (self.dir / f).unlink(missing_ok=True)
        resume = self.resuming
        self.dir.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(self.dir))
        if not resume:
            cfg = asdict(args) if is_dataclass(args) else dict(args)
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" +
                                 "\n".join(f"|{k}|{v}|" for k, v in cfg.items()))
        self.evals = self._read_evals() if resume else []
        self.diags = self._read_diagnostics() if resume else []
        if track:
            try:
                import wandb  # noqa: F401
            except ImportError:
                raise UserError("--track needs wandb: pip install wandb") from None
            wandb.init(project="aca", name=self.dir.name, config=asdict(args), sync_tensorboard=True,
                       dir=str(self.dir), resume="allow")

    def _read_evals(self) -> list:
        f = self.dir / "evals.csv"
        if not f.is_file():
            return []
        with f.open() as fh:
            return [dict(phase=r["phase"], step=int(r["step"]), return_mean=float(r["return_mean"]),
                         return_std=float(r["return_std"]), normalized_score=float(r["normalized_score"]))
                    for r in csv.DictReader(fh)]

    def _read_diagnostics(self) -> list:
        f = self.dir / "diagnostics.csv"
        if not f.is_file():
            return []
        with f.open() as fh:
            return [dict(r, step=int(r["step"])) for r in csv.DictReader(fh)]

    def truncate_evals(self, phase: str, upto_step: int) -> None:
        """On resume: drop evaluations and diagnostics past the checkpoint (they will be redone)."""
        self.evals = [e for e in self.evals if not (e["phase"] == phase and e["step"] > upto_step)]
        self._write_evals()
        self.diags = [e for e in self.diags if not (e["phase"] == phase and e["step"] > upto_step)]
        self._write_diagnostics()

    def log_diagnostics(self, phase: str, step: int, values: dict) -> None:
        """Append a row of diagnostics (name -> float) to diagnostics.csv (beside evals.csv) and log
        each as tensorboard `diagnostics/<name>`."""
        row = dict(phase=phase, step=int(step), **{k: float(v) for k, v in values.items()})
        self.diags.append(row)
        self._write_diagnostics()
        for k, v in values.items():
            self.log(f"diagnostics/{k}", float(v), step)

    def _write_diagnostics(self) -> None:
        if not self.diags:
            return
        fields = list(dict.fromkeys(k for r in self.diags for k in r))
        tmp = self.dir / ".diagnostics.csv.tmp"
        with tmp.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(self.diags)
        os.replace(tmp, self.dir / "diagnostics.csv")

    def _write_evals(self) -> None:
        tmp = self.dir / ".evals.csv.tmp"
        with tmp.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=EVAL_FIELDS)
            w.writeheader()
            w.writerows(self.evals)
        os.replace(tmp, self.dir / "evals.csv")

    def log(self, name: str, value: float, step: int) -> None:
        self.writer.add_scalar(name, value, step)

    def log_eval(self, phase: str, step: int, returns: np.ndarray, score: float, own_refs=None) -> dict:
        """Append an evaluation to evals.csv and tensorboard; `own_refs` = (min, max) of the
        dataset's own reference returns, logged as eval/own_normalized_score."""
        row = dict(phase=phase, step=int(step), return_mean=float(np.mean(returns)),
                   return_std=float(np.std(returns)), normalized_score=float(score))
        if own_refs is not None and None not in own_refs:
            self.log("eval/own_normalized_score", normalized_score(row["return_mean"], *own_refs), step)
        self.evals.append(row)
        self._write_evals()
        self.log("charts/episodic_return", row["return_mean"], step)
        self.log("eval/return_mean", row["return_mean"], step)
        self.log("eval/normalized_score", row["normalized_score"], step)
        return row

    def write_summary(self, **summary) -> None:
        tmp = self.dir / ".summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2, default=float))
        os.replace(tmp, self.dir / "summary.json")

    def close(self) -> None:
        self.writer.close()


class FiniteGuard:
    """Stops a run on a non-finite loss or parameter, naming it and the step. Losses are
    accumulated on the device each update (no host sync); they are read every `every` updates,
    together with the parameters of `modules`. The last good checkpoint is left as it is."""

    def __init__(self, every: int, ckpt_path, modules=()):
        self.every, self.ckpt_path, self.modules = max(1, int(every)), Path(ckpt_path), list(modules)
        self.ok, self.names, self.last_checked = None, None, 0

    def update(self, step: int, **losses) -> None:
        ok = torch.stack([torch.isfinite(v.detach()).all() for v in losses.values()])
        if self.ok is None:
            self.ok, self.names = ok, list(losses)
        else:
            self.ok = self.ok & ok
        if step % self.every == 0:
            self.check(step)

    def check(self, step: int) -> None:
        if self.ok is None:
            return
        bad = [n for n, good in zip(self.names, self.ok.tolist()) if not good]
        for m in self.modules:
            for name, p in m.named_parameters():
                if not torch.isfinite(p.detach()).all():
                    bad.append(f"parameter {type(m).__name__}.{name}")
                    break
        if bad:
            when = f"step {step}" if step - self.last_checked <= 1 else f"steps {self.last_checked + 1}-{step}"
            kept = self.ckpt_path if self.ckpt_path.exists() else "none written yet"
            raise NonFiniteError(f"non-finite {', '.join(bad)} at {when}; stopped, the last good checkpoint is "
                                 f"{kept} (lower the learning rates, or check the data's reward scale)")
        self.last_checked = step


def progress(total: int, initial: int = 0, desc: str = ""):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, mininterval=1.0,
                disable=os.environ.get("ACA_NO_PROGRESS") == "1")


class Timer:
    """Accumulates wall seconds of the update loop alone (start-up and evaluation excluded)."""

    def __init__(self):
        self.seconds, self.count, self._t = 0.0, 0, None

    def __enter__(self):
        self._t = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds += time.perf_counter() - self._t
        self.count += 1

    def rate(self) -> float:
        """Timed blocks (updates) per second."""
        return self.count / self.seconds if self.seconds > 0 else float("nan")
