"""What an offline critic says at the transfer, beside what its policy then returns. The online
phase starts from the offline critic Q and acts with the offline policy pi; whether Q over- or
under-values pi's own actions decides what the first online updates do to pi. For each offline
checkpoint (sac_ml.py's or baselines/cql.py's offline.pt):

- on the policy's own rollouts in the environment, acting as the online phase acts (a ~ pi(s),
  sampled): min_i Q_i(s_t, a_t) against the realised discounted return G_t of the rest of the
  episode, and against the soft return G_t + B_t, where B_t = sum_{k>=1} gamma^k (-alpha log
  pi(a_{t+k}|s_{t+k})) with the checkpoint's temperature alpha (the quantity a SAC target
  estimates; CQL's own target has no entropy term, so for CQL G_t is the one to compare). States
  whose unseen tail would weigh more than --tail (gamma^(steps to a time-limit truncation)) are
  left out; an episode that terminates has no unseen tail.
- on a fixed sample of dataset states: min_i Q_i at the data's action, at a ~ pi(s), and at a
  uniform random action, the gap between what the data showed and what it did not.
- at --branches states of those rollouts (evenly spaced), what the critic says of one action
  against what that action returns: the simulator is set to the state, the first action is a ~
  pi(s) or a uniform random action, then pi acts (sampled) until the episode ends or the unseen
  tail weighs at most --tail; the critic's gap Q(s, a~pi) - Q(s, uniform) beside the true one.
  A critic that values the actions the data never showed as highly as the policy's (a true gap
  it does not see) is what the online phase's first updates act on.

    python checks/critic_calibration.py results/hopper-protocol/runs/hopper-expert__sac_ml__1/offline.pt \\
        results/hopper-expert-table2/runs/hopper-expert__cql__1/offline.pt
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import checkpoints, cli, datasets, envs  # noqa: E402
import aca_online  # noqa: E402  (its Actor.from_state: every phase's policy format)
import sac_ml  # noqa: E402  (its Actor and Twin read every offline checkpoint's policy and critic)
import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args:
    ckpts: tyro.conf.Positional[List[str]]
    """offline checkpoints (sac_ml.py's or baselines/cql.py's offline.pt)"""
    episodes: int = 5
    """rollout episodes per checkpoint"""
    gamma: float = 0.99
    """discount of the returns (the critics were trained with 0.99)"""
    tail: float = 0.01
    """leave out states whose unseen tail before a time-limit truncation weighs more than this"""
    branches: int = 20
    """rollout states at which one pi action and one uniform action are tried (0 = skip)"""
    data_states: int = 2048
    """dataset states for the in-data / out-of-data comparison (0 = skip it, no dataset needed)"""
    seed: int = 0
    """seed of the rollouts' actions and episodes and of the dataset sample"""
    threads: int = 1
    """torch CPU threads"""


def discounted_returns(x: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = x_t + gamma G_{t+1} over one episode, nothing after its last step."""
    g, out = 0.0, np.zeros(len(x))
    for t in range(len(x) - 1, -1, -1):
        g = x[t] + gamma * g
        out[t] = g
    return out


def usable(n: int, terminated: bool, gamma: float, tail: float) -> np.ndarray:
    """Which of an episode's n steps have a known return: all of a terminated episode's; of a
    truncated one, those whose unseen tail weight gamma^(n - t) is at most `tail`."""
    if terminated:
        return np.ones(n, dtype=bool)
    return gamma ** (n - np.arange(n)) <= tail


def rollout(actor, q_min, alpha: float, env_id: str, episodes: int, seed: int, gamma: float, tail: float) -> dict:
    """Per usable state of `episodes` sampled-action episodes: Q, G, and B (see the docstring)."""
    env = envs.make_env(env_id)
    qs, gs, bs, lens, sim = [], [], [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        q, r, logp = [], [], []
        while True:
            sim.append((env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()))
            with torch.no_grad():
                o = torch.as_tensor(np.asarray(obs, dtype=np.float32))[None]
                a, lp = actor.dist(o).sample()
                q.append(q_min(o, a).item())
            logp.append(lp.item())
            obs, rew, term, trunc, _ = env.step(a[0].numpy())
            r.append(float(rew))
            if term or trunc:
                break
        g = discounted_returns(np.array(r), gamma)
        b = gamma * np.append(discounted_returns(-alpha * np.array(logp), gamma)[1:], 0.0)
        keep = usable(len(r), bool(term), gamma, tail)
        qs.append(np.array(q)[keep])
        gs.append(g[keep])
        bs.append(b[keep])
        lens.append(len(r))
    return dict(q=np.concatenate(qs), g=np.concatenate(gs), b=np.concatenate(bs), lengths=lens, sim=sim)


def branch_values(actor, q_min, env_id: str, sim: list, n: int, seed: int, gamma: float, tail: float) -> dict:
    """At n evenly spaced simulator states of `sim`: Q and the realised return G of a first action
    a ~ pi(s) and of a uniform one, pi acting (sampled) after it, for at most the steps after which
    the unseen tail weighs <= tail."""
    env, horizon = envs.make_env(env_id), max(1, int(math.ceil(math.log(tail) / math.log(gamma))))
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("q_pi", "g_pi", "q_uni", "g_uni")}
    for j, i in enumerate(np.linspace(0, len(sim) - 1, n).round().astype(int)):
        for kind in ("pi", "uni"):
            env.reset(seed=seed + j)
            env.unwrapped.set_state(*sim[i])
            obs, rets = env.unwrapped._get_obs(), []
            for t in range(horizon):
                o = torch.as_tensor(np.asarray(obs, dtype=np.float32))[None]
                with torch.no_grad():
                    a = actor.dist(o).sample()[0]
                    if t == 0 and kind == "uni":
                        a = torch.as_tensor(rng.uniform(-1, 1, a.shape), dtype=torch.float32)
                    if t == 0:
                        out[f"q_{kind}"].append(q_min(o, a).item())
                obs, rew, term, trunc, _ = env.step(a[0].numpy())
                rets.append(float(rew))
                if term or trunc:
                    break
            out[f"g_{kind}"].append(discounted_returns(np.array(rets), gamma)[0])
    return {k: np.array(v) for k, v in out.items()}


def data_values(actor, q_min, blob: dict, path, n: int, seed: int) -> dict:
    """Mean min-Q on n dataset states at the data's action, at a ~ pi(s), at a uniform action."""
    ds = datasets.checkpoint_dataset(blob, path)
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(ds), generator=g)[:n].numpy()
    s, a = torch.as_tensor(ds.observations[idx]), torch.as_tensor(ds.actions[idx])
    with torch.no_grad():
        pi_a, _ = actor.dist(s).sample()
        uni = torch.rand(a.shape, generator=g) * 2 - 1
        return {k: q_min(s, x).mean().item() for k, x in (("data", a), ("pi", pi_a), ("uniform", uni))}


def main():
    args = cli.cli(Args, description=__doc__)
    if not (0 < args.tail <= 1 and 0 < args.gamma < 1):
        raise cli.UserError(f"--tail {args.tail} / --gamma {args.gamma}: the tail weight must be in (0, 1] and the "
                          "discount in (0, 1)")
    cli.setup_torch(args.seed, args.threads, "cpu")
    print("| checkpoint | algo | alpha | episode lengths | states | Q on own rollout | return G | soft return G+B "
          "| Q - G | Q - (G+B) | data: Q(s, a_data) | Q(s, a~pi) | Q(s, uniform) |\n" + "|---" * 13 + "|")
    branch_rows = []
    for path in args.ckpts:
        torch.manual_seed(args.seed)  # each checkpoint's rollouts alike, wherever it stands in the list
        blob = checkpoints.load_checkpoint(path, phases=("offline",), algos=("sac_ml", "cql"),
                                 instead="the check reads an offline critic: sac_ml.py's or baselines/cql.py's offline.pt")
        checkpoints.say_if_unfinished(blob, path)
        actor = aca_online.Actor.from_state(blob["actor_config"], blob["actor"], "cpu")
        cfg = blob["actor_config"]
        qf = sac_ml.Twin(cfg["obs_dim"] + cfg["act_dim"])
        qf.load_state_dict(blob["qf"])
        alpha = math.exp(float(blob["log_temperature"].reshape(-1)[0]))

        def q_min(s, a):
            return qf(torch.cat([s, a], -1)).min(0).values
        ro = rollout(actor, q_min, alpha, blob["meta"]["env_id"], args.episodes, args.seed, args.gamma, args.tail)
        if not len(ro["q"]):
            raise cli.UserError(f"{path}: no rollout state has a known return (every episode was truncated before "
                              f"its tail fell under --tail {args.tail}); raise --tail or --episodes")
        q, g, b = ro["q"].mean(), ro["g"].mean(), ro["b"].mean()
        dv = data_values(actor, q_min, blob, path, args.data_states, args.seed) if args.data_states else {}
        cells = [f"{v:.1f}" for v in (q, g, g + b, q - g, q - g - b)]
        cells += [f"{dv[k]:.1f}" if dv else "" for k in ("data", "pi", "uniform")]
        name = "/".join(Path(path).resolve().parts[-2:])
        print(f"| {name} | {blob['algo']} | {alpha:.3g} | {min(ro['lengths'])}-{max(ro['lengths'])} | {len(ro['q'])} | "
              + " | ".join(cells) + " |", flush=True)
        if args.branches:
            bv = branch_values(actor, q_min, blob["meta"]["env_id"], ro["sim"], args.branches, args.seed, args.gamma,
                               args.tail)
            branch_rows.append(f"| {name} | {args.branches} | " + " | ".join(f"{v:.1f}" for v in (
                bv["q_pi"].mean(), bv["g_pi"].mean(), bv["q_uni"].mean(), bv["g_uni"].mean(),
                (bv["q_pi"] - bv["q_uni"]).mean(), (bv["g_pi"] - bv["g_uni"]).mean())) + " |")
    if branch_rows:
        print("\n| checkpoint | states | Q(s, a~pi) | its return | Q(s, uniform) | its return | critic's gap | true gap |\n"
              + "|---" * 8 + "|\n" + "\n".join(branch_rows))


if __name__ == "__main__":
    cli.run_main(main)
