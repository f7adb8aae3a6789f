"""Each baseline's loss against a direct computation of its formula; the scripts chained."""

import csv
import json
import math
import sys

import numpy as np
import pytest
import torch

from conftest import ROOT, assert_user_error, run_script, sac_ml, write_d4rl
from aca_common import checkpoints

sys.path.insert(0, str(ROOT / "baselines"))
import awac  # noqa: E402
import balanced_replay as br  # noqa: E402
import cql  # noqa: E402


def test_cql_penalty_against_direct_formula():
    torch.manual_seed(0)
    B, n, od, ad = 4, 3, 5, 2
    qf = cql.Twin(od + ad)
    actor = sac_ml.Actor(od, ad)
    s, s2 = torch.randn(B, od), torch.randn(B, od)
    a = torch.rand(B, ad) * 2 - 1
    torch.manual_seed(1)
    pen, q_data = cql.cql_penalty(qf, actor.dist(s), actor.dist(s2), s, a, n, ad)
    # the same samples, drawn in the same order, scored one state and one action at a time
    torch.manual_seed(1)
    with torch.no_grad():
        s_rep = s.repeat_interleave(n, 0)
        pi_a, pi_lp = actor.dist(s_rep).sample()
        pi2_a, pi2_lp = actor.dist(s2.repeat_interleave(n, 0)).sample()
        rand_a = torch.rand(B * n, ad) * 2 - 1
    total = 0.0
    for i in range(2):
        per_b = []
        for b in range(B):
            vals = []
            for j in range(n):
                k = b * n + j
                for act, lp in ((pi_a[k], pi_lp[k]), (pi2_a[k], pi2_lp[k]), (rand_a[k], ad * math.log(0.5))):
                    vals.append(qf(torch.cat([s[b], act])[None])[i, 0] - lp)
            per_b.append(torch.logsumexp(torch.stack(vals), 0) - qf(torch.cat([s[b], a[b]])[None])[i, 0])
        total = total + torch.stack(per_b).mean()
    # d3rlpy 1.1: logsumexp.mean(dim=0).mean() - data_values.mean(dim=0).mean(), i.e. the mean
    # over the two critics (the TD loss is their sum); a sum would double the conservative weight
    torch.testing.assert_close(pen, total / 2, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(q_data, qf(torch.cat([s, a], -1)))


def test_cql_bf16_penalty_close_to_fp32():
    """--bf16 scores the sampled actions with bf16 hidden layers: the penalty and the critic's
    gradient stay within bf16 rounding of fp32; Q(s, a_data) (the TD loss's) is exactly fp32's."""
    torch.manual_seed(0)
    B, n, od, ad = 64, 10, 11, 3
    qf = cql.Twin(od + ad)
    actor = sac_ml.Actor(od, ad)
    s, s2, a = torch.randn(B, od), torch.randn(B, od), torch.rand(B, ad) * 2 - 1
    out = {}
    for bf16 in (False, True):
        torch.manual_seed(1)
        qf.zero_grad()
        pen, q_data = cql.cql_penalty(qf, actor.dist(s), actor.dist(s2), s, a, n, ad, bf16=bf16)
        pen.backward()
        out[bf16] = pen.detach(), q_data.detach(), [p.grad.clone() for p in qf.parameters()]
        assert all(p.grad.dtype == torch.float32 for p in qf.parameters())
    torch.testing.assert_close(out[True][1], out[False][1])
    assert out[True][0] != out[False][0]  # bf16 was used...
    assert abs(out[True][0] - out[False][0]) < 0.02 * abs(out[False][0]) + 0.02  # ...within its rounding
    g16, g32 = (torch.cat([g.flatten() for g in out[k][2]]) for k in (True, False))
    assert torch.nn.functional.cosine_similarity(g16, g32, 0) > 0.99
    assert abs(g16.norm() / g32.norm() - 1) < 0.02


def test_density_ratio_loss_and_priorities():
    w_off = torch.tensor([0.5, 1.0, 2.0])
    w_on = torch.tensor([1.0, 3.0])
    expect = np.mean([-math.log(2 / (w + 1) + 1e-10) for w in (0.5, 1.0, 2.0)]) + \
        np.mean([-math.log(2 * w / (w + 1) + 1e-10) for w in (1.0, 3.0)])
    assert br.density_loss(w_off, w_on).item() == pytest.approx(expect, rel=1e-6)
    w = torch.tensor([0.0, 1.0, 32.0, 1e30])
    p = br.priorities(w, w_off, 5.0)
    denom = np.mean([x ** 0.2 for x in (0.5, 1.0, 2.0)])
    np.testing.assert_allclose(p.numpy(), np.clip([0.0, 1.0 / denom, 2.0 / denom, 1e6 / denom], 1e-3, 1e3), rtol=1e-5)
    net = br.DensityRatio(7)
    out = net(torch.randn(100, 5), torch.randn(100, 2))
    assert (out >= 0).all() and (out - 1).abs().max() < 0.1  # starts near 1


def test_awac_weights_and_policy():
    q = torch.tensor([1.0, 2.0, 3.0, 4.0])
    v = torch.tensor([1.0, 1.0, 1.0, 1.0])
    w = awac.awac_weights(q, v, lam=1.0)
    adv = (q - v).numpy()
    np.testing.assert_allclose(w.numpy(), 4 * np.exp(adv) / np.exp(adv).sum(), rtol=1e-6)
    assert w.sum().item() == pytest.approx(4.0)
    pol = awac.AWACPolicy(5, 2)
    mean, log_std = pol(torch.randn(3, 5))
    assert torch.allclose(log_std, torch.full_like(log_std, -3.0)) and mean.abs().max() <= 1
    a = pol.sample(torch.randn(1000, 5))
    assert a.abs().max() <= 1.0


def test_br_refuses_without_offline_data(tmp_path):
    assert_user_error(run_script("baselines/balanced_replay.py", "--ckpt", tmp_path / "x.pt", "--no-offline-data"),
                      "needs the offline dataset")
    assert_user_error(run_script("baselines/balanced_replay.py", "--ckpt", tmp_path / "x.pt", "--init-alpha", 0),
                      "--init-alpha must be > 0")


STEPS = ("--eval-every", 0, "--eval-episodes", 1)


def _ok(p):
    assert p.returncode == 0, p.stderr[-3000:]


def test_cql_chain(tiny_data, tmp_path):
    d = tiny_data / "hopper-medium.hdf5"
    off = tmp_path / "cql"
    _ok(run_script("baselines/cql.py", "--dataset", d, "--env", "hopper", "--total-steps", 30, *STEPS, "--run-dir", off))
    blob = checkpoints.load_checkpoint(off / "offline.pt", phases=("offline",), algos=("cql",))
    assert "zf" not in blob
    # ACA from CQL: align fits Z (section 6.3), then online ACA
    _ok(run_script("align.py", "--ckpt", off / "offline.pt", "--z-steps", 50, "--diag-samples", 200, "--no-figure"))
    al = checkpoints.load_checkpoint(off / "aligned.pt", phases=("aligned",))
    assert al["report"]["z_fit_steps"] == 50 and al["report"]["max_abs_R_minus_Z"] <= 1e-4
    _ok(run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--total-steps", 30, *STEPS,
                   "--run-dir", tmp_path / "aca"))
    # CQL->SAC and CQL->BR
    _ok(run_script("baselines/sac.py", "--ckpt", off / "offline.pt", "--total-steps", 30, *STEPS,
                   "--run-dir", tmp_path / "cqlsac"))
    checkpoints.load_checkpoint(tmp_path / "cqlsac" / "online.pt", phases=("online",), algos=("sac_from_cql",))
    _ok(run_script("baselines/balanced_replay.py", "--ckpt", off / "offline.pt", "--total-steps", 30, *STEPS,
                   "--run-dir", tmp_path / "br"))
    # with --init-alpha unset both keep the offline temperature, and their records say so, not the flag's None
    carried = checkpoints.load_checkpoint(off / "offline.pt")["log_temperature"].exp().item()
    for d in ("cqlsac", "br"):
        for name in ("run.json", "summary.json"):
            rec = json.loads((tmp_path / d / name).read_text())
            assert rec["ran"]["init_alpha"] == pytest.approx(carried, rel=1e-6), (d, name)
    diag = (tmp_path / "br" / "diagnostics.csv").read_text().splitlines()  # one row, at the one evaluation (the end)
    assert len(diag) == 2 and diag[0].split(",")[:2] == ["phase", "step"] and "drift" in diag[0] and "online_frac" in diag[0]
    st = checkpoints.load_checkpoint(tmp_path / "br" / "online.pt", phases=("online",), algos=("br_from_cql",))
    prio = st["priorities"]
    assert prio.shape[0] == 800 + 30
    assert (prio[:800] != 1.0).any()  # drawn dataset rows got their priorities written back
    assert st["max_prio"] >= float(prio.max())  # the running max covers every stored priority
    # Off2OnRL's temperature restart: alpha starts at --init-alpha (held there by a zero learning rate)
    _ok(run_script("baselines/balanced_replay.py", "--ckpt", off / "offline.pt", "--total-steps", 5, *STEPS,
                   "--init-alpha", 1, "--alpha-lr", 0, "--run-dir", tmp_path / "br_alpha1"))
    row = dict(zip(*[r.split(",") for r in (tmp_path / "br_alpha1" / "diagnostics.csv").read_text().splitlines()]))
    assert float(row["alpha"]) == 1.0 and blob["log_temperature"].exp().item() != pytest.approx(1.0)
    assert json.loads((tmp_path / "br_alpha1" / "summary.json").read_text())["method"] == "CQL->BR [alpha0=1, alpha_lr=0]"


def test_sac_ml_to_sac_and_ablations(tiny_data, tmp_path):
    d = tiny_data / "hopper-medium.hdf5"
    off = tmp_path / "sacml"
    # --bf16 here (the fp32 path runs in test_aca's chain): its checkpoint holds fp32 weights as usual
    _ok(run_script("sac_ml.py", "--dataset", d, "--env", "hopper", "--total-steps", 30, *STEPS, "--bf16", "--force-bf16",
                   "--run-dir", off))
    blob = checkpoints.load_checkpoint(off / "offline.pt", phases=("offline",))
    assert all(v.dtype == torch.float32 for k in ("qf", "zf", "actor") for v in blob[k].values())
    _ok(run_script("baselines/sac.py", "--ckpt", off / "offline.pt", "--total-steps", 30, *STEPS,
                   "--run-dir", tmp_path / "sacsac"))
    summ = json.loads((tmp_path / "sacsac" / "summary.json").read_text())
    assert summ["method"] == "SAC->SAC" and summ["offline_normalized_score"] is not None
    st = checkpoints.load_checkpoint(tmp_path / "sacsac" / "online.pt", phases=("online",))
    assert st["buffer"]["size"] == 800 + 30  # ALL dataset transitions prefilled
    _ok(run_script("align.py", "--ckpt", off / "offline.pt", "--diag-samples", 200, "--no-figure"))
    for abl, name in (("bc-only", "SAC->ACA (BC only)"), ("r-init-by-q", "SAC->ACA (R init by Q)")):
        _ok(run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--ablation", abl, "--total-steps", 30, *STEPS,
                       *(["--bf16", "--force-bf16"] if abl == "bc-only" else []), "--run-dir", tmp_path / abl))
        assert json.loads((tmp_path / abl / "summary.json").read_text())["method"] == name
    _ok(run_script("baselines/sac.py", "--env", "hopper", "--total-steps", 300, *STEPS,
                   "--run-dir", tmp_path / "scratch"))


def test_awac_offline_then_online(tiny_data, tmp_path):
    """Both phases run and checkpoint; the offline phase evaluates on its own schedule."""
    run = tmp_path / "awac"
    _ok(run_script("baselines/awac.py", "--dataset", tiny_data / "hopper-medium.hdf5", "--env", "hopper",
                   "--offline-steps", 30, "--total-steps", 30, "--eval-episodes", 1, "--eval-every", 10,
                   "--offline-eval-every", 15, "--run-dir", run))
    with open(run / "evals.csv") as f:
        evals = [(r["phase"], int(r["step"])) for r in csv.DictReader(f)]
    assert evals == [("offline", 0), ("offline", 15), ("offline", 30),
                     ("online", 0), ("online", 10), ("online", 20), ("online", 30)], evals
    checkpoints.load_checkpoint(run / "offline.pt", phases=("offline",), algos=("awac",))
    checkpoints.load_checkpoint(run / "online.pt", phases=("online",), algos=("awac",))
    # its policy is not a squashed Gaussian: align.py says so
    assert_user_error(run_script("align.py", "--ckpt", run / "offline.pt"), "sac_ml")


def test_sac_refuses_an_explicit_env_that_is_not_the_checkpoints(tmp_path):
    """--env hopper given on the command line is checked against a walker2d checkpoint like any
    other --env (it is not mistaken for the flag's absence)."""
    walker = write_d4rl(tmp_path / "walker2d_medium-v2.hdf5", n=400, obs_dim=17, act_dim=6)
    off = tmp_path / "off"
    _ok(run_script("sac_ml.py", "--dataset", walker, "--total-steps", 5, "--eval-every", 0, "--eval-episodes", 1,
                   "--run-dir", off))
    assert_user_error(run_script("baselines/sac.py", "--ckpt", off / "offline.pt", "--env", "hopper", "--total-steps", 5,
                                 "--run-dir", tmp_path / "on"), "--env hopper")


def test_sac_logs_an_update_at_the_env_step_after_it(tmp_path):
    """Like every online script, baselines/sac.py logs the losses of the update made at env step t
    (0-based) at step t + 1: the first update, once the buffer holds more than a batch (257 rows,
    after step 256), is logged at 257."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "r"
    _ok(run_script("baselines/sac.py", "--env", "hopper", "--total-steps", 260, "--eval-every", 0, "--eval-episodes", 1,
                   "--run-dir", run))
    acc = EventAccumulator(str(run))
    acc.Reload()
    assert [e.step for e in acc.Scalars("losses/qf_loss")][:2] == [257, 258]
