"""--compile: the update under torch.compile (torch 2.13 compiles each loss as its own graph: it breaks
the graph at every zero_grad and backward) computes what the eager update computes. Both run the same updates from the same
parameters on the same batches, with the policy's noise fixed per shape (a compiled update draws
from the compiled generator otherwise); then every loss, every parameter and every Adam moment are
compared. Tolerance: losses and outputs to 1e-4 relative (1e-5 absolute); parameters to 2e-4
absolute and Adam's moments to 1e-3 of their largest entry after 5 updates (float reassociation in
the fused kernels; an Adam step moves a weight by up to lr = 3e-4, so a wrong gradient, a wrong bias
correction or a skipped step each fail it)."""

import copy
import json
import math
import sys
import types
from types import SimpleNamespace

import pytest
import torch

from conftest import ROOT

sys.path.insert(0, str(ROOT / "baselines"))
import aca_online  # noqa: E402
import awac  # noqa: E402
import balanced_replay as br  # noqa: E402
import cql  # noqa: E402
import sac  # noqa: E402
import sac_ml  # noqa: E402

OD, AD, B, N = 5, 2, 32, 5
NS = 10  # CQL's sampled actions per state
NOISE = {(B, AD): torch.randn(B, AD, generator=torch.Generator().manual_seed(11)),  # module-level: the graph reads it
         (B * NS, AD): torch.randn(B * NS, AD, generator=torch.Generator().manual_seed(12))}
UNIFORM = {(B * NS, AD): torch.rand(B * NS, AD, generator=torch.Generator().manual_seed(13))}


def fixed_rand(*size, **kw):
    return UNIFORM[tuple(size)]


@pytest.fixture
def fixed_noise(monkeypatch):
    """Every SquashedGaussian.sample of a script uses one fixed standard normal per shape."""
    def patch(mod):
        orig = mod.SquashedGaussian.sample

        def sample(self, noise=None, **kw):  # with_u=, where the script's copy has it
            return orig(self, NOISE[tuple(self.mu.shape)], **kw)
        monkeypatch.setattr(mod.SquashedGaussian, "sample", sample)
    return patch


def batches(n=N):
    g = torch.Generator().manual_seed(3)
    return [(torch.randn(B, OD, generator=g), torch.rand(B, AD, generator=g) * 1.8 - 0.9, torch.randn(B, generator=g),
             torch.randn(B, OD, generator=g), (torch.rand(B, generator=g) < 0.2).float()) for _ in range(n)]


def adam(params):
    return torch.optim.Adam(params, lr=3e-4, fused=True)


def named_parameters(net):
    """Every parameter and learned scalar of an update's networks (a SimpleNamespace), by name."""
    for name, m in vars(net).items():
        if isinstance(m, torch.nn.Module):
            yield from ((f"{name}.{n}", p) for n, p in m.named_parameters())
        else:
            yield name, m


def compare(eager, comp):
    (net_e, opts_e, outs_e), (net_c, opts_c, outs_c) = eager, comp
    for oe, oc in zip(outs_e, outs_c):
        for k in oe:
            torch.testing.assert_close(oc[k].detach(), oe[k].detach(), rtol=1e-4, atol=1e-5, msg=lambda m, k=k: f"{k}: {m}")
    for (name, pe), (_, pc) in zip(named_parameters(net_e), named_parameters(net_c)):
        torch.testing.assert_close(pc, pe, rtol=0, atol=2e-4, msg=lambda m, name=name: f"{name}: {m}")
    for role in opts_e:
        se, sc = opts_e[role].state_dict()["state"], opts_c[role].state_dict()["state"]
        assert se.keys() == sc.keys(), role
        for i in se:
            assert float(sc[i]["step"]) == float(se[i]["step"]) == N, role
            for m in ("exp_avg", "exp_avg_sq"):  # to 1e-3 of the moment's largest entry
                err, scale = (sc[i][m] - se[i][m]).abs().max(), se[i][m].abs().max()
                assert err <= 1e-3 * scale + 1e-12, f"{role} {m}: {float(err)} against {float(scale)}"


def sac_ml_nets():
    torch.manual_seed(0)
    actor, qf, zf = sac_ml.Actor(OD, AD), sac_ml.Twin(OD + AD), sac_ml.Twin(OD)
    la = torch.tensor([math.log(0.5)], requires_grad=True)
    opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()), z=adam(zf.parameters()),
                temperature=adam([la]))
    return SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), zf=zf, log_alpha=la), opts


@pytest.mark.parametrize("order", ["authors", "joint"])
def test_sac_ml_compiled_equals_eager(fixed_noise, order):
    fixed_noise(sac_ml)
    args = sac_ml.Args(update_order=order)
    runs = []
    for compiled in (False, True):
        net, opts = sac_ml_nets()
        fn = torch.compile(sac_ml.update) if compiled else sac_ml.update
        runs.append((net, opts, [fn(net, opts, b, args, -float(AD)) for b in batches()]))
    compare(*runs)


def test_aca_online_compiled_equals_eager(fixed_noise):
    """k changes every update (a 0-dim tensor, as the script passes it); the gradient clip is active."""
    fixed_noise(aca_online)
    args = aca_online.Args(ckpt="unused", actor_grad_clip=0.05, rho=0.8)
    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        actor0 = aca_online.Actor(OD, AD).requires_grad_(False)
        actor = copy.deepcopy(actor0).requires_grad_(True)
        with torch.no_grad():
            for p in actor.parameters():
                p.add_(0.05 * torch.randn_like(p))
        rf, la = aca_online.Twin(OD + AD), torch.tensor([0.0], requires_grad=True)
        net = SimpleNamespace(actor=actor, actor0=actor0, rf=rf, rf_target=copy.deepcopy(rf).requires_grad_(False), log_alpha=la)
        opts = dict(actor=adam(actor.parameters()), critic=adam(rf.parameters()), temperature=adam([la]))
        fn = torch.compile(aca_online.update) if compiled else aca_online.update
        k, outs = torch.zeros(()), []
        for i, b in enumerate(batches()):
            outs.append(fn(net, opts, b, k.fill_(0.9 - 0.01 * i), 5.0, args, -float(AD)))
        assert outs[-1]["grad_norm"] > 0.05  # the clip acted
        runs.append((net, opts, outs))
    compare(*runs)


def test_sac_compiled_equals_eager(fixed_noise):
    fixed_noise(sac)
    args = sac.Args()
    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        actor, qf = sac.Actor(OD, AD), sac.Twin(OD + AD)
        la = torch.tensor([0.0], requires_grad=True)
        net = SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), log_alpha=la)
        opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()), temperature=adam([la]))
        fn = torch.compile(sac.update) if compiled else sac.update
        runs.append((net, opts, [fn(net, opts, b, args, -float(AD)) for b in batches()]))
    compare(*runs)


def test_cql_compiled_equals_eager(fixed_noise, monkeypatch):
    """CQL's Lagrange step runs between the critic's forward and its step."""
    fixed_noise(cql)
    fixed_torch = types.ModuleType("torch_with_fixed_rand")  # torch, with torch.rand fixed per shape
    fixed_torch.__dict__.update(torch.__dict__)
    fixed_torch.rand = fixed_rand
    monkeypatch.setattr(cql, "torch", fixed_torch)
    args = cql.Args(n_action_samples=NS)
    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        actor, qf = cql.Actor(OD, AD), cql.Twin(OD + AD)
        lt, ll = torch.tensor([0.0], requires_grad=True), torch.tensor([0.3], requires_grad=True)
        net = SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), log_temp=lt, log_lagrange=ll)
        opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()), temperature=adam([lt]),
                    lagrange=adam([ll]))
        fn = torch.compile(cql.update) if compiled else cql.update
        runs.append((net, opts, [fn(net, opts, b, args) for b in batches()]))
    assert runs[0][0].log_lagrange.item() != 0.3  # the multiplier moved
    torch.testing.assert_close(runs[1][0].log_lagrange, runs[0][0].log_lagrange, rtol=0, atol=2e-4)
    compare(*runs)


def test_awac_compiled_equals_eager(monkeypatch):
    """AWAC: the critic's step, then the actor's on advantage weights from the stepped critic; the
    actor's Adam with weight decay (large here, so that a step that ignored it would differ), the
    critic's without (the default path)."""
    actor_wd = 0.5
    def sample(self, obs):
        mean, log_std = self(obs)
        return (mean + log_std.exp() * NOISE[tuple(mean.shape)]).clamp(-1.0, 1.0)
    monkeypatch.setattr(awac.AWACPolicy, "sample", sample)
    args = awac.Args()
    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        actor, qf = awac.AWACPolicy(OD, AD), awac.Twin(OD + AD)
        net = SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False))
        opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=3e-4, weight_decay=actor_wd, fused=True),
                    critic=adam(qf.parameters()))
        fn = torch.compile(awac.update) if compiled else awac.update
        runs.append((net, opts, [fn(net, opts, b, args) for b in batches()]))
    compare(*runs)


def test_balanced_replay_compiled_equals_eager(fixed_noise, monkeypatch):
    """CQL->BR: SAC, then the density net on FIFO samples, then the new priorities, in one graph.
    The online FIFO grows by a row before each update, as in the script: the graph is compiled
    twice (the second time with the FIFO's size symbolic) and never again (a third compilation
    fails under the "fail_on_recompile" stance). FIFO draws are fixed rows that depend on the size."""
    fixed_noise(br)
    monkeypatch.setattr(br.FIFO, "sample", lambda self, n: (self.s[torch.arange(n) % self.size],
                                                            self.a[torch.arange(n) % self.size]))
    args = br.Args(ckpt="unused", batch_size=B)
    g = torch.Generator().manual_seed(5)
    rows = torch.randn(N + 40, OD, generator=g), torch.rand(N + 40, AD, generator=g) * 1.8 - 0.9
    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        actor, qf, wnet = br.Actor(OD, AD), br.Twin(OD + AD), br.DensityRatio(OD + AD)
        la = torch.tensor([0.0], requires_grad=True)
        net = SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf).requires_grad_(False), log_alpha=la, wnet=wnet)
        opts = dict(actor=adam(actor.parameters()), critic=adam(qf.parameters()), temperature=adam([la]),
                    density=adam(wnet.parameters()))
        off, on = br.FIFO(OD, AD, 40, "cpu"), br.FIFO(OD, AD, 40, "cpu")
        off.add(rows[0][:40], rows[1][:40])
        fn = torch.compile(br.update) if compiled else br.update
        outs = []
        for i, b in enumerate(batches()):
            on.add(rows[0][40 + i:41 + i], rows[1][40 + i:41 + i])
            with torch.compiler.set_stance("fail_on_recompile" if compiled and i >= 2 else "default"):
                outs.append(fn(net, opts, b, off, on, args, -float(AD)))
        runs.append((net, opts, outs))
    assert not torch.equal(runs[0][2][0]["priorities"], runs[0][2][-1]["priorities"])  # the density net moved them
    compare(*runs)


def test_compiled_runs_checkpoint_resume_and_hand_over(tmp_path):
    """sac_ml.py --compile writes a checkpoint that an eager --resume continues (Adam states
    included), that align.py reads, and aca_online.py --compile trains from the aligned critic."""
    from conftest import run_script, write_d4rl
    data = write_d4rl(tmp_path / "hopper_medium-v2.hdf5", n=600)
    off = tmp_path / "off"
    common = ("--dataset", data, "--env", "hopper", "--eval-every", 0, "--eval-episodes", 1, "--run-dir", off)
    p = run_script("sac_ml.py", *common, "--total-steps", 20, "--compile")
    assert p.returncode == 0, p.stderr[-3000:]
    blob = torch.load(off / "offline.pt", map_location="cpu", weights_only=False)
    assert {float(s["step"]) for s in blob["optimizers"]["critic"]["state"].values()} == {20.0}
    p = run_script("sac_ml.py", *common, "--total-steps", 30, "--resume")
    assert p.returncode == 0, p.stderr[-3000:]
    blob = torch.load(off / "offline.pt", map_location="cpu", weights_only=False)
    assert {float(s["step"]) for s in blob["optimizers"]["critic"]["state"].values()} == {30.0}
    p = run_script("align.py", "--ckpt", off / "offline.pt", "--z-steps", 10)
    assert p.returncode == 0, p.stderr[-3000:]
    on = tmp_path / "on"
    p = run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--run-dir", on, "--total-steps", 300,
                   "--eval-every", 0, "--eval-episodes", 1, "--compile")
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads((on / "summary.json").read_text())
    assert summary["steps"] == 300
