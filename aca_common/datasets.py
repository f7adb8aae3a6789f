"""Datasets: D4RL HDF5 files, Minari datasets and the project's built-in datasets (rolled out
from committed behaviour agents by make_dataset.py, cached), all returned as one validated
`Dataset`."""

from __future__ import annotations

import fcntl
import json
import os
import re
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from .agents import REPO_ROOT, agent_manifest, agents_dir, pick_snapshots
from .checkpoints import check_ckpt_dims, check_ckpt_env
from .cli import Interrupted, UserError
from .envs import ENVS, LEVELS, EnvInfo, check_env_level, normalized_score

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
    snapshots: Optional[list] = None  # built-in data: the behaviour snapshots it was rolled out from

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

    def score(self, ret: float) -> float:
        return normalized_score(ret, self.ref_min, self.ref_max)

    def own_score(self, ret: float) -> Optional[float]:
        """Normalised by the dataset's own reference returns (built-in, Minari), if it has them."""
        if self.own_ref_min is None or self.own_ref_max is None:
            return None
        return normalized_score(ret, self.own_ref_min, self.own_ref_max)

    def identity(self) -> dict:
        """What names these data in a run's record: the source, the file's name, the size (and the
        behaviour snapshots of built-in data)."""
        return data_record(self.describe())

    def describe(self) -> dict:
        """What a checkpoint's meta keeps of its data (`dataset_info`): the identity's fields and the references."""
        out = dict(source=self.source, path=self.path, env_id=self.env_id, transitions=len(self),
                   ref_min=self.ref_min, ref_max=self.ref_max,
                   own_ref_min=self.own_ref_min, own_ref_max=self.own_ref_max)
        if self.snapshots:
            out["snapshots"] = list(self.snapshots)
        return out


def data_record(info: dict) -> dict:
    """A run's data record from a `Dataset.describe()` dict: source, file name, size, snapshots if any."""
    out = dict(source=info["source"], file=Path(info["path"]).name if info.get("path") else None,
               transitions=info.get("transitions"))
    if info.get("snapshots"):
        out["snapshots"] = list(info["snapshots"])
    return out


def trained_data(meta: dict) -> Optional[dict]:
    """The data record (as `Dataset.identity`) of what a checkpoint's phase trained on, from its meta's
    `dataset_info`, for a run that reads no dataset itself; None where the checkpoint does not say."""
    info = meta.get("dataset_info") or {}
    return data_record(info) if info.get("source") else None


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
    if path.is_dir():
        raise UserError(f"dataset {path} is a directory; pass the .hdf5 file inside it")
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
    if n == 0:
        raise UserError(f"dataset {path} holds no transitions")
    for k in ("actions", "rewards", "terminals", "timeouts"):
        if len(arr[k]) != n:
            raise UserError(f"dataset {path}: {k!r} has {len(arr[k])} rows but observations has {n}")
    if obs.ndim != 2:
        raise UserError(f"dataset {path}: 'observations' has shape {obs.shape}, expected (N, {info.obs_dim})")
    for k in ("terminals", "timeouts"):  # flags: a 0.3 would silently become True
        vals = np.asarray(arr[k]).reshape(-1)
        if vals.dtype != bool and not np.isin(vals, (0, 1)).all():
            bad = vals[~np.isin(vals, (0, 1))][0]
            raise UserError(f"dataset {path}: {k!r} holds {bad!r}; it must be 0/1 (or bool)")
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
                 env_name=env_name, level=level or _as_str(md.get("level", "")),
                 snapshots=_provenance(md).get("snapshots"))
    return validate_dataset(ds, info)


def _provenance(md: dict) -> dict:
    """A built file's provenance (make_dataset's JSON in its metadata), or {} where it has none."""
    try:
        prov = json.loads(_as_str(md["provenance"]))
    except (KeyError, ValueError, TypeError):
        return {}
    return prov if isinstance(prov, dict) else {}


def _as_str(x) -> str:
    if isinstance(x, bytes):
        return x.decode()
    if isinstance(x, np.ndarray):
        return _as_str(x.item())
    return str(x)


def _opt_float(x) -> Optional[float]:
    return None if x is None else float(np.asarray(x).item())


def level_from_name(name: str) -> Optional[str]:
    """The level a dataset's name says: D4RL's `hopper_medium_replay-v2(.hdf5)`, this project's
    `hopper-medium-replay.hdf5`, Minari's `mujoco/hopper/expert-v0`; None where it says none."""
    stem = Path(name.split("/")[-1]).name.removesuffix(".hdf5").removesuffix(".h5")
    stem = re.sub(r"-v\d+$", "", stem).replace("_", "-")
    for env in ENVS:
        stem = stem.removeprefix(env + "-")
    return stem if stem in LEVELS else None


def agree_level(ds: "Dataset", level: Optional[str], what: str) -> "Dataset":
    """The level comes from the data where it says one; --level must agree with it, and names it
    where the data cannot tell."""
    if ds.level and level and ds.level != level:
        raise UserError(f"{what} is {ds.level} data (from its metadata or name), but --level {level}; drop --level")
    ds.level = ds.level or level or ""
    return ds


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
    spec = getattr(mds.spec, "eval_env_spec", None) or mds.spec.env_spec  # the env minari evaluates on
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
                 env_name=env_name or "", level=level_from_name(dataset_id) or "")
    return validate_dataset(ds, info)


def resolve_dataset(env: str = "hopper", level: Optional[str] = None, dataset: Optional[str] = None,
                    download: bool = False, quiet: bool = False) -> Dataset:
    """The dataset a script trains on, from --env/--level or an explicit --dataset:

    * a path to a D4RL-format .hdf5 file (or `file:<path>`), or `d4rl:<env>-<level>-v2` (looked up in
      $D4RL_DATASET_DIR or ~/.d4rl/datasets under D4RL's file names);
    * `minari:<id>` (from $MINARI_DATASETS_PATH or ~/.minari/datasets; --download fetches);
    * `builtin:<env>-<level>` (built from the committed behaviour agents on first use, cached in
      $ACA_DATA_DIR or ~/.cache/aca/datasets);
    * no --dataset: a local D4RL file for env/level if present, else built-in (level: medium).
    The level is the data's own (metadata, D4RL file name, Minari id); `level` must agree with it,
    and is what the dataset's `level` says where the data cannot tell ("" where neither does).
    """
    if dataset is not None and dataset.startswith("file:"):  # "file:<path>", a Dataset's `source` for a file
        dataset = dataset[5:]
    if dataset is None:
        level = level or "medium"
        check_env_level(env, level)
        p = d4rl_dir() / d4rl_filename(env, level)
        ds = read_d4rl_hdf5(p, env, level, source=f"d4rl:{env}-{level}-v2") if p.is_file() else \
            load_builtin(env, level)
    elif dataset.startswith("d4rl:"):
        name = dataset[5:].removesuffix("-v2")
        env_, _, level_ = name.partition("-")
        check_env_level(env_, level_)
        if level and level != level_:
            raise UserError(f"{dataset} is {level_} data, but --level {level}; drop --level")
        p = d4rl_dir() / d4rl_filename(env_, level_)
        if not p.is_file():
            raise UserError(f"{dataset}: no file {p}; put D4RL's file there or set $D4RL_DATASET_DIR")
        ds = read_d4rl_hdf5(p, env_, level_, source=dataset)
    elif dataset.startswith("minari:"):
        ds = agree_level(read_minari(dataset[7:], download=download), level, dataset)
    elif dataset.startswith("builtin:"):
        env_, _, level_ = dataset[8:].partition("-")
        check_env_level(env_, level_)
        if level and level != level_:  # before building anything
            raise UserError(f"{dataset} is {level_} data, but --level {level}; drop --level")
        ds = load_builtin(env_, level_)
    elif dataset.endswith((".hdf5", ".h5")) or Path(dataset).exists():
        ds = read_d4rl_hdf5(dataset, None, source=f"file:{dataset}", fallback_env=env)
        ds.level = ds.level or level_from_name(str(dataset)) or ""
        agree_level(ds, level, str(dataset))
    else:
        raise UserError(f"unknown dataset {dataset!r}; use a .hdf5 path, d4rl:<env>-<level>-v2, "
                        "minari:<id> or builtin:<env>-<level>")
    if not quiet:
        print(f"dataset: {ds.source} ({ds.path}, {len(ds)} transitions, evaluated on {ds.env_id})", flush=True)
    return ds


def checkpoint_dataset(blob: dict, ckpt, env: Optional[str] = None, level: Optional[str] = None,
                       dataset: Optional[str] = None) -> Dataset:
    """The dataset a checkpoint's phase trained on (its meta), unless --env / --level / --dataset
    name another, checked against the checkpoint's dims and env."""
    meta = blob["meta"]
    if env is not None and meta.get("env") and env != meta["env"]:
        raise UserError(f"checkpoint {ckpt} was trained on {meta.get('env_id') or meta['env']}, but --env {env}; "
                        f"drop --env, or use a checkpoint trained on {env}")
    named = dataset or (meta.get("dataset") if env is None else None)
    if dataset is None and named and named.startswith("builtin:"):
        check_builtin_pin(meta, ckpt, named)
    ds = resolve_dataset(env or meta["env"], (level or meta["level"]) if named is None or dataset else None, named)
    check_ckpt_dims(blob, ckpt, ds.obs_dim, ds.act_dim, f"dataset {ds.source}")
    check_ckpt_env(blob, ckpt, ds.env_id)
    return ds


def check_builtin_pin(meta: dict, ckpt, source: str) -> None:
    """A checkpoint trained on builtin:<env>-<level> reads the file it was trained on, or stops with one
    line: the level's pin (its behaviour snapshots, its size) changed since, and the name now builds
    other data. Checked by the cache file's content-hashed name, before anything is built."""
    trained = (meta.get("dataset_info") or {}).get("path")
    if not trained:
        return
    env_, _, level_ = source[len("builtin:"):].partition("-")
    check_env_level(env_, level_)
    now = builtin_path(env_, level_).name
    if Path(trained).name != now:
        raise UserError(f"checkpoint {ckpt} was trained on {Path(trained).name}, but {source} now builds {now} (the "
                        "level's behaviour snapshots changed since); pass --dataset with the file it was trained on "
                        "(agents/README.md says how to rebuild an earlier pin)")


# ---- built-in datasets: D4RL's procedure with the committed behaviour agents (make_dataset.py builds them)
def builtin_path(env: str, level: str) -> Path:
    """Cache file of builtin:<env>-<level>. Its name carries a hash of what decides the level's
    content (the snapshots it is rolled out from, their bytes, its size), so a retrained agent or
    a new pin never serves data built from another one, and new snapshots of an agent still in
    training do not invalidate levels they do not change."""
    import hashlib

    picks = pick_snapshots(agent_manifest(env))
    base = {"random": [], "medium": [picks["medium"]], "expert": [picks["expert"]],
            "medium-replay": picks["replay"], "medium-expert": [picks["medium"], picks["expert"]]}[level]
    # medium-replay's recipe changed to whole episodes: a file of the earlier recipe keeps its own name
    recipe = ":whole-episodes" if level == "medium-replay" else ""
    h = hashlib.sha256(f"{level}:{level_size(env, level, None)}{recipe}".encode())
    for snap in base:
        h.update(snap["file"].encode())
        h.update((agents_dir() / env / snap["file"]).read_bytes())
    # every level's metadata carries the expert's reference return
    h.update(picks["expert"]["file"].encode())
    h.update((agents_dir() / env / picks["expert"]["file"]).read_bytes())
    return builtin_dir() / f"{env}-{level}-{h.hexdigest()[:10]}.hdf5"


def load_builtin(env: str, level: str) -> Dataset:
    """builtin:<env>-<level>, from the cache; on first use `make_dataset.py --cache` builds it
    (D4RL's procedure with the committed behaviour agent), printing its progress."""
    check_env_level(env, level)
    path = builtin_path(env, level)
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.parent / f".{env}-build.lock", "a") as lock:  # parallel runs build each file once
            if not path.is_file():
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    print(f"waiting for another process building builtin:{env}-* in {path.parent}", flush=True)
                    fcntl.flock(lock, fcntl.LOCK_EX)
            if not path.is_file():
                print(f"building builtin:{env}-{level} into {path} (first use; later runs reuse it)", flush=True)
                cmd = [sys.executable, str(REPO_ROOT / "make_dataset.py"), "--env", env, "--levels", level, "--cache"]
                rc, stopped = build_in_child(cmd)
                if stopped:
                    raise Interrupted(f"{signal.Signals(stopped).name} stopped the first-use build of builtin:{env}-{level}; "
                                      f"nothing was cached; run the same command again to build it (or `{' '.join(cmd[1:])}`)",
                                      stopped)
                if rc != 0 or not path.is_file():
                    raise UserError(f"building builtin:{env}-{level} failed (see above); run `python make_dataset.py "
                                    f"--env {env} --levels {level} --cache` to see why")
    return read_d4rl_hdf5(path, env, level, source=f"builtin:{env}-{level}")


def build_in_child(cmd: list) -> tuple:
    """Run a build as a child process that SIGINT and SIGTERM reach too: a signal to this process is
    passed on, and the child (which removes its unfinished file) is waited for, so that none is left
    running on its own. Returns (exit status, the signal that stopped it or 0)."""
    import threading

    proc = subprocess.Popen(cmd)
    stopped = []

    def forward(signum, frame):
        stopped.append(signum)
        proc.send_signal(signum)

    main = threading.current_thread() is threading.main_thread()
    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        rc = proc.wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return rc, stopped[0] if stopped else 0


D4RL_SIZES = {"random": 1_000_000, "medium": 1_000_000, "expert": 1_000_000,
              "medium-replay": {"hopper": 402_000, "halfcheetah": 202_000, "walker2d": 302_000}}


def level_size(env: str, level: str, steps_per_level: Optional[int]) -> int:
    if level == "medium-expert":
        return 2 * level_size(env, "medium", steps_per_level)
    if steps_per_level is not None:
        return steps_per_level
    if os.environ.get("ACA_BUILTIN_STEPS"):  # tests and quick trials: smaller built-in levels (in the cache key too)
        return int(os.environ["ACA_BUILTIN_STEPS"])
    size = D4RL_SIZES[level]
    return size[env] if isinstance(size, dict) else size


def check_batch(ds: Dataset, batch_size: int) -> None:
    """A dataset smaller than one minibatch is refused (one line): every update would draw each row
    several times over."""
    if len(ds) < batch_size:
        raise UserError(f"dataset {ds.path or ds.source} holds {len(ds)} transitions, fewer than --batch-size {batch_size}; "
                        "use a larger dataset or a smaller --batch-size")

