"""The fast updates equal the plain reference implementations (fp32, same seed, same batches)."""

import importlib.util
import sys

import pytest
import torch

from conftest import ROOT

spec = importlib.util.spec_from_file_location("throughput", ROOT / "benchmarks" / "throughput.py")
tp = importlib.util.module_from_spec(spec)
sys.modules["throughput"] = tp
spec.loader.exec_module(tp)


def _twin_vs_pair(twin, pair):
    for i, seq in enumerate(pair):
        for j, lin in enumerate((seq[0], seq[2], seq[4])):
            torch.testing.assert_close(twin.w[j][i].T, lin.weight, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(twin.b[j][i, 0], lin.bias, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["sac_ml", "aca_online", "br"])
def test_fast_update_equals_plain_reference(name):
    make_fast, make_plain, plain_update = tp.CASES[name]
    net, fast = make_fast(0)
    ref = make_plain(net)
    bs = tp.batches(30, seed=3)
    torch.manual_seed(7)
    fast_outs = [fast(b) for b in bs]
    fast_losses = [{k: v.item() for k, v in o.items() if k.endswith("loss")} for o in fast_outs]
    torch.manual_seed(7)
    plain_outs = [plain_update(ref, b) for b in bs]
    plain_losses = [{k: v.item() for k, v in o.items() if k.endswith("loss")} for o in plain_outs]
    for f, p in zip(fast_losses, plain_losses):
        assert p.keys() <= f.keys()
        for k, v in p.items():
            assert f[k] == pytest.approx(v, rel=1e-4, abs=1e-5), k
    for pf, pp in zip(net.actor.parameters(), ref.actor.parameters()):
        torch.testing.assert_close(pf, pp, rtol=1e-4, atol=1e-5)
    if name == "sac_ml":
        _twin_vs_pair(net.qf, (ref.q1, ref.q2))
        _twin_vs_pair(net.qf_target, (ref.q1t, ref.q2t))
        _twin_vs_pair(net.zf, (ref.z1, ref.z2))
    elif name == "br":  # the critic, the density net and the batch's new priorities
        _twin_vs_pair(net.qf, (ref.q1, ref.q2))
        _twin_vs_pair(net.qf_target, (ref.q1t, ref.q2t))
        for pf, pp in zip(net.wnet.parameters(), ref.w.parameters()):
            torch.testing.assert_close(pf, pp, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(fast_outs[-1]["priorities"], plain_outs[-1]["priorities"], rtol=1e-4, atol=1e-5)
        assert not torch.equal(plain_outs[0]["priorities"], plain_outs[-1]["priorities"])
    else:
        _twin_vs_pair(net.rf, (ref.r1, ref.r2))
        _twin_vs_pair(net.rf_target, (ref.r1t, ref.r2t))
    assert fast_losses[0] != fast_losses[-1]  # the parameters did move


def test_protocol_estimate_from_rates():
    """500k offline updates with their draws + 600 evaluations + 100k steps of the online loop."""
    res = dict(sac_ml=dict(ms_per_update=10.0), sample_ms=0.1, evaluation_10_episodes_s=2.0, loop=50.0)
    assert tp.protocol_estimate(res, "sac_ml", "loop") == pytest.approx(500_000 * 0.0101 + 600 * 2.0 + 100_000 / 50.0)


def test_benchmark_runs_and_prints_json():
    """benchmarks/throughput.py runs end to end at a tiny size; the protocol estimate needs both
    SAC+ML cases, so a single one leaves it out."""
    import json
    import subprocess

    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "throughput.py"), "--which", "sac_ml", "--updates", "3",
                        "--warmup", "1", "--repeats", "1", "--loop-steps", "5", "--json"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    r = res["sac_ml"]
    assert r["speedup"] > 0 and res["sample_ms"] > 0 and res["evaluation_10_episodes_s"] > 0
    assert 0 < r["matmul_ms"] < r["ms_per_update"] and r["speedup_ceiling"] > r["speedup"]
    assert r["speedup_ceiling"] == pytest.approx(r["plain_ms_per_update"] / r["matmul_ms"])
    assert res["protocol_estimate_fp32_s"] > 0  # sac_ml and the online loop were timed
    assert "protocol_estimate_bf16_s" not in res and "protocol_estimate_compile_s" not in res  # not timed


def test_sac_ml_update_orders():
    """--update-order: every order sees the same snapshot for the temperature loss; `joint` computes
    Z's loss on the snapshot the authors' order also uses (Z reads neither alpha nor Q with the
    paper's target), `paper` computes it after the actor's step, so it differs."""
    b = tp.batches(1, seed=5)[0]
    out = {}
    for order in ("authors", "paper", "joint"):
        net, fast = tp.fast_sac_ml(0, order)
        torch.manual_seed(11)
        out[order] = {k: v.item() for k, v in fast(b).items() if k.endswith("loss")}
        assert all(torch.isfinite(torch.tensor(v)) for v in out[order].values())
    a, p, j = out["authors"], out["paper"], out["joint"]
    assert a["alpha_loss"] == p["alpha_loss"] == j["alpha_loss"]
    assert a["qf_loss"] == pytest.approx(p["qf_loss"], rel=1e-6)  # both after the temperature step
    assert j["z_loss"] == pytest.approx(a["z_loss"], rel=1e-6)
    assert p["z_loss"] != pytest.approx(a["z_loss"], rel=1e-6)
