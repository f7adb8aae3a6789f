"""A behaviour agent: SAC from scratch that keeps policy snapshots with their evaluation returns,
from which make_dataset.py builds the built-in D4RL-style datasets (agents/<env>/).

The SAC of baselines/sac.py (twin Q, target entropy -|A|, one update per environment step), with
uniform-random actions for the first --random-steps steps, and every --snapshot-every steps a
policy snapshot and its evaluation in --snapshot-dir (manifest.json). Beside the snapshots it
keeps agent_state.pt (networks, Adam states, temperature, RNG and step, no replay buffer), from
which --continue-from continues the agent on another machine; --prefill puts the buffer rebuilt
from its snapshots (make_dataset.py --replay-until STEP) back first.

    python agents/train_agent.py --env hopper --total-steps 1000000 --snapshot-dir agents/hopper
    python make_dataset.py --env hopper --out data/
"""

from __future__ import annotations

import copy
import math
import sys
from dataclasses import dataclass
from types import SimpleNamespace
from pathlib import Path
from typing import Optional

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import agents, cli, datasets, envs, replay, runs  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn
import torch.nn.functional as F  # noqa: E402


@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    snapshot_dir: str
    """where the policy snapshots, their evaluations (manifest.json) and agent_state.pt go (agents/<env> to commit)"""
    env: str = "hopper"
    """environment: hopper, halfcheetah or walker2d"""
    level: str = "medium"
    """only a label of the run directory"""
    seed: int = 1
    """random seed"""
    total_steps: int = 1_000_000
    """environment steps (one update each)"""
    random_steps: int = 5000
    """uniform-random actions for the first N steps (medium-replay rolls them out too)"""
    learning_starts: int = 0
    """no update until the replay buffer holds N transitions (0: from the first full batch); refills the empty buffer of a --continue-from agent before its critic trains"""
    snapshot_every: int = 10_000
    """steps between snapshots"""
    continue_from: Optional[str] = None
    """an agent_state.pt (its --snapshot-dir's): continue that agent in a new run dir, with an empty replay buffer"""
    prefill: Optional[str] = None
    """with --continue-from: a dataset put into the replay buffer first, the agent's buffer rebuilt from its snapshots (make_dataset.py --replay-until STEP)"""
    eval_every: int = 10_000
    """evaluate every N steps (0 = only at the end; a snapshot evaluates too)"""
    eval_episodes: int = 10
    """evaluation episodes"""
    batch_size: int = 256
    """minibatch size"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak step for the target critics"""
    actor_lr: float = 3e-4
    """policy learning rate"""
    critic_lr: float = 3e-4
    """Q learning rate"""
    alpha_lr: float = 3e-4
    """temperature learning rate"""
    init_alpha: Optional[float] = None
    """initial temperature (unset: 1; a --continue-from agent keeps its own)"""
    ckpt_every: int = 10_000
    """steps between resumable checkpoints (0 = only at the end)"""
    check_every: int = 1000
    """updates between non-finite checks of the losses and parameters (1 = every update)"""
    run_dir: Optional[str] = None
    """run directory (unset: runs/<env>-<level>__sac_scratch__<seed>)"""
    compile: bool = False
    """run the update under torch.compile (each loss its own graph): same losses; on a CPU faster for CQL only (docs/speed.md)"""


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


class Twin(nn.Module):
    """Twin MLPs [in, 256, 256, 1] as one batched ensemble: each layer is one batched matmul over
    both members, with nn.Linear's default init per member. `detach=True` uses detached weights
    (the actor's view of the critic)."""

    def __init__(self, in_dim: int, hidden: int = 256, n: int = 2):
        super().__init__()
        dims = [in_dim, hidden, hidden, 1]
        self.n, self.hidden = n, hidden
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / fan_in ** 0.5
            self.w.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.b.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """x: (B, in) -> (n, B)."""
        w = [p.detach() for p in self.w] if detach else list(self.w)
        b = [p.detach() for p in self.b] if detach else list(self.b)
        # every member reads the same input; baddbmm keeps (n, B, hidden) contiguous
        h = torch.relu(torch.baddbmm(b[0], x.expand(self.n, *x.shape), w[0]))
        h = torch.relu(torch.baddbmm(b[1], h, w[1]))
        return torch.baddbmm(b[2], h, w[2]).squeeze(-1)


def update(net, opts, batch, args, target_entropy: float) -> dict:
    """One SAC update: temperature (11), critic (9)-(10), actor, Polyak; returns the losses."""
    s, a, r, s2, d = batch
    with torch.no_grad():
        _, logp_t = net.actor.dist(s).sample()
    # temperature (11): -log_alpha * (log pi(a~|s) - H_bar), H_bar = |A| (target_entropy = -H_bar)
    alpha_loss = -(net.log_alpha * (logp_t + target_entropy)).mean()
    opts["temperature"].zero_grad()
    alpha_loss.backward()
    opts["temperature"].step()
    alpha = net.log_alpha.detach().exp()

    # critic: y = r + gamma (1-d) (min_i Qbar_i(s',a') - alpha log pi(a'|s')), a' ~ pi(s')
    with torch.no_grad():
        next_a, next_logp = net.actor.dist(s2).sample()
        q_next = net.qf_target(torch.cat([s2, next_a], -1)).min(0).values - alpha * next_logp
        y = r + args.gamma * (1.0 - d) * q_next
    q = net.qf(torch.cat([s, a], -1))
    qf_loss = (q - y).pow(2).mean(1).sum()
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()

    # actor: mean(alpha log pi(a|s) - min_i Q_i(s,a)), a ~ pi(s) reparameterised
    pi_a, logp = net.actor.dist(s).sample()
    actor_loss = (alpha * logp - net.qf(torch.cat([s, pi_a], -1), detach=True).min(0).values).mean()
    opts["actor"].zero_grad()
    actor_loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    return dict(alpha_loss=alpha_loss.detach(), qf_loss=qf_loss.detach(), q=q.detach(), y=y, actor_loss=actor_loss.detach(),
                alpha=alpha)


def main():
    args = cli.cli(Args, description=__doc__)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    if args.init_alpha is not None and args.continue_from is not None:
        raise cli.UserError("--continue-from continues the agent's own temperature; drop --init-alpha")
    if args.prefill is not None and args.continue_from is None:
        raise cli.UserError("--prefill refills a --continue-from agent's buffer; add --continue-from, or drop --prefill")
    info = envs.check_env_level(args.env, args.level)
    env = envs.make_env(info.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    script = "sac_scratch"  # the checkpoints' algorithm name: agent_state.pt files made before this script carry it
    run = runs.Run.of(args, script, args.env, args.level, ckpts=("online.pt",), inputs=(), total_steps=args.total_steps,
                      data=None, env_id=info.env_id)

    actor = Actor(obs_dim, act_dim).to(device)
    qf = Twin(obs_dim + act_dim).to(device)
    log_alpha = torch.tensor([float(np.log(1.0 if args.init_alpha is None else args.init_alpha))], device=device,
                             requires_grad=True)
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=True),  # keyed by role, as checkpoints store them
                critic=torch.optim.Adam(qf.parameters(), lr=args.critic_lr, fused=True),
                temperature=torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True))
    target_entropy = -float(act_dim)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_target, log_alpha=log_alpha)
    rb = replay.ReplayBuffer(obs_dim, act_dim, args.buffer_size, device)
    snaps = agents.PolicySnapshots(args.snapshot_dir, args.resume or args.continue_from is not None, args.env, info.env_id,
                                   args.seed, args.eval_episodes, args.random_steps)

    ckpt_path = run.dir / "online.pt"
    modules = dict(actor=actor, qf=qf, qf_target=qf_target, log_temperature=log_alpha, buffer=rb)
    portable = {k: m for k, m in modules.items() if k != "buffer"}  # what another machine needs to continue
    st = restore(run, args, ckpt_path, script, modules, portable, opts, rb, (obs_dim, act_dim, info.env_id))
    start_step, n_updates = (st["step"], st["updates"]) if st else (0, 0)
    meta = dict(env=args.env, env_id=info.env_id, level=args.level, dataset=None, seed=args.seed,
                script="agents/train_agent.py")

    def save(step):
        run.save(ckpt_path, "online", script, meta, modules, opts, actor_config=actor.config, step=step, updates=n_updates)
        # beside the snapshots, to commit: --continue-from continues from it elsewhere
        run.save(snaps.dir / "agent_state.pt", "online", script, meta, portable, opts, actor_config=actor.config,
                 step=step, updates=n_updates)

    def do_eval(step):
        return run.evaluate(actor, info.env_id, "online", step, (info.ref_min, info.ref_max), None, args.total_steps, device)

    if start_step == 0:
        snaps.add(0, actor, do_eval(0))
    episodes = runs.Episodes(env, run, seed=args.seed + start_step)
    step_fn = torch.compile(update) if args.compile else update
    timer = runs.Timer(device)
    guard = runs.FiniteGuard(args.check_every, ckpt_path, (actor, qf))
    for step in run.steps(start_step, args.total_steps, save):
        obs = episodes.obs
        if step < args.random_steps:
            action = np.random.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            action = actor.act(episodes.obs_tensor(device), deterministic=False)[0].cpu().numpy()
        next_obs, reward, terminated, truncated = episodes.step(action, step)
        rb.add(obs, action, reward, next_obs, terminated)  # a time-limit truncation is not a terminal
        if rb.size > args.batch_size and rb.size >= args.learning_starts:
            with timer:
                out = step_fn(net, opts, rb.sample(args.batch_size), args, target_entropy)
                n_updates += 1
            guard.update(n_updates, out)
            if n_updates % 1000 == 0 or n_updates <= 10:
                run.log_many({"losses/qf_loss": out["qf_loss"].item() / 2, "losses/qf_values": out["q"].mean().item(),
                              "losses/actor_loss": out["actor_loss"].item(), "losses/alpha": out["alpha"].item(),
                              "losses/alpha_loss": out["alpha_loss"].item(), "charts/SPS": run.sps(step + 1)}, step + 1)
        done = step + 1
        row = do_eval(done) if runs.due(done, args.eval_every, args.total_steps) else None
        if done % args.snapshot_every == 0 or done == args.total_steps:
            snaps.add(done, actor, row or do_eval(done))
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save(done)
    guard.check(n_updates)
    save(args.total_steps)
    run.finish(script="agents/train_agent.py", method="SAC (behaviour agent)", env=args.env, level=args.level,
               env_id=info.env_id, dataset=None, seed=args.seed, steps=args.total_steps, updates_per_s=timer.rate(),
               snapshot_dir=str(snaps.dir))


def restore(run, args, ckpt_path, script, modules, portable, opts, rb, identity):
    """The run's own checkpoint (--resume), else with --continue-from the agent's state without its
    replay buffer, and with --prefill its rebuilt history in the buffer."""
    st = run.restore(ckpt_path, "online", script, modules, opts, identity)
    if st is None and args.continue_from is not None:
        st = run.restore(args.continue_from, "online", script, portable, opts, identity, carry=True)
        if args.prefill is not None:  # its history in place of the lost buffer (a --resume restores its own instead)
            pre = datasets.resolve_dataset(args.env, None, args.prefill)
            if pre.env_id != identity[2]:
                raise cli.UserError(f"--prefill {args.prefill} holds {pre.env_id} data, the agent acts in {identity[2]}; "
                                    "rebuild it from this agent's snapshots")
            rb.add_dataset(pre)
    return st


if __name__ == "__main__":
    cli.run_main(main)
