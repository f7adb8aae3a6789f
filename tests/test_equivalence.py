"""Issue 4: the fast updates equal the plain reference implementations (fp32, same seed, same batches)."""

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


@pytest.mark.parametrize("name", ["sac_ml", "aca_online"])
def test_fast_update_equals_plain_reference(name):
    make_fast, make_plain, plain_update = tp.CASES[name]
    net, fast = make_fast(0)
    ref = make_plain(net)
    bs = tp.batches(30, seed=3)
    torch.manual_seed(7)
    fast_losses = [{k: v.item() for k, v in fast(b).items() if k.endswith("loss")} for b in bs]
    torch.manual_seed(7)
    plain_losses = [{k: v.item() for k, v in plain_update(ref, b).items()} for b in bs]
    for f, p in zip(fast_losses, plain_losses):
        for k, v in p.items():
            assert f[k] == pytest.approx(v, rel=1e-4, abs=1e-5), k
    for pf, pp in zip(net.actor.parameters(), ref.actor.parameters()):
        torch.testing.assert_close(pf, pp, rtol=1e-4, atol=1e-5)
    if name == "sac_ml":
        _twin_vs_pair(net.qf, (ref.q1, ref.q2))
        _twin_vs_pair(net.qf_target, (ref.q1t, ref.q2t))
        _twin_vs_pair(net.zf, (ref.z1, ref.z2))
    else:
        _twin_vs_pair(net.rf, (ref.r1, ref.r2))
        _twin_vs_pair(net.rf_target, (ref.r1t, ref.r2t))
    assert fast_losses[0] != fast_losses[-1]  # the parameters did move
