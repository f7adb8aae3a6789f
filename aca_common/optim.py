"""The networks of an update as one module, and its optimisers by role, with one `step` that a
compiled update can capture whole.

Eager (the default), `opts.step(loss_fn, "critic")` is `zero_grad; loss.backward(); step()`. With
`--compile`, `torch.compile(update, fullgraph=True)` cannot trace `loss.backward()` or
`Optimizer.step()` (both break the graph in torch 2.13), so a compiled update takes its gradients with
`torch.func.grad_and_value` over `torch.func.functional_call(net, ...)` and steps Adam in plain tensor
arithmetic on the optimiser's own state tensors: the update is the same function, read once, and
the optimiser states stay torch.optim.Adam's (checkpoints, resume and eager runs are unchanged).
A step may run inside another step's loss (CQL's Lagrange step inside the critic's): eager, it is
an ordinary step between the loss's forward and its backward; compiled, it writes through to the
tensors the enclosing step passed into its gradient transform."""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn as nn

__all__ = ["Nets", "Optimisers", "compiled"]


class Nets(nn.Module):
    """An update's networks and learned scalars by name (`net.qf`, `net.log_alpha`): modules are
    submodules, tensors are buffers (they keep their identity, so the optimisers still own them).
    `net(fn)` runs `fn()`: `functional_call(net, params, (fn,))` runs a loss with its parameters
    replaced by differentiable ones."""

    def __init__(self, **members):
        super().__init__()
        for name, m in members.items():
            if isinstance(m, nn.Module):
                self.add_module(name, m)
            else:
                self.register_buffer(name, m, persistent=False)

    def forward(self, fn: Callable):
        return fn()


def _as_tuple(out):
    return out if isinstance(out, tuple) else (out,)


class Optimisers(dict):
    """torch.optim optimisers keyed by role (as checkpoints store them), with `step`."""

    functional: Optional[Nets] = None

    def step(self, loss_fn: Callable, *roles: str, clip_grad_norm: Optional[float] = None):
        """One optimiser step on `loss_fn()`'s first output for the optimisers of `roles`; returns
        `loss_fn()`'s outputs (a tuple if it returned one), and with `clip_grad_norm` also the
        gradient norm before clipping (nn.utils.clip_grad_norm_'s)."""
        if self.functional is None:
            out = loss_fn()
            for k in roles:
                self[k].zero_grad(set_to_none=True)
            _as_tuple(out)[0].backward()
            norm = None
            if clip_grad_norm is not None:
                params = [p for k in roles for g in self[k].param_groups for p in g["params"]]
                norm = nn.utils.clip_grad_norm_(params, clip_grad_norm)
            for k in roles:
                self[k].step()
            return (out, norm) if clip_grad_norm is not None else out
        return self._functional_step(loss_fn, roles, clip_grad_norm)

    # ---- the compiled path ------------------------------------------------------------------
    def use_functional(self, net: Nets) -> None:
        """Take gradients by torch.func over `net` and step Adam as tensor arithmetic (what a
        fullgraph compile can capture). Every optimiser must be a torch.optim.Adam without amsgrad
        (weight decay: Adam's own L2 form); its state is created as Adam's first step would."""
        members = list(net.named_parameters(remove_duplicate=False)) + list(net.named_buffers(remove_duplicate=False))
        names = {id(t): n for n, t in members}
        self._member_tensors = {n: t for n, t in members if t is not None}
        self._names, self._view = {}, None
        for role, opt in self.items():
            if not isinstance(opt, torch.optim.Adam):
                raise ValueError(f"--compile steps only torch.optim.Adam; the {role} optimiser is {type(opt).__name__}")
            for group in opt.param_groups:
                if group["amsgrad"] or group["maximize"] or group.get("decoupled_weight_decay"):
                    raise ValueError(f"--compile: the {role} optimiser uses an Adam option it does not implement")
                for p in group["params"]:
                    if id(p) not in names:
                        raise ValueError(f"--compile: a {role} parameter is not a member of the update's networks")
                    st = opt.state[p]
                    if not st:  # Adam's lazy state, made now so that the graph sees fixed tensors
                        st["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                        st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                        st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    elif st["step"].device != p.device:  # a CPU step counter (non-fused Adam) moves to its tensor
                        st["step"] = st["step"].to(p.device)
            self._names[role] = {id(p): names[id(p)] for g in opt.param_groups for p in g["params"]}
        self.functional = net

    def _functional_step(self, loss_fn, roles, clip_grad_norm):
        """Gradients of `loss_fn` by torch.func, then Adam in place. Every tensor a step may write
        (all parameters, buffers and Adam moments) goes into the transform as an input, so that a
        step nested inside a loss (CQL's Lagrange step inside the critic's) writes through to them:
        torch.func refuses in-place writes to tensors a transformed function only captures."""
        tensors = self._view if self._view is not None else self._all_tensors()
        diff = {n: tensors[n] for k in roles for n in self._names[k].values()}
        rest = {n: t for n, t in tensors.items() if n not in diff}

        def loss_of(diff, rest):
            view, outer = {**rest, **diff}, self._view
            self._view = view
            try:
                out = torch.func.functional_call(self.functional, {n: view[n] for n in self._member_tensors}, (loss_fn,),
                                                 strict=False)
            finally:
                self._view = outer
            return _as_tuple(out)[0].reshape(()), out  # a one-element loss, as backward() takes it

        with torch.no_grad():  # grad_and_value differentiates inside; nothing outside needs a graph
            grads, (_, out) = torch.func.grad_and_value(loss_of, argnums=0, has_aux=True)(diff, rest)
        norm = None
        if clip_grad_norm is not None:  # nn.utils.clip_grad_norm_: scale by min(1, max / (norm + 1e-6))
            norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads.values()]))
            coef = (clip_grad_norm / (norm + 1e-6)).clamp(max=1.0)
            grads = {n: g * coef for n, g in grads.items()}
        with torch.no_grad():
            for k in roles:
                for group in self[k].param_groups:
                    lr, (b1, b2), eps, wd = group["lr"], group["betas"], group["eps"], group["weight_decay"]
                    for p in group["params"]:
                        n = self._names[k][id(p)]
                        adam_step(tensors[n], grads[n], {m: tensors[f"{n}/{m}"] for m in ADAM_STATE}, lr, b1, b2, eps, wd)
        return (out, norm) if clip_grad_norm is not None else out

    def _all_tensors(self) -> dict:
        """name -> tensor: the networks' parameters and buffers, and `<param>/<moment>` for Adam's state."""
        out = dict(self._member_tensors)
        for role, opt in self.items():
            for g in opt.param_groups:
                for p in g["params"]:
                    out.update({f"{self._names[role][id(p)]}/{m}": opt.state[p][m] for m in ADAM_STATE})
        return out


ADAM_STATE = ("step", "exp_avg", "exp_avg_sq")


def adam_step(p, g, st, lr, b1, b2, eps, weight_decay=0.0) -> None:
    """torch.optim.Adam's update (weight decay as Adam's L2 term g + wd p, no amsgrad) on its state
    tensors, in ops a gradient transform can write through (no lerp_ or addcmul_: their fused forms cannot)."""
    if weight_decay:
        g = g + weight_decay * p
    st["step"].add_(1)
    st["exp_avg"].mul_(b1).add_(g, alpha=1 - b1)
    st["exp_avg_sq"].mul_(b2).add_(g * g, alpha=1 - b2)
    bias1, bias2 = 1 - b1 ** st["step"], 1 - b2 ** st["step"]
    denom = (st["exp_avg_sq"].sqrt() / bias2.sqrt()).add_(eps)
    p.sub_(lr / bias1 * st["exp_avg"] / denom)


def compiled(update: Callable, net: Nets, opts: Optimisers, device, cuda_graphs: bool = True) -> Callable:
    """`update` captured whole (`torch.compile(fullgraph=True)`; on CUDA with CUDA graphs on top,
    mode "reduce-overhead", unless `cuda_graphs=False`): gradients by torch.func and Adam as tensor
    arithmetic (see the module's docstring). Its random draws come from the compiled generator: the
    same distributions as eager, not the same numbers. An update that reads a Python int which
    changes every call (a growing buffer's size) is compiled once more with that int symbolic; CUDA
    graphs would record one graph per value, so such an update passes `cuda_graphs=False`."""
    opts.use_functional(net)
    mode = "reduce-overhead" if torch.device(device).type == "cuda" and cuda_graphs else None
    return torch.compile(update, fullgraph=True, mode=mode)
