"""How far a policy checkpoint's score falls when its mean action moves: each policy is evaluated
(deterministic, tanh(mu)) with mu shifted to mu + sigma(s) delta, for fixed random directions delta
of squared length d. d is the same quantity as the online runs' `drift` diagnostic,
E ||(mu - mu0) / sigma0||^2, here with a state-independent shift, so a score that falls at small d
marks a policy on a narrow peak, whatever the algorithm that moves it.

    python checks/policy_fragility.py results/hopper-protocol/runs/hopper-medium__sac_ml__1/offline.pt \\
        results/hopper-protocol/runs/hopper-expert__sac_ml__1/offline.pt
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import checkpoints, cli, envs  # noqa: E402
import aca_online  # noqa: E402  (its Actor.from_state: every phase's policy format)
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args:
    ckpts: tyro.conf.Positional[List[str]]
    """policy checkpoints (offline.pt, aligned.pt, online.pt)"""
    drifts: List[float] = field(default_factory=lambda: [0.0, 0.04, 0.16, 0.36, 0.64])
    """squared shift lengths d to try (0 = the policy as it is)"""
    directions: int = 5
    """random directions per d (the same for every checkpoint)"""
    episodes: int = 10
    """evaluation episodes per policy"""
    seed: int = 0
    """seed of the directions and of the evaluation episodes"""
    threads: int = 1
    """torch CPU threads"""


class Shifted(nn.Module):
    """A policy whose mean is moved by sigma(s) * delta (delta fixed, in pre-tanh units)."""

    def __init__(self, actor: nn.Module, delta: torch.Tensor):
        super().__init__()
        self.actor, self.delta = actor, delta

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        mu, log_std = self.actor(obs)
        return torch.tanh(mu + log_std.exp() * self.delta)


def labels(paths) -> list:
    """Each checkpoint's name in the table: its last two path parts, more where two would collide."""
    parts = [Path(p).resolve().parts for p in paths]
    for k in range(2, max(map(len, parts), default=2) + 1):
        names = ["/".join(q[-k:]) for q in parts]
        if len(set(names)) == len(names):
            return names
    return [str(p) for p in paths]


def main():
    args = cli.cli(Args, description=__doc__)
    cli.setup_torch(args.seed, args.threads, "cpu")
    print("| checkpoint | d | mean score | min | max |\n|---|---|---|---|---|")
    for path, name in zip(args.ckpts, labels(args.ckpts)):
        blob = checkpoints.load_checkpoint(path)
        checkpoints.say_if_unfinished(blob, path)
        meta = blob["meta"]
        info = envs.check_env_level(meta["env"], meta["level"])
        actor = aca_online.Actor.from_state(blob["actor_config"], blob["actor"], "cpu")
        g = torch.Generator().manual_seed(args.seed)
        dirs = torch.randn(args.directions, actor.config["act_dim"], generator=g)
        dirs = dirs / dirs.norm(dim=1, keepdim=True)
        for d in args.drifts:
            scores = []
            for z in (dirs[:1] * 0 if d == 0 else dirs):
                rets, _ = envs.evaluate(Shifted(actor, z * d ** 0.5), meta["env_id"], args.episodes, seed=args.seed)
                scores.append(envs.normalized_score(float(rets.mean()), info.ref_min, info.ref_max))
            print(f"| {name} | {d:g} | {sum(scores) / len(scores):.1f} | {min(scores):.1f} | {max(scores):.1f} |",
                  flush=True)


if __name__ == "__main__":
    cli.run_main(main)
