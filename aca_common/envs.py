"""Environments: ids and dims, D4RL's reference returns and the normalised score, and batched
evaluation."""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .cli import UserError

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

# The mean episode return of D4RL's <env>-medium-v2 file, what a built-in medium level aims at
# (within +-15%); the values the commonly used D4RL download scripts print for the v2 files.
D4RL_MEDIUM_RETURNS = {"hopper": 1422.0, "walker2d": 2852.0, "halfcheetah": 4770.0}


def check_env_level(env: str, level: Optional[str]) -> EnvInfo:
    if env not in ENVS:
        raise UserError(f"unknown env {env!r}; choose one of {', '.join(ENVS)}")
    if not level:  # None or "": a dataset whose level neither its name nor its metadata gives
        raise UserError(f"the dataset's level is unknown (neither its name nor its metadata says); pass --level "
                        f"{{{','.join(LEVELS)}}}")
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
# Evaluation: all episodes as one batch (one policy forward per step for every live env)
# ----------------------------------------------------------------------------------------------
_EVAL_ENVS: dict = {}  # env_id -> environments reused by evaluate()


def evaluate(actor, env_id: str, episodes: int = 10, seed: int = 0, device="cpu",
             random_actions: bool = False, deterministic: bool = True):
    """Returns (returns, lengths) of `episodes` episodes run side by side with the deterministic
    action tanh(mu) (or `deterministic=False` to sample). The environments are made once per
    process and reused (each episode starts from reset(seed=seed + i), so reuse changes nothing).
    A policy on a GPU is evaluated through a CPU copy of it (the batch is at most `episodes` rows)."""
    gym = gym_module()
    pool = _EVAL_ENVS.setdefault(env_id, [])
    pool.extend(gym.make(env_id) for _ in range(episodes - len(pool)))
    envs = pool[:episodes]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
    alive = np.ones(episodes, dtype=bool)
    rets = np.zeros(episodes)
    lens = np.zeros(episodes, dtype=int)
    rng = np.random.default_rng(seed)
    if actor is not None and torch.device(device).type != "cpu":  # a CPU copy: no GPU round trip per env step
        actor, device = copy.deepcopy(actor).cpu(), "cpu"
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


def check_video(env_id: str) -> None:
    """--capture-video before any training: a two-frame video of `env_id` written to a temporary
    file, so that a missing renderer or mp4 writer is one line now, not at the last evaluation."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        record_video(None, env_id, Path(d) / "check.mp4", max_steps=1)


def record_video(actor, env_id: str, path, seed: int = 0, device="cpu", max_steps: int = 1000) -> Path:
    """One evaluation episode (the deterministic action tanh(mu); zero actions where `actor` is
    None) rendered headless to an mp4 at `path` (MUJOCO_GL=egl unless set; --capture-video sets it
    before MuJoCo loads)."""
    try:
        import imageio.v3 as iio
    except ImportError:
        raise UserError("--capture-video needs imageio with ffmpeg: pip install 'imageio[ffmpeg]'") from None
    env = None
    try:
        env = gym_module().make(env_id, render_mode="rgb_array")
        obs, _ = env.reset(seed=seed)
        frames = [env.render()]
        for _ in range(max_steps):
            if actor is None:
                a = np.zeros(env.action_space.shape, dtype=np.float32)
            else:
                with torch.no_grad():
                    a = actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device)[None], True)[0].cpu().numpy()
            obs, _, term, trunc, _ = env.step(a)
            frames.append(env.render())
            if term or trunc:
                break
    except Exception as e:  # no GL context: a headless machine without EGL / OSMesa
        raise UserError(f"--capture-video: MuJoCo cannot render here ({type(e).__name__}: {e}); set MUJOCO_GL=egl "
                        "or osmesa, or drop --capture-video") from None
    finally:
        if env is not None:
            env.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        iio.imwrite(path, np.stack(frames), fps=env.metadata.get("render_fps", 30))
    except Exception as e:  # no ffmpeg plugin (ImportError, OSError, ...), or one that fails
        raise UserError(f"--capture-video: cannot write {path}: imageio has no mp4 writer here ({type(e).__name__}); "
                        "pip install 'imageio[ffmpeg]' (not among the pinned requirements), or drop --capture-video") from None
    return path
