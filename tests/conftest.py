"""Shared fixtures: tiny datasets and a tiny behaviour agent made by the tests themselves."""

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import aca_common as C  # noqa: E402
import sac_ml  # noqa: E402  (its Actor: the policy format every phase shares)

torch.set_num_threads(1)


def write_d4rl(path, n=600, obs_dim=11, act_dim=3, dtype=np.float32, ep_len=100, seed=0, drop=(), nan_row=None,
               obs_dim_override=None):
    """A D4RL-layout file: float arrays, bool terminals/timeouts, infos/ and metadata/ groups."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, obs_dim_override or obs_dim)).astype(dtype)
    act = rng.uniform(-0.99, 0.99, size=(n, act_dim)).astype(dtype)
    rew = rng.normal(size=n).astype(dtype)
    term = np.zeros(n, bool)
    tout = np.zeros(n, bool)
    tout[ep_len - 1::ep_len] = True
    term[ep_len // 2] = True  # one true termination
    nxt = obs[1:].copy()
    obs = obs[:-1]
    if nan_row is not None:
        obs[nan_row, 0] = np.nan
    with h5py.File(path, "w") as f:
        for k, v in dict(observations=obs, actions=act, rewards=rew, terminals=term, timeouts=tout,
                         next_observations=nxt).items():
            if k not in drop:
                f.create_dataset(k, data=v, compression="gzip")
        f.create_dataset("infos/qpos", data=np.zeros((n, 6), dtype))
        f.create_dataset("infos/qvel", data=np.zeros((n, 6), dtype))
        f.create_dataset("infos/action_log_probs", data=np.zeros(n, dtype))
        f.create_dataset("metadata/algorithm", data="SAC")
        f.create_dataset("metadata/policy/fc0/weight", data=np.zeros((2, 2), dtype))
    return Path(path)


def run_script(script, *args, env=None, timeout=600):
    e = dict(os.environ, ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")
    e.update(env or {})
    return subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], capture_output=True, text=True,
                          env=e, timeout=timeout, cwd=str(ROOT))


def assert_user_error(proc, *needles):
    """Exit status 2, one line on stderr starting 'error:', no traceback, naming the problem."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    err = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(err) >= 1 and err[-1].startswith("error: "), proc.stderr
    for n in needles:
        assert n.lower() in err[-1].lower(), (n, err[-1])


@pytest.fixture(scope="session")
def tiny_agent(tmp_path_factory):
    """A behaviour-agent dir like agents/hopper: untrained snapshots with made-up eval returns."""
    d = tmp_path_factory.mktemp("agents") / "hopper"
    d.mkdir()
    snaps = []
    for i, (step, ret) in enumerate([(0, 20.0), (1000, 300.0), (2000, 900.0), (3000, 2700.0)]):
        torch.manual_seed(i)
        actor = sac_ml.Actor(11, 3)
        name = f"policy_{step:07d}.pt"
        torch.save(dict(actor_config=actor.config, actor=actor.state_dict()), d / name)
        snaps.append(dict(file=name, step=step, eval_return=ret))
    (d / "manifest.json").write_text(json.dumps(dict(env="hopper", env_id="Hopper-v4", snapshots=snaps,
                                                     random_return=18.0, reference_returns=[18.0, 2700.0])))
    return d


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory, tiny_agent):
    """Tiny built-in hopper datasets (all five levels), built by make_dataset.py."""
    out = tmp_path_factory.mktemp("data")
    p = run_script("make_dataset.py", "--env", "hopper", "--out", out, "--steps-per-level", 800,
                   "--snapshots", tiny_agent)
    assert p.returncode == 0, p.stderr[-3000:]
    return out
