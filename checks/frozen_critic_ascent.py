"""Where the offline critic alone leads the policy: SAC->SAC's actor step (Eq. 7 without the ML
term: mean(alpha log pi(a~|s) - min_i Q_i(s,a~)), a~ ~ pi(s) reparameterised, fresh Adam at the
online learning rate, minibatches of dataset states) against the offline critic held fixed, with
no environment step and no critic update. At each asked step: the policy's score (deterministic,
tanh(mu)), its drift from the offline policy E ||(mu - mu0) / sigma0||^2 (the online runs' `drift`
diagnostic) and what the critic says of it, the mean of min_i Q_i(s, tanh mu(s)) on fixed dataset
states, beside the same at step 0.

If the score falls here as SAC->SAC's does online, the offline critic's own action-gradient leads
the policy off, before any online data reaches the critic; if it holds, the collapse needs the
critic's online updates. The temperature stays at the checkpoint's value (SAC->SAC also updates
it; from SAC+ML's ~exp(-142) it cannot move in a few thousand steps).

    python checks/frozen_critic_ascent.py results/aca-vs-sac-protocol/runs/walker2d-medium__sac_ml__1/offline.pt
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import checkpoints, cli, datasets, envs, replay  # noqa: E402
import aca_online  # noqa: E402  (its Actor.from_state: every phase's policy format)
import sac_ml  # noqa: E402  (its Actor and Twin read every offline checkpoint)
import torch  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args:
    ckpts: tyro.conf.Positional[List[str]]
    """offline checkpoints (sac_ml.py's or baselines/cql.py's offline.pt)"""
    steps: List[int] = field(default_factory=lambda: [0, 100, 300, 1000, 3000])
    """actor steps after which to evaluate (0 = the offline policy)"""
    actor_lr: float = 3e-4
    """the actor's learning rate (SAC->SAC's online one)"""
    batch_size: int = 256
    """dataset states per actor step"""
    episodes: int = 10
    """evaluation episodes per point"""
    diag_states: int = 10_000
    """fixed dataset states for the drift and the critic's value"""
    seed: int = 0
    """seed of the minibatches, the policy noise and the evaluation episodes"""
    threads: int = 1
    """torch CPU threads"""
    device: str = "cpu"
    """torch device of the networks (evaluation runs on a CPU copy)"""


def actor_step(actor, qf, alpha, s, opt) -> torch.Tensor:
    """SAC's actor step (Eq. 7 with lambda = 0) on states s, the critic held fixed: minimise
    mean(alpha log pi(a~|s) - min_i Q_i(s,a~)), a~ = tanh(mu + sigma eps) reparameterised."""
    a, logp = actor.dist(s).sample()
    loss = (alpha * logp - qf(torch.cat([s, a], -1)).min(0).values).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.detach()  # no .item(): no device sync per step


def main():
    args = cli.cli(Args, description=__doc__)
    if sorted(set(args.steps)) != args.steps or args.steps[0] < 0:
        raise cli.UserError(f"--steps {' '.join(map(str, args.steps))}: give increasing step counts from 0 or more")
    device = cli.setup_torch(args.seed, args.threads, args.device)
    print("| checkpoint | actor steps | score | drift | critic's min Q at tanh mu (step 0: its value) |\n"
          "|---|---|---|---|---|")
    for path in args.ckpts:
        blob = checkpoints.load_checkpoint(path, phases=("offline",), algos=("sac_ml", "cql"),
                                 instead="pass an offline.pt of sac_ml.py or baselines/cql.py")
        checkpoints.say_if_unfinished(blob, path)
        meta = blob["meta"]
        info = envs.check_env_level(meta["env"], meta["level"])
        ds = datasets.checkpoint_dataset(blob, path, None, None, None)
        actor = aca_online.Actor.from_state(blob["actor_config"], blob["actor"], device)
        actor0 = aca_online.Actor.from_state(blob["actor_config"], blob["actor"], device).requires_grad_(False)
        qf = sac_ml.Twin(actor.config["obs_dim"] + actor.config["act_dim"]).to(device)
        qf.load_state_dict(blob["qf"])
        qf.requires_grad_(False)
        alpha = blob["log_temperature"].to(device).exp().reshape(())
        obs = torch.as_tensor(ds.observations, dtype=torch.float32, device=device)
        g = torch.Generator(device=device).manual_seed(args.seed)
        fixed = obs[torch.randint(len(obs), (args.diag_states,), generator=g, device=device)]
        opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
        name = "/".join(Path(path).resolve().parts[-2:])

        def q_at_mean() -> float:
            with torch.no_grad():
                return qf(torch.cat([fixed, actor.act(fixed)], -1)).min(0).values.mean().item()

        done = 0
        for target in args.steps:
            while done < target:
                actor_step(actor, qf, alpha, obs[torch.randint(len(obs), (args.batch_size,), generator=g, device=device)], opt)
                done += 1
            rets, _ = envs.evaluate(actor, meta["env_id"], args.episodes, seed=args.seed, device=device)
            score = envs.normalized_score(float(rets.mean()), info.ref_min, info.ref_max)
            print(f"| {name} | {done} | {score:.1f} | {replay.policy_drift(actor, actor0, fixed):.3g} | {q_at_mean():.1f} |",
                  flush=True)


if __name__ == "__main__":
    cli.run_main(main)
