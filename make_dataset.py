"""Build D4RL-style datasets from a behaviour agent's policy snapshots (D4RL's procedure).

    python make_dataset.py --env hopper --out data/            # D4RL sizes, all five levels
    python make_dataset.py --env hopper --out data/ --steps-per-level 200000 --levels medium expert

Writes DIR/<env>-<level>.hdf5 in D4RL's HDF5 layout (observations, actions, rewards,
next_observations, terminals, timeouts, infos/qpos, infos/qvel, infos/action_log_probs, metadata/):
  random         uniform random actions
  medium         the stable snapshot whose sampled return is closest to D4RL's medium file's
                 (aca_common.pick_snapshots), or the one levels.json pins, which may be another
                 agent's ("../halfcheetah-s1/policy_0260000.pt")
  medium-replay  every snapshot up to medium, of the agent that holds it, each for the share of
                 training steps it stood for, in whole episodes (an approximation of D4RL's
                 replay buffer, which is not kept)
  expert         the best evaluated snapshot (or the pinned one)
  medium-expert  medium followed by expert (twice the size)

Actions are SAMPLED from the stochastic policy, as D4RL did. The metadata holds the env id, the
provenance, and the reference returns of a random and of the expert policy.
The snapshots come from `python agents/train_agent.py --snapshot-dir DIR` (agents/<env> by default).
Existing files are never overwritten unless --overwrite. With --cache the levels go into the
built-in cache under their cache-key names: what a script does on the first use of builtin:<env>-<level>.
"""

from __future__ import annotations

import json
import math
import os
import signal
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from aca_common.agents import agent_manifest, agents_dir, load_manifest, pick_snapshots, write_manifest
from aca_common.cli import Interrupted, UserError, cli, run_main, setup_torch
from aca_common.datasets import D4RL_KEYS, Dataset, builtin_path, level_size, read_d4rl_hdf5, resolve_dataset
from aca_common.envs import ENVS, LEVELS, check_env_level, evaluate, gym_module
from aca_common.runs import progress

import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class Args:
    env: str = "hopper"
    """environment: hopper, halfcheetah or walker2d"""
    out: str = "data"
    """output directory"""
    levels: tuple[str, ...] = LEVELS
    """levels to build"""
    steps_per_level: Optional[int] = None
    """transitions per level (medium-expert gets twice); default the D4RL sizes"""
    snapshots: Optional[str] = None
    """snapshot dir with manifest.json (unset: the committed agents/<env>)"""
    seed: int = 0
    """rollout seed"""
    ref_episodes: int = 20
    """episodes for the random / expert reference returns"""
    overwrite: bool = False
    """replace existing files"""
    measure_snapshots: bool = False
    """measure every snapshot's return with SAMPLED actions (what a dataset contains) over --measure-episodes
    episodes, write it into the manifest (sampled_return, its std), print the levels the rule picks, and exit"""
    measure_episodes: int = 20
    """episodes per snapshot for --measure-snapshots"""
    describe: bool = False
    """print what the files already in --out for --levels hold (episodes, complete episodes, their mean return and
    scores: the lines a build ends with) and exit, building nothing"""
    files: tuple[str, ...] = ()
    """with --describe: these datasets instead of --out's (paths, d4rl:<env>-<level>-v2, minari:<id>), D4RL's own too"""
    cache: bool = False
    """build into the built-in cache ($ACA_DATA_DIR or ~/.cache/aca/datasets) under its cache-key names (--out unused)"""
    threads: int = 1
    """torch CPU threads"""
    replay_until: Optional[int] = None
    """rebuild an agent's replay buffer: medium-replay's recipe over the training run up to this step (not up to
    medium), one transition per step, into <out>/<env>-replay-<step>.hdf5 (for agents/train_agent.py --prefill)"""
    replay_recipe: Literal["episodes", "chunks"] = "episodes"
    """medium-replay: episodes (each snapshot's share in whole episodes, one env, as a replay buffer holds them) or
    chunks (each share in 16 envs cut at the share's end: the recipe before, whose cut episodes score low)"""


LOG_2, LOG_SQRT_2PI = math.log(2.0), 0.5 * math.log(2.0 * math.pi)


def squashed_log_prob(mu: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log pi(tanh u) for pre-tanh u ~ N(mu, exp(log_std)^2), summed over action dims; the tanh
    correction in the stable form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))."""
    z = (u - mu) * torch.exp(-log_std)
    gauss = (-0.5 * z.pow(2) - log_std - LOG_SQRT_2PI).sum(-1)
    return gauss - (2.0 * (LOG_2 - u - F.softplus(-2.0 * u))).sum(-1)


class SquashedGaussian:
    """pi(.|s) for a batch of states, a = tanh(u), u ~ N(mu, sigma^2): one policy forward serves
    every sample and log-prob of an update."""

    def __init__(self, mu: torch.Tensor, log_std: torch.Tensor):
        self.mu, self.log_std = mu, log_std

    def sample(self, noise: Optional[torch.Tensor] = None):
        """Reparameterised a = tanh(mu + sigma eps) and log pi(a|s) from the raw u."""
        u = self.mu + self.log_std.exp() * (torch.randn_like(self.mu) if noise is None else noise)
        return torch.tanh(u), squashed_log_prob(self.mu, self.log_std, u)

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) of given actions in [-1, 1] (dataset actions, another policy's)."""
        return squashed_log_prob(self.mu, self.log_std, torch.atanh(actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6)))


class Actor(nn.Module):
    """tanh-squashed Gaussian policy: trunk [obs, 256, 256] ReLU, heads for mean and log_std
    (clamped). Its checkpoint entries (actor_config, actor) are the interface between phases."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, log_std_min: float = -20.0,
                 log_std_max: float = 2.0):
        super().__init__()
        self.config = dict(obs_dim=obs_dim, act_dim=act_dim, hidden=hidden, log_std_min=log_std_min,
                           log_std_max=log_std_max)
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mu, self.log_std = nn.Linear(hidden, act_dim), nn.Linear(hidden, act_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor):
        h = self.trunk(obs)
        return self.mu(h), self.log_std(h).clamp(self.log_std_min, self.log_std_max)

    def dist(self, obs: torch.Tensor) -> SquashedGaussian:
        return SquashedGaussian(*self(obs))

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        mu, log_std = self(obs)
        return torch.tanh(mu if deterministic else mu + log_std.exp() * torch.randn_like(mu))

    @staticmethod
    def from_state(config: dict, state: dict, device) -> "Actor":
        """An actor from a checkpoint's actor_config and actor entries."""
        actor = Actor(**config).to(device)
        actor.load_state_dict(state)
        return actor


def rollout(policy, env_id: str, steps: int, seed: int, num_envs: int = 16, random_actions: bool = False,
            max_episode_steps: int = 1000, whole_episodes: bool = False) -> dict:
    """Collect exactly `steps` transitions with actions SAMPLED from the stochastic policy (as D4RL),
    in `num_envs` envs stepped together (one batched policy forward per step). Records qpos/qvel and
    the action log-probs; `timeouts` marks the 1000-step limit, `terminals` a true termination.
    `whole_episodes`: every episode runs to its end (an env stops at the first episode end after
    `steps` transitions in all), so it returns `steps` or more and cuts no episode."""
    gym = gym_module()
    envs = [gym.make(env_id, max_episode_steps=max_episode_steps) for _ in range(num_envs)]
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
    per_env = [dict(o=[], a=[], r=[], no=[], d=[], t=[], qp=[], qv=[], lp=[]) for _ in envs]
    total = 0
    active = [True] * num_envs
    act_dim = envs[0].action_space.shape[0]
    bar = progress(steps, 0, desc=f"rollout {'random' if random_actions else 'policy'} on {env_id}")
    while any(active) if whole_episodes else total < steps:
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
            if not active[i]:
                continue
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
            total += 1
            if term or trunc:
                active[i] = not (whole_episodes and total >= steps)
                nobs, _ = e.reset()
            obs[i] = nobs
        bar.update(sum(active) if whole_episodes else num_envs)
    bar.close()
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
    out = {k: np.concatenate(v) if whole_episodes else np.concatenate(v)[:steps] for k, v in out.items()}
    if len(out["timeouts"]):
        out["timeouts"][-1] |= not out["terminals"][-1]
    return out


def load_snapshot_policy(env: str, snap: dict, snapshots_dir: Path) -> Actor:
    f = Path(snapshots_dir) / snap["file"]
    try:
        blob = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserError(f"behaviour snapshot {f} cannot be read ({type(e).__name__}); re-train or re-checkout it") from None
    actor = Actor.from_state(blob["actor_config"], blob["actor"], "cpu")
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
                seed: int = 0, refs: Optional[tuple] = None, replay_recipe: str = "episodes",
                replay_until: Optional[int] = None) -> Path:
    """Write one D4RL-layout HDF5 file for env/level built from the behaviour snapshots.
    medium-replay with `replay_recipe` "episodes" runs each snapshot's share of the training steps as
    whole episodes in one env, in training order (a share overshot by its last episode is taken from
    the next one), and cuts only the file's last episode at D4RL's size: what a replay buffer holds.
    `replay_until`: medium-replay of the training run up to that step instead of up to medium."""
    info = check_env_level(env, level)
    snapshots = Path(snapshots) if snapshots is not None else agents_dir() / env
    if not (snapshots / "manifest.json").is_file():
        raise UserError(f"no manifest.json in snapshot dir {snapshots}; train with `python agents/train_agent.py "
                        f"--env {env} --random-steps 5000 --snapshot-dir {snapshots}`")
    man = load_manifest(snapshots)
    picks = pick_snapshots(man)
    n = replay_until if replay_until is not None else level_size(env, level, steps_per_level)  # one row per step
    if level == "random":
        parts = [(None, n, True)]
    elif level in ("medium", "expert"):
        parts = [(picks[level], n, False)]
    elif level == "medium-expert":
        parts = [(picks["medium"], n // 2, False), (picks["expert"], n - n // 2, False)]
    else:  # medium-replay: the training run up to medium; snapshot i stands for steps [s_i, s_i+1)
        replay = picks["replay"] if replay_until is None else \
            sorted((s for s in man["snapshots"] if s["step"] <= replay_until), key=lambda s: s["step"])
        warmup = picks["replay_random_steps"] if replay_until is None else man.get("random_steps", 0)
        steps = [s["step"] for s in replay]
        ends = steps[1:] + ([] if replay_until is None else [replay_until])  # the last one up to replay_until
        spans = [(None, warmup)] if warmup else []
        for i, snap in enumerate(replay[:len(ends)]):
            lo = max(steps[i], warmup)
            spans.append((snap, max(ends[i] - lo, 0)))
        spans = [sp for sp in spans if sp[1] > 0] or [(replay[-1], 1)]
        total = sum(c for _, c in spans)
        counts = [int(c / total * n) for _, c in spans]
        counts[-1] += n - sum(counts)
        parts = [(snap, c, snap is None) for (snap, _), c in zip(spans, counts) if c > 0]
    chunks, rows = [], []
    whole = level == "medium-replay" and replay_recipe == "episodes"
    wanted = 0
    for j, (snap, count, rand) in enumerate(parts):
        wanted += count
        budget = wanted - sum(rows)
        if budget <= 0:  # the previous share's last episode covered this one
            rows.append(0)
            continue
        pol = None if rand else load_snapshot_policy(env, snap, snapshots)
        chunks.append(rollout(pol, info.env_id, budget, seed=seed + 1000 * j, random_actions=rand,
                              num_envs=1 if whole else 16, whole_episodes=whole))
        rows.append(len(chunks[-1]["rewards"]))
    data = {k: np.concatenate([c[k] for c in chunks])[:n] for k in chunks[0]}
    last = max(i for i, r in enumerate(rows) if r > 0)
    rows[last] -= sum(rows) - n  # the cut at the level's size (only whole-episode medium-replay overshoots)
    if whole:  # ... ends the last episode
        data["timeouts"][-1] |= not data["terminals"][-1]
    if refs is None:
        refs = tuple(man["reference_returns"]) if "reference_returns" in man else reference_returns(env, snapshots)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp{os.getpid()}")
    UNFINISHED.append(tmp)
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
            steps=[c for _, c, _ in parts], rows=rows, seed=seed, d4rl_procedure=True,
            actions="sampled from stochastic policy", **({"replay_recipe": replay_recipe} if level == "medium-replay" else {}),
            **({"replay_until": replay_until} if replay_until is not None else {})))
    install(tmp, out_path, env, level)
    return out_path


def concat_levels(parts: list, out_path) -> Path:
    """medium-expert = medium followed by expert (D4RL), from two built files; metadata merged."""

    out_path = Path(out_path)
    tmp = out_path.with_name(f".{out_path.name}.tmp{os.getpid()}")
    UNFINISHED.append(tmp)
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
    install(tmp, out_path, parts[0].env_name, "medium-expert")
    return out_path


UNFINISHED: list = []  # files being written, removed if a signal stops the build


def stop_build(signum, frame) -> None:
    """SIGINT / SIGTERM: remove the unfinished file and stop with one line (exit 128 + the signal)."""
    for f in UNFINISHED:
        Path(f).unlink(missing_ok=True)
    raise Interrupted(f"{signal.Signals(signum).name} stopped the build; no unfinished file is left; run the same "
                        "command again to build", signum)


def install(tmp: Path, out_path: Path, env: str, level: str) -> None:
    """Validate a written file as every script reads it, then rename it into place; a file that
    fails validation is removed, never left where the next run would find it."""
    try:
        read_d4rl_hdf5(tmp, env, level)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, out_path)


def complete_episodes(ds: Dataset, max_steps: int = 1000) -> np.ndarray:
    """Which episodes are whole: ended by a termination or by the env's time limit (`max_steps`).
    The others are cut by the step budget (each rollout env's last episode), and their returns
    are not an episode's."""
    return np.array([bool(ds.terminals[e - 1]) or e - s >= max_steps for s, e in ds.episode_bounds()], dtype=bool)


def describe(path, env: str, level: str) -> str:
    """One line on a built file, read as every script reads it: transitions, episodes, and the
    mean return and D4RL- / own-reference-normalised scores, of its complete episodes for a level
    rolled out from one policy, of all its episodes for medium-replay (many short rollouts, one per
    snapshot and env, whose complete episodes are mostly the early failures)."""
    return describe_dataset(read_d4rl_hdf5(path, env, level), path)


def describe_dataset(ds: Dataset, name) -> str:
    """`describe`'s line for a dataset already read (any source; its own level decides the mean)."""
    level = ds.level
    rets, whole = ds.episode_returns(), complete_episodes(ds)
    all_mean = f"{rets.mean():.1f} over all"
    whole_mean = f"{rets[whole].mean():.1f} over the complete ones" if whole.any() else None
    if level == "medium-replay" or whole_mean is None:
        ret, means = rets.mean(), all_mean + (f" ({whole_mean})" if whole_mean else "")
    else:
        ret, means = rets[whole].mean(), f"{whole_mean} ({all_mean})"
    own = ds.own_score(ret)
    return (f"{name}: {len(ds)} transitions, {len(rets)} episodes ({whole.sum()} complete), mean return {means}, "
            f"D4RL score {ds.score(ret):.1f}" + ("" if own is None else f", own-reference score {own:.1f}"))


def measure_snapshots(env: str, snaps: Path, episodes: int, seed: int) -> None:
    """Return with sampled actions of every snapshot (mean and std over `episodes`), into the
    manifest; then the medium and expert snapshots the selection rule picks from them."""
    mf = snaps / "manifest.json"
    man = json.loads(mf.read_text())
    for snap in man["snapshots"]:
        rets, _ = evaluate(load_snapshot_policy(env, snap, snaps), ENVS[env].env_id, episodes, seed,
                             deterministic=False)
        snap.update(sampled_return=float(rets.mean()), sampled_return_std=float(rets.std()), sampled_episodes=episodes)
        print(f"{snap['file']}: sampled {rets.mean():.1f} +- {rets.std():.1f} (deterministic {snap['eval_return']:.1f})",
              flush=True)
    write_manifest(snaps, man)
    picks = pick_snapshots(dict(man, pinned={}))
    pins = load_manifest(snaps).get("pinned", {})
    for lv in ("medium", "expert"):
        p = picks[lv]
        note = "" if pins.get(lv) in (None, p["file"]) else f" (levels.json pins {pins[lv]}: update it to re-pin)"
        print(f"{lv}: {p['file']}, sampled {p['sampled_return']:.1f} +- {p['sampled_return_std']:.1f}{note}", flush=True)


def main():
    args = cli(Args, description=__doc__)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, stop_build)
    setup_torch(args.seed, args.threads, "cpu")
    check_env_level(args.env, "medium")
    for level in args.levels:
        check_env_level(args.env, level)
    if args.files and not args.describe:
        raise UserError("--files names datasets for --describe; add --describe")
    if args.describe and args.files:  # any datasets, D4RL's among them: the same line
        for spec in args.files:
            print(describe_dataset(resolve_dataset(args.env, None, spec, quiet=True), spec), flush=True)
        return
    if args.describe:  # files already built: no behaviour agent needed
        files = {lv: Path(args.out) / f"{args.env}-{lv}.hdf5" for lv in args.levels}
        missing = [str(p) for p in files.values() if not p.is_file()]
        if missing:
            raise UserError(f"--describe: no {', '.join(missing)}; build them first (drop --describe), or pass --out / --levels")
        for lv, p in files.items():
            print(describe(p, args.env, lv), flush=True)
        return
    snaps = Path(args.snapshots) if args.snapshots else agents_dir() / args.env
    if args.snapshots is None:
        agent_manifest(args.env)  # says which command builds the agent when none is committed
    elif not (snaps / "manifest.json").is_file():
        raise UserError(f"no manifest.json in {snaps}; train with `python agents/train_agent.py --snapshot-dir {snaps}`")
    if args.measure_snapshots:
        return measure_snapshots(args.env, snaps, args.measure_episodes, args.seed)
    out = Path(args.out)
    if args.replay_until is not None:
        if args.cache or args.steps_per_level is not None:
            raise UserError("--replay-until writes one transition per training step into --out; drop --cache / "
                              "--steps-per-level")
        if args.replay_until <= 0:
            raise UserError(f"--replay-until {args.replay_until}: give the agent's step (a positive number)")
        targets = {"medium-replay": out / f"{args.env}-replay-{args.replay_until}.hdf5"}
    elif args.cache:  # the built-in cache, under the names scripts look for; present levels are kept
        if args.replay_recipe != "episodes":
            raise UserError("--cache builds the built-in data, whose medium-replay is in whole episodes; drop "
                              "--replay-recipe, or build the other recipe into --out")
        if args.snapshots is not None or args.steps_per_level is not None:
            raise UserError("--cache builds the committed agent's levels at D4RL sizes; drop --snapshots / "
                              "--steps-per-level, or build into --out instead")
        levels = set(args.levels) | ({"medium", "expert"} if "medium-expert" in args.levels else set())
        targets = {lv: builtin_path(args.env, lv) for lv in sorted(levels) if not builtin_path(args.env, lv).is_file()}
        for p in targets.values():
            p.parent.mkdir(parents=True, exist_ok=True)
    else:
        targets = {lv: out / f"{args.env}-{lv}.hdf5" for lv in args.levels}
    existing = [str(p) for p in targets.values() if p.exists()]
    if existing and not args.overwrite:
        raise UserError(f"{', '.join(existing)} already exist; pass --overwrite or another --out")
    man = load_manifest(snaps)
    refs = tuple(man["reference_returns"]) if "reference_returns" in man else \
        reference_returns(args.env, snaps, episodes=args.ref_episodes)
    print(f"reference returns: random {refs[0]:.1f}, expert {refs[1]:.1f}", flush=True)
    picks = pick_snapshots(man)
    print(f"medium = {picks['medium']['file']} (eval {picks['medium']['eval_return']:.0f}), "
          f"expert = {picks['expert']['file']} (eval {picks['expert']['eval_return']:.0f})", flush=True)
    tmpdir = None
    for level, path in sorted(targets.items(), key=lambda kv: kv[0] == "medium-expert"):
        if args.cache and level not in args.levels:
            print(f"building builtin:{args.env}-{level} into {path} (medium-expert is medium followed by expert)",
                  flush=True)
        if level == "medium-expert":  # D4RL's medium-expert: medium followed by expert
            parts = []
            for lv in ("medium", "expert"):
                if lv in targets:  # built above (levels are built in order, medium-expert last)
                    src = targets[lv]
                elif args.cache:  # already in the cache
                    src = builtin_path(args.env, lv)
                else:
                    tmpdir = tmpdir or Path(tempfile.mkdtemp(prefix="aca-mx-"))
                    src = build_level(args.env, lv, tmpdir / f"{lv}.hdf5", snaps, args.steps_per_level, args.seed,
                                      refs, args.replay_recipe)
                parts.append(read_d4rl_hdf5(src, args.env, lv))
            concat_levels(parts, path)
        else:
            build_level(args.env, level, path, snapshots=snaps, steps_per_level=args.steps_per_level, seed=args.seed,
                        refs=refs, replay_recipe=args.replay_recipe, replay_until=args.replay_until)
        print(describe(path, args.env, level), flush=True)
    if tmpdir is not None:
        shutil.rmtree(tmpdir)


if __name__ == "__main__":
    run_main(main)
