"""Phase 1 of ACA: offline SAC+ML with the twin state baseline Z(s) (Algorithm 1).

SAC on a fixed dataset, with a maximum-likelihood regulariser on the dataset actions (Eq. 7) and
Z_1, Z_2 fitted in the same loop by the Bellman residual of Q(s,a) = log pi(a|s) + Z(s) (Eqs. 13-15).
Z has no influence on SAC+ML itself (A.1); it prepares the alignment (align.py).

    python sac_ml.py --env hopper --level medium
    python align.py --ckpt runs/hopper-medium__sac_ml__1/offline.pt

Where the paper and the authors' code differ (see --help of each flag):
  --lambda-form code   lambda = omega / mean|min Q(s,b)| at sampled b (authors' code, default)
             paper     lambda = omega / mean min Q(s,a) at dataset a (Eq. 8)
  --z-target   paper   y_Z = r + g(1-d)(log pi(a'|s') + min Z(s'))  (Eq. 14, default)
               code    ... - alpha log pi(a'|s') as well (authors' code)
               consistent  y_Z = r + g(1-d) min Z(s'): the online target of Eq. 31 at t=0
                           (alpha = 1, k = 1, pi = pi0), so the aligned critic starts with no TD bias
  --update-order authors  temperature, critics, Z, actor, each seeing the last one's step (default)
                 paper    temperature, critics, actor, Z (Algorithm 1)
                 joint    every loss on one parameter snapshot, one optimiser step (rlkit's order)

Transitions: the dataset's next_observations; timeouts are not terminals (we bootstrap).
"""

from __future__ import annotations

import copy
import math
import shlex
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Literal, Optional

from aca_common import cli, datasets, replay, runs

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    # the paper's hyper-parameters
    omega: float = 30.0
    """omega of Eq. 8 (Table 7)"""
    lambda_form: Literal["code", "paper"] = "code"
    """code: omega/mean|min Q(s,b)|, b~pi (authors); paper: omega/mean min Q(s,a_data) (Eq. 8)"""
    z_target: Literal["paper", "code", "consistent"] = "paper"
    """paper: Eq. 14; code: also subtracts alpha log pi(a'|s') (authors); consistent: r + g(1-d) min Z(s') (Eq. 31 at t=0)"""
    update_order: Literal["authors", "paper", "joint"] = "authors"
    """authors: alpha, Q, Z, actor; paper: alpha, Q, actor, Z (Alg. 1); joint: one snapshot, one step"""
    batch_size: int = 256
    """minibatch size"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak step for the target critics"""
    actor_lr: float = 3e-4
    """policy learning rate (Table 9)"""
    critic_lr: float = 3e-4
    """Q learning rate"""
    z_lr: float = 3e-4
    """Z learning rate"""
    alpha_lr: float = 3e-4
    """temperature learning rate"""
    init_alpha: float = 1.0
    """initial temperature"""
    log_std_min: float = -20.0
    """policy log_std lower clamp (authors: -20; CleanRL: -5)"""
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
    """run directory (unset: runs/<env>-<level>__sac_ml__<seed>)"""
    bf16: bool = False
    """run the twin critics' hidden layers in bf16 (output layers, losses and log-probs stay fp32; see benchmarks/RESULTS.md)"""
    compile: bool = False
    """run the update under torch.compile (each loss its own graph): same losses; on a CPU faster for CQL only (docs/speed.md)"""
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


def alpha_loss_fn(net, pi_s, target_entropy):
    """Temperature (11): -log_alpha * (log pi(a~|s) - H_bar), a~ ~ pi(s), H_bar = |A| (target_entropy = -H_bar)."""
    with torch.no_grad():
        _, logp = pi_s.sample()
    return -(net.log_alpha * (logp + target_entropy)).mean()


def critic_loss_fn(net, batch, pi_s2, alpha, gamma):
    """Critics (9)-(10): y = r + gamma (1-d) (min_i Qbar_i(s',a') - alpha log pi(a'|s')), a' ~ pi(s')."""
    s, a, r, s2, d = batch
    with torch.no_grad():
        a2, logp2 = pi_s2.sample()
        y = r + gamma * (1.0 - d) * (net.qf_target(torch.cat([s2, a2], -1)).min(0).values - alpha * logp2)
    q = net.qf(torch.cat([s, a], -1))
    return (q - y).pow(2).mean(1).sum(), q


def z_loss_fn(net, batch, pi_s, pi_s2, alpha, gamma, z_target):
    """Baselines (13)-(15), semi-gradient: sum_i mean((log pi(a|s) + Z_i(s) - y_Z)^2),
    y_Z = r + gamma (1-d) (log pi(a'|s') + min_j Z_j(s') [- alpha log pi(a'|s') for the code's form]);
    `consistent` drops the log pi(a'|s') term (the t=0 online target of Eq. 31). Returns the loss
    and the residuals (n, B) of Eq. 13."""
    s, a, r, s2, d = batch
    with torch.no_grad():
        logp_data = pi_s.log_prob(a)
        v2 = net.zf(s2).min(0).values
        if z_target != "consistent":
            _, logp2 = pi_s2.sample()
            v2 = logp2 + v2
            if z_target == "code":
                v2 = v2 - alpha * logp2
        y_z = r + gamma * (1.0 - d) * v2
    resid = logp_data + net.zf(s) - y_z
    return resid.pow(2).mean(1).sum(), resid


def actor_loss_fn(net, pi_s, s, a, alpha, omega, lambda_form):
    """Actor (7)-(8): lambda mean(alpha log pi(b|s) - min_i Q_i(s,b)) - mean(log pi(a|s)), b ~ pi(s)
    reparameterised; Q's weights detached (no gradient into Q)."""
    b, logp_b = pi_s.sample()
    q_b = net.qf(torch.cat([s, b], -1), detach=True).min(0).values
    if lambda_form == "code":
        lam = omega / q_b.abs().mean().detach()
    else:
        with torch.no_grad():
            lam = omega / net.qf(torch.cat([s, a], -1)).min(0).values.mean()
    ml = pi_s.log_prob(a).mean()
    return lam * (alpha * logp_b - q_b).mean() - ml, ml, lam


def update(net, opts, batch, args, target_entropy) -> dict:
    """One SAC+ML iteration (Algorithm 1); returns the losses. pi(.|s) and pi(.|s') are computed once
    for the targets; the actor's loss makes its own forward (each loss draws its own actions, as the
    authors' code does). --update-order:
      authors  temperature, critics, Z, actor, each seeing the previous one's step (the default)
      paper    Z after the actor (Algorithm 1), on the stepped policy
      joint    every loss on one parameter snapshot, one backward, every optimiser steps (rlkit's order)"""
    s, a, s2 = batch[0], batch[1], batch[3]
    with torch.no_grad():
        pi_s, pi_s2 = net.actor.dist(s), net.actor.dist(s2)
    if args.update_order == "joint":
        alpha = net.log_alpha.detach().exp()
        alpha_loss = alpha_loss_fn(net, pi_s, target_entropy)
        qf_loss, q = critic_loss_fn(net, batch, pi_s2, alpha, args.gamma)
        z_loss, z_res = z_loss_fn(net, batch, pi_s, pi_s2, alpha, args.gamma, args.z_target)
        actor_loss, ml, lam = actor_loss_fn(net, net.actor.dist(s), s, a, alpha, args.omega, args.lambda_form)
        for opt in opts.values():
            opt.zero_grad()
        (alpha_loss + qf_loss + z_loss + actor_loss).backward()
        for opt in opts.values():
            opt.step()
    else:
        alpha_loss = alpha_loss_fn(net, pi_s, target_entropy)  # temperature (11)
        opts["temperature"].zero_grad()
        alpha_loss.backward()
        opts["temperature"].step()
        alpha = net.log_alpha.detach().exp()

        qf_loss, q = critic_loss_fn(net, batch, pi_s2, alpha, args.gamma)  # critics (9)-(10)
        opts["critic"].zero_grad()
        qf_loss.backward()
        opts["critic"].step()

        if args.update_order == "authors":  # Z (13)-(15) before the actor
            z_loss, z_res = z_loss_fn(net, batch, pi_s, pi_s2, alpha, args.gamma, args.z_target)
            opts["z"].zero_grad()
            z_loss.backward()
            opts["z"].step()

        actor_loss, ml, lam = actor_loss_fn(net, net.actor.dist(s), s, a, alpha, args.omega, args.lambda_form)  # (7)-(8)
        opts["actor"].zero_grad()
        actor_loss.backward()
        opts["actor"].step()

        if args.update_order == "paper":  # Z (13)-(15) after the actor, on the stepped policy
            with torch.no_grad():
                pi_s, pi_s2 = net.actor.dist(s), net.actor.dist(s2)
            z_loss, z_res = z_loss_fn(net, batch, pi_s, pi_s2, alpha, args.gamma, args.z_target)
            opts["z"].zero_grad()
            z_loss.backward()
            opts["z"].step()
    with torch.no_grad():  # Polyak on the Q targets
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    return dict(alpha_loss=alpha_loss.detach(), qf_loss=qf_loss.detach(), q=q.detach(), z_loss=z_loss.detach(),
                z_res=z_res.detach(), actor_loss=actor_loss.detach(), ml=ml.detach(), lam=lam, alpha=alpha)


def diagnostics(out: dict) -> dict:
    """What the last update saw, on its minibatch: lambda of Eq. 8 as used, mean log pi(a_data|s),
    the temperature, and the Z residual of Eq. 13 (mean and mean square over both Z members)."""
    return dict(lam=out["lam"].item(), logp_data=out["ml"].item(), alpha=out["alpha"].item(),
                z_res_mean=out["z_res"].mean().item(), z_res_sq=out["z_res"].pow(2).mean().item())


def main():
    args = cli.cli(Args, description=__doc__)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    ds = datasets.resolve_dataset(args.env, args.level, args.dataset, args.download)
    datasets.check_batch(ds, args.batch_size)
    run = runs.Run.of(args, "sac_ml", args.env, ds.level, args.dataset, ckpts=("offline.pt",), total_steps=args.total_steps,
                   data=ds.identity(), env_id=ds.env_id, later=runs.ALIGN_OUTPUTS)
    obs_dim, act_dim = ds.obs_dim, ds.act_dim

    actor = Actor(obs_dim, act_dim, log_std_min=args.log_std_min).to(device)
    qf = Twin(obs_dim + act_dim, bf16=args.bf16).to(device)
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    zf = Twin(obs_dim, bf16=args.bf16).to(device)  # Z_1, Z_2 (no target network: semi-gradient, Eq. 14)
    log_alpha = torch.tensor([float(np.log(args.init_alpha))], device=device, requires_grad=True)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=True),  # keyed by role, as checkpoints store them
                critic=torch.optim.Adam(qf.parameters(), lr=args.critic_lr, fused=True),
                z=torch.optim.Adam(zf.parameters(), lr=args.z_lr, fused=True),
                temperature=torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True))
    target_entropy = -float(act_dim)  # H_bar = |A| (Table 9), standard SAC target entropy -|A|
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_target, zf=zf, log_alpha=log_alpha)

    rb = replay.ReplayBuffer(obs_dim, act_dim, len(ds), device)
    rb.add_dataset(ds)
    ckpt_path = run.dir / "offline.pt"
    meta = dict(env=ds.env_name or args.env, env_id=ds.env_id, level=ds.level,
                dataset=args.dataset or ds.source, dataset_info=ds.describe(), seed=args.seed,
                script="sac_ml.py", args=vars(args))
    modules = dict(actor=actor, qf=qf, qf_target=qf_target, zf=zf, log_temperature=log_alpha)
    st = run.restore(ckpt_path, "offline", "sac_ml", modules, opts, (obs_dim, act_dim, f"dataset {ds.source}"))
    start = st["step"] if st else 0

    def save(step):
        run.save(ckpt_path, "offline", "sac_ml", meta, modules, opts, actor_config=actor.config, step=step,
                 total_steps=args.total_steps)

    def do_eval(step):
        return run.evaluate(actor, ds.env_id, "offline", step, (ds.ref_min, ds.ref_max),
                            (ds.own_ref_min, ds.own_ref_max), args.total_steps, device)

    if start == 0 and args.eval_every:
        do_eval(0)
    step_fn = torch.compile(update) if args.compile else update
    timer = runs.Timer(device)
    guard = runs.FiniteGuard(args.check_every, ckpt_path, (actor, qf, zf))
    for it in run.steps(start, args.total_steps, save):
        with timer:
            out = step_fn(net, opts, rb.sample(args.batch_size), args, target_entropy)
        done = it + 1
        guard.update(done, out)
        if done % 1000 == 0 or done == args.total_steps:
            run.log_many({"losses/qf_loss": out["qf_loss"].item() / 2, "losses/qf_values": out["q"].mean().item(),
                          "losses/z_loss": out["z_loss"].item() / 2, "losses/actor_loss": out["actor_loss"].item(),
                          "losses/ml_logp": out["ml"].item(), "losses/alpha": out["alpha"].item(),
                          "losses/alpha_loss": out["alpha_loss"].item(), "charts/SPS": run.sps(done)}, done)
        if runs.due(done, args.eval_every, args.total_steps):
            run.log_diagnostics("offline", done, diagnostics(out))
            do_eval(done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save(done)
    guard.check(args.total_steps)
    save(args.total_steps)
    run.finish(script="sac_ml.py", method="SAC+ML", env=meta["env"], level=meta["level"], env_id=ds.env_id,
               dataset=ds.source, seed=args.seed, steps=args.total_steps, updates_per_s=timer.rate(),
               checkpoint=str(ckpt_path), next_step=f"python align.py --ckpt {shlex.quote(str(ckpt_path))}")


if __name__ == "__main__":
    cli.run_main(main)
