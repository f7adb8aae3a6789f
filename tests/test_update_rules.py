"""Every update rule against a second computation written from the paper's equations (d3rlpy's and
Off2OnRL's formulas where the spec says so): one update from fixed parameters and a fixed batch,
then every loss and every parameter compared, at settings where each term matters (k != 1,
rho != 1, alpha != 1, beta with the clip active for some actions, terminal rows).

The reference shares no code with the scripts: networks are evaluated from their weight tensors,
log-densities from the Normal density, and Adam's first step is written out
(p <- p - lr g / (|g| + eps)). All in float64. Random draws are made order-independent: within a
test, torch.randn_like and torch.rand return one fixed tensor per shape, so every sample of a batch
uses the same noise whichever loss draws it first."""

import copy
import math
import sys
import zlib
from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

from conftest import ROOT
from aca_common import replay

sys.path.insert(0, str(ROOT / "baselines"))
import aca_online  # noqa: E402
import awac  # noqa: E402
import balanced_replay as br  # noqa: E402
import cql  # noqa: E402
import sac  # noqa: E402
import sac_ml  # noqa: E402

OD, AD, B = 4, 2, 32
LR, EPS, GAMMA, TAU = 3e-4, 1e-8, 0.99, 0.005
DT = torch.float64


@pytest.fixture
def noise(monkeypatch):
    """torch.randn_like / torch.rand give one fixed tensor per shape (see the module docstring)."""
    cache = {}
    randn, rand = torch.randn, torch.rand

    def fixed(shape, kind):
        key = (tuple(int(x) for x in shape), kind)
        if key not in cache:
            g = torch.Generator().manual_seed(zlib.crc32(repr(key).encode()))
            cache[key] = (randn if kind == "n" else rand)(key[0], generator=g, dtype=DT)
        return cache[key].clone()

    def randn_like(x, **kw):
        return fixed(x.shape, "n").to(x.dtype)

    def rand_(*size, **kw):
        size = size[0] if len(size) == 1 and isinstance(size[0], (tuple, list, torch.Size)) else size
        return fixed(size, "u").to(kw.get("dtype") or torch.get_default_dtype())

    monkeypatch.setattr(torch, "randn_like", randn_like)
    monkeypatch.setattr(torch, "rand", rand_)
    torch.set_default_dtype(DT)  # the scripts' torch.rand draws and constants in float64 too
    yield fixed
    torch.set_default_dtype(torch.float32)


# ---- the reference: weights in, numbers out --------------------------------------------------
def twin_member(tw, i, x):
    """Member i of a batched twin [in, h, h, 1] from its weight tensors: (B, in) -> (B,)."""
    h = torch.relu(x @ tw["w.0"][i] + tw["b.0"][i, 0])
    h = torch.relu(h @ tw["w.1"][i] + tw["b.1"][i, 0])
    return (h @ tw["w.2"][i] + tw["b.2"][i, 0]).squeeze(-1)


def twin_all(tw, x):
    return torch.stack([twin_member(tw, i, x) for i in range(2)])


def policy(P, s):
    """The squashed-Gaussian policy's mean and log_std from its Linear weights (log_std clamped)."""
    h = torch.relu(s @ P["trunk.0.weight"].T + P["trunk.0.bias"])
    h = torch.relu(h @ P["trunk.2.weight"].T + P["trunk.2.bias"])
    mu = h @ P["mu.weight"].T + P["mu.bias"]
    return mu, (h @ P["log_std.weight"].T + P["log_std.bias"]).clamp(-20.0, 2.0)


def logp_u(mu, log_std, u):
    """log pi(tanh u): the Normal log-density of u minus log |d tanh(u)/du| = log(1 - tanh(u)^2)."""
    sd = log_std.exp()
    gauss = (-0.5 * ((u - mu) / sd) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    return gauss - torch.log(1 - torch.tanh(u) ** 2).sum(-1)


def logp_a(mu, log_std, a):
    return logp_u(mu, log_std, torch.atanh(a))


def adam_first_step(p, g, lr=LR):
    return p - lr * g / (g.abs() + EPS)


def leaves(state: dict) -> dict:
    return {k: v.detach().clone().requires_grad_(True) for k, v in state.items()}


def grads(loss, params: dict) -> dict:
    gs = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
    return {k: torch.zeros_like(v) if g is None else g for (k, v), g in zip(params.items(), gs)}


def stepped(params: dict, g: dict, lr=LR) -> dict:
    return {k: adam_first_step(v.detach(), g[k], lr) for k, v in params.items()}


def polyak(target: dict, online: dict) -> dict:
    return {k: target[k] + TAU * (online[k] - target[k]) for k in target}


def assert_params(module, expect: dict, rtol=1e-7, atol=1e-10):
    got = {k: v.detach() for k, v in module.state_dict().items()}
    assert set(got) == set(expect)
    for k in got:
        torch.testing.assert_close(got[k], expect[k].detach(), rtol=rtol, atol=atol, msg=k)


def assert_moved(module, before: dict):
    """Guards the comparison itself: the update did move these parameters."""
    assert any(not torch.equal(v, before[k]) for k, v in module.state_dict().items())


def batch(seed=1, terminal_rows=(1, 5, 9)):
    g = torch.Generator().manual_seed(seed)
    s, s2 = torch.randn(B, OD, generator=g, dtype=DT), torch.randn(B, OD, generator=g, dtype=DT)
    a = torch.rand(B, AD, generator=g, dtype=DT) * 1.8 - 0.9
    r = torch.randn(B, generator=g, dtype=DT)
    d = torch.zeros(B, dtype=DT)
    d[list(terminal_rows)] = 1.0
    return s, a, r, s2, d



class HostReads(TorchFunctionMode):
    """Counts the tensor reads back to the host (`.item()`, `bool()`, `float()`, `int()`,
    `.tolist()` of a tensor), which on a GPU each stall the host until the device has caught up."""

    READS = {"item", "__bool__", "__float__", "__int__", "__index__", "tolist"}

    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.n += getattr(func, "__name__", "") in self.READS
        return func(*args, **(kwargs or {}))


def no_host_read(fn, *args):
    """fn(*args), asserting that it reads nothing back to the host (an update runs on the device
    from its minibatch to its optimiser steps)."""
    with HostReads() as reads:
        out = fn(*args)
    assert reads.n == 0, f"{fn.__module__}.{fn.__name__} read {reads.n} value(s) back to the host"
    return out

def make_actor(seed=0, mod=sac_ml):
    """The policy of script `mod` (every copy makes the same initial weights from the same seed)."""
    torch.manual_seed(seed)
    return mod.Actor(OD, AD).to(DT)


def make_twin(mod, in_dim, seed):
    torch.manual_seed(seed)
    return mod.Twin(in_dim).to(DT)


def adam(params):
    return torch.optim.Adam(params, lr=LR, fused=True)


# ---- SAC+ML (Algorithm 1, the authors' order) --------------------------------------------------
@pytest.mark.parametrize("z_target,lambda_form", [("paper", "code"), ("code", "paper"), ("consistent", "code")])
def test_sac_ml_update(noise, z_target, lambda_form):
    actor, qf, zf = make_actor(0), make_twin(sac_ml, OD + AD, 1), make_twin(sac_ml, OD, 2)
    qf_t = copy.deepcopy(qf).requires_grad_(False)
    with torch.no_grad():  # a target that differs from the online critic
        for p in qf_t.parameters():
            p.mul_(0.9)
    log_alpha = torch.tensor([math.log(0.5)], dtype=DT, requires_grad=True)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_t, zf=zf, log_alpha=log_alpha)
    opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()), z=adam(zf.parameters()),
                temperature=adam([log_alpha]))
    P, Q, Qt, Z = (leaves(m.state_dict()) for m in (actor, qf, qf_t, zf))
    la = log_alpha.detach().clone().requires_grad_(True)
    b_ = batch()
    s, a, r, s2, d = b_
    args = sac_ml.Args(z_target=z_target, lambda_form=lambda_form, omega=30.0)
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    out = no_host_read(sac_ml.update, net, opts, b_, args, -float(AD))

    # reference: temperature (11), alpha stepped first
    E = noise((B, AD), "n")
    mu, ls = policy(P, s)
    u = mu + ls.exp() * E
    alpha_loss = -(la * (logp_u(mu, ls, u).detach() - AD)).mean()
    la1 = stepped({"la": la}, grads(alpha_loss, {"la": la}))["la"]
    alpha = la1.exp()
    # critics (9)-(10) and Z (13)-(14), from the same snapshot, both stepped
    with torch.no_grad():
        mu2, ls2 = policy(P, s2)
        u2 = mu2 + ls2.exp() * E
        logp2 = logp_u(mu2, ls2, u2)
        y = r + GAMMA * (1 - d) * (twin_all(Qt, torch.cat([s2, torch.tanh(u2)], -1)).min(0).values - alpha * logp2)
    q_loss = ((twin_all(Q, torch.cat([s, a], -1)) - y) ** 2).mean(1).sum()
    with torch.no_grad():
        v2 = twin_all(Z, s2).min(0).values
        if z_target != "consistent":
            v2 = v2 + logp2
        if z_target == "code":
            v2 = v2 - alpha * logp2
        y_z = r + GAMMA * (1 - d) * v2
        logp_data = logp_a(*policy(P, s), a)
    z_loss = ((logp_data + twin_all(Z, s) - y_z) ** 2).mean(1).sum()
    Q1, Z1 = stepped(Q, grads(q_loss, Q)), stepped(Z, grads(z_loss, Z))
    # actor (7)-(8) on the stepped critic
    qb = twin_all(Q1, torch.cat([s, torch.tanh(u)], -1)).min(0).values
    if lambda_form == "code":
        lam = 30.0 / qb.abs().mean().detach()
    else:
        lam = 30.0 / twin_all(Q1, torch.cat([s, a], -1)).min(0).values.mean().detach()
    ml = logp_a(mu, ls, a).mean()
    actor_loss = lam * (alpha * logp_u(mu, ls, u) - qb).mean() - ml
    P1 = stepped(P, grads(actor_loss, P))

    for k, v in dict(alpha_loss=alpha_loss, qf_loss=q_loss, z_loss=z_loss, actor_loss=actor_loss, ml=ml, lam=lam).items():
        assert out[k].item() == pytest.approx(v.item(), rel=1e-9, abs=1e-12), k
    assert_moved(actor, before)
    assert_params(actor, P1)
    assert_params(qf, Q1)
    assert_params(zf, Z1)
    assert_params(qf_t, polyak(Qt, Q1))
    torch.testing.assert_close(log_alpha.detach(), la1.detach())


# ---- online ACA (Algorithm 3) and the critic ablations -------------------------------------------
def c_beta_ref(mu0, ls0, beta):
    sd0 = ls0.exp()
    return torch.minimum(logp_u(mu0, ls0, mu0 - beta * sd0), logp_u(mu0, ls0, mu0 + beta * sd0))


def clip_ref(x, cb):
    return F.softplus(x - cb) + cb


def reduce_ref(q, rho):
    return rho * q.min(0).values + (1 - rho) * q.max(0).values


@pytest.mark.parametrize("ablation", ["none", "bc-only"])
def test_aca_online_update(noise, ablation):
    actor0 = make_actor(0, aca_online).requires_grad_(False)
    actor = make_actor(0, aca_online)
    with torch.no_grad():  # pi != pi0
        for p in actor.parameters():
            p.add_(0.1 * torch.randn(p.shape, dtype=DT))
    rf = make_twin(aca_online, OD + AD, 3)
    rf_t = copy.deepcopy(rf).requires_grad_(False)
    with torch.no_grad():
        for p in rf_t.parameters():
            p.mul_(1.1)
    log_alpha = torch.tensor([math.log(0.4)], dtype=DT, requires_grad=True)
    net = SimpleNamespace(actor=actor, actor0=actor0, rf=rf, rf_target=rf_t, log_alpha=log_alpha)
    opts = dict(actor=adam(actor.parameters()), critic=adam(rf.parameters()), temperature=adam([log_alpha]))
    P, P0, R, Rt = (leaves(m.state_dict()) for m in (actor, actor0, rf, rf_t))
    la = log_alpha.detach().clone().requires_grad_(True)
    b_ = batch(2)
    s, a, r, s2, d = b_
    k, beta, rho = 0.6, 1.0, 0.75
    args = aca_online.Args(ckpt="", rho=rho, ablation=ablation, actor_grad_clip=0.01)
    out = no_host_read(aca_online.update, net, opts, b_, k, beta, args, -float(AD))

    E = noise((B, AD), "n")
    mu, ls = policy(P, s)
    u = mu + ls.exp() * E
    alpha_loss = -(la * (logp_u(mu, ls, u).detach() - AD)).mean()
    alpha = stepped({"la": la}, grads(alpha_loss, {"la": la}))["la"].exp()
    with torch.no_grad():
        mu0, ls0 = policy(P0, s)
        cb = c_beta_ref(mu0, ls0, beta)
        mu2, ls2 = policy(P, s2)
        u2 = mu2 + ls2.exp() * E
        v2 = reduce_ref(twin_all(Rt, torch.cat([s2, torch.tanh(u2)], -1)), rho) - alpha * logp_u(mu2, ls2, u2)
        if ablation == "none":  # Eq. 31: + k CLIP_beta(log pi0(a'|s'))
            mu02, ls02 = policy(P0, s2)
            v2 = v2 + k * clip_ref(logp_u(mu02, ls02, u2), c_beta_ref(mu02, ls02, beta))
        y = r + GAMMA * (1 - d) * v2
        prior = k * clip_ref(logp_a(mu0, ls0, a), cb) if ablation == "none" else 0.0
    q_loss = ((twin_all(R, torch.cat([s, a], -1)) + prior - y) ** 2).mean(1).sum()  # Eq. 30
    R1 = stepped(R, grads(q_loss, R))
    # actor (29): the gradient flows through log pi0(a|s) via a
    lp0 = logp_u(mu0, ls0, u)
    q_pi = k * clip_ref(lp0, cb) + reduce_ref(twin_all(R1, torch.cat([s, torch.tanh(u)], -1)), rho)
    actor_loss = (alpha * logp_u(mu, ls, u) - q_pi).mean()
    g = grads(actor_loss, P)
    norm = torch.sqrt(sum((v ** 2).sum() for v in g.values()))
    coef = min(1.0, 0.01 / (norm.item() + 1e-6))
    P1 = stepped(P, {kk: v * coef for kk, v in g.items()})

    below = (lp0 < cb).double().mean().item()
    assert 0.0 < below < 1.0  # the clip is active for some policy actions, not all
    assert coef < 1.0  # the grad-norm clip is active
    for key, v in dict(alpha_loss=alpha_loss, qf_loss=q_loss, actor_loss=actor_loss, grad_norm=norm).items():
        assert out[key].item() == pytest.approx(v.item(), rel=1e-9, abs=1e-12), key
    assert_params(actor, P1)
    assert_params(rf, R1)
    assert_params(rf_t, polyak(Rt, R1))
    assert_params(actor0, P0)  # pi0 stays frozen


# ---- SAC (the online baseline) -----------------------------------------------------------------
def sac_reference(P, Q, Qt, la, b_, E):
    """SAC's update written out: temperature (11), critic with the entropy term, actor on the
    stepped critic. Returns the three losses and the stepped critic and policy."""
    s, a, r, s2, d = b_
    mu, ls = policy(P, s)
    u = mu + ls.exp() * E
    alpha_loss = -(la * (logp_u(mu, ls, u).detach() - AD)).mean()
    alpha = stepped({"la": la}, grads(alpha_loss, {"la": la}))["la"].exp()
    with torch.no_grad():
        mu2, ls2 = policy(P, s2)
        u2 = mu2 + ls2.exp() * E
        y = r + GAMMA * (1 - d) * (twin_all(Qt, torch.cat([s2, torch.tanh(u2)], -1)).min(0).values
                                   - alpha * logp_u(mu2, ls2, u2))
    q_loss = ((twin_all(Q, torch.cat([s, a], -1)) - y) ** 2).mean(1).sum()
    Q1 = stepped(Q, grads(q_loss, Q))
    actor_loss = (alpha * logp_u(mu, ls, u) - twin_all(Q1, torch.cat([s, torch.tanh(u)], -1)).min(0).values).mean()
    return alpha_loss, q_loss, actor_loss, Q1, stepped(P, grads(actor_loss, P))


def test_sac_update(noise):
    actor, qf = make_actor(0, sac), make_twin(sac, OD + AD, 4)
    qf_t = copy.deepcopy(qf).requires_grad_(False)
    with torch.no_grad():
        for p in qf_t.parameters():
            p.mul_(0.8)
    log_alpha = torch.tensor([math.log(2.0)], dtype=DT, requires_grad=True)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_t, log_alpha=log_alpha)
    opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()), temperature=adam([log_alpha]))
    P, Q, Qt = (leaves(m.state_dict()) for m in (actor, qf, qf_t))
    la = log_alpha.detach().clone().requires_grad_(True)
    b_ = batch(3)
    s, a, r, s2, d = b_
    out = no_host_read(sac.update, net, opts, b_, sac.Args(), -float(AD))

    alpha_loss, q_loss, actor_loss, Q1, P1 = sac_reference(P, Q, Qt, la, b_, noise((B, AD), "n"))
    for key, v in dict(alpha_loss=alpha_loss, qf_loss=q_loss, actor_loss=actor_loss).items():
        assert out[key].item() == pytest.approx(v.item(), rel=1e-9, abs=1e-12), key
    assert_params(actor, P1)
    assert_params(qf, Q1)
    assert_params(qf_t, polyak(Qt, Q1))


# ---- CQL (d3rlpy 1.1) --------------------------------------------------------------------------
def test_cql_update(noise):
    n = 3
    actor, qf = make_actor(0, cql), make_twin(cql, OD + AD, 5)
    qf_t = copy.deepcopy(qf).requires_grad_(False)
    log_temp = torch.tensor([math.log(0.7)], dtype=DT, requires_grad=True)
    log_lag = torch.tensor([math.log(1.5)], dtype=DT, requires_grad=True)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_t, log_temp=log_temp, log_lagrange=log_lag)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=1e-4, fused=True), critic=adam(qf.parameters()),
                temperature=torch.optim.Adam([log_temp], lr=1e-4, fused=True), lagrange=torch.optim.Adam([log_lag], lr=1e-4, fused=True))
    P, Q, Qt = (leaves(m.state_dict()) for m in (actor, qf, qf_t))
    lt, ll = (x.detach().clone().requires_grad_(True) for x in (log_temp, log_lag))
    b_ = batch(4)
    s, a, r, s2, d = b_
    args = cql.Args(n_action_samples=n, conservative_weight=10.0, lagrange_threshold=1.0)
    out = no_host_read(cql.update, net, opts, b_, args)

    E, En, U = noise((B, AD), "n"), noise((B * n, AD), "n"), noise((B * n, AD), "u")
    mu, ls = policy(P, s)
    u = mu + ls.exp() * E
    temp_loss = -(lt * (logp_u(mu, ls, u).detach() - AD)).mean()
    temp = stepped({"t": lt}, grads(temp_loss, {"t": lt}), 1e-4)["t"].exp()
    with torch.no_grad():
        mu2, ls2 = policy(P, s2)
        y = r + GAMMA * (1 - d) * twin_all(Qt, torch.cat([s2, torch.tanh(mu2)], -1)).min(0).values

    def penalty(Qp):
        """CQL(H): per critic, logsumexp over 3n importance-corrected sampled actions at s minus
        Q(s, a_data); averaged over the critics and the batch."""
        per_critic = []
        for i in range(2):
            rows = []
            for b in range(B):
                vals = []
                for (m_, l_) in ((mu[b], ls[b]), (mu2[b], ls2[b])):
                    for j in range(n):
                        uu = (m_ + l_.exp() * En[b * n + j]).detach()
                        vals.append(twin_member(Qp, i, torch.cat([s[b], torch.tanh(uu)])[None])[0]
                                    - logp_u(m_.detach(), l_.detach(), uu))
                for j in range(n):
                    ra = U[b * n + j] * 2 - 1
                    vals.append(twin_member(Qp, i, torch.cat([s[b], ra])[None])[0] - AD * math.log(0.5))
                rows.append(torch.logsumexp(torch.stack(vals), 0) - twin_member(Qp, i, torch.cat([s[b], a[b]])[None])[0])
            per_critic.append(torch.stack(rows).mean())
        return torch.stack(per_critic).mean()

    pen = penalty(Q)
    # Lagrange multiplier: maximise alpha' (w pen - threshold), i.e. minimise its negative
    lag_loss = -(ll.exp().clamp(0, 1e6) * (10.0 * pen.detach() - 1.0))
    g_ll = grads(lag_loss, {"l": ll})["l"]
    ll1 = stepped({"l": ll}, {"l": g_ll}, 1e-4)["l"]
    td = ((twin_all(Q, torch.cat([s, a], -1)) - y) ** 2).mean(1).sum()
    q_loss = td + ll1.exp().clamp(0, 1e6) * (10.0 * pen - 1.0)
    Q1 = stepped(Q, grads(q_loss, Q))
    actor_loss = (temp * logp_u(mu, ls, u) - twin_all(Q1, torch.cat([s, torch.tanh(u)], -1)).min(0).values).mean()
    P1 = stepped(P, grads(actor_loss, P), 1e-4)

    assert 10.0 * pen.item() > 1.0 and ll1.item() > math.log(1.5)  # the multiplier rose: the gap exceeds the threshold
    for key, v in dict(temp_loss=temp_loss, penalty=pen, td=td, qf_loss=q_loss, actor_loss=actor_loss).items():
        assert out[key].item() == pytest.approx(v.item(), rel=1e-9, abs=1e-12), key
    assert log_lag.item() == pytest.approx(ll1.item(), rel=1e-12)
    assert_params(actor, P1)
    assert_params(qf, Q1)
    assert_params(qf_t, polyak(Qt, Q1))


# ---- AWAC (d3rlpy 1.1) -------------------------------------------------------------------------
def test_awac_update(noise):
    torch.manual_seed(0)
    actor = awac.AWACPolicy(OD, AD).to(DT)
    with torch.no_grad():
        actor.log_std_param.fill_(0.5)
    qf = make_twin(awac, OD + AD, 6)
    qf_t = copy.deepcopy(qf).requires_grad_(False)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_t)
    opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()))
    P, Q, Qt = (leaves(m.state_dict()) for m in (actor, qf, qf_t))
    b_ = batch(5)
    s, a, r, s2, d = b_
    out = no_host_read(awac.update, net, opts, b_, awac.Args(lam=0.5))

    E = noise((B, AD), "n")

    def gauss(Pp, x):
        h = torch.relu(x @ Pp["trunk.0.weight"].T + Pp["trunk.0.bias"])
        h = torch.relu(h @ Pp["trunk.2.weight"].T + Pp["trunk.2.bias"])
        return torch.tanh(h @ Pp["mu.weight"].T + Pp["mu.bias"]), -6.0 + 6.0 * torch.sigmoid(Pp["log_std_param"])

    with torch.no_grad():
        m2, l2 = gauss(P, s2)
        y = r + GAMMA * (1 - d) * twin_all(Qt, torch.cat([s2, (m2 + l2.exp() * E).clamp(-1, 1)], -1)).min(0).values
    q_loss = ((twin_all(Q, torch.cat([s, a], -1)) - y) ** 2).mean(1).sum()
    Q1 = stepped(Q, grads(q_loss, Q))
    m, lsd = gauss(P, s)
    with torch.no_grad():
        adv = (twin_all(Q1, torch.cat([s, a], -1)).min(0).values
               - twin_all(Q1, torch.cat([s, (m + lsd.exp() * E).clamp(-1, 1)], -1)).min(0).values)
        w = B * torch.softmax(adv / 0.5, 0)
    logp = (-0.5 * ((a - m) / lsd.exp()) ** 2 - lsd - 0.5 * math.log(2 * math.pi)).sum(-1)
    actor_loss = -(w * logp).sum()
    P1 = stepped(P, grads(actor_loss, P))
    for key, v in dict(qf_loss=q_loss, actor_loss=actor_loss).items():
        assert out[key].item() == pytest.approx(v.item(), rel=1e-9, abs=1e-12), key
    assert_params(actor, P1)
    assert_params(qf, Q1)
    assert_params(qf_t, polyak(Qt, Q1))


# ---- balanced replay (Off2OnRL) ------------------------------------------------------------------
class StubFIFO:
    def __init__(self, s, a):
        self.s, self.a = s, a

    def sample(self, n):
        return self.s[:n], self.a[:n]


def test_balanced_replay_update(noise):
    actor, qf = make_actor(0, br), make_twin(br, OD + AD, 7)
    qf_t = copy.deepcopy(qf).requires_grad_(False)
    torch.manual_seed(8)
    wnet = br.DensityRatio(OD + AD).to(DT)
    log_alpha = torch.tensor([math.log(0.3)], dtype=DT, requires_grad=True)
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_t, log_alpha=log_alpha, wnet=wnet)
    opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()), temperature=adam([log_alpha]),
                density=adam(wnet.parameters()))
    P, Q, Qt, W = (leaves(m.state_dict()) for m in (actor, qf, qf_t, wnet))
    la = log_alpha.detach().clone().requires_grad_(True)
    b_ = batch(6)
    s, a, r, s2, d = b_
    g = torch.Generator().manual_seed(9)
    off = StubFIFO(torch.randn(B, OD, generator=g, dtype=DT), torch.rand(B, AD, generator=g, dtype=DT) * 2 - 1)
    on = StubFIFO(torch.randn(B, OD, generator=g, dtype=DT) + 1, torch.rand(B, AD, generator=g, dtype=DT) * 2 - 1)
    out = no_host_read(br.update, net, opts, b_, off, on, br.Args(ckpt="", batch_size=B, temperature=5.0),
                       -float(AD))

    alpha_loss, q_loss, actor_loss, Q1, P1 = sac_reference(P, Q, Qt, la, b_, noise((B, AD), "n"))

    def w_of(Wp, ss, aa):
        h = torch.relu(torch.cat([ss, aa], -1) @ Wp["net.0.weight"].T + Wp["net.0.bias"])
        h = torch.relu(h @ Wp["net.2.weight"].T + Wp["net.2.bias"])
        return torch.relu(h @ Wp["net.4.weight"].T + Wp["net.4.bias"]).squeeze(-1)

    w_off, w_on = w_of(W, off.s, off.a), w_of(W, on.s, on.a)
    d_loss = (-torch.log(2 / (w_off + 1) + 1e-10)).mean() + (-torch.log(2 * w_on / (w_on + 1) + 1e-10)).mean()
    W1 = stepped(W, grads(d_loss, W))
    with torch.no_grad():
        prio = (w_of(W1, s, a) ** 0.2 / ((w_of(W1, off.s, off.a) ** 0.2).mean() + 1e-10)).clamp(1e-3, 1e3)
    for key, v in dict(alpha_loss=alpha_loss, qf_loss=q_loss, actor_loss=actor_loss, density_loss=d_loss).items():
        assert out[key].item() == pytest.approx(v.item(), rel=1e-9, abs=1e-12), key
    torch.testing.assert_close(out["priorities"], prio)
    assert_params(actor, P1)
    assert_params(qf, Q1)
    assert_params(wnet, W1)


def test_balanced_replay_sampler_entry_write_back_and_fifo():
    rb = replay.ReplayBuffer(OD, AD, 10, "cpu")
    rb.add_batch(*(torch.zeros(4, *sh).numpy() for sh in ((OD,), (AD,), (), (OD,), ())))
    pb = br.Prioritised(rb, 4, max_prio=2.0)
    assert pb.prio[:4].tolist() == [1.0] * 4
    i = no_host_read(pb.add, torch.zeros(OD).numpy(), torch.zeros(AD).numpy(), 0.0, torch.zeros(OD).numpy(), False)
    assert i == 4 and pb.prio[4].item() == 2.0  # new samples enter at the running max
    no_host_read(pb.set, torch.tensor([0, 1]), torch.tensor([6.0, 0.5]))
    assert pb.max_prio.item() == 6.0 and pb.prio[:5].tolist() == [6.0, 0.5, 1.0, 1.0, 2.0]
    pb.set(torch.tensor([0]), torch.tensor([0.1]))
    assert pb.max_prio.item() == 6.0  # never decreases
    pb.add(torch.zeros(OD).numpy(), torch.zeros(AD).numpy(), 0.0, torch.zeros(OD).numpy(), False)
    assert pb.prio[5].item() == 6.0
    # draws in proportion to priority: 200k draws against p_i / sum p
    torch.manual_seed(0)
    idx = pb.draw(200_000)
    freq = torch.bincount(idx, minlength=6).double() / 200_000
    p = torch.tensor([0.1, 0.5, 1.0, 1.0, 2.0, 6.0], dtype=torch.float64)
    torch.testing.assert_close(freq, p / p.sum(), atol=4e-3, rtol=0)
    assert pb.finite.item()
    pb.set(torch.tensor([2, 3]), torch.tensor([float("nan"), 3.0]))  # the NaN row kept as it was
    assert pb.prio[2].item() == 1.0 and pb.prio[3].item() == 3.0 and pb.max_prio.item() == 6.0
    assert not pb.finite.item()  # which the run's guard reads
    # the FIFO keeps the last `cap` entries
    f = br.FIFO(1, 1, 3, "cpu")
    f.add(torch.arange(5.0)[:, None], torch.arange(5.0)[:, None])
    assert f.size == 3 and sorted(f.s[:, 0].tolist()) == [2.0, 3.0, 4.0]


def test_every_mutation_of_the_mutation_check_applies_exactly_once():
    """checks/mutations.py finds each mistake's text once in its file (a refactor that moves the
    text would otherwise leave that mutation untested)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("mutations", ROOT / "checks" / "mutations.py")
    mutations = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mutations)
    assert len(mutations.MUTATIONS) >= 20
    for name, path, old, new, _ in mutations.MUTATIONS:
        assert (ROOT / path).read_text().count(old) == 1 and old != new, name


def test_replay_add_stores_what_add_batch_stores_without_a_host_read():
    """ReplayBuffer.add (one staging row, one copy, a Python-int index) keeps exactly the float32
    values add_batch keeps, wraps around at capacity, and reads nothing back to the host."""
    import numpy as np

    one, many = replay.ReplayBuffer(OD, AD, 5, "cpu"), replay.ReplayBuffer(OD, AD, 5, "cpu")
    rng = np.random.default_rng(0)
    for i in range(7):
        t = (rng.normal(size=OD), rng.normal(size=AD).astype(np.float32), float(rng.normal()), rng.normal(size=OD),
             bool(i % 3 == 0))
        no_host_read(one.add, *t)
        many.add_batch(*(np.asarray(x, dtype=np.float64)[None] for x in t[:2]), np.asarray([t[2]]),
                       np.asarray(t[3])[None], np.asarray([float(t[4])]))
    assert (one.ptr, one.size) == (many.ptr, many.size) == (2, 5)
    for k in replay.TRANSITION_FIELDS:
        assert torch.equal(getattr(one, k), getattr(many, k)), k
