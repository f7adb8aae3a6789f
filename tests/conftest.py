"""Shared fixtures: tiny datasets and a tiny behaviour agent made by the tests themselves."""

import json
import os
import select
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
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


BASE_ENV = dict(os.environ, ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")


class Zygote:
    """tests/zygote.py, started once: scripts forked from it skip the imports of torch and MuJoCo.
    Only variables the scripts read while running (ACA_*) may differ from its environment; a run
    that changes any other (one read when the interpreter or a library starts) gets its own
    interpreter."""

    proc, buf = None, b""

    @classmethod
    def _line(cls, timeout=None):
        """The zygote's next answer line, or None after `timeout` seconds."""
        fd = cls.proc.stdout.fileno()
        while b"\n" not in cls.buf:
            if not select.select([fd], [], [], timeout)[0]:
                return None
            chunk = os.read(fd, 4096)
            assert chunk, "tests/zygote.py exited"
            cls.buf += chunk
        line, cls.buf = cls.buf.split(b"\n", 1)
        return json.loads(line)

    @classmethod
    def run(cls, argv, env, timeout):
        if cls.proc is None or cls.proc.poll() is not None:
            cls.proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "zygote.py")], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, env=BASE_ENV, cwd=str(ROOT))
            cls.buf = b""
        with tempfile.TemporaryDirectory() as d:
            out, err = Path(d) / "out", Path(d) / "err"
            req = dict(argv=argv, cwd=str(ROOT), env=env, out=str(out), err=str(err))
            cls.proc.stdin.write((json.dumps(req) + "\n").encode())
            cls.proc.stdin.flush()
            pid = cls._line()["pid"]
            answer = cls._line(timeout)
            timed_out = answer is None
            if timed_out:
                os.killpg(pid, signal.SIGKILL)
                answer = cls._line()
            p = subprocess.CompletedProcess([sys.executable, *argv], answer["rc"], out.read_text(), err.read_text())
        if timed_out:
            raise subprocess.TimeoutExpired(p.args, timeout, p.stdout, p.stderr)
        return p


def run_script(script, *args, env=None, timeout=600):
    """`python <script> <args>` from the repository root: exit status, stdout and stderr."""
    e = dict(BASE_ENV, **(env or {}))
    argv = [str(ROOT / script), *map(str, args)]
    if all(k.startswith("ACA_") for k, v in e.items() if BASE_ENV.get(k) != v):
        return Zygote.run(argv, e, timeout)
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=e, timeout=timeout,
                          cwd=str(ROOT))


def wait_until(done, proc, timeout=300):
    """Poll `done()` every 50 ms while `proc` (started with stderr piped) is still running; fail with
    its stderr if it ends first, or if `timeout` seconds pass."""
    import time

    t0 = time.time()
    while not done():
        assert proc.poll() is None, f"ended before the awaited state: {proc.stderr.read()[-2000:]}"
        assert time.time() - t0 < timeout, f"not reached within {timeout} s"
        time.sleep(0.05)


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


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A tiny D4RL-layout hopper file (600 transitions), one per test module."""
    return write_d4rl(tmp_path_factory.mktemp("d") / "hopper_medium-v2.hdf5", n=600)


@pytest.fixture(scope="module")
def offline(data, tmp_path_factory):
    """A finished 20-update sac_ml run on `data` (an evaluation every 10), one per test module."""
    d = tmp_path_factory.mktemp("off") / "run"
    p = run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 20, "--eval-every", 10,
                   "--eval-episodes", 1, "--run-dir", d)
    assert p.returncode == 0, p.stderr[-2000:]
    return d
