"""Online SAC: from scratch (the paper's "SAC" baseline), or from an offline checkpoint
(--ckpt: SAC->SAC from sac_ml.py's offline.pt, CQL->SAC from baselines/cql.py's offline.pt).

Standard SAC (Haarnoja et al. 2018) with twin Q, target entropy -|A|, one update per environment
step as soon as the buffer holds more than one batch. From a checkpoint: load the policy, twin Q
(+targets) and temperature, prefill the buffer with ALL dataset transitions, then plain SAC. The
Adam states start fresh, as in every transfer of this project; --carry-optimizers carries the
offline actor's, critic's and temperature's states by role (as d3rlpy's load_model did), with
the command line's learning rates.

The behaviour agents from which make_dataset.py builds the built-in datasets are trained by
agents/train_agent.py (this SAC, with snapshots).

    python baselines/sac.py --env hopper --total-steps 100000
    python baselines/sac.py --ckpt runs/hopper-medium__sac_ml__1/offline.pt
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
from aca_common import checkpoints, cli, datasets, envs, replay, runs  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn
import torch.nn.functional as F  # noqa: E402


@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    # the input
    ckpt: Optional[str] = None
    """offline checkpoint to start from (SAC->SAC / CQL->SAC); none = SAC from scratch"""
    # the paper's hyper-parameters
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
    """initial temperature (unset: 1 from scratch, the checkpoint's with --ckpt; SAC+ML's can fall to ~0 offline)"""
    carry_optimizers: bool = False
    """with --ckpt: carry the offline Adam states (actor, critic, temperature) as the authors' code did (off: fresh states)"""
    # the data and the protocol
    env: Optional[str] = None
    """environment: hopper, halfcheetah or walker2d (from scratch: default hopper; with --ckpt: the checkpoint's, which --env must agree with)"""
    level: Optional[str] = None
    """dataset level (with --ckpt: the checkpoint's; without: only a label, default medium)"""
    dataset: Optional[str] = None
    """explicit dataset (.hdf5 path, d4rl:..., minari:..., builtin:...); default from the checkpoint"""
    seed: int = 1
    """random seed"""
    total_steps: int = 100_000
    """environment steps (one update each)"""
    eval_every: int = 1000
    """evaluate every N steps (0 = only at the end)"""
    eval_episodes: int = 10
    """evaluation episodes"""
    # run flags (--help lists them under run options)
    allow_partial: bool = False
    """start from an unfinished offline checkpoint as it is (its method and record then say so)"""
    ckpt_every: int = 10_000
    """steps between resumable checkpoints (0 = only at the end)"""
    check_every: int = 1000
    """updates between non-finite checks of the losses and parameters (1 = every update)"""
    run_dir: Optional[str] = None
    """run directory (unset: runs/<env>-<level>__sac_from_<sac_ml or cql>__<seed>, or __sac_scratch__ without --ckpt)"""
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

    @staticmethod
    def from_state(config: dict, state: dict, device) -> "Actor":
        """An actor from a checkpoint's actor_config and actor entries."""
        actor = Actor(**config).to(device)
        actor.load_state_dict(state)
        return actor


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


def diagnostics(net, batch, out: dict, diag_states, gen) -> dict:
    """At an evaluation, on the last update's minibatch: the TD error's mean and std (both
    critics), alpha, the norm of the action-gradient of min Q at policy actions (w.r.t. the
    pre-tanh action), and, from a checkpoint, the drift from the starting policy on dataset
    states, E ||(mu - mu0) / sigma0||^2 (pre-tanh)."""
    diag = replay.sac_critic_diagnostics(net.actor, lambda s, a: net.qf(torch.cat([s, a], -1), detach=True).min(0).values,
                                    batch[0], out, gen)
    if net.actor0 is not None:
        diag["drift"] = replay.policy_drift(net.actor, net.actor0, diag_states)
    return diag


def main():
    args = cli.cli(Args, description=__doc__)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    blob, partial, script, env_name, level, ds, info = load_start(args)
    env = envs.make_env(info.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if ds is not None and (ds.obs_dim, ds.act_dim) != (obs_dim, act_dim):
        raise cli.UserError(f"dataset {ds.source} dims {ds.obs_dim}/{ds.act_dim} do not match {info.env_id}")
    run = runs.Run.of(args, script, env_name, level, ckpts=("online.pt",), inputs=(args.ckpt,) if args.ckpt else (),
                      total_steps=args.total_steps, data=ds.identity() if ds is not None else None, env_id=info.env_id)
    if partial:
        run.note(unfinished_offline=dict(step=partial[0], total_steps=partial[1]))
    net, opts = networks(blob, args, obs_dim, act_dim, device, run)
    target_entropy = -float(act_dim)
    rb = replay.ReplayBuffer(obs_dim, act_dim, max(args.buffer_size, len(ds) if ds is not None else 0), device)
    if ds is not None:
        rb.add_dataset(ds)  # SAC->SAC / CQL->SAC: prefill with ALL dataset transitions
    ckpt_path = run.dir / "online.pt"
    modules = dict(actor=net.actor, qf=net.qf, qf_target=net.qf_target, log_temperature=net.log_alpha, buffer=rb)
    st = run.restore(ckpt_path, "online", script, modules, opts, (obs_dim, act_dim, info.env_id))
    start_step, n_updates = (st["step"], st["updates"]) if st else (0, 0)
    diag_states = replay.diagnostic_states(ds, device) if ds is not None else None
    batch, out = None, None
    meta = dict(env=env_name, env_id=info.env_id, level=level, dataset=ds.source if ds is not None else None,
                seed=args.seed, script="baselines/sac.py")

    def save(step):
        run.save(ckpt_path, "online", script, meta, modules, opts, actor_config=net.actor.config, step=step,
                 updates=n_updates)

    def do_eval(step):
        return run.evaluate(net.actor, info.env_id, "online", step, (info.ref_min, info.ref_max),
                            None if ds is None else (ds.own_ref_min, ds.own_ref_max), args.total_steps, device)

    if start_step == 0:
        do_eval(0)
    episodes = runs.Episodes(env, run, seed=args.seed + start_step)
    step_fn = torch.compile(update) if args.compile else update
    timer = runs.Timer(device)
    guard = runs.FiniteGuard(args.check_every, ckpt_path, (net.actor, net.qf))
    for step in run.steps(start_step, args.total_steps, save):
        obs = episodes.obs
        action = net.actor.act(episodes.obs_tensor(device), deterministic=False)[0].cpu().numpy()  # the step's one sync
        next_obs, reward, terminated, truncated = episodes.step(action, step)
        rb.add(obs, action, reward, next_obs, terminated)  # a time-limit truncation is not a terminal: bootstrap through it
        if rb.size > args.batch_size:
            with timer:
                batch = rb.sample(args.batch_size)
                out = step_fn(net, opts, batch, args, target_entropy)
                n_updates += 1
            guard.update(n_updates, out)
            if n_updates % 1000 == 0 or n_updates <= 10:
                run.log_many({"losses/qf_loss": out["qf_loss"].item() / 2, "losses/qf_values": out["q"].mean().item(),
                              "losses/actor_loss": out["actor_loss"].item(), "losses/alpha": out["alpha"].item(),
                              "losses/alpha_loss": out["alpha_loss"].item(), "charts/SPS": run.sps(step + 1)}, step + 1)
        done = step + 1
        if runs.due(done, args.eval_every, args.total_steps):
            if out is not None:  # policy actions from a generator of their own, seeded by the step
                gen = torch.Generator(device=device).manual_seed(args.seed * 1_000_003 + done)
                run.log_diagnostics("online", done, diagnostics(net, batch, out, diag_states, gen))
            do_eval(done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save(done)
    guard.check(n_updates)
    save(args.total_steps)
    offline_evals = blob.get("evals", []) if blob is not None else []
    run.finish(script=f"baselines/sac.py ({script})", method=method_label(args, script, blob, partial), env=env_name,
               level=level, env_id=info.env_id, dataset=meta["dataset"], seed=args.seed, steps=args.total_steps,
               offline_normalized_score=offline_evals[-1]["normalized_score"] if offline_evals else None,
               offline_run_dir=str(Path(args.ckpt).resolve().parent) if args.ckpt else None, updates_per_s=timer.rate())


def load_start(args):
    """What the run starts from: with --ckpt the offline checkpoint (an unfinished one only with
    --allow-partial) and its dataset, else nothing (SAC from scratch); the run's name, env and level."""
    if args.ckpt is None:
        if args.allow_partial:
            raise cli.UserError("--allow-partial takes an unfinished --ckpt; SAC from scratch has none: drop it")
        env_name, level = args.env or "hopper", args.level or "medium"
        return None, None, "sac_scratch", env_name, level, None, envs.check_env_level(env_name, level)
    blob = checkpoints.load_checkpoint(args.ckpt, phases=("offline",), algos=("sac_ml", "cql"),
                                       instead="SAC->SAC needs sac_ml.py's offline.pt, CQL->SAC baselines/cql.py's")
    partial = checkpoints.require_finished(blob, args.ckpt, args.allow_partial, "train")
    meta = blob["meta"]
    ds = datasets.checkpoint_dataset(blob, args.ckpt, args.env, args.level, args.dataset)
    info = SimpleNamespace(env_id=ds.env_id, ref_min=ds.ref_min, ref_max=ds.ref_max)
    return blob, partial, "sac_from_" + blob["algo"], args.env or meta["env"], args.level or meta["level"], ds, info


def networks(blob, args, obs_dim: int, act_dim: int, device, run):
    """The policy, twin Q and its target, and the temperature: new (SAC from scratch), or the offline
    checkpoint's (SAC->SAC, CQL->SAC; its temperature unless --init-alpha); the Adam optimisers,
    keyed by role as checkpoints store them, fresh unless --carry-optimizers."""
    actor = Actor(obs_dim, act_dim).to(device)
    qf = Twin(obs_dim + act_dim).to(device)
    log_alpha = torch.tensor([float(np.log(1.0 if args.init_alpha is None else args.init_alpha))], device=device,
                             requires_grad=True)
    actor0 = None  # the starting policy, for the drift diagnostic
    if blob is not None:
        actor = Actor.from_state(blob["actor_config"], blob["actor"], device)
        actor0 = Actor.from_state(blob["actor_config"], blob["actor"], device).requires_grad_(False)
        qf.load_state_dict(blob["qf"])
        if args.init_alpha is None:  # SAC->SAC / CQL->SAC keep the offline temperature (--init-alpha restarts it)
            log_alpha.data.copy_(blob["log_temperature"].to(device))
            run.ran(init_alpha=log_alpha.exp().item())  # the record says what ran, not the unset flag
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    if blob is not None and "qf_target" in blob:
        qf_target.load_state_dict(blob["qf_target"])
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=args.critic_lr, fused=True),
                temperature=torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True))
    if blob is not None and not run.resuming:
        checkpoints.say_carried(checkpoints.carry_optimizers(opts, blob.get("optimizers", {})) if args.carry_optimizers
                                else [])
    return SimpleNamespace(actor=actor, actor0=actor0, qf=qf, qf_target=qf_target, log_alpha=log_alpha), opts


def method_label(args, script: str, blob, partial) -> str:
    """The method as the report names it; a changed setting names the run's variant."""
    method = {"sac_scratch": "SAC", "sac_from_sac_ml": "SAC->SAC", "sac_from_cql": "CQL->SAC"}[script]
    variants = (cli.transfer_variants(args, partial) if blob is not None else []) + cli.changed_flags(
        args, ("actor_lr", "critic_lr", "alpha_lr", "batch_size", "gamma", "tau"))
    return method + (f" [{', '.join(variants)}]" if variants else "")


if __name__ == "__main__":
    cli.run_main(main)
