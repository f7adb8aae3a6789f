"""d3rlpy 1.1's own AWAC on a built-in dataset, evaluated as baselines/awac.py evaluates: the
comparison that says whether an AWAC result here is this repository's implementation or the
algorithm on this data. Writes <out>/evals.csv (the columns of a run's evals.csv, offline only)
with the critic's mean Q on 1024 dataset transitions beside each evaluation, and prints the table.

    pip install "cython<3" wheel && pip install --no-build-isolation --no-deps d3rlpy==1.1.1 \\
        && pip install structlog colorama tensorboardX scikit-learn "gym==0.26.2"   # best in a venv
    python checks/d3rlpy_awac.py --env hopper --level expert --steps 60000 --out runs/d3rlpy_awac

d3rlpy is not a dependency of this repository; only this check reads it. Settings default to the
paper's Table 9 (batch 256, weight decay 0); `--batch-size 1024 --actor-weight-decay 1e-4` are
d3rlpy 1.1's own defaults.
"""

from __future__ import annotations

import csv
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402

from aca_common import cli, datasets, envs, runs  # noqa: E402


@dataclass
class Args:
    env: str = "hopper"
    """environment of the built-in dataset"""
    level: str = "expert"
    """level of the built-in dataset"""
    steps: int = 60000
    """offline updates"""
    eval_every: int = 5000
    """updates between evaluations"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    batch_size: int = 256
    """minibatch size (Table 9: 256; d3rlpy 1.1's default 1024)"""
    actor_weight_decay: float = 0.0
    """the actor's Adam weight decay (Table 9: 0; d3rlpy 1.1's default 1e-4)"""
    seed: int = 1
    """seed of d3rlpy's and torch's generators"""
    threads: int = 1
    """torch CPU threads"""
    out: str = "runs/d3rlpy_awac"
    """output directory (must not exist)"""


class _Policy:
    """What aca_common.evaluate calls: act(obs) -> the deterministic action, tanh(mu) in d3rlpy."""

    def __init__(self, algo):
        self.algo, self.training = algo, False

    def eval(self):
        return self

    def act(self, obs, deterministic=True):
        return torch.as_tensor(self.algo.predict(obs.numpy()))


def main(args: Args) -> None:
    try:
        import d3rlpy
        from d3rlpy.algos import AWAC
        from d3rlpy.dataset import MDPDataset
        from d3rlpy.models.optimizers import AdamFactory
    except ImportError as e:
        raise cli.UserError(f"this check needs d3rlpy 1.1 ({e}); install it as the module's docstring says") from None
    if not d3rlpy.__version__.startswith("1.1"):
        raise cli.UserError(f"d3rlpy {d3rlpy.__version__} is installed; this check is written for 1.1 (pip install d3rlpy==1.1.1)")
    out = Path(args.out)
    if out.exists():
        raise cli.UserError(f"{out} exists; choose another --out (nothing is overwritten)")
    torch.set_num_threads(args.threads)
    d3rlpy.seed(args.seed)
    info = envs.check_env_level(args.env, args.level)
    ds = datasets.load_builtin(args.env, args.level)
    ends = ds.terminals.astype(bool) | ds.timeouts.astype(bool)
    ends[-1] = True
    data = MDPDataset(ds.observations.astype(np.float32), ds.actions.astype(np.float32),
                      ds.rewards.astype(np.float32), ds.terminals.astype(np.float32), ends.astype(np.float32))
    algo = AWAC(actor_learning_rate=3e-4, critic_learning_rate=3e-4, batch_size=args.batch_size,
                actor_optim_factory=AdamFactory(weight_decay=args.actor_weight_decay), lam=1.0,
                n_action_samples=1, n_critics=2, use_gpu=False)
    rng = np.random.default_rng(args.seed)
    probe = rng.integers(0, len(ds), 1024)
    probe_obs, probe_act = ds.observations[probe].astype(np.float32), ds.actions[probe].astype(np.float32)
    out.mkdir(parents=True)
    rows = []

    def evaluate(step):
        rets, _ = envs.evaluate(_Policy(algo), info.env_id, args.eval_episodes, seed=0)
        q = float(np.mean(algo.predict_value(probe_obs, probe_act)))
        rows.append(dict(phase="offline", step=step, return_mean=rets.mean(), return_std=rets.std(),
                         normalized_score=envs.normalized_score(rets.mean(), info.ref_min, info.ref_max), qf_mean=q))
        print(f"step {step}: score {rows[-1]['normalized_score']:.1f}, mean Q {q:.4g}", flush=True)

    algo.build_with_dataset(data)
    evaluate(0)
    for epoch, _ in algo.fitter(data, n_steps=args.steps, n_steps_per_epoch=args.eval_every, logdir=str(out),
                                verbose=False, show_progress=False, save_interval=10 ** 9):
        evaluate(epoch * args.eval_every)
    with open(out / "evals.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[*runs.EVAL_FIELDS, "qf_mean"])
        w.writeheader()
        w.writerows(rows)
    print("| step | " + " | ".join(str(r["step"]) for r in rows) + " |")
    print("| mean Q (score) | " + " | ".join(f"{r['qf_mean']:.4g} ({r['normalized_score']:.1f})" for r in rows) + " |")


if __name__ == "__main__":
    cli.run_main(lambda: main(tyro.cli(Args, description=__doc__)))
