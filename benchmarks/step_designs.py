"""The two designs of an update's optimiser steps, timed beside the plain reference, eager and under
`torch.compile`: the measurement behind the scripts' design (docs/speed.md).

    python benchmarks/step_designs.py                       # SAC+ML, ACA online, CQL and CQL->BR, a table
    python benchmarks/step_designs.py --which cql --updates 40 --warmup 10 --repeats 3

textbook    the scripts' own `update`: `opt.zero_grad(); loss.backward(); opt.step()` per loss, as
            CleanRL writes it; eager, and under `torch.compile` (torch 2.13 breaks the graph at
            every `zero_grad` and `backward`, so each loss compiles as its own graph)
functional  the design the scripts had before, kept here for this comparison: every step is
            `opts.step(loss_fn, role)`, which under `--compile` takes its gradients by `torch.func`
            and steps Adam by its formula on Adam's own state, so that
            `torch.compile(fullgraph=True)` captures the whole update in one graph
plain       the plain reference of `benchmarks/throughput.py` (the denominator of every ratio)

All run in one process on identical batches, in alternating rounds (the best round counts), so
the ratios share the machine's load. The rule: keep the functional design only if its compiled
update is at least 1.25x the textbook design's best (eager or compiled).
"""

from __future__ import annotations

import copy
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Literal, Optional

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "baselines"), str(ROOT / "benchmarks")]
from aca_common import cli  # noqa: E402
import aca_online  # noqa: E402
import balanced_replay as br  # noqa: E402
import cql  # noqa: E402
import sac_ml  # noqa: E402
import throughput as T  # noqa: E402

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402


@dataclass
class Args:
    which: Literal["all", "sac_ml", "aca_online", "cql", "br"] = "all"
    """which update to time"""
    updates: int = 200
    """timed updates per implementation and round"""
    warmup: int = 20
    """untimed updates first (the compilations fall here)"""
    repeats: int = 3
    """alternating timing rounds (the best round counts)"""
    threads: int = 1
    """torch CPU threads"""
    json: bool = False
    """print one JSON line instead of a table"""


# ---- the functional design: the networks as one module, optimisers by role with one `step` ------
class Nets(nn.Module):
    """An update's networks and learned scalars by name (`net.qf`, `net.log_alpha`): modules are
    submodules, tensors are buffers (they keep their identity, so the optimisers still own them).
    `net(fn)` runs `fn()`: `functional_call(net, params, (fn,))` runs a loss with its parameters
    replaced by differentiable ones."""

    def __init__(self, **members):
        super().__init__()
        for name, m in members.items():
            if isinstance(m, nn.Module):
                self.add_module(name, m)
            else:
                self.register_buffer(name, m, persistent=False)

    def forward(self, fn: Callable):
        return fn()


def _as_tuple(out):
    return out if isinstance(out, tuple) else (out,)


class Optimisers(dict):
    """torch.optim optimisers keyed by role (as checkpoints store them), with `step`."""

    functional: Optional[Nets] = None

    def step(self, loss_fn: Callable, *roles: str, clip_grad_norm: Optional[float] = None):
        """One optimiser step on `loss_fn()`'s first output for the optimisers of `roles`; returns
        `loss_fn()`'s outputs (a tuple if it returned one), and with `clip_grad_norm` also the
        gradient norm before clipping (nn.utils.clip_grad_norm_'s)."""
        if self.functional is None:
            out = loss_fn()
            for k in roles:
                self[k].zero_grad(set_to_none=True)
            _as_tuple(out)[0].backward()
            norm = None
            if clip_grad_norm is not None:
                params = [p for k in roles for g in self[k].param_groups for p in g["params"]]
                norm = nn.utils.clip_grad_norm_(params, clip_grad_norm)
            for k in roles:
                self[k].step()
            return (out, norm) if clip_grad_norm is not None else out
        return self._functional_step(loss_fn, roles, clip_grad_norm)

    # ---- the compiled path ------------------------------------------------------------------
    def use_functional(self, net: Nets) -> None:
        """Take gradients by torch.func over `net` and step Adam as tensor arithmetic (what a
        fullgraph compile can capture). Every optimiser must be a torch.optim.Adam without amsgrad
        (weight decay: Adam's own L2 form); its state is created as Adam's first step would."""
        members = list(net.named_parameters(remove_duplicate=False)) + list(net.named_buffers(remove_duplicate=False))
        names = {id(t): n for n, t in members}
        self._member_tensors = {n: t for n, t in members if t is not None}
        self._names, self._view = {}, None
        for role, opt in self.items():
            if not isinstance(opt, torch.optim.Adam):
                raise ValueError(f"--compile steps only torch.optim.Adam; the {role} optimiser is {type(opt).__name__}")
            for group in opt.param_groups:
                if group["amsgrad"] or group["maximize"] or group.get("decoupled_weight_decay"):
                    raise ValueError(f"--compile: the {role} optimiser uses an Adam option it does not implement")
                for p in group["params"]:
                    if id(p) not in names:
                        raise ValueError(f"--compile: a {role} parameter is not a member of the update's networks")
                    st = opt.state[p]
                    if not st:  # Adam's lazy state, made now so that the graph sees fixed tensors
                        st["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                        st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                        st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    elif st["step"].device != p.device:  # a CPU step counter (non-fused Adam) moves to its tensor
                        st["step"] = st["step"].to(p.device)
            self._names[role] = {id(p): names[id(p)] for g in opt.param_groups for p in g["params"]}
        self.functional = net

    def _functional_step(self, loss_fn, roles, clip_grad_norm):
        """Gradients of `loss_fn` by torch.func, then Adam in place. Every tensor a step may write
        (all parameters, buffers and Adam moments) goes into the transform as an input, so that a
        step nested inside a loss (CQL's Lagrange step inside the critic's) writes through to them:
        torch.func refuses in-place writes to tensors a transformed function only captures."""
        tensors = self._view if self._view is not None else self._all_tensors()
        diff = {n: tensors[n] for k in roles for n in self._names[k].values()}
        rest = {n: t for n, t in tensors.items() if n not in diff}

        def loss_of(diff, rest):
            view, outer = {**rest, **diff}, self._view
            self._view = view
            try:
                out = torch.func.functional_call(self.functional, {n: view[n] for n in self._member_tensors}, (loss_fn,),
                                                 strict=False)
            finally:
                self._view = outer
            return _as_tuple(out)[0].reshape(()), out  # a one-element loss, as backward() takes it

        with torch.no_grad():  # grad_and_value differentiates inside; nothing outside needs a graph
            grads, (_, out) = torch.func.grad_and_value(loss_of, argnums=0, has_aux=True)(diff, rest)
        norm = None
        if clip_grad_norm is not None:  # nn.utils.clip_grad_norm_: scale by min(1, max / (norm + 1e-6))
            norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads.values()]))
            coef = (clip_grad_norm / (norm + 1e-6)).clamp(max=1.0)
            grads = {n: g * coef for n, g in grads.items()}
        with torch.no_grad():
            for k in roles:
                for group in self[k].param_groups:
                    lr, (b1, b2), eps, wd = group["lr"], group["betas"], group["eps"], group["weight_decay"]
                    for p in group["params"]:
                        n = self._names[k][id(p)]
                        adam_step(tensors[n], grads[n], {m: tensors[f"{n}/{m}"] for m in ADAM_STATE}, lr, b1, b2, eps, wd)
        return (out, norm) if clip_grad_norm is not None else out

    def _all_tensors(self) -> dict:
        """name -> tensor: the networks' parameters and buffers, and `<param>/<moment>` for Adam's state."""
        out = dict(self._member_tensors)
        for role, opt in self.items():
            for g in opt.param_groups:
                for p in g["params"]:
                    out.update({f"{self._names[role][id(p)]}/{m}": opt.state[p][m] for m in ADAM_STATE})
        return out


ADAM_STATE = ("step", "exp_avg", "exp_avg_sq")


def adam_step(p, g, st, lr, b1, b2, eps, weight_decay=0.0) -> None:
    """torch.optim.Adam's update (weight decay as Adam's L2 term g + wd p, no amsgrad) on its state
    tensors, in ops a gradient transform can write through (no lerp_ or addcmul_: their fused forms cannot)."""
    if weight_decay:
        g = g + weight_decay * p
    st["step"].add_(1)
    st["exp_avg"].mul_(b1).add_(g, alpha=1 - b1)
    st["exp_avg_sq"].mul_(b2).add_(g * g, alpha=1 - b2)
    bias1, bias2 = 1 - b1 ** st["step"], 1 - b2 ** st["step"]
    denom = (st["exp_avg_sq"].sqrt() / bias2.sqrt()).add_(eps)
    p.sub_(lr / bias1 * st["exp_avg"] / denom)


def sac_ml_functional_update(net, opts, batch, args, target_entropy) -> dict:
    """One SAC+ML iteration (Algorithm 1) in the authors' order: temperature, critics, Z, actor,
    each seeing the previous one's step; returns the losses. Each `opts.step(loss, role)` is one
    optimiser step of that loss. pi(.|s) and pi(.|s') are computed once for the targets; the actor's
    loss makes its own forward inside its step (each loss draws its own actions, as the authors'
    code does)."""
    s, a = batch[0], batch[1]
    with torch.no_grad():
        pi_s, pi_s2 = net.actor.dist(s), net.actor.dist(batch[3])
    a_loss = opts.step(lambda: sac_ml.alpha_loss_fn(net, pi_s, target_entropy), "temperature")  # temperature (11)
    alpha = net.log_alpha.detach().exp()
    q_loss, q = opts.step(lambda: sac_ml.critic_loss_fn(net, batch, pi_s2, alpha, args.gamma), "critic")  # critics (9)-(10)
    z_loss, z_res = opts.step(lambda: sac_ml.z_loss_fn(net, batch, pi_s, pi_s2, alpha, args.gamma, args.z_target), "z")  # Z (13)-(15)
    pi_loss, ml, lam = opts.step(lambda: sac_ml.actor_loss_fn(net, net.actor.dist(s), s, a, alpha, args.omega,
                                                       args.lambda_form), "actor")  # actor (7)-(8)
    with torch.no_grad():  # Polyak on the Q targets
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    return dict(alpha_loss=a_loss, qf_loss=q_loss, q=q, z_loss=z_loss, z_res=z_res, actor_loss=pi_loss, ml=ml,
                lam=lam, alpha=alpha)



def aca_functional_update(net, opts, batch, k, beta: float, args, target_entropy: float) -> dict:
    """One online ACA update (Algorithm 3): temperature (11), critic (30)-(31), actor (29), Polyak.
    --ablation bc-only trains R with the plain SAC critic (32)-(33) instead. pi(.|s'), pi0(.|s) and
    pi(.|s) for the targets are each computed once; the actor's loss makes its own forward inside its
    step. `k`: a float or a 0-dim tensor (a compiled update takes it as a tensor)."""
    s, a, r, s2, d = batch
    with torch.no_grad():  # pi0 is frozen; pi(.|s) and pi(.|s') are only targets here
        pi_s, pi_s2, pi0_s = net.actor.dist(s), net.actor.dist(s2), net.actor0.dist(s)
        cb_s = aca_online.c_beta(pi0_s, beta)

    def alpha_loss_fn():  # temperature (11)
        with torch.no_grad():
            _, logp_t = pi_s.sample()
        return -(net.log_alpha * (logp_t + target_entropy)).mean()
    alpha_loss = opts.step(alpha_loss_fn, "temperature")
    alpha = net.log_alpha.detach().exp()
    aca_critic = args.ablation != "bc-only"
    # critic (30)-(31): y = r + gamma (1-d) (min Rbar(s',a') + k CLIP(log pi0(a'|s')) - alpha log pi(a'|s'))
    with torch.no_grad():
        a2, logp2, u2 = pi_s2.sample(with_u=True)
        v2 = aca_online.reduce(net.rf_target(torch.cat([s2, a2], -1)), args.rho) - alpha * logp2
        if aca_critic:
            pi0_s2 = net.actor0.dist(s2)
            v2 = v2 + k * aca_online.clip_beta(pi0_s2.log_prob_u(u2), aca_online.c_beta(pi0_s2, beta))
        y = r + args.gamma * (1.0 - d) * v2
        prior = k * aca_online.clip_beta(pi0_s.log_prob(a), cb_s) if aca_critic else torch.zeros_like(r)

    def critic_loss_fn():
        q = net.rf(torch.cat([s, a], -1)) + prior  # Q^{k,beta}_i(s,a), Eq. 28
        return (q - y).pow(2).mean(1).sum(), q
    q_loss, q = opts.step(critic_loss_fn, "critic")

    def actor_loss_fn():  # actor (29): the gradient flows through log pi0(a|s) via a; R's weights detached
        pa, logp, u = net.actor.dist(s).sample(with_u=True)
        q_pi = k * aca_online.clip_beta(pi0_s.log_prob_u(u), cb_s) + aca_online.reduce(net.rf(torch.cat([s, pa], -1), detach=True), args.rho)
        return (alpha * logp - q_pi).mean()
    actor_loss, grad_norm = opts.step(actor_loss_fn, "actor", clip_grad_norm=args.actor_grad_clip)
    with torch.no_grad():
        for t, p in zip(net.rf_target.parameters(), net.rf.parameters()):
            t.lerp_(p, args.tau)
    return dict(alpha_loss=alpha_loss, qf_loss=q_loss, q=q, y=y, actor_loss=actor_loss, alpha=alpha,
                grad_norm=grad_norm, c_beta=cb_s)



def cql_functional_update(net, opts, batch, args) -> dict:
    """One CQL iteration in d3rlpy 1.1's order: temperature, Lagrange multiplier, critic, actor, Polyak.
    Each `opts.step(loss, role)` is one optimiser step of that loss. pi(.|s) and pi(.|s') are
    computed once for the samples; the actor's loss makes its own forward."""
    s, a, r, s2, d = batch
    qf = net.qf
    target_entropy = -float(a.shape[-1])  # -|A|, as every SAC temperature here
    with torch.no_grad():
        pi_s, pi_s2 = net.actor.dist(s), net.actor.dist(s2)

    def temp_loss_fn():  # SAC temperature (11): -log_temp * (log pi(a~|s) + target_entropy)
        with torch.no_grad():
            _, logp_t = pi_s.sample()
        return -(net.log_temp * (logp_t + target_entropy)).mean()
    temp_loss = opts.step(temp_loss_fn, "temperature")
    temp = net.log_temp.detach().exp()
    # critic: TD to the deterministic next action, no entropy term, plus the CQL penalty
    with torch.no_grad():
        a2 = torch.tanh(pi_s2.mu)
        y = r + args.gamma * (1.0 - d) * net.qf_target(torch.cat([s2, a2], -1)).min(0).values

    def critic_loss_fn():
        penalty, q_data = cql.cql_penalty(qf, pi_s, pi_s2, s, a, args.n_action_samples, a.shape[-1], args.bf16)
        td = (q_data - y).pow(2).mean(1).sum()
        # Lagrange multiplier, between the critic's forward and its step as in d3rlpy: maximise
        # lagrange (w penalty - threshold). d3rlpy recomputes the penalty with fresh samples at the
        # same Q; we reuse this one (detached).
        if args.lagrange_lr > 0:
            opts.step(lambda: -(net.log_lagrange.exp().clamp(0.0, 1e6) *
                                (args.conservative_weight * penalty.detach() - args.lagrange_threshold)), "lagrange")
        lagrange = net.log_lagrange.detach().exp().clamp(0.0, 1e6)
        return td + lagrange * (args.conservative_weight * penalty - args.lagrange_threshold), td, penalty, q_data, lagrange
    q_loss, td, penalty, q_data, lagrange = opts.step(critic_loss_fn, "critic")

    def actor_loss_fn():  # actor: SAC's, Q weights detached
        pa, logp = net.actor.dist(s).sample()
        return (temp * logp - qf(torch.cat([s, pa], -1), detach=True).min(0).values).mean()
    actor_loss = opts.step(actor_loss_fn, "actor")
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), qf.parameters()):
            t.lerp_(p, args.tau)
    return dict(temp_loss=temp_loss, qf_loss=q_loss, td=td, penalty=penalty, q=q_data, actor_loss=actor_loss,
                temp=temp, lagrange=lagrange)


def br_functional_update(net, opts, batch, off_fifo, on_fifo, args, target_entropy: float) -> dict:
    """One CQL->BR update: SAC on the prioritised minibatch (temperature (11), critic, actor,
    Polyak), then the density-ratio net on `batch_size` offline + `batch_size` online samples,
    then the new priorities of the minibatch's rows (returned as `priorities`). Each
    `opts.step(loss, role)` is one optimiser step of that loss."""
    s, a, r, s2, d = batch

    def alpha_loss_fn():
        with torch.no_grad():
            _, logp_t = net.actor.dist(s).sample()
        return -(net.log_alpha * (logp_t + target_entropy)).mean()
    alpha_loss = opts.step(alpha_loss_fn, "temperature")
    alpha = net.log_alpha.detach().exp()
    with torch.no_grad():
        a2, logp2 = net.actor.dist(s2).sample()
        y = r + args.gamma * (1 - d) * (net.qf_target(torch.cat([s2, a2], -1)).min(0).values - alpha * logp2)

    def critic_loss_fn():
        q = net.qf(torch.cat([s, a], -1))
        return (q - y).pow(2).mean(1).sum(), q
    q_loss, q = opts.step(critic_loss_fn, "critic")

    def actor_loss_fn():
        pa, logp = net.actor.dist(s).sample()
        return (alpha * logp - net.qf(torch.cat([s, pa], -1), detach=True).min(0).values).mean()
    actor_loss = opts.step(actor_loss_fn, "actor")
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    # density-ratio net on offline + online samples, then the new priorities
    s_off, a_off = off_fifo.sample(args.batch_size)
    s_on, a_on = on_fifo.sample(args.batch_size)
    w_loss = opts.step(lambda: br.density_loss(net.wnet(s_off, a_off), net.wnet(s_on, a_on)), "density")
    with torch.no_grad():
        new_p = br.priorities(net.wnet(s, a), net.wnet(s_off, a_off), args.temperature)
    return dict(alpha_loss=alpha_loss, qf_loss=q_loss, q=q, y=y, actor_loss=actor_loss, alpha=alpha,
                density_loss=w_loss, priorities=new_p)


# ---- the cases: the same networks, optimisers and arguments for both designs ------------------
K, BETA = torch.ones(()), 7.0  # aca_online's k as the script passes it (a device tensor), and beta


def sac_ml_parts(functional: bool):
    torch.manual_seed(0)
    actor, qf, zf = sac_ml.Actor(T.OBS, T.ACT), sac_ml.Twin(T.OBS + T.ACT), sac_ml.Twin(T.OBS)
    la = torch.zeros(1, requires_grad=True)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                z=torch.optim.Adam(zf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([la], lr=3e-4, fused=True))
    members = dict(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), zf=zf, log_alpha=la)
    args, te = sac_ml.Args(), -float(T.ACT)
    if functional:
        return Nets(**members), Optimisers(opts), lambda net, o, b: sac_ml_functional_update(net, o, b, args, te)
    return SimpleNamespace(**members), opts, lambda net, o, b: sac_ml.update(net, o, b, args, te)


def aca_parts(functional: bool):
    torch.manual_seed(0)
    actor, rf = aca_online.Actor(T.OBS, T.ACT), aca_online.Twin(T.OBS + T.ACT)
    la = torch.zeros(1, requires_grad=True)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                critic=torch.optim.Adam(rf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([la], lr=3e-4, fused=True))
    members = dict(actor=actor, actor0=copy.deepcopy(actor).requires_grad_(False), rf=rf,
                   rf_target=copy.deepcopy(rf).requires_grad_(False), log_alpha=la)
    args, te = aca_online.Args(ckpt=""), -float(T.ACT)
    if functional:
        return Nets(**members), Optimisers(opts), lambda net, o, b: aca_functional_update(net, o, b, K, BETA, args, te)
    return SimpleNamespace(**members), opts, lambda net, o, b: aca_online.update(net, o, b, K, BETA, args, te)


def cql_parts(functional: bool):
    torch.manual_seed(0)
    actor, qf = sac_ml.Actor(T.OBS, T.ACT), cql.Twin(T.OBS + T.ACT)
    lt, ll = torch.zeros(1, requires_grad=True), torch.zeros(1, requires_grad=True)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=1e-4, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([lt], lr=1e-4, fused=True),
                lagrange=torch.optim.Adam([ll], lr=1e-4, fused=True))
    members = dict(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), log_temp=lt, log_lagrange=ll)
    args = cql.Args()
    if functional:
        return Nets(**members), Optimisers(opts), lambda net, o, b: cql_functional_update(net, o, b, args)
    return SimpleNamespace(**members), opts, lambda net, o, b: cql.update(net, o, b, args)


def br_parts(functional: bool):
    """CQL->BR's update; the online FIFO grows by a row before each update, as in the script."""
    torch.manual_seed(0)
    actor, qf, wnet = br.Actor(T.OBS, T.ACT), br.Twin(T.OBS + T.ACT), br.DensityRatio(T.OBS + T.ACT)
    la = torch.zeros(1, requires_grad=True)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([la], lr=3e-4, fused=True),
                density=torch.optim.Adam(wnet.parameters(), lr=3e-4, fused=True))
    members = dict(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), log_alpha=la, wnet=wnet)
    args, te = br.Args(ckpt=""), -float(T.ACT)
    off, on = T.br_fifos()
    update = br_functional_update if functional else br.update

    def step(net, o, b, update=update):
        return update(net, o, b, off, on, args, te)
    step.before = lambda b: on.add(b[0][:1], b[1][:1])  # outside the compiled update, as in the script
    if functional:
        return Nets(**members), Optimisers(opts), step
    return SimpleNamespace(**members), opts, step


CASES = {"sac_ml": (sac_ml_parts, T.make_plain_sac_ml, T.plain_sac_ml_update),
         "aca_online": (aca_parts, T.make_plain_aca, T.plain_aca_update),
         "cql": (cql_parts, T.make_plain_cql, T.plain_cql_update),
         "br": (br_parts, T.make_plain_br, T.plain_br_update)}


def implementations(name):
    parts, make_plain, plain_update = CASES[name]
    out = {}
    def timed(fn, net, opts, compiled):
        before = getattr(fn, "before", lambda b: None)
        return lambda b: (before(b), compiled(net, opts, b))[1]
    net, opts, fn = parts(False)
    out["textbook, eager"] = timed(fn, net, opts, fn)
    net, opts, fn = parts(False)
    out["textbook, torch.compile"] = timed(fn, net, opts, torch.compile(fn))
    net, opts, fn = parts(True)
    opts.use_functional(net)
    out["functional, torch.compile(fullgraph)"] = timed(fn, net, opts, torch.compile(fn, fullgraph=True))
    ref = make_plain(net)
    out["plain reference"] = lambda b: plain_update(ref, b)
    return out


def main():
    args = cli.cli(Args, description=__doc__)
    cli.setup_torch(0, args.threads, "cpu")
    res = dict(machine=dict(torch=torch.__version__, threads=args.threads, cpu=cli.cpu_model(),
                            capability=torch.backends.cpu.get_cpu_capability()), updates=args.updates, cases={})
    for name in (CASES if args.which == "all" else [args.which]):
        impls = implementations(name)
        bs = T.batches(args.warmup + args.updates, seed=1)
        for fn in impls.values():
            for b in bs[:args.warmup]:
                fn(b)
        best = {k: float("inf") for k in impls}
        for _ in range(args.repeats):
            for k, fn in impls.items():
                best[k] = min(best[k], T.time_updates(fn, bs[args.warmup:]))
        plain = best["plain reference"]
        res["cases"][name] = {k: dict(updates_per_s=args.updates / t, vs_plain=plain / t) for k, t in best.items()}
        textbook_best = min(best["textbook, eager"], best["textbook, torch.compile"])
        res["cases"][name]["functional_vs_best_textbook"] = textbook_best / best["functional, torch.compile(fullgraph)"]
    if args.json:
        print(json.dumps(res))
        return
    m = res["machine"]
    print(f"torch {m['torch']}, {m['cpu']} ({m['capability']}), {m['threads']} thread(s), {args.updates} updates, "
          f"best of {args.repeats} rounds\n")
    print("| update | design | upd/s | against the plain reference |\n|---|---|---|---|")
    for name, rows in res["cases"].items():
        for k, r in rows.items():
            if isinstance(r, dict):
                print(f"| {name} | {k} | {r['updates_per_s']:.1f} | {r['vs_plain']:.2f}x |")
    for name, rows in res["cases"].items():
        print(f"\n{name}: the functional design's compiled update is {rows['functional_vs_best_textbook']:.2f}x "
              "the textbook design's best")


if __name__ == "__main__":
    cli.run_main(main)
