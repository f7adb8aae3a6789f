"""Phase 3 of ACA: online fine-tuning (Algorithm 3, A.2, A.3) from align.py's aligned.pt.

Plain SAC on the critic Q^{k,beta}(s,a) = k CLIP_beta(log pi0(a|s)) + R(s,a)       (Eq. 28)
  CLIP_beta(x) = softplus(x - C_beta(s)) + C_beta(s)                                 (Eq. 21)
  C_beta(s)    = min(log pi0(tanh(mu0 - beta sigma0)|s), log pi0(tanh(mu0 + beta sigma0)|s))  (Eq. 22)
  critic: sum_i mean((R_i(s,a) + k CLIP(log pi0(a|s)) - y)^2),                       (Eq. 30)
          y = r + gamma (1-d) (min_i Rbar_i(s',a') + k CLIP(log pi0(a'|s')) - alpha log pi(a'|s'))  (Eq. 31)
  actor:  mean(alpha log pi(a|s) - Q^{k,beta}(s,a)), a ~ pi(s), gradient through log pi0(a|s)  (Eq. 29)
          with grad-norm clip 0.25 (B.3)
  k <- max(k - k0/(K*1000), k_min) after every update (critic interpolation, A.2.2)

One update per environment step; the buffer is prefilled with the top-N dataset episodes.

    python aca_online.py --ckpt runs/hopper-medium__sac_ml__1/aligned.pt

The env, dataset and level come from the checkpoint; flags override. The per-level defaults of
beta, k and the prefill are TABLE_8 below (the authors' configs; --help lists them).

--no-offline-data: no prefill, beta x 1.5 for medium-replay, medium-expert and expert (App. F).

--ablation bc-only | r-init-by-q: the paper's section 6.5 ablations (R initialised from the offline
Q; bc-only also trains R with a plain SAC critic, Eqs. 32-33; r-init-by-q keeps Eqs. 34-35).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Literal, NamedTuple, Optional

from aca_common import checkpoints, cli, datasets, envs, replay, runs

import numpy as np
import torch
import torch.nn as nn
import tyro
import torch.nn.functional as F

@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    # the input
    ckpt: str
    """aligned checkpoint (aligned.pt from align.py)"""
    # the paper's hyper-parameters
    beta: Optional[float] = None
    """beta of CLIP_beta (unset: the level's, x1.5 with --no-offline-data where App. F says)"""
    k0: Optional[float] = None
    """initial k (unset: the level's)"""
    k_decay_k: Optional[float] = None
    """K: k falls by k0/(K*1000) per update (unset: the level's)"""
    k_min: Optional[float] = None
    """floor of k (unset: the level's)"""
    top_n: Optional[int] = None
    """dataset episodes (highest return) prefilled into the buffer (unset: the level's)"""
    no_offline_data: tyro.conf.FlagCreatePairsOff[bool] = False
    """start with an empty buffer (section 6.4)"""
    rho: float = 1.0
    """ensemble reduction rho*min + (1-rho)*max (1 = plain min, the default; Table 7 lists 0.75)"""
    actor_grad_clip: float = 0.25
    """max grad norm of the actor update (Table 7)"""
    ablation: Literal["none", "bc-only", "r-init-by-q"] = "none"
    """section 6.5: none (ACA), bc-only (Eqs. 32-33), r-init-by-q (Eqs. 34-35)"""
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
    """R learning rate"""
    alpha_lr: float = 3e-4
    """temperature learning rate"""
    # the data and the protocol
    env: Optional[str] = None
    """override the checkpoint's env"""
    level: Optional[str] = None
    """override the checkpoint's level (and so the per-level defaults)"""
    dataset: Optional[str] = None
    """override the dataset whose top-N episodes prefill the buffer"""
    seed: int = 1
    """random seed"""
    total_steps: int = 100_000
    """environment steps (one update each)"""
    eval_every: int = 1000
    """evaluate every N steps (0 = only at the end)"""
    eval_episodes: int = 10
    """evaluation episodes"""
    # run flags (--help lists them under run options)
    ckpt_every: int = 10_000
    """steps between resumable checkpoints, replay buffer included (0 = only at the end)"""
    check_every: int = 1000
    """updates between non-finite checks of the losses and parameters (1 = every update)"""
    run_dir: Optional[str] = None
    """run directory (unset: runs/<env>-<level>__aca_online__<seed>)"""
    bf16: bool = False
    """run the twin critics' hidden layers in bf16 (output layers, losses and log-probs stay fp32; see benchmarks/RESULTS.md)"""
    compile: bool = False
    """run the update under torch.compile (each loss its own graph): same losses; on a CPU faster for CQL only (docs/speed.md)"""
    force_bf16: bool = False
    """run --bf16 even where bf16 is not native (an AVX2-only CPU, where it is about 12x slower than fp32)"""


class LevelSettings(NamedTuple):
    """ACA's settings for a dataset level; each has a flag that overrides it."""

    beta: float  # CLIP_beta's scale (Eq. 21): the soft floor under log pi0
    k0: float  # k at the first online update (Eq. 28)
    K: float  # k's decay (A.2.2): k falls by k0 / (K * 1000) per update
    k_min: float  # k's floor
    top_n: int  # the dataset episodes of highest return prefilled into the online buffer (Algorithm 3)


TABLE_8 = {  # the paper's Table 8, as the authors' configs set it (align.py keeps its own copy of the beta column)
    "random": LevelSettings(beta=7.0, k0=1.0, K=10.0, k_min=0.0, top_n=0),
    "medium": LevelSettings(beta=7.0, k0=1.0, K=40.0, k_min=0.5, top_n=0),
    "medium-replay": LevelSettings(beta=7.0, k0=1.0, K=40.0, k_min=0.5, top_n=50),
    "medium-expert": LevelSettings(beta=15.0, k0=1.0, K=100.0, k_min=1.0, top_n=50),
    "expert": LevelSettings(beta=15.0, k0=1.0, K=100.0, k_min=1.0, top_n=50),
}


TABLE_8_TEXT = "; ".join(f"{level} beta {c.beta:g}, (k0, K, k_min) ({c.k0:g}, {c.K:g}, {c.k_min:g}), top-{c.top_n}"
                         for level, c in TABLE_8.items()) + "."


def level_settings(level: str, args: Args) -> tuple[LevelSettings, list[str]]:
    """Table 8's row for `level`, with App. F's change under --no-offline-data (no prefill, beta x 1.5
    on the three levels with good data) and then each flag that is set; also the settings that
    differ from the row (the run's variant label)."""
    row = TABLE_8[level]
    if args.no_offline_data:
        if args.top_n:
            raise cli.UserError("--top-n > 0 contradicts --no-offline-data; drop one of them")
        good = level in ("medium-replay", "medium-expert", "expert")
        row = row._replace(top_n=0, beta=row.beta * 1.5 if good else row.beta)
    flags = dict(beta=args.beta, k0=args.k0, K=args.k_decay_k, k_min=args.k_min, top_n=args.top_n)
    out = row._replace(**{k: v for k, v in flags.items() if v is not None})
    if out.K <= 0 or out.k_min > out.k0:  # A.2.2: k falls from k0 to k_min
        raise cli.UserError(f"the k schedule k0 {out.k0:g} -> k_min {out.k_min:g} over K {out.K:g} cannot run: k falls "
                          "from k0 to k_min (k_min <= k0) at k0/(K*1000) per update (K > 0); fix --k0, --k-min or --k-decay-k")
    changed = [f"{k}={v:g}" for k, v, d in zip(out._fields, out, row) if v != d]
    return out, changed


def top_episodes(ds, n: int) -> np.ndarray:
    """Algorithm 3's prefill: the row indices of the dataset's n episodes of highest return (on a
    tie, the earlier episode first), in that order."""
    if n <= 0:
        return np.zeros(0, dtype=np.int64)
    bounds = ds.episode_bounds()
    order = np.argsort(-ds.episode_returns(), kind="stable")[:n]
    return np.concatenate([np.arange(*bounds[i]) for i in order])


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

    def sample(self, noise: Optional[torch.Tensor] = None, with_u: bool = False):
        """Reparameterised a = tanh(mu + sigma eps) and log pi(a|s) from the raw u (`with_u`: u too)."""
        u = self.mu + self.log_std.exp() * (torch.randn_like(self.mu) if noise is None else noise)
        a, logp = torch.tanh(u), squashed_log_prob(self.mu, self.log_std, u)
        return (a, logp, u) if with_u else (a, logp)

    def log_prob_u(self, u: torch.Tensor) -> torch.Tensor:
        """log pi(tanh(u)|s) from the pre-tanh u (exact and differentiable in u)."""
        return squashed_log_prob(self.mu, self.log_std, u)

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


def c_beta(pi0, beta: float) -> torch.Tensor:
    """Eq. 22, no grad: the full log-density of pi0(.|s) at the raw pre-tanh vectors mu0 -/+ beta sigma0."""
    with torch.no_grad():
        mu, sd = pi0.mu, pi0.log_std.exp()
        return torch.minimum(pi0.log_prob_u(mu - beta * sd), pi0.log_prob_u(mu + beta * sd))


def clip_beta(logp0: torch.Tensor, cb: torch.Tensor) -> torch.Tensor:
    """Eq. 21: CLIP_beta(x) = softplus(x - C_beta(s)) + C_beta(s) (a soft floor at C_beta)."""
    return F.softplus(logp0 - cb) + cb


def k_schedule(k: float, k0: float, K: float, k_min: float) -> float:
    """One step of critic interpolation (A.2.2): k <- max(k - k0 / (K * 1000), k_min)."""
    return max(k - k0 / (K * 1000.0), k_min)


def reduce(q: torch.Tensor, rho: float) -> torch.Tensor:
    """Ensemble reduction over the twin axis: plain min (rho = 1), else rho min + (1 - rho) max."""
    return q.min(0).values if rho == 1.0 else rho * q.min(0).values + (1 - rho) * q.max(0).values


def update(net, opts, batch, k, beta: float, args, target_entropy: float) -> dict:
    """One online ACA update (Algorithm 3): temperature (11), critic (30)-(31), actor (29), Polyak.
    --ablation bc-only trains R with the plain SAC critic (32)-(33) instead. pi(.|s'), pi0(.|s) and
    pi(.|s) for the targets are each computed once; the actor's loss makes its own forward.
    `k`: a float or a 0-dim tensor (a compiled update takes it as a tensor)."""
    s, a, r, s2, d = batch
    with torch.no_grad():  # pi0 is frozen; pi(.|s) and pi(.|s') are only targets here
        pi_s, pi_s2, pi0_s = net.actor.dist(s), net.actor.dist(s2), net.actor0.dist(s)
        cb_s = c_beta(pi0_s, beta)
        _, logp_t = pi_s.sample()
    alpha_loss = -(net.log_alpha * (logp_t + target_entropy)).mean()  # temperature (11)
    opts["temperature"].zero_grad()
    alpha_loss.backward()
    opts["temperature"].step()
    alpha = net.log_alpha.detach().exp()

    aca_critic = args.ablation != "bc-only"
    # critic (30)-(31): y = r + gamma (1-d) (min Rbar(s',a') + k CLIP(log pi0(a'|s')) - alpha log pi(a'|s'))
    with torch.no_grad():
        a2, logp2, u2 = pi_s2.sample(with_u=True)
        v2 = reduce(net.rf_target(torch.cat([s2, a2], -1)), args.rho) - alpha * logp2
        if aca_critic:
            pi0_s2 = net.actor0.dist(s2)
            v2 = v2 + k * clip_beta(pi0_s2.log_prob_u(u2), c_beta(pi0_s2, beta))
        y = r + args.gamma * (1.0 - d) * v2
        prior = k * clip_beta(pi0_s.log_prob(a), cb_s) if aca_critic else torch.zeros_like(r)
    q = net.rf(torch.cat([s, a], -1)) + prior  # Q^{k,beta}_i(s,a), Eq. 28
    qf_loss = (q - y).pow(2).mean(1).sum()
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()

    # actor (29): the gradient flows through log pi0(a|s) via a; R's weights detached
    pa, logp, u = net.actor.dist(s).sample(with_u=True)
    q_pi = k * clip_beta(pi0_s.log_prob_u(u), cb_s) + reduce(net.rf(torch.cat([s, pa], -1), detach=True), args.rho)
    actor_loss = (alpha * logp - q_pi).mean()
    opts["actor"].zero_grad()
    actor_loss.backward()
    grad_norm = nn.utils.clip_grad_norm_(net.actor.parameters(), args.actor_grad_clip)  # B.3
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.rf_target.parameters(), net.rf.parameters()):
            t.lerp_(p, args.tau)
    return dict(alpha_loss=alpha_loss.detach(), qf_loss=qf_loss.detach(), q=q.detach(), y=y, actor_loss=actor_loss.detach(),
                alpha=alpha, grad_norm=grad_norm, c_beta=cb_s)


def diagnostics(net, batch, out: dict, k: float, beta: float, args, diag_states, gen) -> dict:
    """At an evaluation, on the last update's minibatch (what locates a drop or a stall):
      td_mean, td_std   the critic's TD error Q^{k,beta}_i(s,a) - y over both critics (Eqs. 30-31)
      k, alpha          the interpolation weight and the temperature
      barrier_frac      share of policy actions a ~ pi(s) with log pi0(a|s) < C_beta(s) (the clip active)
      grad_r_norm       mean norm of the action-gradient of R at policy actions
      grad_prior_norm   mean norm of the action-gradient of k CLIP_beta(log pi0) at policy actions
      drift             E ||(mu - mu0) / sigma0||^2 on a fixed sample of dataset states (pre-tanh)
    Gradients are taken w.r.t. the pre-tanh action u (a = tanh u), the variable the actor's
    reparameterised gradient moves; the tanh Jacobian multiplies both terms alike. The policy
    actions use `gen`, so the training's random stream is untouched."""
    s = batch[0]
    td = (out["q"] - out["y"]).detach()
    with torch.no_grad():
        pi, pi0 = net.actor.dist(s), net.actor0.dist(s)
        u = pi.mu + pi.log_std.exp() * torch.randn(pi.mu.shape, generator=gen, device=gen.device)
        cb = c_beta(pi0, beta)
        barrier = (pi0.log_prob_u(u) < cb).float().mean()
    u = u.requires_grad_(True)
    g_r = torch.autograd.grad(reduce(net.rf(torch.cat([s, torch.tanh(u)], -1), detach=True), args.rho).sum(), u)[0]
    u0 = u.detach().requires_grad_(True)
    g_p = torch.autograd.grad((k * clip_beta(pi0.log_prob_u(u0), cb)).sum(), u0)[0]
    diag = dict(td_mean=td.mean().item(), td_std=td.std().item(), k=float(k), alpha=out["alpha"].item(),
                barrier_frac=barrier.item(), grad_r_norm=g_r.norm(dim=-1).mean().item(),
                grad_prior_norm=g_p.norm(dim=-1).mean().item())
    if diag_states is not None:
        diag["drift"] = replay.policy_drift(net.actor, net.actor0, diag_states)
    return diag


def main():
    args = cli.cli(Args, description=__doc__ + "\nPer-level defaults: " + TABLE_8_TEXT)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    blob, meta, env_name, level, info, env_id, r_init, script = load_aligned(args)
    (beta, k0, K, k_min, top_n), changed = level_settings(level, args)
    env, obs_dim, act_dim = make_env(blob, args, env_id)
    ds, prefill = prefill_rows(args, blob, top_n)  # Algorithm 3: the top-N dataset episodes
    run = runs.Run.of(args, script, env_name, level, ckpts=("online.pt",), inputs=(args.ckpt,), total_steps=args.total_steps,
                      data=ds.identity() if ds is not None else datasets.trained_data(meta), env_id=env_id)
    note_stale_offline(run, args, blob)
    net, opts = networks(blob, r_init, args, obs_dim + act_dim, device, carry=not run.resuming)
    target_entropy = -float(act_dim)
    rb = replay.ReplayBuffer(obs_dim, act_dim, args.buffer_size, device)
    if ds is not None:
        rb.add_dataset(ds, prefill)
    ckpt_path = run.dir / "online.pt"
    modules = dict(actor=net.actor, rf=net.rf, rf_target=net.rf_target, log_temperature=net.log_alpha, buffer=rb)
    st = run.restore(ckpt_path, "online", script, modules, opts, (obs_dim, act_dim, env_id))
    k, step0, n_updates = (st["k"], st["step"], st["updates"]) if st else (k0, 0, 0)
    settings = dict(beta=beta, k0=k0, K=K, k_min=k_min, top_n=top_n, prefilled=len(prefill))
    announce(env_id, settings, step0, rb.size)
    meta.update(env=env_name, level=level, env_id=env_id, seed=args.seed, script="aca_online.py",
                aligned_ckpt=str(args.ckpt), settings=settings, ablation=args.ablation)

    def save(step):
        run.save(ckpt_path, "online", script, meta, modules, opts, actor_config=net.actor.config, actor0=blob["actor0"],
                 k=k, step=step, updates=n_updates, offline_evals=blob.get("offline_evals", []))

    def do_eval(step):
        own_refs = tuple((meta.get("dataset_info") or {}).get(k) for k in ("own_ref_min", "own_ref_max"))  # if any
        run.evaluate(net.actor, env_id, "online", step, (info.ref_min, info.ref_max), own_refs, args.total_steps, device)
        run.log("charts/k", k, step)
    diag_states = blob["diag_states"].to(device) if "diag_states" in blob else (  # dataset states, fixed by align.py
        replay.diagnostic_states(ds, device) if ds is not None else None)
    batch, out = None, None
    if step0 == 0:
        do_eval(0)
    episodes = runs.Episodes(env, run, seed=args.seed + step0)
    step_fn = torch.compile(update) if args.compile else update
    k_dev = torch.zeros((), device=device)  # k as a device tensor: the compiled update reads it without recompiling
    timer = runs.Timer(device)
    guard = runs.FiniteGuard(args.check_every, ckpt_path, (net.actor, net.rf))
    for step in run.steps(step0, args.total_steps, save):
        obs = episodes.obs
        action = net.actor.act(episodes.obs_tensor(device), deterministic=False)[0].cpu().numpy()  # the step's one sync
        next_obs, reward, terminated, truncated = episodes.step(action, step)
        rb.add(obs, action, reward, next_obs, terminated)  # a time-limit truncation is not a terminal: bootstrap through it
        if rb.size > args.batch_size:
            with timer:
                batch = rb.sample(args.batch_size)
                out = step_fn(net, opts, batch, k_dev.fill_(k), beta, args, target_entropy)
                k = k_schedule(k, k0, K, k_min)
                n_updates += 1
            guard.update(n_updates, out)
            if n_updates % 1000 == 0 or n_updates <= 10:
                log_losses(run, out, k, step + 1)
        done = step + 1
        if runs.due(done, args.eval_every, args.total_steps):
            if out is not None:  # policy actions from a generator of their own, seeded by the step
                gen = torch.Generator(device=device).manual_seed(args.seed * 1_000_003 + done)
                run.log_diagnostics("online", done, diagnostics(net, batch, out, k, beta, args, diag_states, gen))
            do_eval(done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save(done)
    guard.check(n_updates)
    save(args.total_steps)
    run.finish(script="aca_online.py", method=method_label(args, blob, meta, changed), env=env_name, level=level,
               env_id=env_id, dataset=meta.get("dataset"), seed=args.seed, steps=args.total_steps, settings=settings,
               offline_normalized_score=offline_score(blob), offline_run_dir=meta.get("offline_run_dir"),
               updates_per_s=timer.rate(), checkpoint=str(ckpt_path))



def make_env(blob, args, env_id: str):
    """The online env, its dimensions checked against the checkpoint's."""
    env = envs.make_env(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    checkpoints.check_ckpt_env(blob, args.ckpt, env_id, obs_dim, act_dim)
    return env, obs_dim, act_dim


def networks(blob, r_init: str, args, in_dim: int, device, carry: bool):
    """Algorithm 3's start from aligned.pt: pi from pi0, pi0 frozen, R (R == Z, or the offline Q
    under --ablation) and its target, alpha = 1; their Adam optimisers, keyed by role as checkpoints
    store them (`carry`: with the offline states aligned.pt carries, if any)."""
    actor = Actor.from_state(blob["actor_config"], blob["actor"], device)
    actor0 = Actor.from_state(blob["actor_config"], blob["actor0"], device).requires_grad_(False)  # theta_0
    rf = Twin(in_dim, bf16=args.bf16).to(device)
    rf.load_state_dict(blob[r_init])
    rf_target = copy.deepcopy(rf).requires_grad_(False)
    log_alpha = torch.zeros(1, device=device, requires_grad=True)  # alpha reset to 1
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=True),
                critic=torch.optim.Adam(rf.parameters(), lr=args.critic_lr, fused=True),
                temperature=torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True))
    if carry:  # the offline states travel only with align.py --carry-optimizers (the authors' code)
        checkpoints.say_carried(checkpoints.carry_optimizers(opts, blob.get("optimizers", {})), "align.py --carry-optimizers")
    return SimpleNamespace(actor=actor, actor0=actor0, rf=rf, rf_target=rf_target, log_alpha=log_alpha), opts


def load_aligned(args):
    """aligned.pt, validated; the env and level (flags override the checkpoint's), which checkpoint
    entry R starts from (R_i == Z_i, Algorithm 2, or the offline Q_i under --ablation) and the run's name."""
    blob = checkpoints.load_checkpoint(args.ckpt, phases=("aligned",),
                                       instead="run align.py --ckpt <offline.pt> first and pass the aligned.pt it writes")
    meta = dict(blob["meta"])
    env_name, level = args.env or meta["env"], args.level or meta["level"]
    info = envs.check_env_level(env_name, level)  # the level picks beta, k and the prefill
    env_id = meta.get("env_id", info.env_id) if args.env is None else info.env_id
    r_init = "rf" if args.ablation == "none" else "qf_offline"
    if r_init not in blob:
        why = (f"{args.ckpt} lacks R (rf), which align.py writes; align its offline checkpoint again with align.py"
               if r_init == "rf" else f"--ablation {args.ablation} needs the offline Q, which {args.ckpt} does not keep; "
               "align a checkpoint that has one (sac_ml.py or baselines/cql.py)")
        raise cli.UserError(why)
    script = "aca_online" if args.ablation == "none" else f"aca_{args.ablation.replace('-', '_')}"
    return blob, meta, env_name, level, info, env_id, r_init, script


def prefill_rows(args, blob, top_n: int):
    """The dataset (only where a prefill needs it) and the rows of its top-N episodes."""
    ds = datasets.checkpoint_dataset(blob, args.ckpt, args.env, args.level, args.dataset) if top_n > 0 else None
    prefill = top_episodes(ds, top_n) if ds is not None else []
    if len(prefill) > args.buffer_size:
        raise cli.UserError(f"the top-{top_n} episodes hold {len(prefill):,} transitions, more than --buffer-size "
                            f"{args.buffer_size:,}: the prefill would be cut; raise --buffer-size or lower --top-n")
    return ds, prefill


def log_losses(run, out: dict, k: float, step: int) -> None:
    run.log_many({"losses/qf_loss": out["qf_loss"].item() / 2, "losses/qf_values": out["q"].mean().item(),
                  "losses/actor_loss": out["actor_loss"].item(), "losses/alpha": out["alpha"].item(),
                  "losses/alpha_loss": out["alpha_loss"].item(), "losses/actor_grad_norm": out["grad_norm"].item(),
                  "losses/C_beta": out["c_beta"].mean().item(), "charts/k": k, "charts/SPS": run.sps(step)}, step)


def note_stale_offline(run, args, blob) -> None:
    """The aligned checkpoint holds all it needs; if its offline.pt changed since, the run says so."""
    stale = checkpoints.source_changed(args.ckpt, blob)
    if stale:
        print(f"note: {stale}", flush=True)
        run.note(offline_changed_since_alignment=stale)


def announce(env_id: str, settings: dict, step0: int, buffer_size: int) -> None:
    k0, K, k_min = settings["k0"], settings["K"], settings["k_min"]
    k_updates = (k0 - k_min) * K * 1000.0 / k0 if k0 > k_min else 0.0  # k falls k0/(K*1000) per update
    k_text = f"k {k0:g} -> {k_min:g} over {k_updates / 1000:g}k updates" if k_updates else f"k held at {k0:g}"
    print(f"ACA online on {env_id}: beta {settings['beta']}, {k_text}, top-{settings['top_n']} episodes prefilled "
          f"({settings['prefilled']} transitions)"
          + (f"; resumed at step {step0}, the buffer holds {buffer_size}" if step0 else ""), flush=True)


def offline_score(blob):
    """The offline run's last normalised score, as aligned.pt carries it."""
    evals = blob.get("offline_evals", [])
    return evals[-1]["normalized_score"] if evals else None


def method_label(args, blob, meta, changed: list) -> str:
    """The method as the report names it; a run off the paper's defaults carries its variants (Table 8's
    settings, then the other hyper-parameters, that differ)."""
    method = ("CQL->" if meta.get("offline_algo") == "cql" else "SAC->") + {
        "none": "ACA", "bc-only": "ACA (BC only)", "r-init-by-q": "ACA (R init by Q)"}[args.ablation]
    variants = checkpoints.aligned_variants(blob) + changed + cli.changed_flags(args, (
        "rho", "actor_lr", "critic_lr", "alpha_lr", "actor_grad_clip", "batch_size", "gamma", "tau"))
    return method + (f" [{', '.join(variants)}]" if variants else "")


if __name__ == "__main__":
    cli.run_main(main)
