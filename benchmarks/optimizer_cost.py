"""What the scripts' plain `torch.optim.Adam(fused=True)` costs an SAC+ML update, against the same
update whose optimisers call torch's fused Adam kernel directly (the private `torch._fused_adam_`,
skipping torch.optim's per-call grouping and hooks: the form the scripts had before they kept to
public APIs); and Polyak as the scripts do it (`lerp_` per tensor) against `torch._foreach_lerp_`. Same weights, same batches, one process, timing rounds alternated; best round counts.

    python benchmarks/optimizer_cost.py --updates 200 --repeats 7
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import throughput as T  # noqa: E402

import aca_common as C  # noqa: E402
import sac_ml  # noqa: E402
import torch  # noqa: E402


@dataclass
class Args:
    updates: int = 200
    """timed updates per round"""
    repeats: int = 7
    """timing rounds per form (alternated)"""
    threads: int = 1
    """torch CPU threads"""


class DirectFusedAdam(torch.optim.Adam):
    """torch.optim.Adam(fused=True) whose step() after the first calls the fused kernel on the same
    state directly (one parameter group, no amsgrad, no weight decay: what the scripts use)."""

    def __init__(self, params, lr: float):
        super().__init__(list(params), lr=lr, fused=True)
        self._direct = None

    def zero_grad(self, set_to_none: bool = True):
        if self._direct is None:
            return super().zero_grad(set_to_none)
        for p in self._direct[0]:
            p.grad = None

    @torch.no_grad()
    def step(self, closure=None):
        if self._direct is None:
            super().step()
            ps = self.param_groups[0]["params"]
            st = [self.state[p] for p in ps]
            self._direct = (ps, [s["exp_avg"] for s in st], [s["exp_avg_sq"] for s in st], [s["step"] for s in st])
            return
        ps, m, v, steps = self._direct
        g = self.param_groups[0]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(ps, [p.grad for p in ps], m, v, [], steps, amsgrad=False, lr=g["lr"], beta1=g["betas"][0],
                           beta2=g["betas"][1], weight_decay=0.0, eps=g["eps"], maximize=False)


def main():
    args = C.cli(Args, description=__doc__)
    C.setup_torch(0, args.threads, "cpu")
    forms = {}
    for name, make in (("torch.optim.Adam", lambda p: torch.optim.Adam(p, lr=3e-4, fused=True)),
                       ("direct fused kernel", lambda p: DirectFusedAdam(p, lr=3e-4))):
        net, _ = T.fast_sac_ml(0)
        opts = dict(actor=make(net.actor.parameters()), critic=make(net.qf.parameters()),
                    z=make(net.zf.parameters()), temperature=make([net.log_alpha]))
        a = sac_ml.Args()
        forms[name] = (net, lambda b, net=net, opts=opts, a=a: sac_ml.update(net, opts, b, a, -float(T.ACT)))
    bs = T.batches(20 + args.updates, seed=1)
    for _, fn in forms.values():
        for b in bs[:20]:
            fn(b)
    times = {name: [] for name in forms}
    for _ in range(args.repeats):
        for name, (_, fn) in forms.items():
            times[name].append(T.time_updates(fn, bs[20:]) / args.updates * 1000)
    print(f"SAC+ML update, batch {T.B}, {args.threads} thread(s), torch {torch.__version__}, best of {args.repeats}:")
    for name, t in times.items():
        print(f"  {name:20s} {min(t):6.2f} ms  (median {sorted(t)[len(t) // 2]:.2f})")
    plain, direct = (min(t) for t in times.values())
    print(f"  plain ms / direct ms: {plain / direct:.3f}")
    # Polyak on the twin critic's target: lerp_ per tensor (the scripts) against the private foreach form
    net = forms["torch.optim.Adam"][0]
    tgt, src = list(net.qf_target.parameters()), list(net.qf.parameters())

    def per_tensor():
        for t, p in zip(tgt, src):
            t.lerp_(p, 0.005)

    polyak = {"lerp_ per tensor": per_tensor, "torch._foreach_lerp_": lambda: torch._foreach_lerp_(tgt, src, 0.005)}
    ptimes = {name: [] for name in polyak}
    with torch.no_grad():
        for _ in range(args.repeats):
            for name, fn in polyak.items():
                t0 = time.perf_counter()
                for _ in range(1000):
                    fn()
                ptimes[name].append(time.perf_counter() - t0)
    for name, t in ptimes.items():
        print(f"  Polyak, {name:20s} {min(t):.3f} ms per call")


if __name__ == "__main__":
    C.run_main(main)
