"""Transfers between phases (optimiser states by role, checkpoint upgrades) and the diagnostics
that locate a drop at transfer, each against a direct computation on a tiny case."""

import copy
import json
import math
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import ROOT, run_script
from aca_common import checkpoints, runs

sys.path.insert(0, str(ROOT / "baselines"))
import aca_online  # noqa: E402
import balanced_replay as br  # noqa: E402
import sac  # noqa: E402
import sac_ml  # noqa: E402

OD, AD, B = 5, 2, 16


def normal_squashed_logp(mu, log_std, u):
    """log pi(tanh u) written from the densities: Normal log-density minus log |d tanh/du|."""
    sd = log_std.exp()
    gauss = (-0.5 * ((u - mu) / sd) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    return gauss - torch.log(1 - torch.tanh(u) ** 2).sum(-1)


def _opt(p, lr):
    return torch.optim.Adam([p], lr=lr)


def test_carry_optimizers_by_role_keeps_command_line_rates():
    torch.manual_seed(0)
    src = {r: torch.zeros(3, requires_grad=True) for r in ("actor", "critic", "temperature", "lagrange")}
    src_opts = {r: _opt(p, 1e-4) for r, p in src.items()}
    for r, p in src.items():  # give every optimiser its own, recognisable moments
        p.grad = torch.full((3,), {"actor": 1.0, "critic": 2.0, "temperature": 5.0, "lagrange": -104.0}[r])
        src_opts[r].step()
    states = {r: o.state_dict() for r, o in src_opts.items()}
    dst = {r: torch.zeros(3, requires_grad=True) for r in ("actor", "critic", "temperature")}
    dst_opts = {r: _opt(p, 3e-4) for r, p in dst.items()}
    carried = checkpoints.carry_optimizers(dst_opts, states)
    assert carried == ["actor", "critic", "temperature"]
    for r in carried:
        m = dst_opts[r].state[dst[r]]["exp_avg"]
        # Adam's first moment after one step is (1 - beta1) g
        expect = 0.1 * {"actor": 1.0, "critic": 2.0, "temperature": 5.0}[r]
        torch.testing.assert_close(m, torch.full((3,), expect))
        assert dst_opts[r].param_groups[0]["lr"] == 3e-4  # the command line's, not the saved 1e-4


def test_version1_cql_checkpoint_maps_optimisers_by_role():
    """In version 1 a CQL checkpoint's optimiser `alpha` was the Lagrange multiplier's and `temp` the
    temperature's; elsewhere `alpha` was the temperature's."""
    v1 = dict(format=checkpoints.CKPT_FORMAT, version=1, phase="offline", algo="cql", log_alpha=torch.tensor([0.5]),
              log_cql_alpha=torch.tensor([2.0]), optimizers=dict(actor="A", qf="Q", temp="T", alpha="L"))
    up = checkpoints.upgrade_v1(v1)
    assert up["optimizers"] == dict(actor="A", critic="Q", temperature="T", lagrange="L")
    assert float(up["log_temperature"]) == 0.5 and float(up["log_lagrange"]) == 2.0 and up["version"] == 2
    v1s = dict(v1, algo="sac_ml", optimizers=dict(actor="A", qf="Q", zf="Z", alpha="T"))
    v1s.pop("log_cql_alpha")
    assert checkpoints.upgrade_v1(v1s)["optimizers"] == dict(actor="A", critic="Q", z="Z", temperature="T")


def test_balanced_replay_priorities_all_zero_density_stay_finite():
    """Off2OnRL: w^(1/T) / (mean(w_off^(1/T)) + 1e-10), clamped to [1e-3, 1e3]."""
    w_off = torch.zeros(8)
    p = br.priorities(torch.tensor([0.0, 0.5, 2.0]), w_off, 5.0)
    assert torch.isfinite(p).all()
    expect = [min(max(w ** 0.2 / 1e-10, 1e-3), 1e3) for w in (0.0, 0.5, 2.0)]
    torch.testing.assert_close(p, torch.tensor(expect))
    w_off = torch.tensor([1.0, 4.0])
    ref = 3.0 ** 0.2 / ((1 + 4 ** 0.2) / 2 + 1e-10)
    torch.testing.assert_close(br.priorities(torch.tensor([3.0]), w_off, 5.0), torch.tensor([ref]))


def _sac_ml_net(seed=0):
    torch.manual_seed(seed)
    actor = sac_ml.Actor(OD, AD)
    qf = sac_ml.Twin(OD + AD)
    return SimpleNamespace(actor=actor, qf=qf, qf_target=copy.deepcopy(qf), zf=sac_ml.Twin(OD),
                           log_alpha=torch.zeros(1, requires_grad=True))


def _batch(seed=1, b=B):
    g = torch.Generator().manual_seed(seed)
    s, s2 = torch.randn(b, OD, generator=g), torch.randn(b, OD, generator=g)
    a = torch.rand(b, AD, generator=g) * 1.8 - 0.9
    r = torch.randn(b, generator=g)
    d = (torch.rand(b, generator=g) < 0.3).float()
    return s, a, r, s2, d


@pytest.mark.parametrize("z_target", ["paper", "consistent"])
def test_z_residual_against_direct_formula(z_target):
    """Eq. 13's residual log pi(a|s) + Z_i(s) - y_Z with y_Z of Eq. 14 (paper) or r + g(1-d) min Z(s')
    (consistent); the loss is the sum over both Z of the mean square."""
    net = _sac_ml_net()
    batch = _batch()
    s, a, r, s2, d = batch
    torch.manual_seed(5)
    loss, res = sac_ml.z_loss_fn(net, batch, net.actor.dist(s), net.actor.dist(s2), 0.7, 0.99, z_target)
    torch.manual_seed(5)
    mu, ls = net.actor(s)
    u_data = torch.atanh(a)
    logp_data = normal_squashed_logp(mu, ls, u_data)
    mu2, ls2 = net.actor(s2)
    u2 = mu2 + ls2.exp() * torch.randn_like(mu2)
    zmin2 = torch.stack([net.zf(s2[i:i + 1])[:, 0] for i in range(B)], 1).min(0).values
    v2 = zmin2 + (normal_squashed_logp(mu2, ls2, u2) if z_target == "paper" else 0.0)
    y = r + 0.99 * (1 - d) * v2
    expect = logp_data + net.zf(s) - y
    torch.testing.assert_close(res, expect.detach(), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(loss, expect.pow(2).mean(1).sum().detach(), rtol=1e-4, atol=1e-4)
    diag = sac_ml.diagnostics(dict(lam=torch.tensor(3.0), ml=logp_data.mean(), alpha=torch.tensor(0.7), z_res=res))
    assert diag["z_res_mean"] == pytest.approx(expect.mean().item(), rel=1e-4, abs=1e-5)
    assert diag["z_res_sq"] == pytest.approx(loss.item() / 2, rel=1e-4)


def test_lambda_as_used_against_direct_formula():
    """Eq. 8 in the authors' form: lambda = omega / mean |min_i Q_i(s, b)|, b ~ pi(s) reparameterised."""
    net = _sac_ml_net()
    s, a = _batch()[:2]
    torch.manual_seed(9)
    _, ml, lam = sac_ml.actor_loss_fn(net, net.actor.dist(s), s, a, 1.0, 30.0, "code")
    torch.manual_seed(9)
    mu, ls = net.actor(s)
    b = torch.tanh(mu + ls.exp() * torch.randn_like(mu))
    q = net.qf(torch.cat([s, b], -1)).min(0).values
    assert lam.item() == pytest.approx(30.0 / q.abs().mean().item(), rel=1e-5)
    assert ml.item() == pytest.approx(normal_squashed_logp(mu, ls, torch.atanh(a)).mean().item(), rel=1e-5)


def _aca_net(seed=0):
    torch.manual_seed(seed)
    actor0 = aca_online.Actor(OD, AD).double()
    actor = copy.deepcopy(actor0)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))  # pi != pi0, so that the drift is not 0
    rf = aca_online.Twin(OD + AD).double()
    return SimpleNamespace(actor=actor, actor0=actor0.requires_grad_(False), rf=rf,
                           rf_target=copy.deepcopy(rf), log_alpha=torch.zeros(1, dtype=torch.float64, requires_grad=True))


def test_online_aca_diagnostics_against_direct_computation():
    net = _aca_net()
    batch = tuple(x.double() for x in _batch(b=64))
    s = batch[0]
    k, beta = 0.7, 1.0  # beta small enough that the barrier is active for some policy actions
    out = dict(q=torch.randn(2, 64, dtype=torch.float64), y=torch.randn(64, dtype=torch.float64),
               alpha=torch.tensor(0.3))
    states = torch.randn(50, OD, dtype=torch.float64)
    gen = torch.Generator().manual_seed(123)
    diag = aca_online.diagnostics(net, batch, out, k, beta, aca_online.Args(ckpt=""), states, gen)
    td = out["q"] - out["y"]
    assert diag["td_mean"] == pytest.approx(td.mean().item()) and diag["td_std"] == pytest.approx(td.std().item())
    assert diag["k"] == k and diag["alpha"] == pytest.approx(0.3)
    # the same policy actions, from the same generator state
    gen.manual_seed(123)
    mu, ls = net.actor(s)
    u = (mu + ls.exp() * torch.randn(mu.shape, generator=gen)).detach()
    mu0, ls0 = net.actor0(s)
    sd0 = ls0.exp()
    cb = torch.minimum(normal_squashed_logp(mu0, ls0, mu0 - beta * sd0), normal_squashed_logp(mu0, ls0, mu0 + beta * sd0))
    below = (normal_squashed_logp(mu0, ls0, u) < cb).double().mean().item()
    assert 0 < below < 1 and diag["barrier_frac"] == pytest.approx(below)

    # action-gradients (w.r.t. the pre-tanh action) by central finite differences, in float64
    def fd_grad_norm(f, eps=1e-5):
        g = torch.zeros_like(u)
        for j in range(AD):
            e = torch.zeros_like(u)
            e[:, j] = eps
            g[:, j] = (f(u + e) - f(u - e)) / (2 * eps)
        return g.norm(dim=-1).mean().item()

    with torch.no_grad():
        def r_min(x):
            return net.rf(torch.cat([s, torch.tanh(x)], -1)).min(0).values

        def prior(x):
            z = normal_squashed_logp(mu0, ls0, x)
            return k * (torch.nn.functional.softplus(z - cb) + cb)

        assert diag["grad_r_norm"] == pytest.approx(fd_grad_norm(r_min), rel=1e-4)
        assert diag["grad_prior_norm"] == pytest.approx(fd_grad_norm(prior), rel=1e-4)
        m, l_ = net.actor(states)
        m0, l0 = net.actor0(states)
        drift = sum((((m[i] - m0[i]) / l0[i].exp()) ** 2).sum().item() for i in range(50)) / 50
    assert drift > 0 and diag["drift"] == pytest.approx(drift, rel=1e-6)


@pytest.mark.parametrize("script", ["sac", "balanced_replay"])
def test_sac_and_balanced_replay_diagnostics_against_direct_computation(script):
    """SAC's and CQL->BR's diagnostics: TD error, alpha, the action-gradient of min Q (w.r.t. the
    pre-tanh action, by finite differences), the drift from the offline policy, and (BR) the
    values it is handed."""
    mod = {"sac": sac, "balanced_replay": br}[script]
    torch.manual_seed(0)
    actor0 = mod.Actor(OD, AD).double()
    actor = copy.deepcopy(actor0)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    net = SimpleNamespace(actor=actor, actor0=actor0.requires_grad_(False), qf=mod.Twin(OD + AD).double())
    batch = tuple(x.double() for x in _batch(b=64))
    s = batch[0]
    out = dict(q=torch.randn(2, 64, dtype=torch.float64), y=torch.randn(64, dtype=torch.float64), alpha=torch.tensor(0.3))
    states = torch.randn(50, OD, dtype=torch.float64)
    gen = torch.Generator().manual_seed(7)
    if script == "sac":
        diag = sac.diagnostics(net, batch, out, states, gen)
    else:
        diag = br.diagnostics(net, batch, out, 0.25, 12.5, states, gen)
        assert diag["online_frac"] == 0.25 and diag["max_priority"] == 12.5
    td = out["q"] - out["y"]
    assert diag["td_mean"] == pytest.approx(td.mean().item()) and diag["td_std"] == pytest.approx(td.std().item())
    assert diag["alpha"] == pytest.approx(0.3)
    gen.manual_seed(7)
    mu, ls = actor(s)
    u = (mu + ls.exp() * torch.randn(mu.shape, generator=gen)).detach()
    with torch.no_grad():
        def q_min(x):
            return net.qf(torch.cat([s, torch.tanh(x)], -1)).min(0).values
        g = torch.zeros_like(u)
        for j in range(AD):
            e = torch.zeros_like(u)
            e[:, j] = 1e-5
            g[:, j] = (q_min(u + e) - q_min(u - e)) / 2e-5
        m, l_ = actor(states)
        m0, l0 = actor0(states)
        drift = sum((((m[i] - m0[i]) / l0[i].exp()) ** 2).sum().item() for i in range(50)) / 50
    assert diag["grad_q_norm"] == pytest.approx(g.norm(dim=-1).mean().item(), rel=1e-4)
    assert drift > 0 and diag["drift"] == pytest.approx(drift, rel=1e-6)


def test_run_log_diagnostics_writes_csv_and_truncates_on_resume(tmp_path):
    run = runs.Run(tmp_path / "r", dict(a=1), "x")
    for step in (10, 20, 30):
        run.log_diagnostics("online", step, dict(td_mean=step / 10, k=1.0))
    run.close()
    lines = (tmp_path / "r" / "diagnostics.csv").read_text().splitlines()
    assert lines[0] == "phase,step,td_mean,k" and lines[2] == "online,20,2.0,1.0" and len(lines) == 4
    (tmp_path / "r" / "online.pt").write_bytes(b"x")  # a checkpoint exists: --resume continues
    run = runs.Run(tmp_path / "r", dict(a=1), "x", resume=True, ckpts=("online.pt",))
    assert run.resuming
    run.truncate_evals("online", 20)
    run.close()
    assert [ln.split(",")[1] for ln in (tmp_path / "r" / "diagnostics.csv").read_text().splitlines()[1:]] == ["10", "20"]


def test_transfer_scripts_say_which_states_they_carry(tiny_data, tmp_path):
    """CQL->SAC with --carry-optimizers carries actor, critic and temperature (never the Lagrange
    multiplier's state); without the flag every state starts fresh. Online diagnostics land in
    diagnostics.csv at every evaluation."""
    d = tiny_data / "hopper-medium-replay.hdf5"
    off = tmp_path / "cql"
    p = run_script("baselines/cql.py", "--dataset", d, "--env", "hopper", "--level", "medium-replay",
                   "--total-steps", 20, "--eval-every", 0, "--eval-episodes", 1, "--run-dir", off)
    assert p.returncode == 0, p.stderr[-2000:]
    blob = checkpoints.load_checkpoint(off / "offline.pt")
    assert set(blob["optimizers"]) == {"actor", "critic", "temperature", "lagrange"}
    assert "log_temperature" in blob and "log_lagrange" in blob
    for flag, needle in ((["--carry-optimizers"], "carried the offline Adam states of: actor, critic, temperature"),
                         ([], "fresh Adam states")):
        on = tmp_path / f"on{len(flag)}"
        p = run_script("baselines/sac.py", "--ckpt", off / "offline.pt", "--total-steps", 300, "--eval-every", 150,
                       "--eval-episodes", 1, "--run-dir", on, *flag)
        assert p.returncode == 0, p.stderr[-2000:]
        assert needle in p.stdout, p.stdout
    rows = (on / "diagnostics.csv").read_text().splitlines()
    assert rows[0].split(",") == ["phase", "step", "td_mean", "td_std", "alpha", "grad_q_norm", "drift"]
    assert [r.split(",")[1] for r in rows[1:]] == ["150", "300"]


def test_sac_from_a_checkpoint_keeps_its_temperature_unless_init_alpha_restarts_it(tiny_data, tmp_path):
    """SAC->SAC starts at the checkpoint's temperature; with --init-alpha at that value, and its
    method says so, as it names a changed learning rate. After 20 updates at lr 3e-4 Adam has moved
    log alpha by at most 20 * 3e-4 (plus its epsilon slack), so the first logged alpha pins where it
    started."""
    d = tiny_data / "hopper-medium-replay.hdf5"
    off = tmp_path / "off"
    p = run_script("sac_ml.py", "--dataset", d, "--env", "hopper", "--level", "medium-replay", "--total-steps", 20,
                   "--init-alpha", "0.5", "--eval-every", 0, "--eval-episodes", 1, "--run-dir", off)
    assert p.returncode == 0, p.stderr[-2000:]
    log_t0 = float(checkpoints.load_checkpoint(off / "offline.pt")["log_temperature"].reshape(-1)[0])
    assert min(abs(log_t0 - math.log(0.25)), abs(log_t0)) > 0.1  # neither start is the other, nor the default alpha 1
    for i, (flag, start, method) in enumerate((([], log_t0, "SAC->SAC"),
                                               (["--init-alpha", "0.25"], math.log(0.25), "SAC->SAC [alpha0=0.25]"),
                                               (["--critic-lr", "0.001"], log_t0, "SAC->SAC [critic_lr=0.001]"))):
        on = tmp_path / f"on{i}"
        p = run_script("baselines/sac.py", "--ckpt", off / "offline.pt", "--total-steps", 20, "--eval-every", 20,
                       "--eval-episodes", 1, "--run-dir", on, *flag)
        assert p.returncode == 0, p.stderr[-2000:]
        head, row = (on / "diagnostics.csv").read_text().splitlines()[:2]
        alpha = float(row.split(",")[head.split(",").index("alpha")])
        assert abs(math.log(alpha) - start) < 20 * 3e-4 * 1.01, (flag, alpha, start)
        assert json.loads((on / "summary.json").read_text())["method"] == method


def test_align_reports_t0_td_error_mean_and_std(tiny_data, tmp_path):
    """align_report.json: the t=0 TD error's mean and std agree with its mean square
    (E[x^2] = mean^2 + var (n-1)/n); --z-target consistent refits Z and says so."""
    d = tiny_data / "hopper-medium-replay.hdf5"
    off = tmp_path / "off"
    p = run_script("sac_ml.py", "--dataset", d, "--env", "hopper", "--level", "medium-replay", "--total-steps", 20,
                   "--eval-every", 0, "--eval-episodes", 1, "--run-dir", off)
    assert p.returncode == 0, p.stderr[-2000:]
    p = run_script("align.py", "--ckpt", off / "offline.pt", "--diag-samples", 300, "--no-figure",
                   "--refine-steps", 30, "--z-target", "consistent", "--carry-optimizers")
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads((off / "align_report.json").read_text())
    n = 2 * 300
    mean, std = rep["td_error_t0_mean"], rep["td_error_t0_std"]
    assert rep["bellman_residual_t0"] == pytest.approx(mean ** 2 + std ** 2 * (n - 1) / n, rel=1e-4)
    assert rep["z_target"] == "consistent" and rep["z_fit_steps"] == 30
    al = checkpoints.load_checkpoint(off / "aligned.pt")
    assert set(al["optimizers"]) == {"actor", "critic", "temperature"}
    assert al["diag_states"].shape[1] == 11 and 0 < al["diag_states"].shape[0] <= 2048
    p = run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--total-steps", 300, "--eval-every", 150,
                   "--eval-episodes", 1, "--run-dir", tmp_path / "on", "--top-n", 2)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "carried the offline Adam states of: actor, critic, temperature" in p.stdout
    rows = (tmp_path / "on" / "diagnostics.csv").read_text().splitlines()
    assert rows[0].split(",") == ["phase", "step", "td_mean", "td_std", "k", "alpha", "barrier_frac", "grad_r_norm",
                                  "grad_prior_norm", "drift"]
    vals = np.array([[float(x) for x in r.split(",")[2:]] for r in rows[1:]])
    assert np.isfinite(vals).all() and rows[-1].split(",")[1] == "300"  # from the first evaluation after an update
