"""Update throughput of the real scripts against plain reference implementations, in one run.

    python benchmarks/throughput.py                 # all, a table
    python benchmarks/throughput.py --json          # one machine-readable line
    python benchmarks/throughput.py --which sac_ml --updates 300

For each algorithm, the update step the script itself runs (imported from it) and a plain
reference of the same update written the way CleanRL / CORL / d3rlpy write it (kept in this file:
one nn.Sequential per twin, one default Adam per network, a backward per loss with gradients into
the critic from the actor loss, a Polyak loop over parameters; for CQL each sampled-action set
through each Q net separately and the penalty computed again for the Lagrange step, as d3rlpy and
CORL do) are timed on identical batches and seeds. Reported: updates/s, ms/update, the ratio to
the reference, matmul FLOPs per update (torch's FlopCounterMode), the fraction of this machine's
matmul peak measured in the same run, the time our update spends inside matmul kernels (profiled)
and the speedup ceiling it sets (plain ms / that: the ratio if all else took no time). Also:
environment steps/s of a whole online ACA loop (env step, action, buffer, update), the cost of one
evaluation (10 episodes, batched), of one minibatch draw, and from these the paper's protocol for
one dataset and seed (fp32, --bf16 and --compile). The `_compile` cases run the update under
torch.compile, as the scripts' --compile does; their first updates, the compilation, fall in the warm-up.
"""

from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Literal

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "baselines")]
from aca_common import agents, cli, envs, replay  # noqa: E402
import make_dataset  # noqa: E402
import sac_ml  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402


@dataclass
class Args:
    which: Literal["all", "sac_ml", "sac_ml_joint", "sac_ml_bf16", "sac_ml_compile", "aca_online", "aca_online_bf16",
                   "aca_online_compile", "cql", "cql_bf16", "cql_compile", "br", "br_compile"] = "all"
    """which update to time"""
    updates: int = 200
    """timed updates per implementation"""
    warmup: int = 20
    """untimed updates first"""
    repeats: int = 3
    """alternating timing rounds (the best round counts)"""
    threads: int = 1
    """torch CPU threads"""
    device: str = "cpu"
    """torch device"""
    loop_steps: int = 300
    """environment steps of the timed online ACA loop (0 = skip it)"""
    eval_cost: bool = True
    """time one 10-episode evaluation"""
    json: bool = False
    """print one JSON line instead of a table"""


OBS, ACT, B = 11, 3, 256  # hopper


# ---- plain references -------------------------------------------------------------------------
def mlp(i, o=1):
    return nn.Sequential(nn.Linear(i, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, o))


def plain_pair(twin):
    """Two nn.Sequential copies of a batched Twin's members (same weights)."""
    nets = []
    for i in range(twin.n):
        m = mlp(twin.w[0].shape[1])
        with torch.no_grad():
            for j, lin in enumerate((m[0], m[2], m[4])):
                lin.weight.copy_(twin.w[j][i].T)
                lin.bias.copy_(twin.b[j][i, 0])
        nets.append(m)
    return nets


def polyak_loop(target, online, tau):
    for p, tp in zip(online.parameters(), target.parameters()):
        tp.data.copy_(tau * p.data + (1 - tau) * tp.data)


def plain_temperature_step(ref, s, te):
    """SAC's temperature step (11) the plain way; returns its loss and the new alpha."""
    with torch.no_grad():
        _, logp = ref.actor.dist(s).sample()
    alpha_loss = -(ref.log_alpha * (logp + te)).mean()
    ref.opts["alpha"].zero_grad()
    alpha_loss.backward()
    ref.opts["alpha"].step()
    return alpha_loss, ref.log_alpha.detach().exp()


def plain_sac_critic_step(ref, batch, alpha, gamma):
    """SAC's twin-critic step on the min of the target pair, the plain way; returns its loss."""
    s, a, r, s2, d = batch
    with torch.no_grad():
        a2, logp2 = ref.actor.dist(s2).sample()
        x2 = torch.cat([s2, a2], -1)
        y = r + gamma * (1 - d) * (torch.min(ref.q1t(x2), ref.q2t(x2)).squeeze(-1) - alpha * logp2)
    x = torch.cat([s, a], -1)
    q_loss = F.mse_loss(ref.q1(x).squeeze(-1), y) + F.mse_loss(ref.q2(x).squeeze(-1), y)
    ref.opts["qf"].zero_grad()
    q_loss.backward()
    ref.opts["qf"].step()
    return q_loss


def plain_sac_actor_step_and_polyak(ref, s, alpha, tau):
    """SAC's actor step on the min of the twin pair, then Polyak on both targets; returns its loss."""
    pa, lp = ref.actor.dist(s).sample()
    xp = torch.cat([s, pa], -1)
    actor_loss = (alpha * lp - torch.min(ref.q1(xp), ref.q2(xp)).squeeze(-1)).mean()
    ref.opts["actor"].zero_grad()
    actor_loss.backward()
    ref.opts["actor"].step()
    polyak_loop(ref.q1t, ref.q1, tau)
    polyak_loop(ref.q2t, ref.q2, tau)
    return actor_loss


def make_plain_sac_ml(fast):
    q1, q2 = plain_pair(fast.qf)
    z1, z2 = plain_pair(fast.zf)
    ref = SimpleNamespace(actor=copy.deepcopy(fast.actor), q1=q1, q2=q2, q1t=copy.deepcopy(q1), q2t=copy.deepcopy(q2),
                          z1=z1, z2=z2, log_alpha=fast.log_alpha.detach().clone().requires_grad_(True))
    ref.opts = dict(actor=torch.optim.Adam(ref.actor.parameters(), lr=3e-4),
                    qf=torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4),
                    zf=torch.optim.Adam(list(z1.parameters()) + list(z2.parameters()), lr=3e-4),
                    alpha=torch.optim.Adam([ref.log_alpha], lr=3e-4))
    return ref


def plain_sac_ml_update(ref, batch, gamma=0.99, tau=0.005, omega=30.0, te=-float(ACT)):
    s, a, r, s2, d = batch
    o = ref.opts
    alpha_loss, alpha = plain_temperature_step(ref, s, te)
    q_loss = plain_sac_critic_step(ref, batch, alpha, gamma)
    with torch.no_grad():
        lpd = ref.actor.dist(s).log_prob(a)
        _, lp2 = ref.actor.dist(s2).sample()
        yz = r + gamma * (1 - d) * (lp2 + torch.min(ref.z1(s2), ref.z2(s2)).squeeze(-1))
    z_loss = F.mse_loss(lpd + ref.z1(s).squeeze(-1), yz) + F.mse_loss(lpd + ref.z2(s).squeeze(-1), yz)
    o["zf"].zero_grad()
    z_loss.backward()
    o["zf"].step()
    b, logp_b = ref.actor.dist(s).sample()
    xb = torch.cat([s, b], -1)
    qb = torch.min(ref.q1(xb), ref.q2(xb)).squeeze(-1)
    lam = omega / qb.abs().mean().detach()
    actor_loss = lam * (alpha * logp_b - qb).mean() - ref.actor.dist(s).log_prob(a).mean()
    o["actor"].zero_grad()
    actor_loss.backward()
    o["actor"].step()
    polyak_loop(ref.q1t, ref.q1, tau)
    polyak_loop(ref.q2t, ref.q2, tau)
    return dict(alpha_loss=alpha_loss, qf_loss=q_loss, z_loss=z_loss, actor_loss=actor_loss)


def make_plain_aca(fast):
    r1, r2 = plain_pair(fast.rf)
    ref = SimpleNamespace(actor=copy.deepcopy(fast.actor), actor0=fast.actor0, r1=r1, r2=r2, r1t=copy.deepcopy(r1),
                          r2t=copy.deepcopy(r2), log_alpha=fast.log_alpha.detach().clone().requires_grad_(True))
    ref.opts = dict(actor=torch.optim.Adam(ref.actor.parameters(), lr=3e-4),
                    rf=torch.optim.Adam(list(r1.parameters()) + list(r2.parameters()), lr=3e-4),
                    alpha=torch.optim.Adam([ref.log_alpha], lr=3e-4))
    return ref


def plain_aca_update(ref, batch, k=1.0, beta=7.0, gamma=0.99, tau=0.005, te=-float(ACT)):
    s, a, r, s2, d = batch
    o = ref.opts

    def cb(obs):
        with torch.no_grad():
            mu, ls = ref.actor0(obs)
            sd = ls.exp()
            return torch.min(sac_ml.squashed_log_prob(mu, ls, mu - beta * sd), sac_ml.squashed_log_prob(mu, ls, mu + beta * sd))

    def clip(x, c):
        return F.softplus(x - c) + c

    with torch.no_grad():
        _, logp = ref.actor.dist(s).sample()
    alpha_loss = -(ref.log_alpha * (logp + te)).mean()
    o["alpha"].zero_grad()
    alpha_loss.backward()
    o["alpha"].step()
    alpha = ref.log_alpha.detach().exp()
    cb_s = cb(s)
    with torch.no_grad():
        a2, logp2, u2 = ref.actor.dist(s2).sample(with_u=True)
        x2 = torch.cat([s2, a2], -1)
        v2 = torch.min(ref.r1t(x2), ref.r2t(x2)).squeeze(-1) - alpha * logp2
        v2 = v2 + k * clip(ref.actor0.dist(s2).log_prob_u(u2), cb(s2))
        y = r + gamma * (1 - d) * v2
        prior = k * clip(ref.actor0.dist(s).log_prob(a), cb_s)
    x = torch.cat([s, a], -1)
    q_loss = F.mse_loss(ref.r1(x).squeeze(-1) + prior, y) + F.mse_loss(ref.r2(x).squeeze(-1) + prior, y)
    o["rf"].zero_grad()
    q_loss.backward()
    o["rf"].step()
    pa, lp, u = ref.actor.dist(s).sample(with_u=True)
    xp = torch.cat([s, pa], -1)
    q_pi = k * clip(ref.actor0.dist(s).log_prob_u(u), cb_s) + torch.min(ref.r1(xp), ref.r2(xp)).squeeze(-1)
    actor_loss = (alpha * lp - q_pi).mean()
    o["actor"].zero_grad()
    actor_loss.backward()
    nn.utils.clip_grad_norm_(ref.actor.parameters(), 0.25)
    o["actor"].step()
    polyak_loop(ref.r1t, ref.r1, tau)
    polyak_loop(ref.r2t, ref.r2, tau)
    return dict(alpha_loss=alpha_loss, qf_loss=q_loss, actor_loss=actor_loss)


def plain_cql_update(ref, batch, n=10, gamma=0.99, tau=0.005, w=10.0, thr=10.0, te=-float(ACT)):
    """CQL the d3rlpy / CORL way: every sampled-action set through every Q net separately."""
    s, a, r, s2, d = batch
    o = ref.opts

    def penalty():
        s_rep = s.repeat_interleave(n, 0)
        with torch.no_grad():
            pa, plp = ref.actor.dist(s_rep).sample()
            pa2, plp2 = ref.actor.dist(s2.repeat_interleave(n, 0)).sample()
            ra = torch.rand(B * n, ACT) * 2 - 1
        tot = 0.0
        for q in (ref.q1, ref.q2):
            sets = [q(torch.cat([s_rep, pa], -1)).view(B, n) - plp.view(B, n),
                    q(torch.cat([s_rep, pa2], -1)).view(B, n) - plp2.view(B, n),
                    q(torch.cat([s_rep, ra], -1)).view(B, n) - ACT * np.log(0.5)]
            tot = tot + (torch.logsumexp(torch.cat(sets, 1), 1) - q(torch.cat([s, a], -1)).squeeze(-1)).mean()
        return tot / 2  # averaged over the two critics, as d3rlpy 1.1

    with torch.no_grad():
        _, logp = ref.actor.dist(s).sample()
    temp_loss = -(ref.log_temp * (logp + te)).mean()
    o["temp"].zero_grad()
    temp_loss.backward()
    o["temp"].step()
    temp = ref.log_temp.detach().exp()
    with torch.no_grad():
        pen_a = penalty()
    alpha_loss = -(ref.log_alpha.exp().clamp(0, 1e6) * (w * pen_a - thr))
    o["alpha"].zero_grad()
    alpha_loss.backward()
    o["alpha"].step()
    with torch.no_grad():
        a2 = torch.tanh(ref.actor(s2)[0])
        x2 = torch.cat([s2, a2], -1)
        y = r + gamma * (1 - d) * torch.min(ref.q1t(x2), ref.q2t(x2)).squeeze(-1)
    x = torch.cat([s, a], -1)
    td = F.mse_loss(ref.q1(x).squeeze(-1), y) + F.mse_loss(ref.q2(x).squeeze(-1), y)
    q_loss = td + ref.log_alpha.detach().exp().clamp(0, 1e6) * (w * penalty() - thr)
    o["qf"].zero_grad()
    q_loss.backward()
    o["qf"].step()
    actor_loss = plain_sac_actor_step_and_polyak(ref, s, temp, tau)
    return dict(qf_loss=q_loss, actor_loss=actor_loss)


# ---- the real updates, built as the scripts build them ----------------------------------------
def fast_sac_ml(seed=0, order="authors", bf16=False, compile=False):
    torch.manual_seed(seed)
    actor = sac_ml.Actor(OBS, ACT)
    qf = sac_ml.Twin(OBS + ACT, bf16=bf16)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), zf=sac_ml.Twin(OBS, bf16=bf16),
                          log_alpha=torch.zeros(1, requires_grad=True))
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                z=torch.optim.Adam(net.zf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([net.log_alpha], lr=3e-4, fused=True))
    args = sac_ml.Args(update_order=order)
    update = torch.compile(sac_ml.update) if compile else sac_ml.update
    return net, (lambda batch: update(net, opts, batch, args, -float(ACT)))


def fast_aca(seed=0, bf16=False, compile=False):
    import aca_online

    torch.manual_seed(seed)
    actor = aca_online.Actor(OBS, ACT)
    rf = aca_online.Twin(OBS + ACT, bf16=bf16)
    net = SimpleNamespace(actor=actor, actor0=copy.deepcopy(actor).requires_grad_(False), rf=rf,
                          rf_target=copy.deepcopy(rf).requires_grad_(False), log_alpha=torch.zeros(1, requires_grad=True))
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                critic=torch.optim.Adam(rf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([net.log_alpha], lr=3e-4, fused=True))
    args = aca_online.Args(ckpt="")
    update = torch.compile(aca_online.update) if compile else aca_online.update
    k = torch.ones(())  # as the script passes it: a device tensor
    return net, (lambda batch: update(net, opts, batch, k, 7.0, args, -float(ACT)))


def fast_cql(seed=0, bf16=False, compile=False):
    """baselines/cql.py's update, built as its main() builds it."""
    import cql

    torch.manual_seed(seed)
    actor = sac_ml.Actor(OBS, ACT)
    qf = cql.Twin(OBS + ACT)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False),
                          log_temp=torch.zeros(1, requires_grad=True), log_lagrange=torch.zeros(1, requires_grad=True))
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=1e-4, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([net.log_temp], lr=1e-4, fused=True),
                lagrange=torch.optim.Adam([net.log_lagrange], lr=1e-4, fused=True))
    args = cql.Args(bf16=bf16)
    update = torch.compile(cql.update) if compile else cql.update
    return net, (lambda batch: update(net, opts, batch, args))


def make_plain_cql(fast):
    q1, q2 = plain_pair(fast.qf)
    ref = SimpleNamespace(actor=copy.deepcopy(fast.actor), q1=q1, q2=q2, q1t=copy.deepcopy(q1), q2t=copy.deepcopy(q2),
                          log_temp=fast.log_temp.detach().clone().requires_grad_(True),
                          log_alpha=fast.log_lagrange.detach().clone().requires_grad_(True))
    ref.opts = dict(actor=torch.optim.Adam(ref.actor.parameters(), lr=1e-4),
                    qf=torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4),
                    temp=torch.optim.Adam([ref.log_temp], lr=1e-4), alpha=torch.optim.Adam([ref.log_alpha], lr=1e-4))
    return ref


def br_fifos():
    """Balanced replay's two density-net stores on the default device: 100k offline rows, and an
    online one that starts at 1000 rows and grows by a row before each update, as in the script."""
    import balanced_replay as br

    g, dev = torch.Generator().manual_seed(2), torch.get_default_device()
    off, on = br.FIFO(OBS, ACT, 100_000, dev), br.FIFO(OBS, ACT, 250_000, dev)
    for fifo, n in ((off, 100_000), (on, 1000)):
        fifo.add(torch.randn(n, OBS, generator=g).to(dev), (torch.rand(n, ACT, generator=g) * 1.9 - 0.95).to(dev))
    return off, on


def fast_br(seed=0, compile=False):
    """baselines/balanced_replay.py's update, built as its main() builds it."""
    import balanced_replay as br

    torch.manual_seed(seed)
    actor, qf, wnet = br.Actor(OBS, ACT), br.Twin(OBS + ACT), br.DensityRatio(OBS + ACT)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False),
                          log_alpha=torch.zeros(1, requires_grad=True), wnet=wnet)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=3e-4, fused=True),
                temperature=torch.optim.Adam([net.log_alpha], lr=3e-4, fused=True),
                density=torch.optim.Adam(wnet.parameters(), lr=3e-4, fused=True))
    args = br.Args(ckpt="")
    update = torch.compile(br.update) if compile else br.update
    off, on = br_fifos()

    def step(batch):
        on.add(batch[0][:1], batch[1][:1])
        return update(net, opts, batch, off, on, args, -float(ACT))
    return net, step


def make_plain_br(fast):
    q1, q2 = plain_pair(fast.qf)
    ref = SimpleNamespace(actor=copy.deepcopy(fast.actor), q1=q1, q2=q2, q1t=copy.deepcopy(q1), q2t=copy.deepcopy(q2),
                          log_alpha=fast.log_alpha.detach().clone().requires_grad_(True), w=copy.deepcopy(fast.wnet.net))
    ref.opts = dict(actor=torch.optim.Adam(ref.actor.parameters(), lr=3e-4),
                    qf=torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4),
                    alpha=torch.optim.Adam([ref.log_alpha], lr=3e-4), w=torch.optim.Adam(ref.w.parameters(), lr=3e-4))
    ref.off, ref.on = br_fifos()
    return ref


def plain_br_update(ref, batch, gamma=0.99, tau=0.005, temperature=5.0, te=-float(ACT)):
    """SAC, then the density-ratio net on offline + online samples, then the batch's priorities."""
    s, a, r, s2, d = batch
    ref.on.add(s[:1], a[:1])
    o = ref.opts
    alpha_loss, alpha = plain_temperature_step(ref, s, te)
    q_loss = plain_sac_critic_step(ref, batch, alpha, gamma)
    actor_loss = plain_sac_actor_step_and_polyak(ref, s, alpha, tau)

    def w(s_, a_):
        return torch.relu(ref.w(torch.cat([s_, a_], -1))).squeeze(-1)
    (s_off, a_off), (s_on, a_on) = ref.off.sample(B), ref.on.sample(B)
    w_off, w_on = w(s_off, a_off), w(s_on, a_on)
    w_loss = (-torch.log(2.0 / (w_off + 1.0) + 1e-10)).mean() + (-torch.log(2.0 * w_on / (w_on + 1.0) + 1e-10)).mean()
    o["w"].zero_grad()
    w_loss.backward()
    o["w"].step()
    with torch.no_grad():
        new_p = (w(s, a).pow(1 / temperature) / (w(s_off, a_off).pow(1 / temperature).mean() + 1e-10)).clamp(1e-3, 1e3)
    return dict(alpha_loss=alpha_loss, qf_loss=q_loss, actor_loss=actor_loss, density_loss=w_loss, priorities=new_p)


CASES = {
    "sac_ml": (fast_sac_ml, make_plain_sac_ml, plain_sac_ml_update),
    # --update-order joint: every loss on one parameter snapshot, one backward (a different algorithm
    # in detail, not validated on learning runs yet); timed against the same plain reference
    "sac_ml_joint": (lambda seed=0: fast_sac_ml(seed, "joint"), make_plain_sac_ml, plain_sac_ml_update),
    # --bf16: the twins' hidden layers in bf16 (output layers, losses and log-probs fp32)
    "sac_ml_bf16": (lambda seed=0: fast_sac_ml(seed, bf16=True), make_plain_sac_ml, plain_sac_ml_update),
    # --compile: the update under torch.compile (each loss its own graph)
    "sac_ml_compile": (lambda seed=0: fast_sac_ml(seed, compile=True), make_plain_sac_ml, plain_sac_ml_update),
    "aca_online": (fast_aca, make_plain_aca, plain_aca_update),
    "aca_online_compile": (lambda seed=0: fast_aca(seed, compile=True), make_plain_aca, plain_aca_update),
    "aca_online_bf16": (lambda seed=0: fast_aca(seed, bf16=True), make_plain_aca, plain_aca_update),
    "cql": (fast_cql, make_plain_cql, plain_cql_update),
    # --bf16: the penalty's sampled actions through bf16 hidden layers (the fastest CQL option)
    "cql_bf16": (lambda seed=0: fast_cql(seed, bf16=True), make_plain_cql, plain_cql_update),
    "cql_compile": (lambda seed=0: fast_cql(seed, compile=True), make_plain_cql, plain_cql_update),
    # CQL->BR's online update (SAC, density-ratio net, priorities)
    "br": (fast_br, make_plain_br, plain_br_update),
    "br_compile": (lambda seed=0: fast_br(seed, compile=True), make_plain_br, plain_br_update),
}


def batches(n, seed=0):
    """n minibatches of B random transitions (drawn on the CPU, the same on every device), on the
    default device."""
    g = torch.Generator().manual_seed(seed)
    N = 100_000
    cpu = dict(generator=g, device="cpu")
    data = (torch.randn(N, OBS, **cpu), torch.rand(N, ACT, **cpu) * 1.9 - 0.95, torch.randn(N, **cpu),
            torch.randn(N, OBS, **cpu), (torch.rand(N, **cpu) < 0.01).float())
    out = []
    dev = torch.get_default_device()
    for _ in range(n):
        idx = torch.randint(0, N, (B,), **cpu)
        out.append(tuple(x[idx].to(dev) for x in data))
    return out


def sync() -> None:
    """Wait for the GPU's queued work (timing on CUDA measures the work, not its enqueueing)."""
    if torch.get_default_device().type == "cuda":
        torch.cuda.synchronize()


def time_updates(fn, bs) -> float:
    sync()
    t = time.perf_counter()
    for b in bs:
        fn(b)
    sync()
    return time.perf_counter() - t


def matmul_peak() -> float:
    """GFLOP/s of fp32 matmuls of this workload's shapes (batch 256, width 256), best of 5."""
    x, w = torch.randn(2048, 256), torch.randn(256, 256)
    best = 0.0
    sync()
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(50):
            x @ w
        sync()
        best = max(best, 50 * 2 * 2048 * 256 * 256 / (time.perf_counter() - t) / 1e9)
    return best


def flops_per_update(fn, b) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn(b)
    return fc.get_total_flops()


MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


def matmul_share(fn, bs) -> float:
    """Fraction of an update's wall time spent inside matmul kernels (torch.profiler self time over
    the wall time of the same profiled updates, so the VM's drift between rounds cancels). Times
    the best ms/update, it is the part that no removal of overhead shrinks; the speedup divided by
    it is the ceiling: the ratio to the plain reference if everything else took no time. The
    profiler's own per-op cost lengthens the wall time, so the share is if anything low and the
    ceiling high (an optimistic bound)."""
    from torch.profiler import ProfilerActivity, profile

    cuda = torch.get_default_device().type == "cuda"
    with profile(activities=[ProfilerActivity.CUDA if cuda else ProfilerActivity.CPU]) as prof:
        sync()
        t = time.perf_counter()
        for b in bs:
            fn(b)
        sync()
        wall = time.perf_counter() - t
    if cuda:  # kernels' device time (their names are cuBLAS's, not aten's): every gemm
        return sum(e.self_device_time_total for e in prof.key_averages() if "gemm" in e.key.lower()) / 1e6 / wall
    return sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in MATMUL_OPS) / 1e6 / wall


def online_loop_rate(steps: int, bf16: bool = False, compile: bool = False) -> float:
    """Environment steps/s of a whole online ACA loop: act, env step, buffer add, one update
    (`compile`: the compiled update, compiled before the timing starts)."""
    net, fast = fast_aca(0, bf16, compile)
    env = envs.make_env("Hopper-v4")
    rb = replay.ReplayBuffer(OBS, ACT, 100_000, torch.get_default_device())
    for b in batches(2):
        rb.add_batch(*(x.cpu().numpy() for x in b))
    for _ in range(3 if compile else 0):
        fast(rb.sample(B))
    obs, _ = env.reset(seed=0)
    sync()
    t = time.perf_counter()
    for _ in range(steps):
        act = net.actor.act(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=False)[0].cpu().numpy()
        nobs, r, term, trunc, _ = env.step(act)
        rb.add(obs, act, r, nobs, term)
        obs = env.reset()[0] if term or trunc else nobs
        fast(rb.sample(B))
    sync()
    return steps / (time.perf_counter() - t)


def main():
    args = cli.cli(Args, description=__doc__)
    dev = cli.setup_torch(0, args.threads, args.device)
    torch.set_default_device(dev)  # every network, buffer and batch below is made there
    res = dict(machine=dict(torch=torch.__version__, threads=args.threads, cpu=cli.cpu_model(),
               capability=torch.backends.cpu.get_cpu_capability(), device=str(dev),
               gpu=torch.cuda.get_device_name(dev) if dev.type == "cuda" else None), updates=args.updates)
    peak = matmul_peak()
    res["matmul_peak_gflops"] = peak
    for name in (CASES if args.which == "all" else [args.which]):
        make_fast, make_plain, plain_update = CASES[name]
        net, fast = make_fast(0)
        ref = make_plain(net)
        bs = batches(args.warmup + args.updates, seed=1)
        plain = (lambda b, ref=ref, pu=plain_update: pu(ref, b))
        # a compiled update's FLOPs are its eager twin's (the counter sees only what the dispatcher runs)
        flops = flops_per_update(CASES[name.removesuffix("_compile")][0](0)[1] if name.endswith("_compile") else fast, bs[0])
        for b in bs[:args.warmup]:
            fast(b)
            plain(b)
        t_fast, t_plain = [], []
        for _ in range(args.repeats):  # alternate, so that a busy neighbour hurts both alike
            t_plain.append(time_updates(plain, bs[args.warmup:]))
            t_fast.append(time_updates(fast, bs[args.warmup:]))
        tf, tp = min(t_fast) / args.updates, min(t_plain) / args.updates
        share = matmul_share(fast, bs[args.warmup:args.warmup + 20])
        res[name] = dict(updates_per_s=1 / tf, ms_per_update=1000 * tf, plain_updates_per_s=1 / tp,
                         plain_ms_per_update=1000 * tp, speedup=tp / tf, gflop_per_update=flops / 1e9,
                         fraction_of_matmul_peak=flops / tf / 1e9 / peak, matmul_ms=1000 * tf * share,
                         speedup_ceiling=tp / tf / share)
    if args.loop_steps:
        res["online_loop_env_steps_per_s"] = online_loop_rate(args.loop_steps)
        res["online_loop_bf16_env_steps_per_s"] = online_loop_rate(args.loop_steps, bf16=True)
        if args.which in ("all", "aca_online_compile"):
            res["online_loop_compile_env_steps_per_s"] = online_loop_rate(args.loop_steps, compile=True)
    if args.eval_cost:
        res["evaluation_10_episodes_s"], res["evaluation_env_steps"] = eval_cost()
    res["sample_ms"] = sample_cost()
    if args.loop_steps and args.eval_cost:
        for key, off, on in (("fp32", "sac_ml", "online_loop_env_steps_per_s"),
                             ("bf16", "sac_ml_bf16", "online_loop_bf16_env_steps_per_s"),
                             ("compile", "sac_ml_compile", "online_loop_compile_env_steps_per_s")):
            if off in res and on in res:
                res[f"protocol_estimate_{key}_s"] = protocol_estimate(res, off, on)
    if args.json:
        print(json.dumps(res))
        return
    print(f"machine: {res['machine']}, matmul peak {peak:.0f} GFLOP/s (fp32, measured now)")
    print(f"{'update':<16}{'ours upd/s':>12}{'ms':>8}{'plain upd/s':>13}{'ms':>8}{'speedup':>9}{'GFLOP':>8}{'% peak':>8}"
          f"{'matmul ms':>11}{'ceiling':>9}")
    for name in CASES:
        if name in res:
            r = res[name]
            print(f"{name:<16}{r['updates_per_s']:>12.1f}{r['ms_per_update']:>8.2f}{r['plain_updates_per_s']:>13.1f}"
                  f"{r['plain_ms_per_update']:>8.2f}{r['speedup']:>8.2f}x{r['gflop_per_update']:>8.2f}"
                  f"{100 * r['fraction_of_matmul_peak']:>7.0f}%{r['matmul_ms']:>11.2f}{r['speedup_ceiling']:>8.2f}x")
    print("matmul ms: our ms x the share of its time inside matmul kernels (profiled); ceiling: plain ms / "
          "matmul ms, the speedup if all else took no time")
    if "online_loop_env_steps_per_s" in res:
        print(f"online ACA loop: {res['online_loop_env_steps_per_s']:.1f} env steps/s (one update each)")
    if "online_loop_bf16_env_steps_per_s" in res:
        print(f"online ACA loop --bf16: {res['online_loop_bf16_env_steps_per_s']:.1f} env steps/s")
    if "online_loop_compile_env_steps_per_s" in res:
        print(f"online ACA loop --compile: {res['online_loop_compile_env_steps_per_s']:.1f} env steps/s")
    if "evaluation_10_episodes_s" in res:
        print(f"one evaluation (10 episodes, batched): {res['evaluation_10_episodes_s']:.2f} s "
              f"for {res['evaluation_env_steps']} env steps")
    print(f"one offline minibatch of {B} from 1M transitions: {res['sample_ms']:.2f} ms")
    for key in ("fp32", "bf16", "compile"):
        if f"protocol_estimate_{key}_s" in res:
            print(f"paper protocol estimate ({key}): {res[f'protocol_estimate_{key}_s'] / 3600:.2f} h "
                  f"(500k SAC+ML updates + sampling, 600 evaluations, 100k online steps; alignment not included)")


PROTOCOL = dict(offline_updates=500_000, online_steps=100_000, eval_every=1000)


def protocol_estimate(res: dict, offline_case: str, online_key: str) -> float:
    """Seconds for the paper's protocol for one dataset and seed from this run's rates: 500k SAC+ML
    updates (each with its minibatch draw), an evaluation every 1000 steps of both phases, 100k steps
    of the whole online loop. The evaluation cost is the 10-episode one timed above (long episodes)."""
    p = PROTOCOL
    evals = (p["offline_updates"] + p["online_steps"]) // p["eval_every"]
    offline = p["offline_updates"] * (res[offline_case]["ms_per_update"] + res["sample_ms"]) / 1000
    return offline + evals * res["evaluation_10_episodes_s"] + p["online_steps"] / res[online_key]


def sample_cost(n: int = 300) -> float:
    """ms per minibatch draw from a replay buffer holding 1M transitions (what sac_ml.py draws from)."""
    rb = replay.ReplayBuffer(OBS, ACT, 1_000_000, torch.get_default_device())
    g = np.random.default_rng(0)
    for _ in range(10):
        k = 100_000
        rb.add_batch(g.standard_normal((k, OBS), np.float32), g.uniform(-1, 1, (k, ACT)).astype(np.float32),
                     g.standard_normal(k).astype(np.float32), g.standard_normal((k, OBS), np.float32),
                     np.zeros(k, np.float32))
    for _ in range(20):
        rb.sample(B)
    sync()
    t = time.perf_counter()
    for _ in range(n):
        rb.sample(B)
    sync()
    return 1000 * (time.perf_counter() - t) / n


def eval_cost():
    """One 10-episode evaluation with the committed hopper expert snapshot (long episodes) if any."""
    actor = sac_ml.Actor(OBS, ACT)
    try:
        picks = agents.pick_snapshots(agents.agent_manifest("hopper"))
        actor = make_dataset.load_snapshot_policy("hopper", picks["expert"], agents.agents_dir() / "hopper")
    except cli.UserError:
        pass
    t = time.perf_counter()
    _, lens = envs.evaluate(actor, "Hopper-v4", 10, seed=0)
    return time.perf_counter() - t, int(lens.sum())


if __name__ == "__main__":
    cli.run_main(main)
