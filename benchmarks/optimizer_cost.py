"""What the scripts' plain optimiser and Polyak calls cost an SAC+ML update, in public torch only:

  - the update itself (four `torch.optim.Adam(fused=True)` steps: actor, critic, Z, temperature);
  - the fixed cost of one `zero_grad()` + `step()` of such an optimiser, timed on a one-element
    parameter, where the arithmetic is nil: four of them bound from above what any leaner step
    path (one that skips torch.optim's per-call grouping and hooks) could save per update;
  - the same four calls over as many one-element parameters as the update's four optimisers hold
    (actor, critic, Z, temperature), less the Python loop that hands them their gradients: what
    torch.optim's per-call and per-parameter bookkeeping costs an update, arithmetic aside;
  - Polyak on the twin critic's target as the scripts do it (`lerp_` per tensor) against one
    `lerp_` over a flat tensor of the same size (the best a fused form could do).
Rounds alternated, best round counts.

    python benchmarks/optimizer_cost.py --updates 200 --repeats 9
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import throughput as T  # noqa: E402

from aca_common import cli  # noqa: E402
import torch  # noqa: E402


@dataclass
class Args:
    updates: int = 200
    """timed updates per round"""
    repeats: int = 9
    """timing rounds (alternated between the measurements)"""
    calls: int = 2000
    """optimiser / Polyak calls per round"""
    threads: int = 1
    """torch CPU threads"""


def per_call_ms(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1000


def main():
    args = cli.cli(Args, description=__doc__)
    cli.setup_torch(0, args.threads, "cpu")
    net, update = T.fast_sac_ml(0)
    bs = T.batches(20 + args.updates, seed=1)
    for b in bs[:20]:
        update(b)

    p, g = torch.zeros(1, requires_grad=True), torch.ones(1)
    opt = torch.optim.Adam([p], lr=3e-4, fused=True)

    def opt_call():
        opt.zero_grad(set_to_none=True)
        p.grad = g
        opt.step()

    counts = [len(list(m.parameters())) for m in (net.actor, net.qf, net.zf)] + [1]  # tensors per optimiser
    roles = [[torch.zeros(1, requires_grad=True) for _ in range(n)] for n in counts]
    role_opts = [torch.optim.Adam(ps, lr=3e-4, fused=True) for ps in roles]

    def give_grads():
        for ps in roles:
            for q in ps:
                q.grad = g

    def role_calls():
        for o in role_opts:
            o.zero_grad(set_to_none=True)
        give_grads()
        for o in role_opts:
            o.step()

    tgt, src = list(net.qf_target.parameters()), list(net.qf.parameters())
    flat_t, flat_s = torch.cat([t.reshape(-1) for t in tgt]), torch.cat([s.reshape(-1) for s in src])

    def per_tensor():
        for t, s in zip(tgt, src):
            t.lerp_(s, 0.005)

    times = dict(update=[], optimizer_call=[], role_calls=[], give_grads=[], polyak_per_tensor=[], polyak_flat=[])
    opt_call()  # their states are made at the first step
    role_calls()
    for _ in range(args.repeats):
        times["update"].append(T.time_updates(update, bs[20:]) / args.updates * 1000)
        times["optimizer_call"].append(per_call_ms(opt_call, args.calls))
        times["role_calls"].append(per_call_ms(role_calls, args.calls))
        times["give_grads"].append(per_call_ms(give_grads, args.calls))
        with torch.no_grad():
            times["polyak_per_tensor"].append(per_call_ms(per_tensor, args.calls))
            times["polyak_flat"].append(per_call_ms(lambda: flat_t.lerp_(flat_s, 0.005), args.calls))
    best = {k: min(v) for k, v in times.items()}
    u = best["update"]
    print(f"SAC+ML update, batch {T.B}, {args.threads} thread(s), torch {torch.__version__}, best of {args.repeats}:")
    print(f"  update                                   {u:7.3f} ms")
    print(f"  one optimiser call (zero_grad + step)    {best['optimizer_call']:7.3f} ms; four per update: "
          f"{4 * best['optimizer_call']:.3f} ms = {400 * best['optimizer_call'] / u:.1f}% of it (upper bound of "
          "what a leaner step path saves)")
    roles_ms = best["role_calls"] - best["give_grads"]
    print(f"  four calls over {'/'.join(map(str, counts))} parameters    {roles_ms:7.3f} ms = {100 * roles_ms / u:.1f}% of it "
          f"(torch.optim's bookkeeping per update, arithmetic aside; handing out the gradients, "
          f"{best['give_grads']:.3f} ms, subtracted)")
    extra = best["polyak_per_tensor"] - best["polyak_flat"]
    print(f"  Polyak, lerp_ per tensor / one flat lerp_ {best['polyak_per_tensor']:7.3f} / {best['polyak_flat']:.3f} ms; "
          f"the difference is {100 * extra / u:.2f}% of the update")


if __name__ == "__main__":
    cli.run_main(main)
