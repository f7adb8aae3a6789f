"""Two ways to write an update's optimiser steps under `--compile`, timed beside the plain reference.

    python benchmarks/step_designs.py                       # SAC+ML, ACA online and CQL, a table
    python benchmarks/step_designs.py --which cql --updates 60 --warmup 10

textbook    the update as CleanRL writes it: `opt.zero_grad(); loss.backward(); opt.step()` per loss
            (CQL's Lagrange step between the critic's forward and its backward), with the scripts'
            own losses and networks; timed eager and under `torch.compile` (torch 2.13 breaks the
            graph at every `zero_grad` and `backward`, so each loss compiles as its own graph; CQL's
            Lagrange step zeroes its gradient first, so that the break keeps its loss out of the
            critic's graph, whose backward would otherwise run twice)
functional  the scripts' update: gradients by `torch.func` and Adam's formula on Adam's own state,
            so that `torch.compile(fullgraph=True)` captures the whole update (`aca_common.optim`)
plain       the plain reference of `benchmarks/throughput.py` (the denominator of every ratio)

All run in one process on identical batches, in alternating rounds (the best round counts), so
the ratios share the machine's load. The decision rule: keep the functional design only if its
compiled update is at least 1.25x the textbook design's best (eager or compiled).
"""

from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "baselines"), str(ROOT / "benchmarks")]
import aca_common as C  # noqa: E402
import aca_online  # noqa: E402
import cql  # noqa: E402
import sac_ml  # noqa: E402
import throughput as T  # noqa: E402

import torch  # noqa: E402


@dataclass
class Args:
    which: Literal["all", "sac_ml", "aca_online", "cql"] = "all"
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


def sac_ml_parts(seed=0):
    torch.manual_seed(seed)
    actor = sac_ml.Actor(T.OBS, T.ACT)
    qf = sac_ml.Twin(T.OBS + T.ACT)
    net = C.Nets(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), zf=sac_ml.Twin(T.OBS),
                 log_alpha=torch.zeros(1, requires_grad=True))
    opts = C.Optimisers(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                        critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                        z=torch.optim.Adam(net.zf.parameters(), lr=3e-4, fused=True),
                        temperature=torch.optim.Adam([net.log_alpha], lr=3e-4, fused=True))
    return net, opts, sac_ml.Args()


def sac_ml_textbook(net, opts, batch, args, te=-float(T.ACT)):
    """sac_ml.update (the authors' order) with every step written out."""
    s, a = batch[0], batch[1]
    with torch.no_grad():
        pi_s, pi_s2 = net.actor.dist(s), net.actor.dist(batch[3])
    alpha_loss = sac_ml.alpha_loss_fn(net, pi_s, te)
    opts["temperature"].zero_grad()
    alpha_loss.backward()
    opts["temperature"].step()
    alpha = net.log_alpha.detach().exp()
    qf_loss, q = sac_ml.critic_loss_fn(net, batch, pi_s2, alpha, args.gamma)
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()
    z_loss, _ = sac_ml.z_loss_fn(net, batch, pi_s, pi_s2, alpha, args.gamma, args.z_target)
    opts["z"].zero_grad()
    z_loss.backward()
    opts["z"].step()
    actor_loss, _, _ = sac_ml.actor_loss_fn(net, net.actor.dist(s), s, a, alpha, args.omega, args.lambda_form)
    opts["actor"].zero_grad()
    actor_loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    return qf_loss.detach()


def sac_ml_functional(net, opts, batch, args):
    return sac_ml.update(net, opts, batch, args, -float(T.ACT))


def aca_parts(seed=0):
    torch.manual_seed(seed)
    actor = sac_ml.Actor(T.OBS, T.ACT)
    rf = aca_online.Twin(T.OBS + T.ACT)
    net = C.Nets(actor=actor, actor0=copy.deepcopy(actor).requires_grad_(False), rf=rf,
                 rf_target=copy.deepcopy(rf).requires_grad_(False), log_alpha=torch.zeros(1, requires_grad=True))
    opts = C.Optimisers(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                        critic=torch.optim.Adam(rf.parameters(), lr=3e-4, fused=True),
                        temperature=torch.optim.Adam([net.log_alpha], lr=3e-4, fused=True))
    return net, opts, aca_online.Args(ckpt="")


K, BETA = torch.ones(()), 7.0  # as the script passes k: a device tensor


def aca_textbook(net, opts, batch, args, te=-float(T.ACT)):
    """aca_online.update with every step written out."""
    s, a, r, s2, d = batch
    k, beta = K, BETA
    clip_beta, c_beta = aca_online.clip_beta, aca_online.c_beta
    with torch.no_grad():
        pi_s, pi_s2, pi0_s = net.actor.dist(s), net.actor.dist(s2), net.actor0.dist(s)
        cb_s = c_beta(pi0_s, beta)
        _, logp_t = pi_s.sample()
    alpha_loss = -(net.log_alpha * (logp_t + te)).mean()
    opts["temperature"].zero_grad()
    alpha_loss.backward()
    opts["temperature"].step()
    alpha = net.log_alpha.detach().exp()
    with torch.no_grad():
        a2, logp2, u2 = pi_s2.sample(with_u=True)
        pi0_s2 = net.actor0.dist(s2)
        v2 = (net.rf_target(torch.cat([s2, a2], -1)).min(0).values - alpha * logp2
              + k * clip_beta(pi0_s2.log_prob_u(u2), c_beta(pi0_s2, beta)))
        y = r + args.gamma * (1.0 - d) * v2
        prior = k * clip_beta(pi0_s.log_prob(a), cb_s)
    q = net.rf(torch.cat([s, a], -1)) + prior
    qf_loss = (q - y).pow(2).mean(1).sum()
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()
    pa, logp, u = net.actor.dist(s).sample(with_u=True)
    q_pi = k * clip_beta(pi0_s.log_prob_u(u), cb_s) + net.rf(torch.cat([s, pa], -1), detach=True).min(0).values
    actor_loss = (alpha * logp - q_pi).mean()
    opts["actor"].zero_grad()
    actor_loss.backward()
    torch.nn.utils.clip_grad_norm_(net.actor.parameters(), args.actor_grad_clip)
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.rf_target.parameters(), net.rf.parameters()):
            t.lerp_(p, args.tau)
    return qf_loss.detach()


def aca_functional(net, opts, batch, args):
    return aca_online.update(net, opts, batch, K, BETA, args, -float(T.ACT))


def cql_parts(seed=0):
    torch.manual_seed(seed)
    actor = sac_ml.Actor(T.OBS, T.ACT)
    qf = cql.Twin(T.OBS + T.ACT)
    net = C.Nets(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False),
                 log_temp=torch.zeros(1, requires_grad=True), log_lagrange=torch.zeros(1, requires_grad=True))
    opts = C.Optimisers(actor=torch.optim.Adam(actor.parameters(), lr=1e-4, fused=True),
                        critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                        temperature=torch.optim.Adam([net.log_temp], lr=1e-4, fused=True),
                        lagrange=torch.optim.Adam([net.log_lagrange], lr=1e-4, fused=True))
    return net, opts, cql.Args()


def cql_textbook(net, opts, batch, args):
    """cql.update with every step written out, the Lagrange step between the critic's forward and backward."""
    s, a, r, s2, d = batch
    te = -float(a.shape[-1])
    with torch.no_grad():
        pi_s, pi_s2 = net.actor.dist(s), net.actor.dist(s2)
        _, logp_t = pi_s.sample()
    temp_loss = -(net.log_temp * (logp_t + te)).mean()
    opts["temperature"].zero_grad()
    temp_loss.backward()
    opts["temperature"].step()
    temp = net.log_temp.detach().exp()
    with torch.no_grad():
        y = r + args.gamma * (1.0 - d) * net.qf_target(torch.cat([s2, torch.tanh(pi_s2.mu)], -1)).min(0).values
    penalty, q_data = cql.cql_penalty(net.qf, pi_s, pi_s2, s, a, args.n_action_samples, a.shape[-1])
    td = (q_data - y).pow(2).mean(1).sum()
    opts["lagrange"].zero_grad()  # first: compiled, this graph break keeps the Lagrange loss out of the critic's graph
    lagrange_loss = -(net.log_lagrange.exp().clamp(0.0, 1e6) * (args.conservative_weight * penalty.detach()
                                                                 - args.lagrange_threshold))
    lagrange_loss.backward()
    opts["lagrange"].step()
    lagrange = net.log_lagrange.detach().exp().clamp(0.0, 1e6)
    qf_loss = td + lagrange * (args.conservative_weight * penalty - args.lagrange_threshold)
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()
    pa, logp = net.actor.dist(s).sample()
    actor_loss = (temp * logp - net.qf(torch.cat([s, pa], -1), detach=True).min(0).values).mean()
    opts["actor"].zero_grad()
    actor_loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    return qf_loss.detach()


def cql_functional(net, opts, batch, args):
    return cql.update(net, opts, batch, args)


CASES = {"sac_ml": (sac_ml_parts, sac_ml_textbook, sac_ml_functional, T.make_plain_sac_ml, T.plain_sac_ml_update),
         "aca_online": (aca_parts, aca_textbook, aca_functional, T.make_plain_aca, T.plain_aca_update),
         "cql": (cql_parts, cql_textbook, cql_functional, T.make_plain_cql, T.plain_cql_update)}


def implementations(name):
    parts, textbook, functional, make_plain, plain_update = CASES[name]
    out = {}
    net, opts, args = parts()
    out["textbook, eager"] = lambda b, n=net, o=opts, a=args: textbook(n, o, b, a)
    net, opts, args = parts()
    tb = torch.compile(textbook)
    out["textbook, torch.compile"] = lambda b, n=net, o=opts, a=args: tb(n, o, b, a)
    net, opts, args = parts()
    fn = C.compiled(functional, net, opts, torch.get_default_device())
    out["functional, torch.compile(fullgraph)"] = lambda b, n=net, o=opts, a=args: fn(n, o, b, a)
    ref = make_plain(net)
    out["plain reference"] = lambda b: plain_update(ref, b)
    return out


def main():
    args = C.cli(Args, description=__doc__)
    C.setup_torch(0, args.threads, "cpu")
    res = dict(machine=dict(torch=torch.__version__, threads=args.threads, cpu=C.cpu_model(),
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
    C.run_main(main)
