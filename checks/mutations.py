"""Deliberate single-line mistakes in the update rules and scores, each applied to a copy of the
repository; the test suite must fail on every one. Prints which mutations the tests kill and
which survive (exit status 1 if any survives).

    python checks/mutations.py              # every mutation, the default test selection
    python checks/mutations.py --list       # the mutations, without running anything
    python checks/mutations.py --only k_in_eq31 cql_sum --tests tests/test_update_rules.py

Not part of `python -m pytest`: it runs the tests once per mutation (a few minutes in all).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# name, file, the exact text (must occur once), its replacement, the class of mistake
MUTATIONS = [
    ("k_in_eq31", "aca_online.py", "v2 = v2 + k * clip_beta(pi0_s2.log_prob_u(u2)", "v2 = v2 + clip_beta(pi0_s2.log_prob_u(u2)",
     "dropped term: k in the online target (Eq. 31)"),
    ("k_in_eq30", "aca_online.py", "prior = k * clip_beta(pi0_s.log_prob(a), cb_s)", "prior = clip_beta(pi0_s.log_prob(a), cb_s)",
     "dropped term: k in the online critic (Eq. 30)"),
    ("pi_for_pi0", "aca_online.py", "q_pi = k * clip_beta(pi0_s.log_prob_u(u), cb_s)", "q_pi = k * clip_beta(pi_s.log_prob_u(u), cb_s)",
     "pi in place of pi0 in the actor's prior (Eq. 29)"),
    ("detach_pi0_grad", "aca_online.py", "q_pi = k * clip_beta(pi0_s.log_prob_u(u), cb_s)",
     "q_pi = k * clip_beta(pi0_s.log_prob_u(u.detach()), cb_s)", "detached gradient that should flow through log pi0(a|s)"),
    ("entropy_sign", "aca_online.py", "v2 = reduce(net.rf_target(torch.cat([s2, a2], -1)), args.rho) - alpha * logp2",
     "v2 = reduce(net.rf_target(torch.cat([s2, a2], -1)), args.rho) + alpha * logp2", "flipped sign: entropy in Eq. 31"),
    ("rho_swapped", "aca_online.py", "rho * q.min(0).values + (1 - rho) * q.max(0).values",
     "rho * q.max(0).values + (1 - rho) * q.min(0).values", "wrong reduction over the ensemble (rho)"),
    ("c_beta_max", "aca_online.py", "return torch.minimum(pi0.log_prob_u(mu - beta * sd)", "return torch.maximum(pi0.log_prob_u(mu - beta * sd)",
     "C_beta as a max (Eq. 22)"),
    ("k_schedule_slope", "aca_online.py", "return max(k - k0 / (K * 1000.0), k_min)", "return max(k - k0 / (K * 100.0), k_min)",
     "k schedule slope (A.2.2)"),
    ("k_twice", "aca_online.py", "k = k_schedule(k, k0, K, k_min)", "k = k_schedule(k_schedule(k, k0, K, k_min), k0, K, k_min)",
     "k decayed twice per update"),
    ("beta_x15", "aca_online.py", "beta=row.beta * 1.5 if good", "beta=row.beta * 1.0 if good", "App. F's beta x 1.5 without offline data"),
    ("critic_reduction", "sac_ml.py", "return (q - y).pow(2).mean(1).sum(), q", "return (q - y).pow(2).mean(1).mean(), q",
     "wrong reduction over the ensemble (SAC+ML critic)"),
    ("z_target_logp", "sac_ml.py", "v2 = logp2 + v2", "v2 = v2", "dropped term: log pi(a'|s') in Eq. 14"),
    ("lambda_abs", "sac_ml.py", "lam = omega / q_b.abs().mean().detach()", "lam = omega / q_b.mean().detach()",
     "lambda without the absolute value (authors' Eq. 8)"),
    ("ml_sign", "sac_ml.py", "return lam * (alpha * logp_b - q_b).mean() - ml, ml, lam",
     "return lam * (alpha * logp_b - q_b).mean() + ml, ml, lam", "flipped sign: the ML term (Eq. 7)"),
    ("terminal_ignored", "sac_ml.py", "y = r + gamma * (1.0 - d) * (net.qf_target", "y = r + gamma * (net.qf_target",
     "dropped term: (1 - d) in the critic target"),
    ("cql_sum", "baselines/cql.py", "penalty = (torch.logsumexp(scored, -1) - q_data).mean()",
     "penalty = (torch.logsumexp(scored, -1) - q_data).mean(1).sum()", "CQL penalty summed over the critics"),
    ("lagrange_sign", "baselines/cql.py", "lagrange_loss = -(net.log_lagrange.exp()", "lagrange_loss = (net.log_lagrange.exp()",
     "flipped sign: the Lagrange step"),
    ("sac_polyak", "baselines/sac.py", "t.lerp_(p, args.tau)", "t.lerp_(p, 1 - args.tau)",
     "Polyak step (SAC)"),
    ("awac_adv_sign", "baselines/awac.py", "adv = q_data - v", "adv = v - q_data", "flipped sign: AWAC's advantage"),
    ("br_exponent", "baselines/balanced_replay.py", "t = 1.0 / temperature", "t = temperature", "priority exponent 1/T"),
    ("br_entry", "baselines/balanced_replay.py", "self.prio[i] = self.max_prio", "self.prio[i] = 1.0",
     "new samples not at the max priority"),
    ("r_init_by_q", "aca_online.py", 'r_init = "rf" if args.ablation == "none" else "qf_offline"', 'r_init = "rf"',
     "ablation R init by Q starting from Z instead"),
    ("score_x10", "aca_common/envs.py", "return 100.0 * (ret - ref_min) / (ref_max - ref_min)",
     "return 1000.0 * (ret - ref_min) / (ref_max - ref_min)", "normalised score x 10"),
    ("no_episode_split", "aca_common/datasets.py", "brk[:-1] |= np.any(self.next_observations[:-1] != self.observations[1:], axis=1)",
     "pass", "episodes not split where next_observations differs from the next row"),
    ("tanh_correction_sign", "aca_online.py", "return gauss - (2.0 * (LOG_2 - u - F.softplus(-2.0 * u))).sum(-1)",
     "return gauss + (2.0 * (LOG_2 - u - F.softplus(-2.0 * u))).sum(-1)",
     "flipped sign: the tanh correction (in one script's copy of the policy)"),
]

# the test that each mutation's text occurs once fails on every mutated copy: it must not count as a kill
SELF_CHECK = "tests/test_update_rules.py::test_every_mutation_of_the_mutation_check_applies_exactly_once"
DEFAULT_TESTS = ["tests/test_update_rules.py", "tests/test_interfaces.py", "tests/test_facts.py"]  # --tests tests: all


def copy_repo(dst: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split("\n")
    for f in filter(None, files):
        if f.startswith("results/") or not (ROOT / f).is_file():
            continue
        (dst / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dst / f)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="run these mutations only (names from --list)")
    ap.add_argument("--tests", nargs="*", default=DEFAULT_TESTS, help="test files or node ids to run")
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    a = ap.parse_args()
    muts = [m for m in MUTATIONS if not a.only or m[0] in a.only]
    if a.list or not muts:
        for name, f, _, _, what in MUTATIONS:
            print(f"{name:22s} {f:30s} {what}")
        sys.exit(0 if a.list else 2)
    survived = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "repo"
        copy_repo(base)
        env = dict(os.environ, ACA_DATA_DIR=str(Path(tmp) / "data"), PYTHONDONTWRITEBYTECODE="1")
        for name, f, old, new, what in muts:
            path = base / f
            text = path.read_text()
            if text.count(old) != 1:
                print(f"{name}: the text to mutate occurs {text.count(old)} times in {f}; fix the list", flush=True)
                survived.append(name)
                continue
            path.write_text(text.replace(old, new))
            t0 = time.time()
            p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *a.tests,
                                "--deselect", SELF_CHECK],
                               cwd=base, env=env, capture_output=True, text=True)
            path.write_text(text)
            killed = p.returncode != 0
            first = next((ln for ln in p.stdout.splitlines() if ln.startswith("FAILED") or ln.startswith("ERROR")), "")
            print(f"{'killed  ' if killed else 'SURVIVED'} {name:22s} {time.time() - t0:5.0f} s  {what}"
                  + (f"  [{first.split(' - ')[0]}]" if first else ""), flush=True)
            if not killed:
                survived.append(name)
    print(f"{len(muts) - len(survived)} of {len(muts)} mutations killed" + (f"; survived: {', '.join(survived)}" if survived else ""))
    sys.exit(1 if survived else 0)


if __name__ == "__main__":
    main()
