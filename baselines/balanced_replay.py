"""CQL->BR: online SAC from an offline CQL checkpoint with balanced replay (Lee et al. 2022),
ported onto per-step SAC as the ACA paper did (B.3: one update per environment step; the
original's ensemble of 5 and epoch loop are not used).

  RL minibatches come from one prioritised buffer holding the dataset plus every online sample.
  Two FIFO buffers feed only the density-ratio net w(s,a): offline (the dataset, cap 2.5e6) and
  online (cap 2.5e5). w = ReLU(MLP [obs+act, 256, 256, 1]), last layer U(+-3e-3) with bias 1, so
  w starts near 1; trained each update on 256 offline + 256 online samples with
      L_w = mean(-log(2 / (w_off + 1) + 1e-10)) + mean(-log(2 w_on / (w_on + 1) + 1e-10)).
  After each update the sampled RL indices get priority w^(1/T) / (mean(w_off^(1/T)) + 1e-10),
  T = 5, clamped to [1e-3, 1e3] (Off2OnRL's constant: a density net at 0 on every offline sample
  gives 1e3, not 0/0); a non-finite priority stops the run (exit 3) with its step. Dataset
  samples start at priority 1; new online samples enter at the running max priority, which never
  decreases and is preset to M f / ((1 - f) N) (f = 0.5, N = 1000, M = dataset size) before
  going online.

The policy, twin Q (+targets) and the temperature's value come from the checkpoint, with fresh
Adam states, as in every transfer of this project (--carry-optimizers carries the actor's,
critic's and temperature's; Off2OnRL restarts its temperature at 1: --init-alpha 1).
Balanced replay needs the offline data: --no-offline-data is refused. At each evaluation
diagnostics.csv gets a row (TD error, temperature, the action-gradient of Q, the minibatch's
online share, the running max priority, the drift from the offline policy). --compile captures the
update, density net and priorities included, as one graph (the online FIFO's growing size is read
as a symbolic int after the first step: one recompilation, and no CUDA graphs, which would record
one graph per size); the prioritised draw and the priority write-back stay outside it.

    python baselines/balanced_replay.py --ckpt runs/hopper-medium__cql__1/offline.pt
"""

from __future__ import annotations

import copy
import math
import sys
from dataclasses import dataclass
from types import SimpleNamespace
from pathlib import Path
from typing import Optional

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from aca_common import checkpoints, cli, datasets, envs, replay, runs  # noqa: E402

import torch  # noqa: E402
import torch.nn as nn
import torch.nn.functional as F  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    # the input
    ckpt: str
    """offline checkpoint (baselines/cql.py's offline.pt; sac_ml.py's for the paper's Figure 3)"""
    # the paper's hyper-parameters
    temperature: float = 5.0
    """T of the priority w^(1/T)"""
    f: float = 0.5
    """target online fraction for the initial max priority M f / ((1-f) N)"""
    n_prior: int = 1000
    """N of the initial max priority"""
    offline_cap: int = 2_500_000
    """offline FIFO capacity (density net)"""
    online_cap: int = 250_000
    """online FIFO capacity (density net)"""
    density_lr: float = 3e-4
    """density-ratio net learning rate"""
    batch_size: int = 256
    """RL minibatch size (and each half of the density-ratio batch)"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak step for the target critics"""
    actor_lr: float = 3e-4
    """policy learning rate"""
    critic_lr: float = 3e-4
    """Q learning rate"""
    alpha_lr: float = 3e-4
    """temperature learning rate"""
    init_alpha: Optional[float] = None
    """start the temperature at this value (Off2OnRL's balanced replay: 1; unset: the checkpoint's)"""
    carry_optimizers: bool = False
    """carry the offline Adam states (actor, critic, temperature) as the authors' code did (off: fresh states)"""
    no_offline_data: tyro.conf.FlagCreatePairsOff[bool] = False
    """refused: balanced replay is defined by its mix of offline and online data"""
    # the data and the protocol
    env: Optional[str] = None
    """override the checkpoint's env"""
    level: Optional[str] = None
    """override the checkpoint's level"""
    dataset: Optional[str] = None
    """override the checkpoint's dataset"""
    seed: int = 1
    """random seed"""
    total_steps: int = 100_000
    """environment steps (one update each)"""
    eval_every: int = 1000
    """evaluate every N steps (0 = only at the end)"""
    eval_episodes: int = 10
    """evaluation episodes"""
    # run flags (--help lists them under run options)
    allow_partial: bool = False
    """start from an unfinished offline checkpoint as it is (its method and record then say so)"""
    ckpt_every: int = 10_000
    """steps between resumable checkpoints (0 = only at the end)"""
    check_every: int = 1000
    """updates between non-finite checks of the losses and parameters (1 = every update)"""
    run_dir: Optional[str] = None
    """run directory (unset: runs/<env>-<level>__br_from_<algo>__<seed>)"""
    compile: bool = False
    """run the update under torch.compile (each loss its own graph): same losses; on a CPU faster for CQL only (docs/speed.md)"""


LOG_2, LOG_SQRT_2PI = math.log(2.0), 0.5 * math.log(2.0 * math.pi)


def squashed_log_prob(mu: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log pi(tanh u) for pre-tanh u ~ N(mu, exp(log_std)^2), summed over action dims; the tanh
    correction in the stable form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))."""
    z = (u - mu) * torch.exp(-log_std)
    gauss = (-0.5 * z.pow(2) - log_std - LOG_SQRT_2PI).sum(-1)
    return gauss - (2.0 * (LOG_2 - u - F.softplus(-2.0 * u))).sum(-1)


class SquashedGaussian:
    """pi(.|s) for a batch of states, a = tanh(u), u ~ N(mu, sigma^2): one policy forward serves
    every sample and log-prob of an update."""

    def __init__(self, mu: torch.Tensor, log_std: torch.Tensor):
        self.mu, self.log_std = mu, log_std

    def sample(self, noise: Optional[torch.Tensor] = None):
        """Reparameterised a = tanh(mu + sigma eps) and log pi(a|s) from the raw u."""
        u = self.mu + self.log_std.exp() * (torch.randn_like(self.mu) if noise is None else noise)
        return torch.tanh(u), squashed_log_prob(self.mu, self.log_std, u)

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) of given actions in [-1, 1] (dataset actions, another policy's)."""
        return squashed_log_prob(self.mu, self.log_std, torch.atanh(actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6)))


class Actor(nn.Module):
    """tanh-squashed Gaussian policy: trunk [obs, 256, 256] ReLU, heads for mean and log_std
    (clamped). Its checkpoint entries (actor_config, actor) are the interface between phases."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, log_std_min: float = -20.0,
                 log_std_max: float = 2.0):
        super().__init__()
        self.config = dict(obs_dim=obs_dim, act_dim=act_dim, hidden=hidden, log_std_min=log_std_min,
                           log_std_max=log_std_max)
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mu, self.log_std = nn.Linear(hidden, act_dim), nn.Linear(hidden, act_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor):
        h = self.trunk(obs)
        return self.mu(h), self.log_std(h).clamp(self.log_std_min, self.log_std_max)

    def dist(self, obs: torch.Tensor) -> SquashedGaussian:
        return SquashedGaussian(*self(obs))

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        mu, log_std = self(obs)
        return torch.tanh(mu if deterministic else mu + log_std.exp() * torch.randn_like(mu))

    @staticmethod
    def from_state(config: dict, state: dict, device) -> "Actor":
        """An actor from a checkpoint's actor_config and actor entries."""
        actor = Actor(**config).to(device)
        actor.load_state_dict(state)
        return actor


class Twin(nn.Module):
    """Twin MLPs [in, 256, 256, 1] as one batched ensemble: each layer is one batched matmul over
    both members, with nn.Linear's default init per member. `detach=True` uses detached weights
    (the actor's view of the critic)."""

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

    def forward(self, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """x: (B, in) -> (n, B)."""
        w = [p.detach() for p in self.w] if detach else list(self.w)
        b = [p.detach() for p in self.b] if detach else list(self.b)
        # every member reads the same input; baddbmm keeps (n, B, hidden) contiguous
        h = torch.relu(torch.baddbmm(b[0], x.expand(self.n, *x.shape), w[0]))
        h = torch.relu(torch.baddbmm(b[1], h, w[1]))
        return torch.baddbmm(b[2], h, w[2]).squeeze(-1)


class DensityRatio(nn.Module):
    """w(s,a) = ReLU(MLP [obs+act, 256, 256, 1]); last layer U(+-3e-3), bias 1 (w starts near 1)."""

    def __init__(self, in_dim: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))
        nn.init.uniform_(self.net[-1].weight, -3e-3, 3e-3)
        nn.init.constant_(self.net[-1].bias, 1.0)

    def forward(self, s, a):
        return torch.relu(self.net(torch.cat([s, a], -1))).squeeze(-1)


def density_loss(w_off: torch.Tensor, w_on: torch.Tensor) -> torch.Tensor:
    """The balanced-replay density-ratio loss (JS-style), offline vs online samples."""
    return (-torch.log(2.0 / (w_off + 1.0) + 1e-10)).mean() + (-torch.log(2.0 * w_on / (w_on + 1.0) + 1e-10)).mean()


def priorities(w_batch: torch.Tensor, w_off: torch.Tensor, temperature: float) -> torch.Tensor:
    """w^(1/T) / (mean(w_off^(1/T)) + 1e-10), clamped to [1e-3, 1e3] (Off2OnRL's form)."""
    t = 1.0 / temperature
    return (w_batch.pow(t) / (w_off.pow(t).mean() + 1e-10)).clamp(1e-3, 1e3)


class FIFO:
    """A capacity-bounded first-in-first-out store of (s, a) for the density net."""

    def __init__(self, obs_dim, act_dim, cap, device):
        self.s = torch.zeros(cap, obs_dim, device=device)
        self.a = torch.zeros(cap, act_dim, device=device)
        self.cap, self.ptr, self.size = cap, 0, 0

    def add(self, s, a):
        n = len(s)
        idx = (torch.arange(n, device=self.s.device) + self.ptr) % self.cap
        self.s[idx], self.a[idx] = s, a
        self.ptr, self.size = (self.ptr + n) % self.cap, min(self.size + n, self.cap)

    def sample(self, n):
        idx = torch.randint(0, self.size, (n,), device=self.s.device)
        return self.s[idx], self.a[idx]


class Prioritised:
    """Balanced replay's RL buffer on top of a ReplayBuffer: the dataset rows at priority 1, then
    every online sample, which enters at the running max priority; minibatch indices are drawn
    with replacement in proportion to priority; after an update the drawn rows get new priorities,
    and the running max (preset before going online) never decreases. All of it stays on the
    device (no host read); `finite` says whether every priority written so far was finite."""

    def __init__(self, rb, n_offline: int, max_prio: float):
        dev = rb.obs.device
        self.rb, self.max_prio = rb, torch.tensor(float(max_prio), device=dev)
        self.prio = torch.zeros(rb.capacity, device=dev)
        self.prio[:n_offline] = 1.0
        self.finite = torch.tensor(True, device=dev)

    def add(self, obs, act, rew, next_obs, done) -> int:
        i = self.rb.ptr
        self.rb.add(obs, act, rew, next_obs, done)
        self.prio[i] = self.max_prio  # new online samples enter at the running max priority
        return i

    def draw(self, n: int) -> torch.Tensor:
        return torch.multinomial(self.prio[:self.rb.size], n, replacement=True)

    def set(self, idx, new_p) -> None:
        """Write the drawn rows' finite new priorities and raise the running max; a non-finite one
        leaves its row as it was (multinomial would raise on the next draw) and clears `finite`,
        which the run's non-finite guard reads with the losses."""
        ok = torch.isfinite(new_p)
        self.prio[idx] = torch.where(ok, new_p, self.prio[idx])
        self.max_prio = torch.maximum(self.max_prio, torch.where(ok, new_p, self.max_prio).max())
        self.finite = self.finite & ok.all()


def update(net, opts, batch, off_fifo, on_fifo, args, target_entropy: float) -> dict:
    """One CQL->BR update: SAC on the prioritised minibatch (temperature (11), critic, actor,
    Polyak), then the density-ratio net on `batch_size` offline + `batch_size` online samples,
    then the new priorities of the minibatch's rows (returned as `priorities`)."""
    s, a, r, s2, d = batch
    with torch.no_grad():
        _, logp_t = net.actor.dist(s).sample()
    alpha_loss = -(net.log_alpha * (logp_t + target_entropy)).mean()  # temperature (11)
    opts["temperature"].zero_grad()
    alpha_loss.backward()
    opts["temperature"].step()
    alpha = net.log_alpha.detach().exp()

    with torch.no_grad():  # critic: SAC's target
        a2, logp2 = net.actor.dist(s2).sample()
        y = r + args.gamma * (1 - d) * (net.qf_target(torch.cat([s2, a2], -1)).min(0).values - alpha * logp2)
    q = net.qf(torch.cat([s, a], -1))
    qf_loss = (q - y).pow(2).mean(1).sum()
    opts["critic"].zero_grad()
    qf_loss.backward()
    opts["critic"].step()

    pa, logp = net.actor.dist(s).sample()  # actor: SAC's, Q weights detached
    actor_loss = (alpha * logp - net.qf(torch.cat([s, pa], -1), detach=True).min(0).values).mean()
    opts["actor"].zero_grad()
    actor_loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for t, p in zip(net.qf_target.parameters(), net.qf.parameters()):
            t.lerp_(p, args.tau)

    # density-ratio net on offline + online samples, then the new priorities
    s_off, a_off = off_fifo.sample(args.batch_size)
    s_on, a_on = on_fifo.sample(args.batch_size)
    w_loss = density_loss(net.wnet(s_off, a_off), net.wnet(s_on, a_on))
    opts["density"].zero_grad()
    w_loss.backward()
    opts["density"].step()
    with torch.no_grad():
        new_p = priorities(net.wnet(s, a), net.wnet(s_off, a_off), args.temperature)
    return dict(alpha_loss=alpha_loss.detach(), qf_loss=qf_loss.detach(), q=q.detach(), y=y,
                actor_loss=actor_loss.detach(), alpha=alpha, density_loss=w_loss.detach(), priorities=new_p)


def diagnostics(net, batch, out: dict, online_frac: float, max_prio: float, diag_states, gen) -> dict:
    """At an evaluation, on the last update's minibatch: the TD error's mean and std (both
    critics), alpha, the norm of the action-gradient of min Q at policy actions (w.r.t. the
    pre-tanh action), the minibatch's share of online rows, the running max priority, and the
    drift from the offline policy on dataset states, E ||(mu - mu0) / sigma0||^2 (pre-tanh)."""
    diag = replay.sac_critic_diagnostics(net.actor, lambda s, a: net.qf(torch.cat([s, a], -1), detach=True).min(0).values,
                                    batch[0], out, gen)
    return dict(diag, online_frac=online_frac, max_priority=max_prio,
                drift=replay.policy_drift(net.actor, net.actor0, diag_states))


def main():
    args = cli.cli(Args, description=__doc__)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    blob, partial, meta, env_name, level, ds, info = load_offline(args)
    env = envs.make_env(ds.env_id)
    obs_dim, act_dim = ds.obs_dim, ds.act_dim
    script = f"br_from_{blob['algo']}"
    run = runs.Run.of(args, script, env_name, level, ckpts=("online.pt",), inputs=(args.ckpt,), total_steps=args.total_steps,
                      data=ds.identity(), env_id=ds.env_id)
    if partial:
        run.note(unfinished_offline=dict(step=partial[0], total_steps=partial[1]))
    net, opts = networks(blob, args, obs_dim + act_dim, device, run)
    target_entropy = -float(act_dim)
    rb, pb, off_fifo, on_fifo = buffers(ds, args, obs_dim, act_dim, device)

    ckpt_path = run.dir / "online.pt"
    modules = dict(actor=net.actor, qf=net.qf, qf_target=net.qf_target, wnet=net.wnet, log_temperature=net.log_alpha)
    step0, n_updates = restore(run, ckpt_path, script, modules, opts, ds, rb, pb, on_fifo)
    meta.update(env=env_name, level=level, dataset=ds.source, seed=args.seed,
                script="baselines/balanced_replay.py", offline_ckpt=str(args.ckpt),
                offline_run_dir=str(Path(args.ckpt).resolve().parent))
    offline_evals = blob.get("evals", [])
    diag_states = replay.diagnostic_states(ds, device)

    def save(step):
        run.save(ckpt_path, "online", script, meta, modules, opts, actor_config=net.actor.config, online=rb.rows(len(ds)),
                 priorities=pb.prio[:rb.size].clone().cpu(), max_prio=float(pb.max_prio), step=step, updates=n_updates,
                 offline_evals=offline_evals)

    def do_eval(step):
        run.evaluate(net.actor, ds.env_id, "online", step, (info.ref_min, info.ref_max), (ds.own_ref_min, ds.own_ref_max),
                     args.total_steps, device)

    if step0 == 0:
        do_eval(0)
    episodes = runs.Episodes(env, run, seed=args.seed + step0)
    timer = runs.Timer(device)
    guard = runs.FiniteGuard(args.check_every, ckpt_path, (net.actor, net.qf, net.wnet))
    step_fn = torch.compile(update) if args.compile else update
    for step in run.steps(step0, args.total_steps, save):
        obs = episodes.obs
        action = net.actor.act(episodes.obs_tensor(device), deterministic=False)[0].cpu().numpy()  # the step's one sync
        next_obs, reward, terminated, truncated = episodes.step(action, step)
        i_new = pb.add(obs, action, reward, next_obs, terminated)  # a time-limit truncation is not a terminal
        on_fifo.add(rb.obs[i_new:i_new + 1], rb.act[i_new:i_new + 1])
        with timer:
            idx = pb.draw(args.batch_size)
            batch = rb.at(idx)
            out = step_fn(net, opts, batch, off_fifo, on_fifo, args, target_entropy)
            pb.set(idx, out["priorities"])
            n_updates += 1
        guard.update(n_updates, out, {"balanced-replay priority": pb.finite})
        if n_updates % 1000 == 0 or n_updates <= 10:
            log_losses(run, out, pb, float((idx >= len(ds)).float().mean()), step + 1)
        done = step + 1
        if runs.due(done, args.eval_every, args.total_steps):
            gen = torch.Generator(device=device).manual_seed(args.seed * 1_000_003 + done)  # the diagnostics' own stream
            run.log_diagnostics("online", done, diagnostics(net, batch, out, float((idx >= len(ds)).float().mean()),
                                                            pb.max_prio.item(), diag_states, gen))
            do_eval(done)
        if args.ckpt_every and done % args.ckpt_every == 0 and done < args.total_steps:  # resumable (the last: below)
            save(done)
    guard.check(n_updates)
    save(args.total_steps)
    run.finish(script="baselines/balanced_replay.py", method=method_label(args, blob, partial), env=env_name, level=level,
               env_id=ds.env_id, dataset=meta["dataset"], seed=args.seed, steps=args.total_steps,
               offline_normalized_score=offline_evals[-1]["normalized_score"] if offline_evals else None,
               offline_run_dir=meta["offline_run_dir"], updates_per_s=timer.rate(), checkpoint=str(ckpt_path))


def load_offline(args):
    """The offline checkpoint (an unfinished one only with --allow-partial), its dataset, env and level."""
    if args.no_offline_data:
        raise cli.UserError("balanced replay needs the offline dataset (it balances offline and online samples); "
                            "drop --no-offline-data, or use baselines/sac.py --ckpt for SAC without it")
    blob = checkpoints.load_checkpoint(args.ckpt, phases=("offline",), algos=("cql", "sac_ml"),
                                       instead="CQL->BR needs baselines/cql.py's offline.pt")
    partial = checkpoints.require_finished(blob, args.ckpt, args.allow_partial, "train")
    meta = dict(blob["meta"])
    env_name, level = args.env or meta["env"], args.level or meta["level"]
    ds = datasets.checkpoint_dataset(blob, args.ckpt, args.env, args.level, args.dataset)
    datasets.check_batch(ds, args.batch_size)
    return blob, partial, meta, env_name, level, ds, envs.check_env_level(env_name, level)


def networks(blob, args, in_dim: int, device, run):
    """The offline policy (also kept frozen for the drift), twin Q and its target, the temperature
    (the offline one unless --init-alpha) and a new density-ratio net; their Adam optimisers, keyed by
    role as checkpoints store them, fresh unless --carry-optimizers."""
    actor = Actor.from_state(blob["actor_config"], blob["actor"], device)
    actor0 = Actor.from_state(blob["actor_config"], blob["actor"], device).requires_grad_(False)  # for the drift
    qf = Twin(in_dim).to(device)
    qf.load_state_dict(blob["qf"])
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    qf_target.load_state_dict(blob.get("qf_target", blob["qf"]))
    log_alpha = blob["log_temperature"].clone().to(device)
    if args.init_alpha is not None:  # Off2OnRL's restart of the temperature (theirs: 1)
        log_alpha.fill_(math.log(args.init_alpha))
    else:  # the record says what ran, not the unset flag
        run.ran(init_alpha=log_alpha.exp().item())
    log_alpha.requires_grad_(True)
    wnet = DensityRatio(in_dim).to(device)
    opts = dict(actor=torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=True),
                critic=torch.optim.Adam(qf.parameters(), lr=args.critic_lr, fused=True),
                temperature=torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True),
                density=torch.optim.Adam(wnet.parameters(), lr=args.density_lr, fused=True))
    if not run.resuming:
        checkpoints.say_carried(checkpoints.carry_optimizers(opts, blob.get("optimizers", {})) if args.carry_optimizers
                                else [])
    return SimpleNamespace(actor=actor, actor0=actor0, qf=qf, qf_target=qf_target, log_alpha=log_alpha, wnet=wnet), opts


def buffers(ds, args, obs_dim: int, act_dim: int, device):
    """The prioritised RL buffer (the dataset at priority 1, then every online sample) and the density
    net's two FIFO stores (offline rows, online rows)."""
    rb = replay.ReplayBuffer(obs_dim, act_dim, len(ds) + args.total_steps, device)
    rb.add_dataset(ds)
    pb = Prioritised(rb, len(ds), len(ds) * args.f / ((1.0 - args.f) * args.n_prior))
    off_fifo = FIFO(obs_dim, act_dim, min(args.offline_cap, len(ds)), device)
    off_fifo.add(rb.obs[:min(len(ds), args.offline_cap)], rb.act[:min(len(ds), args.offline_cap)])
    return rb, pb, off_fifo, FIFO(obs_dim, act_dim, args.online_cap, device)


def restore(run, ckpt_path, script, modules, opts, ds, rb, pb, on_fifo):
    """A --resume: the networks and optimisers, then the online rows, their priorities and the running
    max (the dataset is read again). Returns the step and the update count to go on from."""
    st = run.restore(ckpt_path, "online", script, modules, opts, (ds.obs_dim, ds.act_dim, f"dataset {ds.source}"))
    if not st:
        return 0, 0
    rb.add_rows(st["online"])
    on_fifo.add(rb.obs[len(ds):rb.size], rb.act[len(ds):rb.size])
    pb.prio[:rb.size] = st["priorities"].to(pb.prio.device)
    pb.max_prio.fill_(st["max_prio"])
    return st["step"], st["updates"]


def log_losses(run, out: dict, pb, online_frac: float, step: int) -> None:
    run.log_many({"losses/qf_loss": out["qf_loss"].item() / 2, "losses/qf_values": out["q"].mean().item(),
                  "losses/actor_loss": out["actor_loss"].item(), "losses/alpha": out["alpha"].item(),
                  "losses/density_loss": out["density_loss"].item(), "charts/max_priority": pb.max_prio.item(),
                  "charts/online_fraction": online_frac, "charts/SPS": run.sps(step)}, step)


def method_label(args, blob, partial) -> str:
    """The method as the report names it; a changed setting names the run's variant."""
    variants = cli.transfer_variants(args, partial) + cli.changed_flags(
        args, ("actor_lr", "critic_lr", "alpha_lr", "density_lr", "batch_size", "gamma", "tau"))
    return {"cql": "CQL->BR", "sac_ml": "SAC->BR"}[blob["algo"]] + (f" [{', '.join(variants)}]" if variants else "")


if __name__ == "__main__":
    cli.run_main(main)
