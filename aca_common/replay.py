"""The replay buffer, and what the online diagnostics share: the fixed sample of dataset states,
the policy's drift on them, and a SAC critic's TD error and action-gradient."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from .cli import UserError
from .datasets import Dataset


def diagnostic_states(ds: "Dataset", device, n: int = 2048, seed: int = 0) -> torch.Tensor:
    """A fixed sample of the dataset's states (the same for every run on that dataset), on which
    the online phases measure how far the policy drifted from where it started."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(ds), generator=g)[:n]
    return torch.as_tensor(ds.observations[idx.numpy()], device=device)


def policy_drift(actor, actor0, states: torch.Tensor) -> float:
    """How far a policy moved from where it started, on fixed states: E ||(mu - mu0) / sigma0||^2
    over the pre-tanh Gaussians (0 where it has not moved; summed over action dimensions)."""
    with torch.no_grad():
        p, p0 = actor.dist(states), actor0.dist(states)
        return ((p.mu - p0.mu) / p0.log_std.exp()).pow(2).sum(-1).mean().item()


def sac_critic_diagnostics(actor, q_min, s: torch.Tensor, out: dict, gen: torch.Generator) -> dict:
    """On an update's minibatch states `s` and its output `out` (q: both critics, y: the target,
    alpha): the TD error's mean and std, alpha, and the mean norm of the action-gradient of
    `q_min(s, a)` at policy actions a = tanh(u), u ~ pi(s), taken w.r.t. u (the variable the
    actor's reparameterised gradient moves). u is drawn from `gen`, so the training's random
    stream is untouched."""
    td = (out["q"] - out["y"]).detach()
    with torch.no_grad():
        pi = actor.dist(s)
        u = pi.mu + pi.log_std.exp() * torch.randn(pi.mu.shape, generator=gen, device=gen.device)
    u = u.requires_grad_(True)
    g_q = torch.autograd.grad(q_min(s, torch.tanh(u)).sum(), u)[0]
    return dict(td_mean=td.mean().item(), td_std=td.std().item(), alpha=out["alpha"].item(),
                grad_q_norm=g_q.norm(dim=-1).mean().item())


class Staging:
    """Host-to-device copies without a host sync: values are written into a float32 host row
    (pinned where `device` is a GPU) and the row is copied in one asynchronous copy. Two rows are
    taken in turn, so that a row is never rewritten while its copy may still run."""

    def __init__(self, width: int, device):
        self.device = torch.device(device)
        self._rows = [torch.zeros(width, pin_memory=self.device.type == "cuda") for _ in range(2)]
        self._turn = 0

    def send(self, *parts) -> torch.Tensor:
        """The parts (arrays or scalars) side by side, as one (width,) tensor on the device."""
        row = self._rows[self._turn]
        self._turn ^= 1
        buf, at = row.numpy(), 0
        for x in parts:
            n = np.size(x)
            buf[at:at + n] = x
            at += n
        return row.to(self.device, non_blocking=True)


TRANSITION_FIELDS = ("obs", "act", "rew", "next_obs", "done")  # a transition's fields, in the order `sample` returns them


class ReplayBuffer:
    """Ring buffer of tensors on `device`; `sample` draws uniform indices with replacement
    on the device (no host sync). `done` is a true termination only."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, device):
        self.capacity, self.device = int(capacity), torch.device(device)
        z = lambda *s: torch.zeros(self.capacity, *s, device=self.device)  # noqa: E731
        self.obs, self.act, self.rew, self.next_obs, self.done = z(obs_dim), z(act_dim), z(), z(obs_dim), z()
        self.ptr = 0
        self.size = 0
        self._stage = Staging(2 * obs_dim + act_dim + 2, self.device)  # `add`'s row: obs, act, rew, next_obs, done

    def add_batch(self, obs, act, rew, next_obs, done) -> None:
        n = len(rew)
        if n == 0:
            return
        idx = (torch.arange(n) + self.ptr) % self.capacity
        idx = idx.to(self.device)
        for buf, x in ((self.obs, obs), (self.act, act), (self.rew, rew), (self.next_obs, next_obs), (self.done, done)):
            buf[idx] = torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def add(self, obs, act, rew, next_obs, done) -> None:
        """One transition: written into a staging row on the host, copied to the device in one
        copy (asynchronous from pinned memory), and put in place at a Python-int index: no host
        sync, one host-to-device copy."""
        o, a = self.obs.shape[1], self.act.shape[1]
        dev = self._stage.send(obs, act, rew, next_obs, float(done))
        i = self.ptr
        self.obs[i], self.act[i], self.rew[i] = dev[:o], dev[o:o + a], dev[o + a]
        self.next_obs[i], self.done[i] = dev[o + a + 1:-1], dev[-1]
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add_dataset(self, ds: Dataset, rows=None) -> None:
        rows = slice(None) if rows is None else rows
        self.add_batch(ds.observations[rows], ds.actions[rows], ds.rewards[rows], ds.next_observations[rows],
                       ds.terminals[rows].astype(np.float32))

    def sample(self, batch_size: int, generator: Optional[torch.Generator] = None):
        return self.at(torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator))

    def at(self, idx):
        """The transitions (obs, act, rew, next_obs, done) at row indices `idx`."""
        return self.obs[idx], self.act[idx], self.rew[idx], self.next_obs[idx], self.done[idx]

    def rows(self, start: int = 0) -> dict:
        """Rows start..size as CPU tensors by field, for a checkpoint (cloned: torch.save of a slice
        would write the whole capacity's storage); `add_rows` appends them again."""
        return {k: getattr(self, k)[start:self.size].clone().cpu() for k in TRANSITION_FIELDS}

    def add_rows(self, rows: dict) -> None:
        self.add_batch(*(rows[k] for k in TRANSITION_FIELDS))

    def state_dict(self) -> dict:
        return dict(self.rows(), ptr=self.ptr, size=self.size)

    def load_state_dict(self, s: dict) -> None:
        n = s["size"]
        if n > self.capacity:
            raise UserError(f"the checkpoint's replay buffer holds {n} transitions, more than --buffer-size "
                            f"{self.capacity}; resume with --buffer-size {n} or more")
        for k in TRANSITION_FIELDS:
            getattr(self, k)[:n] = s[k].to(self.device)
        self.ptr, self.size = s["ptr"], n

