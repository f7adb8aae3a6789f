"""Phase 2 of ACA: actor-critic alignment (Algorithm 2), with the diagnostics to trust it.

Throws the offline critic away and rebuilds it from the offline policy pi0:
    Q_i(s,a) = log pi0(a|s) + R_i(s,a),  R_i initialised from Z_i exactly     (Eqs. 12, 16)

R_i has Z_i's hidden layers; its first layer's state columns copy Z_i's and its action columns are
zero, so R_i(s,a) == Z_i(s) for every (s,a) (checked). pi0 = frozen copy of the policy; alpha = 1.

Accepts any offline checkpoint with a squashed-Gaussian policy: sac_ml.py's (which carries Z) or
baselines/cql.py's (Z is then fitted here with pi0 frozen, using max(log pi0, 0) in place of
log pi0 in Eqs. 13-14: section 6.3).

Writes, into the offline run's directory (or --run-dir):
  aligned.pt         the online phase's starting point (python aca_online.py --ckpt .../aligned.pt)
  align_report.json  max_abs_R_minus_Z; bellman_residual_t0 (the t=0 online critic's mean square
                     TD error on dataset transitions) and its TD error's mean and std
                     (td_error_t0_mean/std); C_beta_abs_median beside Z_abs_median (Appendix G/H: choose beta
                     offline: |C_beta| comparable to or slightly above |Z|) and a suggested beta
  align_figure1.png  Figure 1's layout: offline Q vs aligned Q as one action dim is swept over
                     [-1, 1], for an in-distribution state (top) and an out-of-distribution one
                     (bottom: a state from the 98-100th percentile of the L1 norm, Appendix D)
"""

from __future__ import annotations

import copy
import math
import shlex
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from aca_common import checkpoints, cli, datasets, envs, plots, replay, runs

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

@dataclass
class Args(cli.RunFlags):
    """This script's flags. --help lists the method's (below) apart from the run flags: cli.RunFlags's
    (--resume, --overwrite, --device, --threads, --track, ...) and those named in cli.RUN_FLAG_NAMES."""

    # the input
    ckpt: str
    """offline checkpoint (offline.pt of sac_ml.py or baselines/cql.py)"""
    # the paper's hyper-parameters
    z_target: Literal["paper", "code", "consistent"] = "paper"
    """Z target when fitting here: paper (Eq. 14), code (also subtracts alpha log pi0(a'|s')), consistent (r + g(1-d) min Z(s'), Eq. 31 at t=0)"""
    z_steps: int = 100_000
    """steps to fit Z from scratch when the checkpoint has none (CQL, section 6.3)"""
    refine_steps: int = 0
    """extra standalone steps of Eq. 13 on a checkpoint that has Z (A.1: 0 by default)"""
    z_lr: float = 3e-4
    """Z learning rate when fitting here"""
    batch_size: int = 256
    """minibatch size when fitting Z"""
    gamma: float = 0.99
    """discount"""
    beta: Optional[float] = None
    """beta for the diagnostics (unset: the level's beta of Table 8)"""
    carry_optimizers: bool = False
    """carry the offline Adam states (actor, critic, temperature) into the online phase, as the authors' code did (off: fresh states)"""
    # the data and the protocol
    env: Optional[str] = None
    """override the checkpoint's env"""
    level: Optional[str] = None
    """override the checkpoint's dataset level"""
    dataset: Optional[str] = None
    """override the checkpoint's dataset (a .hdf5 path, d4rl:..., minari:..., builtin:...)"""
    seed: int = 1
    """random seed"""
    diag_samples: int = 10_000
    """dataset transitions used for the report's statistics"""
    ood_dataset: Optional[str] = None
    """dataset whose high-norm states are the out-of-distribution ones (unset: this dataset)"""
    # run flags (--help lists them under run options)
    figure: bool = True
    """write align_figure1.png"""
    ckpt_every: int = 10_000
    """Z-fitting steps between resumable checkpoints (align_zfit.pt; removed when aligned.pt is written)"""
    check_every: int = 1000
    """Z-fitting steps between non-finite checks"""
    run_dir: Optional[str] = None
    """where aligned.pt goes (unset: the offline checkpoint's directory); --resume continues an interrupted Z fit there"""
    allow_partial: bool = False
    """align an offline checkpoint whose run stopped before its --total-steps"""


# beta of CLIP_beta per dataset level: Table 8's beta column (aca_online.py holds the whole table;
# a test checks that the two agree). Here it sets the diagnostics' clip and Figure 1's.
TABLE_8_BETA = {"random": 7.0, "medium": 7.0, "medium-replay": 7.0, "medium-expert": 15.0, "expert": 15.0}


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

    def sample(self, noise: Optional[torch.Tensor] = None, with_u: bool = False):
        """Reparameterised a = tanh(mu + sigma eps) and log pi(a|s) from the raw u (`with_u`: u too)."""
        u = self.mu + self.log_std.exp() * (torch.randn_like(self.mu) if noise is None else noise)
        a, logp = torch.tanh(u), squashed_log_prob(self.mu, self.log_std, u)
        return (a, logp, u) if with_u else (a, logp)

    def log_prob_u(self, u: torch.Tensor) -> torch.Tensor:
        """log pi(tanh(u)|s) from the pre-tanh u (exact and differentiable in u)."""
        return squashed_log_prob(self.mu, self.log_std, u)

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


def r_from_z(zf: Twin, act_dim: int) -> Twin:
    """Algorithm 2: R_i(s,a) := Z_i(s). Same hidden layers; the first layer's state rows copy Z's,
    its action rows are zero (inputs are cat([s, a]))."""
    obs_dim = zf.w[0].shape[1]
    rf = Twin(obs_dim + act_dim, zf.hidden, zf.n)
    with torch.no_grad():
        rf.w[0].zero_()
        rf.w[0][:, :obs_dim].copy_(zf.w[0])
        for i in range(3):
            rf.b[i].copy_(zf.b[i])
            if i > 0:
                rf.w[i].copy_(zf.w[i])
    return rf.to(zf.w[0].device)


def c_beta(pi0, beta: float) -> torch.Tensor:
    """Eq. 22: C_beta(s) = min over +/- of log pi0(tanh(mu0 +/- beta sigma0)|s), from the raw
    pre-tanh vectors mu0 +/- beta sigma0 (no grad); pi0 = actor0.dist(s)."""
    with torch.no_grad():
        mu, sd = pi0.mu, pi0.log_std.exp()
        return torch.minimum(pi0.log_prob_u(mu - beta * sd), pi0.log_prob_u(mu + beta * sd))


def clip_beta(logp0: torch.Tensor, cb: torch.Tensor) -> torch.Tensor:
    """Eq. 21: CLIP_beta(x) = softplus(x - C_beta(s)) + C_beta(s)."""
    return F.softplus(logp0 - cb) + cb


def main():
    args = cli.cli(Args, description=__doc__)
    device = cli.setup_torch(args.seed, args.threads, args.device)
    blob, ds = load_offline(args)
    datasets.check_batch(ds, args.batch_size)
    meta = dict(blob["meta"])
    env, level = args.env or meta["env"], args.level or meta["level"]
    obs_dim, act_dim = ds.obs_dim, ds.act_dim
    out_dir = Path(args.run_dir) if args.run_dir else Path(args.ckpt).resolve().parent
    if out_dir.resolve() != Path(args.ckpt).resolve().parent:  # a directory of its own, or its offline run's
        foreign = [f for f in ("run.json", "offline.pt", "online.pt", "summary.json", "evals.csv") if (out_dir / f).exists()]
        if foreign:
            raise cli.UserError(f"--run-dir {out_dir} holds another run ({', '.join(foreign)}); align.py writes beside "
                              "its own offline.pt or into a directory of its own: choose another --run-dir")
    if (out_dir / "aligned.pt").exists() and not args.overwrite:  # --resume continues a Z fit, never replaces
        raise cli.UserError(f"{out_dir / 'aligned.pt'} already exists; pass --overwrite to align again, or --run-dir "
                          "elsewhere")
    own = ("aligned.pt", "align_report.json", "align_figure1.png", "align_zfit.pt")
    run = runs.Run(out_dir, args, "align", resume=args.resume, overwrite=args.overwrite, track=args.track,
                ckpts=("align_zfit.pt",), inputs=(args.ckpt,), data=ds.identity(), record="align.json",
                markers=("aligned.pt", "align_zfit.pt"), own=own, beside_input=True, tb_dir="align")
    actor0 = Actor.from_state(blob["actor_config"], blob["actor"], device).requires_grad_(False)  # theta_0
    alpha_off = float(blob["log_temperature"].exp().item()) if "log_temperature" in blob else 1.0
    data = tuple(torch.as_tensor(x, device=device) for x in (
        ds.observations, ds.actions, ds.rewards, ds.next_observations, ds.terminals.astype(np.float32)))
    t0 = time.time()
    zf, steps = fit_z(run, args, blob, data, actor0, alpha_off, device)  # Z from the offline run (Eqs. 13-15)

    # ---- Algorithm 2, line by line -----------------------------------------------------------
    rf = r_from_z(zf, act_dim)  # R_i(s, a) <- Z_i(s): exactly, for every action (Eq. 16)
    pi, pi0 = blob["actor"], blob["actor"]  # theta_0 <- theta: pi0 is the offline policy, frozen; pi starts at it
    rf_target = copy.deepcopy(rf)  # Rbar_i <- R_i: the target copy
    log_alpha = torch.zeros(1)  # alpha <- 1
    aligned = dict(actor_config=blob["actor_config"], actor=pi, actor0=pi0, rf=rf.state_dict(),
                   rf_target=rf_target.state_dict(), zf=zf.state_dict(), log_temperature=log_alpha)
    # kept: pi, pi0, R, Rbar and Z. Deleted: the offline Q and its target (kept aside as qf_offline only for
    # the ablations and Figure 1), the offline temperature, and the offline Adam states (but --carry-optimizers)
    # ------------------------------------------------------------------------------------------

    max_diff, g = check_r_is_z(zf, rf, data[0], act_dim, obs_dim, args.seed, device)
    report = t0_report(args, blob, ds, level, data, actor0, zf, rf, steps, max_diff, g, alpha_off, device)
    report["seconds"] = time.time() - t0
    (out_dir / "align_report.json").write_text(json.dumps(report, indent=2))
    if args.figure:
        ood_ds = datasets.resolve_dataset(env, level, args.ood_dataset, quiet=True) if args.ood_dataset else ds
        figure1(out_dir / "align_figure1.png", blob, actor0, rf, ds, ood_ds, report["beta"], device, args.seed)
    out = out_dir / "aligned.pt"
    write_aligned(out, args, blob, meta, env, level, ds, aligned, report)
    (out_dir / "align_zfit.pt").unlink(missing_ok=True)
    run.close()
    print(f"aligned: max|R-Z| = {max_diff:.2e}, Bellman residual at t=0 = {report['bellman_residual_t0']:.4g} "
          f"(unclipped {report['bellman_residual_t0_unclipped']:.4g}), median |C_beta| = "
          f"{report['C_beta_abs_median']:.3g} vs median |Z| = {report['Z_abs_median']:.3g} (beta {report['beta']}; "
          f"suggested {report['beta_suggested']})", flush=True)
    print(f"wrote {out} and {out_dir / 'align_report.json'}; next: python aca_online.py --ckpt {shlex.quote(str(out))}", flush=True)


def load_offline(args):
    """The offline checkpoint and its dataset; an unfinished offline run only with --allow-partial."""
    blob = checkpoints.load_checkpoint(args.ckpt, phases=("offline",), algos=("sac_ml", "cql"),
                             instead="align.py takes an offline.pt from sac_ml.py or baselines/cql.py")
    checkpoints.require_finished(blob, args.ckpt, args.allow_partial, "align")
    return blob, datasets.checkpoint_dataset(blob, args.ckpt, args.env, args.level, args.dataset)


def fit_z(run, args, blob, data, actor0, alpha_off, device):
    """Z from the checkpoint, or fitted here with pi0 frozen (Eqs. 13-15): --z-steps from scratch
    (a CQL checkpoint has no Z), --refine-steps on top of the offline Z. Resumable: align_zfit.pt
    every --ckpt-every steps and on SIGINT / SIGTERM / SIGUSR2. Returns Z and the steps fitted."""
    obs_t, act_t, rew_t, nxt_t, done_t = data
    from_scratch = "zf" not in blob
    zf = Twin(obs_t.shape[1]).to(device)
    if not from_scratch:
        zf.load_state_dict(blob["zf"])
    steps = args.z_steps if from_scratch else args.refine_steps
    # section 6.3: a CQL policy's log-density is clipped at 0 from below when Z is fitted here, in
    # both places where log pi0 stands for the critic Q = log pi0 + Z (Eq. 13 at (s,a), Eq. 14 at (s',a'))
    lp = (lambda x: x.clamp_min(0.0)) if from_scratch else (lambda x: x)
    zfit_path = run.dir / "align_zfit.pt"
    if steps == 0:
        return zf, steps
    opt = torch.optim.Adam(zf.parameters(), lr=args.z_lr)
    gen = torch.Generator(device=device).manual_seed(args.seed)
    start = 0
    if run.resuming:
        st = checkpoints.load_checkpoint(zfit_path, phases=("zfit",))
        zf.load_state_dict(st["zf"])
        opt.load_state_dict(st["optimizer"])
        gen.set_state(st["rng"])
        start = st["step"]
        run.write_record()
        print(f"resumed the Z fit at step {start}", flush=True)

    def save(step):
        checkpoints.save_checkpoint(zfit_path, "zfit", "align", blob["meta"], actor_config=blob["actor_config"],
                          actor=blob["actor"], zf=zf.state_dict(), optimizer=opt.state_dict(), rng=gen.get_state(),
                          step=step)

    guard = runs.FiniteGuard(args.check_every, zfit_path, (zf,))
    act_dim = act_t.shape[1]
    for it in run.steps(start, steps, save, desc="fit Z"):
        idx = torch.randint(0, len(obs_t), (args.batch_size,), device=device, generator=gen)
        s, a, r, s2, d = obs_t[idx], act_t[idx], rew_t[idx], nxt_t[idx], done_t[idx]
        with torch.no_grad():
            a2, logp2 = actor0.dist(s2).sample(noise=torch.randn(s2.shape[0], act_dim, device=device, generator=gen))
            v2 = zf(s2).min(0).values
            if args.z_target != "consistent":  # consistent: the t=0 online target of Eq. 31
                v2 = lp(logp2) + v2
            if args.z_target == "code":  # SAC's entropy bonus (Eq. 10), not a term of Q: never clipped
                v2 = v2 - alpha_off * logp2
            y = r + args.gamma * (1.0 - d) * v2
            logp0 = lp(actor0.dist(s).log_prob(a))
        loss = (logp0 + zf(s) - y).pow(2).mean(1).sum()  # Eq. 13, semi-gradient
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        done = it + 1
        guard.update(done, dict(z_loss=loss))
        if done % 1000 == 0:
            run.log("align/z_loss", loss.item() / 2, done)
            run.bar.set_postfix(z_loss=f"{loss.item() / 2:.3g}")
        if args.ckpt_every and done % args.ckpt_every == 0 and done < steps:  # resumable (the last: aligned.pt)
            save(done)
    guard.check(steps)
    return zf, steps


def check_r_is_z(zf, rf, obs_t, act_dim: int, obs_dim: int, seed: int, device):
    """R(s,a) == Z(s) (Eq. 16) on dataset states and random states with random actions. Returns
    max |R - Z| over the check, and the generator the report goes on with."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    m = min(4096, len(obs_t))
    s_test = torch.cat([obs_t[:m], torch.randn(m, obs_dim, generator=g).to(device) * obs_t.std(0) * 3 + obs_t.mean(0)])
    a_test = (torch.rand(2 * m, act_dim, generator=g) * 2 - 1).to(device)
    with torch.no_grad():
        z_test = zf(s_test)
        max_diff = (rf(torch.cat([s_test, a_test], -1)) - z_test).abs().max().item()
    # exact up to float rounding (a matmul over obs+act columns may sum in another order)
    if not max_diff <= 1e-5 * (1.0 + z_test.abs().max().item()):
        raise RuntimeError(f"alignment failed: max |R - Z| = {max_diff}")
    return max_diff, g


def t0_report(args, blob, ds, level, data, actor0, zf, rf, steps, max_diff, g, alpha_off, device) -> dict:
    """align_report.json: the t=0 online TD error on dataset transitions (mean square, mean, std;
    clipped and not), |C_beta| beside |Z| (Appendix G/H: the offline choice of beta) with a
    suggested beta, and what the alignment started from."""
    if args.beta is None and level not in TABLE_8_BETA:
        raise cli.UserError(f"the level of {ds.source} is unknown (neither its name nor its metadata says); pass "
                          f"--level {{{','.join(envs.LEVELS)}}} or --beta")
    beta = args.beta if args.beta is not None else TABLE_8_BETA[level]
    obs_t, act_t, rew_t, nxt_t, done_t = data
    n = min(args.diag_samples, len(ds))
    idx = torch.randperm(len(ds), generator=g)[:n].to(device)
    s, a, r, s2, d = obs_t[idx], act_t[idx], rew_t[idx], nxt_t[idx], done_t[idx]
    with torch.no_grad():
        pi0_s = actor0.dist(s)
        cb_s, logp_a = c_beta(pi0_s, beta), pi0_s.log_prob(a)
        z_s = zf(s).min(0).values
        noise = torch.randn(n, ds.act_dim, device=device)  # the same a' ~ pi0(s') for both
        td0, y_clip = t0_td_error(actor0, rf, rf, (s, a, r, s2, d), beta, args.gamma, noise)  # Rbar = R at t=0
        td_raw, _ = t0_td_error(actor0, rf, rf, (s, a, r, s2, d), None, args.gamma, noise)  # Eqs. 17-18
        res_clip, res_raw = td0.pow(2).mean().item(), td_raw.pow(2).mean().item()
        y_var = y_clip.var().item()
        grid = [1.0, 2.0, 3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0]
        z_med = z_s.abs().median().item()
        cmeds = {b: c_beta(pi0_s, b).abs().median().item() for b in grid}
        suggested = next((b for b in grid if cmeds[b] >= z_med), grid[-1])
    return dict(
        checkpoint=str(Path(args.ckpt)), offline_algo=blob["algo"], dataset=ds.source, level=level,
        z_source="fitted here (section 6.3, log pi0 clipped at 0)" if "zf" not in blob else "offline checkpoint",
        z_fit_steps=steps, max_abs_R_minus_Z=max_diff, beta=beta,
        bellman_residual_t0=res_clip, bellman_residual_t0_unclipped=res_raw,
        td_error_t0_mean=td0.mean().item(), td_error_t0_std=td0.std().item(),
        z_target=args.z_target if steps > 0 else (blob["meta"].get("args") or {}).get("z_target"),
        bellman_residual_t0_relative=res_clip / max(y_var, 1e-12),
        C_beta_abs_median=cb_s.abs().median().item(),
        C_beta_abs_quartiles=[torch.quantile(cb_s.abs(), q).item() for q in (0.25, 0.75)],
        Z_abs_median=z_med, Z_abs_quartiles=[torch.quantile(z_s.abs(), q).item() for q in (0.25, 0.75)],
        log_pi0_data_median=logp_a.median().item(),
        C_beta_abs_median_by_beta=cmeds, beta_suggested=suggested,
        offline_alpha=alpha_off, diag_samples=n,
    )


def write_aligned(out, args, blob, meta, env, level, ds, aligned: dict, report) -> None:
    """aligned.pt: Algorithm 2's networks (`aligned`), the offline Adam states only with
    --carry-optimizers, the offline evaluations, the drift diagnostic's states, the report, and the
    offline Q for the ablations."""
    optimizers = {}
    if args.carry_optimizers:  # the authors' code: every offline Adam state carried, by role
        optimizers = {k: v for k, v in blob.get("optimizers", {}).items() if k in checkpoints.OPTIMIZER_ROLES}
        print(f"carrying the offline Adam states of: {', '.join(optimizers) or 'none (the checkpoint has none)'}",
              flush=True)
    payload = dict(aligned, optimizers=optimizers, offline_evals=blob.get("evals", []),
                   diag_states=replay.diagnostic_states(ds, "cpu"), report=report)
    if "qf" in blob:  # kept aside for the ablations (R init by Q, BC only) and Figure 1
        payload.update(qf_offline=blob["qf"], qf_offline_target=blob.get("qf_target", blob["qf"]))
    meta.update(env=env, level=level, dataset=ds.source, offline_ckpt=str(args.ckpt),
                offline_sha256=runs.file_sha256(args.ckpt),  # which offline.pt this was made from, by content
                offline_algo=blob["algo"], offline_run_dir=str(Path(args.ckpt).resolve().parent))
    checkpoints.save_checkpoint(out, "aligned", "align", meta, **payload)


def t0_td_error(actor0, rf, rf_target, batch, beta: Optional[float], gamma: float, noise=None):
    """The online critic's TD error at its first update (t = 0: k = 1, alpha = 1, pi = pi0), per
    critic, (2, B), and its target y: Q = CLIP_beta(log pi0(a|s)) + R_i(s,a) (Eq. 28) against
    y = r + gamma (1-d) (min Rbar(s',a') - log pi0(a'|s') + CLIP_beta(log pi0(a'|s'))), a' ~ pi0(s')
    (Eqs. 30-31), in aca_online.update's order of operations, log pi0(a'|s') from the pre-tanh u'
    exactly as there. `beta` None: unclipped (Eqs. 17-18). A constant bias (the mean) and noise
    (the std) are different problems."""
    s, a, r, s2, d = batch
    pi0_s, pi0_s2 = actor0.dist(s), actor0.dist(s2)
    clip = (lambda x, pi: clip_beta(x, c_beta(pi, beta))) if beta is not None else (lambda x, pi: x)
    a2, logp2, u2 = pi0_s2.sample(noise, with_u=True)
    v2 = rf_target(torch.cat([s2, a2], -1)).min(0).values - logp2 + clip(pi0_s2.log_prob_u(u2), pi0_s2)
    y = r + gamma * (1.0 - d) * v2
    q = rf(torch.cat([s, a], -1)) + clip(pi0_s.log_prob(a), pi0_s)
    return q - y, y


def figure1(path, blob, actor0, rf, ds, ood_ds, beta, device, seed):
    """Figure 1's curves: per action dim, sweep it over [-1, 1] with the others at the dataset
    action, at one dataset state and one out-of-distribution state (top 2% L1 norm): the offline
    Q (min of the twin) and the aligned Q = CLIP_beta(log pi0) + min R (Eqs. 21, 28 at k = 1)."""
    rng = np.random.default_rng(seed)
    i_in = int(rng.integers(len(ds)))
    norms = np.abs(ood_ds.observations).sum(1)
    i_ood = int(rng.choice(np.flatnonzero(norms >= np.quantile(norms, 0.98))))
    qf_off = None
    if "qf" in blob:
        qf_off = Twin(ds.obs_dim + ds.act_dim).to(device)
        qf_off.load_state_dict(blob["qf"])
    sweep = torch.linspace(-0.99, 0.99, 101, device=device)  # [-1, 1] less the tanh poles
    rows = []
    for name, s_np, a_np in (("in-distribution", ds.observations[i_in], ds.actions[i_in]),
                             ("out-of-distribution", ood_ds.observations[i_ood], ood_ds.actions[i_ood])):
        s = torch.as_tensor(s_np, device=device).expand(len(sweep), -1)
        curves = []
        for j in range(ds.act_dim):
            a = torch.as_tensor(a_np, device=device).repeat(len(sweep), 1)
            a[:, j] = sweep
            with torch.no_grad():
                pi0 = actor0.dist(s)
                q_al = clip_beta(pi0.log_prob(a), c_beta(pi0, beta)) + rf(torch.cat([s, a], -1)).min(0).values
                q_of = qf_off(torch.cat([s, a], -1)).min(0).values.cpu().numpy() if qf_off is not None else None
            curves.append((q_of, q_al.cpu().numpy(), float(a_np[j])))
        rows.append((name, curves))
    plots.plot_q_vs_action(path, sweep.cpu().numpy(), rows)


if __name__ == "__main__":
    cli.run_main(main)
