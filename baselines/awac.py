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
from types import SimpleNamespace
from pathlib import Path
from typing import Optional

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import cli, datasets, envs, replay, runs  # noqa: E402

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402


@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    # the paper's hyper-parameters
    lam: float = 1.0
    """lambda of the advantage weights (Table 7)"""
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
    buffer_size: int = 1_000_000
    """online replay capacity (at least the dataset size)"""
    # the data and the protocol
    env: str = "hopper"
    """environment: hopper, halfcheetah or walker2d"""
    level: Optional[str] = None
    """dataset level: random, medium, medium-replay, medium-expert, expert (unset: the data's own; medium with --env alone)"""
    dataset: Optional[str] = None
    """explicit dataset: a .hdf5 path, d4rl:<env>-<level>-v2, minari:<id> or builtin:<env>-<level>"""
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
    # run flags (--help lists them under run options)
    download: bool = False
    """let minari download a minari: dataset (needs a network)"""
    ckpt_every: int = 50_000
    """iterations / steps between resumable checkpoints (0 = only at the end of each phase)"""
    check_every: int = 1000
    """updates between non-finite checks of the losses and parameters (1 = every update)"""
    run_dir: Optional[str] = None
    """run directory (unset: runs/<env>-<level>__awac__<seed>)"""
    compile: bool = False
    """run the update under torch.compile (each loss its own graph): same losses; on a CPU faster for CQL only (docs/speed.md)"""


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
    both members, with nn.Linear's default init per member."""

    def __init__(self, in_dim: int, hidden: int = 256, n: int = 2):
        super().__init__()
        dims = [in_dim, hidden, hidden, 1]
        self.n, self.hidden = n, hidden
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / fan_in ** 0.5
            self.w.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.b.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in) -> (n, B)."""
        w, b = self.w, self.b
        # every member reads the same input; baddbmm keeps (n, B, hidden) contiguous
        h = torch.relu(torch.baddbmm(b[0], x.expand(self.n, *x.shape), w[0]))
        h = torch.relu(torch.baddbmm(b[1], h, w[1]))
        return torch.baddbmm(b[2], h, w[2]).squeeze(-1)


def awac_weights(q_data: torch.Tensor, v: torch.Tensor, lam: float) -> torch.Tensor:
    """w = batch_size * softmax over the batch of (Q(s,a) - Q(s,a~)) / lambda."""
    adv = q_data - v
    return F.softmax(adv / lam, dim=0) * adv.numel()


def update(net, opts, batch, args) -> dict:
    """One AWAC update (d3rlpy 1.1's order): critic, then the actor on weights from the updated
    critic, then Polyak; returns the losses."""
    s, a, r, s2, d = batch
    with torch.no_grad():  # critic target: no entropy term (temperature ~0)
        y = r + args.gamma * (1 - d) * net.qf_target(torch.cat([s2, net.actor.sample(s2)], -1)).min(0).values
    q = net.qf(torch.cat([s, a], -1))
    qf_loss = (q - y).pow(2).mean(1).sum()
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()

    with torch.no_grad():  # advantage weights at the updated critic
        w = awac_weights(net.qf(torch.cat([s, a], -1)).min(0).values,
                         net.qf(torch.cat([s, net.actor.sample(s)], -1)).min(0).values, args.lam)
    actor_loss = -(w * net.actor.log_prob(s, a)).sum()
    opts["actor"].zero_grad()
    actor_loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)
    return dict(qf_loss=qf_loss.detach(), actor_loss=actor_loss.detach(), q=q.detach())


def main():
    args = cli.cli(Args, description=__doc__)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    ds = datasets.resolve_dataset(args.env, args.level, args.dataset, args.download)
    datasets.check_batch(ds, args.batch_size)
    run = runs.Run.of(args, "awac", args.env, ds.level, args.dataset, ckpts=("offline.pt", "online.pt"),
                   data=ds.identity(), env_id=ds.env_id)
    obs_dim, act_dim = ds.obs_dim, ds.act_dim
    env = envs.make_env(ds.env_id)
    actor, qf = AWACPolicy(obs_dim, act_dim).to(device), Twin(obs_dim + act_dim).to(device)
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, weight_decay=args.actor_weight_decay,
                                      fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=args.critic_lr, fused=True))  # keyed by role, as checkpoints store them
    net = SimpleNamespace(actor=actor, qf=qf, qf_target=qf_target)
    rb = replay.ReplayBuffer(obs_dim, act_dim, max(args.buffer_size, len(ds) + args.total_steps), device)
    rb.add_dataset(ds)  # offline: the dataset; online: prefilled with ALL of it
    off_path, on_path = run.dir / "offline.pt", run.dir / "online.pt"
    meta = dict(env=ds.env_name or args.env, env_id=ds.env_id, level=ds.level,
                dataset=args.dataset or ds.source, seed=args.seed, script="baselines/awac.py", args=vars(args))

    def modules(phase):  # an online checkpoint also holds the online part of the buffer
        return dict(actor=actor, qf=qf, qf_target=qf_target, **(dict(buffer_online=rb) if phase == "online" else {}))

    def save(step, phase):
        run.save(on_path if phase == "online" else off_path, phase, "awac", meta, modules(phase), opts,
                 actor_config=actor.config, step=step)

    off_start, on_start = restore(run, args, off_path, on_path, modules, opts)

    def do_eval(phase, step):  # tensorboard: one axis, the online steps after the offline ones (as the losses)
        run.evaluate(actor, ds.env_id, phase, step, (ds.ref_min, ds.ref_max), (ds.own_ref_min, ds.own_ref_max),
                     args.offline_steps if phase == "offline" else args.total_steps, device,
                     tb_step=step if phase == "offline" else args.offline_steps + step)

    step_fn = torch.compile(update) if args.compile else update
    t0, timer = time.time(), runs.Timer(device)
    guard = runs.FiniteGuard(args.check_every, off_path, (actor, qf))
    if off_start < args.offline_steps:  # ---- offline: AWAC on the dataset ----
        offline_phase(run, args, net, opts, rb, step_fn, timer, guard, off_start, do_eval, lambda step: save(step, "offline"))
    guard.ckpt_path = on_path
    # ---- online: AWAC, the buffer prefilled with the dataset ----
    if on_start == 0:
        do_eval("online", 0)
    episodes = runs.Episodes(env, run, seed=args.seed + on_start, log_offset=args.offline_steps)
    timer_on = runs.Timer(device)
    for step in run.steps(on_start, args.total_steps, lambda step: save(step, "online"), desc="awac online"):
        obs = episodes.obs
        action = actor.act(episodes.obs_tensor(device), deterministic=False)[0].cpu().numpy()  # the step's one sync
        next_obs, reward, terminated, truncated = episodes.step(action, step)
        rb.add(obs, action, reward, next_obs, terminated)  # a time-limit truncation is not a terminal: bootstrap through it
        with timer_on:
            out = step_fn(net, opts, rb.sample(args.batch_size), args)
        done = step + 1
        guard.update(args.offline_steps + done, out)
        if done % 1000 == 0:
            log_losses(run, out, args.offline_steps + done)
        if runs.due(done, args.eval_every, args.total_steps):
            do_eval("online", done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save(done, "online")
    guard.check(args.offline_steps + args.total_steps)
    save(args.total_steps, "online")
    variants = cli.changed_flags(args, ("actor_lr", "critic_lr", "actor_weight_decay", "batch_size", "lam", "gamma", "tau"))
    run.finish(script="baselines/awac.py", method="AWAC" + (f" [{', '.join(variants)}]" if variants else ""),  # variants apart
               env=meta["env"], level=meta["level"], env_id=ds.env_id, dataset=ds.source, seed=args.seed,
               steps=args.total_steps, offline_steps=args.offline_steps, offline_run_dir=str(run.dir),
               offline_normalized_score=[e for e in run.evals if e["phase"] == "offline"][-1]["normalized_score"],
               updates_per_s=timer_on.rate() if timer_on.count else timer.rate(), offline_updates_per_s=timer.rate(),
               wall_s=time.time() - t0, checkpoint=str(on_path))



def restore(run, args, off_path, on_path, modules, opts):
    """Where a --resume goes on: in the online phase from online.pt, else in the offline phase."""
    on = run.resuming and on_path.is_file()
    run.total_steps = args.total_steps if on else args.offline_steps  # what a resume may not run past
    st = run.restore(on_path if on else off_path, "online" if on else "offline", "awac",
                     modules("online" if on else "offline"), opts)
    if st and not on:
        run.evals = [e for e in run.evals if e["phase"] == "offline"]
    return (args.offline_steps, st["step"]) if on else (st["step"] if st else 0, 0)


def offline_phase(run, args, net, opts, rb, step_fn, timer, guard, start, do_eval, save):
    """AWAC's offline updates on the dataset, from `start` to --offline-steps, with their evaluations
    and checkpoints."""
    eval_every = args.eval_every if args.offline_eval_every is None else args.offline_eval_every
    if start == 0 and eval_every:
        do_eval("offline", 0)
    for it in run.steps(start, args.offline_steps, save, desc="awac offline"):
        with timer:
            out = step_fn(net, opts, rb.sample(args.batch_size), args)
        done = it + 1
        guard.update(done, out)
        if done % 1000 == 0:
            log_losses(run, out, done)
        if runs.due(done, eval_every, args.offline_steps):
            do_eval("offline", done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.offline_steps:  # resumable (the last: below)
            save(done)
    guard.check(args.offline_steps)
    save(args.offline_steps)


def log_losses(run, out: dict, tb_step: int) -> None:
    """Both phases; tensorboard's axis: the online steps after the offline ones."""
    run.log_many({"losses/qf_loss": out["qf_loss"].item() / 2, "losses/actor_loss": out["actor_loss"].item(),
                  "losses/qf_values": out["q"].mean().item(), "charts/SPS": run.sps(tb_step)}, tb_step)


if __name__ == "__main__":
    cli.run_main(main)
