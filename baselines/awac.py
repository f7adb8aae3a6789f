"""AWAC (Nair et al. 2020) offline then online, lambda = 1, as d3rlpy 1.1 implements it.

  policy: Gaussian, NOT squashed: mean tanh(mu(s)), state-independent log_std = -6 + 6 sigmoid(p)
          (starts at -3); samples clamped to [-1, 1]
  actor:  -sum_b w_b log pi(a_b|s_b),  w = batch_size * softmax_batch(A / lambda),
          A = min_i Q_i(s,a) - min_i Q_i(s, a~), one a~ ~ pi(s)
  critic: SAC's with the temperature fixed at ~0: y = r + gamma (1-d) min_i Qbar_i(s', a'), a' ~ pi(s')
  batch 256, no weight decay (Table 9; d3rlpy's own defaults were 1024 and 1e-4)

Offline phase on the dataset, then online with the buffer prefilled with ALL dataset transitions,
one update per environment step. Writes offline.pt (after the offline phase) and online.pt.
AWAC's policy is not a squashed Gaussian, so align.py does not take its checkpoint.

    python baselines/awac.py --env hopper --level medium
"""

from __future__ import annotations

import copy
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import aca_common as C  # noqa: E402

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402


@dataclass
class Args(C.RunFlags):
    """This script's flags; the run flags (--resume, --overwrite, --device, --threads, --track, ...) are C.RunFlags's."""

    env: str = "hopper"
    """environment: hopper, halfcheetah or walker2d"""
    level: Optional[str] = None
    """dataset level: random, medium, medium-replay, medium-expert, expert (unset: the data's own; medium with --env alone)"""
    dataset: Optional[str] = None
    """explicit dataset: a .hdf5 path, d4rl:<env>-<level>-v2, minari:<id> or builtin:<env>-<level>"""
    download: bool = False
    """let minari download a minari: dataset (needs a network)"""
    seed: int = 1
    """random seed"""
    offline_steps: int = 500_000
    """offline iterations"""
    total_steps: int = 100_000
    """online environment steps (one update each)"""
    eval_every: int = 1000
    """evaluate every N online steps (0 = only at the end of the phase); offline too unless --offline-eval-every"""
    offline_eval_every: Optional[int] = None
    """evaluate every N offline iterations (0 = only at the end of the phase; unset: --eval-every)"""
    eval_episodes: int = 10
    """evaluation episodes"""
    batch_size: int = 256
    """minibatch size"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak step for the target critics"""
    actor_lr: float = 3e-4
    """policy learning rate"""
    critic_lr: float = 3e-4
    """Q learning rate"""
    actor_weight_decay: float = 0.0
    """the policy's Adam weight decay (L2; the paper's Table 9: 0; d3rlpy 1.1's own default: 1e-4)"""
    lam: float = 1.0
    """lambda of the advantage weights (Table 7)"""
    buffer_size: int = 1_000_000
    """online replay capacity (at least the dataset size)"""
    ckpt_every: int = 50_000
    """iterations / steps between resumable checkpoints (0 = only at the end of each phase)"""
    check_every: int = 1000
    """updates between non-finite checks of the losses and parameters (1 = every update)"""
    run_dir: Optional[str] = None
    """run directory (unset: runs/<env>-<level>__awac__<seed>)"""
    compile: bool = False
    """capture the whole update in one graph (torch.compile fullgraph; CUDA graphs on CUDA): same losses, faster on a GPU"""


class AWACPolicy(nn.Module):
    """d3rlpy's non-squashed Gaussian: mean tanh(mu(s)), log_std = -6 + 6 sigmoid(p) per dim."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.config = dict(kind="awac_gaussian", obs_dim=obs_dim, act_dim=act_dim, hidden=hidden)
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std_param = nn.Parameter(torch.zeros(act_dim))

    def forward(self, obs):
        mean = torch.tanh(self.mu(self.trunk(obs)))
        log_std = -6.0 + 6.0 * torch.sigmoid(self.log_std_param)
        return mean, log_std.expand_as(mean)

    def log_prob(self, obs, actions):
        mean, log_std = self(obs)
        dist = torch.distributions.Normal(mean, log_std.exp(), validate_args=False)  # validation reads the host
        return dist.log_prob(actions).sum(-1)

    def sample(self, obs):
        mean, log_std = self(obs)
        return (mean + log_std.exp() * torch.randn_like(mean)).clamp(-1.0, 1.0)

    @torch.no_grad()
    def act(self, obs, deterministic: bool = True):
        return self(obs)[0] if deterministic else self.sample(obs)


class Twin(nn.Module):
    """Twin MLPs [in, 256, 256, 1] as one batched ensemble: each layer is one batched matmul over
    both members, with nn.Linear's default init per member. `detach=True` uses detached weights
    (the actor's view of the critic). `bf16` runs the two hidden layers in bf16 (gradients reach
    the fp32 weights; the output layer and all that follows stay fp32)."""

    def __init__(self, in_dim: int, hidden: int = 256, n: int = 2, bf16: bool = False):
        super().__init__()
        dims = [in_dim, hidden, hidden, 1]
        self.n, self.hidden, self.bf16 = n, hidden, bf16
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / fan_in ** 0.5
            self.w.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.b.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor, detach: bool = False, bf16: Optional[bool] = None) -> torch.Tensor:
        """x: (B, in) -> (n, B); `bf16` overrides the module's choice for this call."""
        w = [p.detach() for p in self.w] if detach else list(self.w)
        b = [p.detach() for p in self.b] if detach else list(self.b)
        if self.bf16 if bf16 is None else bf16:
            x, w[:2], b[:2] = x.bfloat16(), [p.bfloat16() for p in w[:2]], [p.bfloat16() for p in b[:2]]
        # every member reads the same input; baddbmm keeps (n, B, hidden) contiguous
        h = torch.relu(torch.baddbmm(b[0], x.expand(self.n, *x.shape), w[0]))
        h = torch.relu(torch.baddbmm(b[1], h, w[1]))
        return torch.baddbmm(b[2], h.to(w[2].dtype), w[2]).squeeze(-1)


def awac_weights(q_data: torch.Tensor, v: torch.Tensor, lam: float) -> torch.Tensor:
    """w = batch_size * softmax over the batch of (Q(s,a) - Q(s,a~)) / lambda."""
    adv = q_data - v
    return F.softmax(adv / lam, dim=0) * adv.numel()


def update(net, opts, batch, args) -> dict:
    """One AWAC update (d3rlpy 1.1's order): critic, then the actor on weights from the updated
    critic, then Polyak; returns the losses. Each `opts.step(loss, role)` is one optimiser step."""
    s, a, r, s2, d = batch
    with torch.no_grad():  # critic target: no entropy term (temperature ~0)
        y = r + args.gamma * (1 - d) * net.qf_target(torch.cat([s2, net.actor.sample(s2)], -1)).min(0).values

    def critic_loss_fn():
        q = net.qf(torch.cat([s, a], -1))
        return (q - y).pow(2).mean(1).sum(), q
    q_loss, q = opts.step(critic_loss_fn, "critic")
    with torch.no_grad():  # advantage weights at the updated critic
        w = awac_weights(net.qf(torch.cat([s, a], -1)).min(0).values,
                         net.qf(torch.cat([s, net.actor.sample(s)], -1)).min(0).values, args.lam)
    actor_loss = opts.step(lambda: -(w * net.actor.log_prob(s, a)).sum(), "actor")
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    return dict(qf_loss=q_loss, actor_loss=actor_loss, q=q)


def main():
    args = C.cli(Args, description=__doc__)
    device = C.setup_torch(args.seed, args.threads, args.device)
    ds = C.resolve_dataset(args.env, args.level, args.dataset, args.download)
    C.check_batch(ds, args.batch_size)
    run = C.Run.of(args, "awac", args.env, ds.level, args.dataset, ckpts=("offline.pt", "online.pt"),
                   data=ds.identity(), env_id=ds.env_id)
    obs_dim, act_dim = ds.obs_dim, ds.act_dim
    env = C.make_env(ds.env_id)

    actor = AWACPolicy(obs_dim, act_dim).to(device)
    qf = Twin(obs_dim + act_dim).to(device)
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    opts = C.Optimisers(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, weight_decay=args.actor_weight_decay,
                                              fused=True),
                        critic=torch.optim.Adam(qf.parameters(), lr=args.critic_lr, fused=True))  # keyed by role, as checkpoints store them
    net = C.Nets(actor=actor, qf=qf, qf_target=qf_target)
    rb = C.ReplayBuffer(obs_dim, act_dim, max(args.buffer_size, len(ds) + args.total_steps), device)
    rb.add_dataset(ds)  # offline: the dataset; online: prefilled with ALL of it
    off_path, on_path = run.dir / "offline.pt", run.dir / "online.pt"
    meta = dict(env=ds.env_name or args.env, env_id=ds.env_id, level=ds.level,
                dataset=args.dataset or ds.source, seed=args.seed, script="baselines/awac.py", args=vars(args))

    def modules(phase):  # an online checkpoint also holds the online part of the buffer
        return dict(actor=actor, qf=qf, qf_target=qf_target, **(dict(buffer_online=rb) if phase == "online" else {}))

    def save(step, phase):
        run.save(on_path if phase == "online" else off_path, phase, "awac", meta, modules(phase), opts,
                 actor_config=actor.config, step=step)

    on = run.resuming and on_path.is_file()
    run.total_steps = args.total_steps if on else args.offline_steps  # what a resume may not run past
    st = run.restore(on_path if on else off_path, "online" if on else "offline", "awac",
                     modules("online" if on else "offline"), opts)
    off_start, on_start = (args.offline_steps, st["step"]) if on else (st["step"] if st else 0, 0)
    if st and not on:
        run.evals = [e for e in run.evals if e["phase"] == "offline"]

    def do_eval(phase, step):  # tensorboard: one axis, the online steps after the offline ones (as the losses)
        run.evaluate(actor, ds.env_id, phase, step, (ds.ref_min, ds.ref_max), (ds.own_ref_min, ds.own_ref_max),
                     args.offline_steps if phase == "offline" else args.total_steps, device,
                     tb_step=step if phase == "offline" else args.offline_steps + step)

    def log_losses(out, tb_step):  # both phases; tensorboard's axis: the online steps after the offline ones
        run.log_many({"losses/qf_loss": out["qf_loss"].item() / 2, "losses/actor_loss": out["actor_loss"].item(),
                      "losses/qf_values": out["q"].mean().item(), "charts/SPS": run.sps(tb_step)}, tb_step)

    def save_offline(step):
        save(step, "offline")

    def save_online(step):
        save(step, "online")

    step_fn = C.compiled(update, net, opts, device) if args.compile else update
    off_eval_every = args.eval_every if args.offline_eval_every is None else args.offline_eval_every
    t0, timer = time.time(), C.Timer(device)
    guard = C.FiniteGuard(args.check_every, off_path, (actor, qf))
    # ---- offline ---------------------------------------------------------------------------
    if off_start < args.offline_steps:
        if off_start == 0 and off_eval_every:
            do_eval("offline", 0)
        for it in run.steps(off_start, args.offline_steps, save_offline, desc="awac offline"):
            with timer:
                out = step_fn(net, opts, rb.sample(args.batch_size), args)
            done = it + 1
            guard.update(done, out)
            if done % 1000 == 0:
                log_losses(out, done)
            if C.due(done, off_eval_every, args.offline_steps):
                do_eval("offline", done)
            if args.ckpt_every and done % args.ckpt_every == 0 and done < args.offline_steps:  # resumable (the last: below)
                save_offline(done)
        guard.check(args.offline_steps)
        save_offline(args.offline_steps)
    guard.ckpt_path = on_path
    offline_score = [e for e in run.evals if e["phase"] == "offline"][-1]["normalized_score"]
    # ---- online ----------------------------------------------------------------------------
    if on_start == 0:
        do_eval("online", 0)
    episodes = C.Episodes(env, run, seed=args.seed + on_start, log_offset=args.offline_steps)
    timer_on = C.Timer(device)
    for step in run.steps(on_start, args.total_steps, save_online, desc="awac online"):
        obs = episodes.obs
        action = actor.act(episodes.obs_tensor(device), deterministic=False)[0].cpu().numpy()  # the step's one sync
        next_obs, reward, terminated, truncated = episodes.step(action, step)
        # a time-limit truncation is not a terminal: the target bootstraps through it (only `terminated` ends it)
        rb.add(obs, action, reward, next_obs, terminated)
        with timer_on:
            out = step_fn(net, opts, rb.sample(args.batch_size), args)
        done = step + 1
        guard.update(args.offline_steps + done, out)
        if done % 1000 == 0:
            log_losses(out, args.offline_steps + done)
        if C.due(done, args.eval_every, args.total_steps):
            do_eval("online", done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save_online(done)
    guard.check(args.offline_steps + args.total_steps)
    save_online(args.total_steps)
    variants = C.changed_flags(args, ("actor_lr", "critic_lr", "actor_weight_decay", "batch_size", "lam", "gamma", "tau"))
    method = "AWAC" + (f" [{', '.join(variants)}]" if variants else "")  # variants of the paper's settings stay apart
    run.finish(script="baselines/awac.py", method=method, env=meta["env"], level=meta["level"], env_id=ds.env_id,
               dataset=ds.source, seed=args.seed, steps=args.total_steps, offline_steps=args.offline_steps,
               offline_normalized_score=offline_score, offline_run_dir=str(run.dir),
               updates_per_s=timer_on.rate() if timer_on.count else timer.rate(), offline_updates_per_s=timer.rate(),
               wall_s=time.time() - t0, checkpoint=str(on_path))


if __name__ == "__main__":
    C.run_main(main)
