"""The ACA pipeline's pieces against their formulas, and the three scripts chained."""

import copy
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from conftest import assert_user_error, run_script
from aca_common import checkpoints, envs

import align
import aca_online
import sac_ml


def test_squashed_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = aca_online.Actor(11, 3)
    s = torch.randn(64, 11)
    a = torch.rand(64, 3) * 1.9 - 0.95
    mu, log_std = actor(s)
    ref = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()]).log_prob(a).sum(-1)
    torch.testing.assert_close(actor.dist(s).log_prob(a), ref, rtol=1e-4, atol=1e-4)
    # sampled actions: log-prob from the raw u equals the given-action form
    a2, logp2, u2 = actor.dist(s).sample(with_u=True)
    torch.testing.assert_close(actor.dist(s).log_prob_u(u2), logp2)
    inside = a2.abs().max(-1).values < 0.99
    torch.testing.assert_close(actor.dist(s).log_prob(a2)[inside], logp2[inside], rtol=1e-4, atol=1e-3)


def test_r_equals_z_exactly_for_random_states_and_actions():
    torch.manual_seed(1)
    zf = align.Twin(11)
    for p in zf.parameters():  # a Z that is not at its init
        p.data.normal_()
    rf = align.r_from_z(zf, 3)
    s = torch.randn(1000, 11) * 5
    a = torch.rand(1000, 3) * 2 - 1
    z = zf(s)
    r = rf(torch.cat([s, a], -1))
    assert r.shape == (2, 1000)
    assert (r - z).abs().max().item() <= 1e-5 * z.abs().max().item()
    # and R depends on the action once trained: the action columns are real parameters
    assert rf.w[0].shape == (2, 14, 256) and rf.w[0].requires_grad


def test_r_of_aca_online_loads_r_of_align():
    rf = align.r_from_z(align.Twin(11), 3)
    twin = aca_online.Twin(14)
    twin.load_state_dict(rf.state_dict())
    x = torch.randn(5, 14)
    torch.testing.assert_close(twin(x), rf(x))


def test_c_beta_and_clip_beta_formulas():
    torch.manual_seed(2)
    actor0 = aca_online.Actor(11, 3)
    s = torch.randn(32, 11)
    beta = 7.0
    cb = aca_online.c_beta(actor0.dist(s), beta)
    mu, log_std = actor0(s)
    sd = log_std.exp()
    # by hand from the raw pre-tanh values (tanh saturates at beta sigma; use the stable form)
    def by_hand(u):
        gauss = Normal(mu, sd).log_prob(u).sum(-1)
        return gauss - (2 * (math.log(2) - u - torch.nn.functional.softplus(-2 * u))).sum(-1)
    expect = torch.minimum(by_hand(mu - beta * sd), by_hand(mu + beta * sd))
    torch.testing.assert_close(cb, expect)
    x = torch.linspace(-500, 50, 200).unsqueeze(1).expand(200, 32)
    clipped = aca_online.clip_beta(x, cb)
    ok = (x - cb) < 40  # where the textbook form does not overflow
    torch.testing.assert_close(clipped[ok], (torch.log1p(torch.exp(x - cb)) + cb)[ok])
    assert (clipped >= cb - 1e-5).all()  # lower bound C_beta
    assert (clipped >= x - 1e-4).all()  # never below the input
    far = x[-1] - cb > 30
    torch.testing.assert_close(clipped[-1][far], x[-1][far])  # identity well above C_beta
    torch.testing.assert_close(align.clip_beta(x, cb), clipped)
    torch.testing.assert_close(align.c_beta(actor0.dist(s), beta), cb)


@pytest.mark.parametrize("level,steps,expect", [
    ("medium", 0, 1.0), ("medium", 10_000, 0.75), ("medium", 20_000, 0.5), ("medium", 60_000, 0.5),
    ("random", 5_000, 0.5), ("random", 10_000, 0.0), ("expert", 50_000, 1.0),
])
def test_k_schedule(level, steps, expect):
    cfg = aca_online.TABLE_8[level]
    k0, K, k_min = cfg.k0, cfg.K, cfg.k_min
    k = k0
    for _ in range(steps):
        k = aca_online.k_schedule(k, k0, K, k_min)
    assert k == pytest.approx(expect, abs=1e-6)


def test_align_beta_column_is_table_8s():
    """align.py keeps its own copy of Table 8's beta column; it must be aca_online.py's."""
    assert align.TABLE_8_BETA == {level: row.beta for level, row in aca_online.TABLE_8.items()}
    assert list(align.TABLE_8_BETA) == list(envs.LEVELS)


def test_actor_gradient_flows_through_log_pi0():
    """Eq. 29: with R constant, the actor's gradient comes from k CLIP(log pi0(a|s)) through a."""
    torch.manual_seed(3)
    actor = aca_online.Actor(11, 3)
    actor0 = aca_online.Actor(11, 3).requires_grad_(False)
    s = torch.randn(16, 11)
    _, _, u = actor.dist(s).sample(with_u=True)
    q = aca_online.clip_beta(actor0.dist(s).log_prob_u(u), aca_online.c_beta(actor0.dist(s), 7.0))
    (-q.mean()).backward()
    g = torch.cat([p.grad.flatten() for p in actor.parameters() if p.grad is not None])
    assert g.abs().sum() > 0
    assert all(p.grad is None for p in actor0.parameters())


@pytest.mark.parametrize("Twin,in_dim", [(sac_ml.Twin, 14), (sac_ml.Twin, 11), (aca_online.Twin, 14)])
def test_bf16_twin_close_to_fp32(Twin, in_dim):
    """--bf16: the hidden layers in bf16, the output layer fp32; values and gradients stay within
    bf16 rounding of fp32's and the gradients land on the fp32 weights."""
    torch.manual_seed(0)
    fp32, bf16 = Twin(in_dim), Twin(in_dim, bf16=True)
    bf16.load_state_dict(fp32.state_dict())
    x = torch.randn(256, in_dim)
    out = {}
    for net in (fp32, bf16):
        y = net(x)
        assert y.dtype == torch.float32 and y.shape == (2, 256)
        (y.pow(2).mean() + net(x, detach=True).mean()).backward()  # detach: no gradient from that term
        out[net.bf16] = y.detach(), torch.cat([p.grad.flatten() for p in net.parameters()])
        assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in net.parameters())
    (y32, g32), (y16, g16) = out[False], out[True]
    assert not torch.equal(y16, y32)  # bf16 was used...
    torch.testing.assert_close(y16, y32, atol=0.02, rtol=0.02)  # ...within its rounding
    assert torch.nn.functional.cosine_similarity(g16, g32, 0) > 0.99 and abs(g16.norm() / g32.norm() - 1) < 0.02


def test_chain_sac_ml_align_online(tiny_data, tmp_path):
    d = tiny_data / "hopper-medium-replay.hdf5"
    off = tmp_path / "off"
    p = run_script("sac_ml.py", "--dataset", d, "--env", "hopper", "--level", "medium-replay", "--total-steps", 300,
                   "--eval-every", 150, "--eval-episodes", 2, "--run-dir", off)
    assert p.returncode == 0, p.stderr[-3000:]
    blob = checkpoints.load_checkpoint(off / "offline.pt", phases=("offline",))
    assert blob["step"] == 300 and "zf" in blob and "qf" in blob
    assert (off / "summary.json").is_file() and (off / "evals.csv").read_text().count("offline,") == 3
    assert list(off.glob("events.out.tfevents.*"))
    p = run_script("align.py", "--ckpt", off / "offline.pt", "--diag-samples", 500)
    assert p.returncode == 0, p.stderr[-3000:]
    import json
    rep = json.loads((off / "align_report.json").read_text())
    for key in ("max_abs_R_minus_Z", "bellman_residual_t0", "C_beta_abs_median", "Z_abs_median"):
        assert np.isfinite(rep[key])
    assert rep["max_abs_R_minus_Z"] <= 1e-4 and (off / "align_figure1.png").stat().st_size > 10_000
    al = checkpoints.load_checkpoint(off / "aligned.pt", phases=("aligned",))
    assert float(al["log_temperature"]) == 0.0 and "qf_offline" in al
    on = tmp_path / "on"
    p = run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--total-steps", 300, "--eval-every", 150,
                   "--eval-episodes", 2, "--run-dir", on, "--top-n", 2)
    assert p.returncode == 0, p.stderr[-3000:]
    ob = checkpoints.load_checkpoint(on / "online.pt", phases=("online",))
    assert ob["step"] == 300 and ob["buffer"]["size"] > 300
    summ = json.loads((on / "summary.json").read_text())
    assert summ["updates_per_s"] > 0 and summ["offline_normalized_score"] is not None
    # align refuses to overwrite, online refuses a run dir that holds a run
    assert_user_error(run_script("align.py", "--ckpt", off / "offline.pt"), "already exists")
    assert_user_error(run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--run-dir", on), "already holds")


def test_wrong_phase_and_wrong_dims(tiny_data, tmp_path):
    off = tmp_path / "off"
    p = run_script("sac_ml.py", "--dataset", tiny_data / "hopper-medium.hdf5", "--env", "hopper", "--total-steps", 20,
                   "--eval-every", 0, "--eval-episodes", 1, "--run-dir", off)
    assert p.returncode == 0, p.stderr[-3000:]
    assert_user_error(run_script("aca_online.py", "--ckpt", off / "offline.pt", "--run-dir", tmp_path / "x"),
                      "align.py")
    # a hopper checkpoint on walker2d data
    from conftest import write_d4rl
    w = write_d4rl(tmp_path / "walker2d_medium-v2.hdf5", obs_dim=17, act_dim=6)
    assert_user_error(run_script("align.py", "--ckpt", off / "offline.pt", "--dataset", w, "--run-dir", tmp_path / "y"),
                      "dims")
    assert not (tmp_path / "y").exists()
    # missing and corrupt checkpoints
    assert_user_error(run_script("align.py", "--ckpt", tmp_path / "nope.pt"), "does not exist")
    bad = tmp_path / "bad.pt"
    bad.write_bytes((off / "offline.pt").read_bytes()[:5000])
    assert_user_error(run_script("align.py", "--ckpt", bad), "corrupt")


@pytest.mark.parametrize("script", ["sac_ml.py", "align.py", "aca_online.py", "make_dataset.py", "sweep.py",
                                    "report.py", "baselines/sac.py", "baselines/cql.py", "baselines/awac.py",
                                    "baselines/balanced_replay.py", "agents/train_agent.py", "benchmarks/throughput.py"])
def test_help_lists_every_flag_with_its_docstring(script):
    """Every Args field is a flag, and its one-line docstring is its help."""
    import ast
    import re

    from conftest import ROOT

    def fields_of(path, name):
        cls = next(n for n in ast.parse(path.read_text()).body if isinstance(n, ast.ClassDef) and n.name == name)
        out = [f for b in cls.bases if ast.unparse(b) == "cli.RunFlags"  # the shared run flags' own class body
               for f in fields_of(ROOT / "aca_common/cli.py", "RunFlags")]
        for i, node in enumerate(cls.body):
            if isinstance(node, ast.AnnAssign):
                doc = cls.body[i + 1]
                assert isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant), f"{node.target.id} has no docstring"
                out.append((node.target.id, doc.value.value))
        return out

    fields = fields_of(ROOT / script, "Args")
    if script in ("sac_ml.py", "aca_online.py") or script.startswith("baselines/"):  # the training scripts
        assert {"resume", "device", "threads", "track"} <= {f for f, _ in fields}, script
    p = run_script(script, "--help")
    assert p.returncode == 0, p.stderr[-2000:]
    text = re.sub(r"[\s│─╭╮╰╯]+", " ", p.stdout)
    for name, doc in fields:
        flag = name.replace("_", "-")
        assert f"--{flag}" in text or name == "run_dirs", (script, flag)
        assert " ".join(doc.split()[:3]) in text, (script, name, doc)


def test_align_t0_td_error_is_the_first_online_updates(tmp_path):
    """align.py's t=0 TD error (its report's bellman_residual_t0) is the TD error of the online
    critic's first update on the same batch, at k = 1, alpha = 1, pi = pi0, the same a' ~ pi0(s'),
    including actions far into tanh's tails (|u| ~ 8), where log pi0 through atanh(tanh u) is off."""
    torch.manual_seed(0)
    actor0 = align.Actor(11, 3).requires_grad_(False)
    with torch.no_grad():
        actor0.log_std.bias.fill_(1.5)  # wide: some u' far in the tails
    zf = align.Twin(11)
    rf = align.r_from_z(zf, 3)
    B = 256
    s, s2 = torch.randn(B, 11), torch.randn(B, 11)
    a = torch.rand(B, 3) * 1.8 - 0.9
    r, d = torch.randn(B), (torch.rand(B) < 0.1).float()
    beta = 30.0  # a floor far down the tails, so that the clip leaves the tails' log pi0 as it is
    online = aca_online.Actor(11, 3)
    online.load_state_dict(actor0.state_dict())
    online0 = aca_online.Actor(11, 3).requires_grad_(False)
    online0.load_state_dict(actor0.state_dict())
    rf_on = aca_online.Twin(14)
    rf_on.load_state_dict(rf.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    net = SimpleNamespace(actor=online, actor0=online0, rf=rf_on, rf_target=copy.deepcopy(rf_on), log_alpha=log_alpha)
    opts = dict(actor=torch.optim.Adam(online.parameters(), lr=3e-4), critic=torch.optim.Adam(rf_on.parameters()),
                temperature=torch.optim.Adam([log_alpha], lr=0.0))  # alpha stays 1 through the first step
    args = aca_online.Args(ckpt="")
    torch.manual_seed(5)
    out = aca_online.update(net, opts, (s, a, r, s2, d), 1.0, beta, args, -3.0)
    td_online = (out["q"] - out["y"]).detach()
    torch.manual_seed(5)
    torch.randn(B, 3)  # the update's first draw: the temperature's sample at s
    noise = torch.randn(B, 3)  # its second: a' ~ pi(s') = pi0(s')
    with torch.no_grad():
        td_align, _ = align.t0_td_error(actor0, rf, copy.deepcopy(rf), (s, a, r, s2, d), beta, 0.99, noise)
        u2 = actor0.dist(s2).mu + actor0.dist(s2).log_std.exp() * noise
    assert u2.abs().max() > 6  # the tails are in the batch
    torch.testing.assert_close(td_align, td_online, rtol=0, atol=1e-5)
