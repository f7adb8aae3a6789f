"""Offline CQL (Kumar et al. 2020) as d3rlpy 1.1 implements it, the offline phase of CQL->SAC,
CQL->BR and ACA-from-CQL (section 6.3).

  actor and temperature: SAC's (target entropy -|A|), pi lr 1e-4, temperature lr 1e-4
  critic: y = r + gamma (1-d) min_i Qbar_i(s', tanh mu(s'))   (no entropy, deterministic a')
          loss = sum_i mean((Q_i(s,a) - y)^2) + conservative loss
  CQL(H): 10 actions from each of uniform, pi(s) and pi(s'), all scored at Q_i(s, .) and
          importance-corrected (minus log 0.5^|A|, minus log pi), logsumexp over the 30,
          minus Q_i(s, a_data); averaged over i and the batch (d3rlpy), while the TD loss is
          summed over i; times the conservative
          weight 10, times a learned Lagrange multiplier on (penalty - threshold 10):
          lagrange = exp(log_lagrange) clamped to [0, 1e6], initial 1, lr 1e-4, maximising
          lagrange (penalty - threshold) (d3rlpy's and CQL's "alpha'"; alpha is always the
          SAC temperature here: --lagrange-lr, --init-lagrange, --lagrange-threshold).

All 30 sampled actions go through both Q nets as one batched ensemble forward.

    python baselines/cql.py --env hopper --level medium
    python align.py --ckpt runs/hopper-medium__cql__1/offline.pt     # ACA from CQL
    python baselines/sac.py --ckpt runs/hopper-medium__cql__1/offline.pt   # CQL->SAC
"""

from __future__ import annotations

import copy
import math
import shlex
import sys
from dataclasses import dataclass
from types import SimpleNamespace
from pathlib import Path
from typing import Optional

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import cli, datasets, replay, runs  # noqa: E402

import torch  # noqa: E402
import torch.nn as nn
import torch.nn.functional as F  # noqa: E402


@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    # the paper's hyper-parameters
    conservative_weight: float = 10.0
    """weight of the CQL penalty (Table 7)"""
    n_action_samples: int = 10
    """sampled actions per set (uniform, pi(s), pi(s'))"""
    lagrange_threshold: float = 10.0
    """Lagrange threshold on the penalty"""
    lagrange_lr: float = 1e-4
    """Lagrange multiplier learning rate (0 = fixed at its initial value)"""
    init_lagrange: float = 1.0
    """initial Lagrange multiplier"""
    batch_size: int = 256
    """minibatch size"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak step for the target critics"""
    actor_lr: float = 1e-4
    """policy learning rate (Table 9)"""
    critic_lr: float = 3e-4
    """Q learning rate"""
    temp_lr: float = 1e-4
    """SAC temperature learning rate"""
    init_temperature: float = 1.0
    """initial SAC temperature"""
    # the data and the protocol
    env: str = "hopper"
    """environment: hopper, halfcheetah or walker2d"""
    level: Optional[str] = None
    """dataset level: random, medium, medium-replay, medium-expert, expert (unset: the data's own; medium with --env alone)"""
    dataset: Optional[str] = None
    """explicit dataset: a .hdf5 path, d4rl:<env>-<level>-v2, minari:<id> or builtin:<env>-<level>"""
    seed: int = 1
    """random seed"""
    total_steps: int = 500_000
    """offline iterations (one minibatch each)"""
    eval_every: int = 1000
    """evaluate every N iterations (0 = only at the end)"""
    eval_episodes: int = 10
    """evaluation episodes"""
    # run flags (--help lists them under run options)
    download: bool = False
    """let minari download a minari: dataset (needs a network)"""
    ckpt_every: int = 50_000
    """iterations between resumable checkpoints (0 = only at the end)"""
    check_every: int = 1000
    """updates between non-finite checks of the losses and parameters (1 = every update)"""
    run_dir: Optional[str] = None
    """run directory (unset: runs/<env>-<level>__cql__<seed>)"""
    compile: bool = False
    """run the update under torch.compile (each loss its own graph): same losses; on a CPU faster for CQL only (docs/speed.md)"""
    bf16: bool = False
    """score the penalty's sampled actions with bf16 hidden layers (fast on AMX CPUs and GPUs; see benchmarks/RESULTS.md)"""
    force_bf16: bool = False
    """run --bf16 even where bf16 is not native (an AVX2-only CPU, where it is about 12x slower than fp32)"""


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
    (the actor's view of the critic). `bf16` runs the two hidden layers in bf16 (gradients reach
    the fp32 weights; the output layer and all that follows stay fp32)."""

    def __init__(self, in_dim: int, hidden: int = 256, n: int = 2, bf16: bool = False):
        super().__init__()
        dims = [in_dim, hidden, hidden, 1]
        self.n, self.hidden, self.bf16 = n, hidden, bf16
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / fan_in ** 0.5
            self.w.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.b.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor, detach: bool = False, bf16: Optional[bool] = None) -> torch.Tensor:
        """x: (B, in) -> (n, B); `bf16` overrides the module's choice for this call."""
        w = [p.detach() for p in self.w] if detach else list(self.w)
        b = [p.detach() for p in self.b] if detach else list(self.b)
        if self.bf16 if bf16 is None else bf16:
            x, w[:2], b[:2] = x.bfloat16(), [p.bfloat16() for p in w[:2]], [p.bfloat16() for p in b[:2]]
        # every member reads the same input; baddbmm keeps (n, B, hidden) contiguous
        h = torch.relu(torch.baddbmm(b[0], x.expand(self.n, *x.shape), w[0]))
        h = torch.relu(torch.baddbmm(b[1], h, w[1]))
        return torch.baddbmm(b[2], h.to(w[2].dtype), w[2]).squeeze(-1)


def cql_penalty(qf, pi_s, pi_s2, s, a, n_samples: int, act_dim: int, bf16: bool = False):
    """The CQL(H) penalty before weighting: mean_i mean_b [logsumexp_30 (Q_i(s, a~) - log q(a~)) - Q_i(s, a)]
    (d3rlpy 1.1: logsumexp.mean(dim=0).mean() - data_values.mean(dim=0).mean()).
    Returns (penalty, q_data) with q_data = Q_i(s, a) of shape (n, B). `bf16`: the 30 sampled actions
    per state (97% of the rows) go through the Q nets' hidden layers in bf16; Q(s, a_data), which the
    TD loss also uses, stays fp32. pi_s, pi_s2: the policy at s and s' (`actor.dist`), each
    repeated n_samples times rather than recomputed for repeated states."""
    B = s.shape[0]

    def repeat(pi):  # pi(.|s) for each state repeated n_samples times, without another forward
        return SquashedGaussian(pi.mu.repeat_interleave(n_samples, 0), pi.log_std.repeat_interleave(n_samples, 0))

    with torch.no_grad():  # sampled actions and their log-probs carry no gradient (d3rlpy)
        s_rep = s.repeat_interleave(n_samples, 0)
        pi_a, pi_logp = repeat(pi_s).sample()
        pi2_a, pi2_logp = repeat(pi_s2).sample()
        rand_a = torch.rand(B * n_samples, act_dim, device=s.device) * 2 - 1
        rand_logp = math.log(0.5 ** act_dim)
    # all at state s: in fp32 one ensemble forward for the data actions and all 3 x n sampled actions;
    # with bf16 the sampled ones go through their own forward, so that Q(s, a_data) stays fp32
    x_data = torch.cat([s, a], -1)
    x_sampled = torch.cat([s_rep.repeat(3, 1), torch.cat([pi_a, pi2_a, rand_a])], -1)
    if bf16:
        q_data, q_s = qf(x_data), qf(x_sampled, bf16=True)
    else:
        q_all = qf(torch.cat([x_data, x_sampled]))  # (n, B + 3 B n)
        q_data, q_s = q_all[:, :B], q_all[:, B:]
    q_s = q_s.view(qf.n, 3, B, n_samples)
    corr = torch.stack([pi_logp.view(B, n_samples), pi2_logp.view(B, n_samples),
                        torch.full((B, n_samples), rand_logp, device=s.device)])  # (3, B, n_samples)
    scored = (q_s - corr).permute(0, 2, 1, 3).reshape(qf.n, B, 3 * n_samples)
    penalty = (torch.logsumexp(scored, -1) - q_data).mean()  # mean over critics and batch
    return penalty, q_data


def update(net, opts, batch, args) -> dict:
    """One CQL iteration in d3rlpy 1.1's order: temperature, Lagrange multiplier, critic, actor, Polyak.
    pi(.|s) and pi(.|s') are computed once for the samples; the actor's loss makes its own forward."""
    s, a, r, s2, d = batch
    qf = net.qf
    target_entropy = -float(a.shape[-1])  # -|A|, as every SAC temperature here
    with torch.no_grad():
        pi_s, pi_s2 = net.actor.dist(s), net.actor.dist(s2)
        _, logp_t = pi_s.sample()
    temp_loss = -(net.log_temp * (logp_t + target_entropy)).mean()  # SAC temperature (11)
    opts["temperature"].zero_grad()
    temp_loss.backward()
    opts["temperature"].step()
    temp = net.log_temp.detach().exp()

    # critic: TD to the deterministic next action, no entropy term, plus the CQL penalty
    with torch.no_grad():
        a2 = torch.tanh(pi_s2.mu)
        y = r + args.gamma * (1.0 - d) * net.qf_target(torch.cat([s2, a2], -1)).min(0).values
    penalty, q_data = cql_penalty(qf, pi_s, pi_s2, s, a, args.n_action_samples, a.shape[-1], args.bf16)
    td = (q_data - y).pow(2).mean(1).sum()
    if args.lagrange_lr > 0:
        # Lagrange multiplier, between the critic's forward and its step as in d3rlpy: maximise
        # lagrange (w penalty - threshold). d3rlpy recomputes the penalty with fresh samples at the
        # same Q; we reuse this one (detached).
        opts["lagrange"].zero_grad()  # first: under --compile its graph break keeps this loss out of the critic's graph
        lagrange_loss = -(net.log_lagrange.exp().clamp(0.0, 1e6) *
                          (args.conservative_weight * penalty.detach() - args.lagrange_threshold))
        lagrange_loss.backward()
        opts["lagrange"].step()
    lagrange = net.log_lagrange.detach().exp().clamp(0.0, 1e6)
    qf_loss = td + lagrange * (args.conservative_weight * penalty - args.lagrange_threshold)
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()

    pa, logp = net.actor.dist(s).sample()  # actor: SAC's, Q weights detached
    actor_loss = (temp * logp - qf(torch.cat([s, pa], -1), detach=True).min(0).values).mean()
    opts["actor"].zero_grad()
    actor_loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), qf.parameters()):
            t.lerp_(p, args.tau)
    return dict(temp_loss=temp_loss.detach(), qf_loss=qf_loss.detach(), td=td.detach(), penalty=penalty.detach(),
                q=q_data.detach(), actor_loss=actor_loss.detach(), temp=temp, lagrange=lagrange)


def main():
    args = cli.cli(Args, description=__doc__)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    ds = datasets.resolve_dataset(args.env, args.level, args.dataset, args.download)
    datasets.check_batch(ds, args.batch_size)
    run = runs.Run.of(args, "cql", args.env, ds.level, args.dataset, ckpts=("offline.pt",), total_steps=args.total_steps,
                   data=ds.identity(), env_id=ds.env_id, later=runs.ALIGN_OUTPUTS)
    obs_dim, act_dim = ds.obs_dim, ds.act_dim

    actor = Actor(obs_dim, act_dim).to(device)
    qf = Twin(obs_dim + act_dim).to(device)
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    log_temp = torch.tensor([math.log(args.init_temperature)], device=device, requires_grad=True)
    log_lagrange = torch.tensor([math.log(args.init_lagrange)], device=device, requires_grad=True)  # multiplier
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=True),  # keyed by role, as checkpoints store them
                critic=torch.optim.Adam(qf.parameters(), lr=args.critic_lr, fused=True),
                temperature=torch.optim.Adam([log_temp], lr=args.temp_lr, fused=True),
                lagrange=torch.optim.Adam([log_lagrange], lr=max(args.lagrange_lr, 1e-12), fused=True))
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_target, log_temp=log_temp, log_lagrange=log_lagrange)
    rb = replay.ReplayBuffer(obs_dim, act_dim, len(ds), device)
    rb.add_dataset(ds)
    ckpt_path = run.dir / "offline.pt"
    meta = dict(env=ds.env_name or args.env, env_id=ds.env_id, level=ds.level,
                dataset=args.dataset or ds.source, dataset_info=ds.describe(), seed=args.seed,
                script="baselines/cql.py", args=vars(args))
    modules = dict(actor=actor, qf=qf, qf_target=qf_target, log_temperature=log_temp, log_lagrange=log_lagrange)
    st = run.restore(ckpt_path, "offline", "cql", modules, opts, (obs_dim, act_dim, f"dataset {ds.source}"))
    start = st["step"] if st else 0

    def save(step):
        run.save(ckpt_path, "offline", "cql", meta, modules, opts, actor_config=actor.config, step=step,
                 total_steps=args.total_steps)

    def do_eval(step):
        return run.evaluate(actor, ds.env_id, "offline", step, (ds.ref_min, ds.ref_max),
                            (ds.own_ref_min, ds.own_ref_max), args.total_steps, device)

    if start == 0 and args.eval_every:
        do_eval(0)
    step_fn = torch.compile(update) if args.compile else update
    timer = runs.Timer(device)
    guard = runs.FiniteGuard(args.check_every, ckpt_path, (actor, qf))
    for it in run.steps(start, args.total_steps, save):
        with timer:
            out = step_fn(net, opts, rb.sample(args.batch_size), args)
        done = it + 1
        guard.update(done, out)
        if done % 1000 == 0 or done == args.total_steps:
            run.log_many({"losses/qf_loss": out["td"].item() / 2, "losses/cql_penalty": out["penalty"].item(),
                          "losses/qf_values": out["q"].mean().item(), "losses/actor_loss": out["actor_loss"].item(),
                          "losses/alpha": out["temp"].item(), "losses/lagrange": out["lagrange"].item(),
                          "charts/SPS": run.sps(done)}, done)
        if runs.due(done, args.eval_every, args.total_steps):
            do_eval(done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save(done)
    guard.check(args.total_steps)
    save(args.total_steps)
    run.finish(script="baselines/cql.py", method="CQL", env=meta["env"], level=meta["level"], env_id=ds.env_id,
               dataset=ds.source, seed=args.seed, steps=args.total_steps, updates_per_s=timer.rate(),
               checkpoint=str(ckpt_path), next_step=f"python baselines/balanced_replay.py --ckpt {shlex.quote(str(ckpt_path))}")


if __name__ == "__main__":
    cli.run_main(main)
