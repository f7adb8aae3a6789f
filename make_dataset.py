"""Build D4RL-style datasets from a behaviour agent's policy snapshots (D4RL's procedure).

    python make_dataset.py --env hopper --out data/            # D4RL sizes, all five levels
    python make_dataset.py --env hopper --out data/ --steps-per-level 200000 --levels medium expert

Writes DIR/<env>-<level>.hdf5 in D4RL's HDF5 layout (observations, actions, rewards,
next_observations, terminals, timeouts, infos/qpos, infos/qvel, infos/action_log_probs, metadata/):
  random         uniform random actions
  medium         the snapshot whose evaluation return is closest to a third of the expert's
  medium-replay  every snapshot up to medium, each for the share of training steps it stood for
                 (an approximation of D4RL's replay buffer, which is not kept)
  expert         the best evaluated snapshot
  medium-expert  medium followed by expert (twice the size)
Actions are SAMPLED from the stochastic policy, as D4RL did. The metadata holds the env id, the
provenance, and the reference returns of a random and of the expert policy.
The snapshots come from `python baselines/sac.py --snapshot-dir DIR` (agents/<env> by default).
Existing files are never overwritten unless --overwrite.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import aca_common as C


@dataclass
class Args:
    env: str = "hopper"
    """environment: hopper, halfcheetah or walker2d"""
    out: str = "data"
    """output directory"""
    levels: tuple[str, ...] = C.LEVELS
    """levels to build"""
    steps_per_level: Optional[int] = None
    """transitions per level (medium-expert gets twice); default the D4RL sizes"""
    snapshots: Optional[str] = None
    """snapshot dir with manifest.json (default: the committed agents/<env>)"""
    seed: int = 0
    """rollout seed"""
    ref_episodes: int = 20
    """episodes for the random / expert reference returns"""
    overwrite: bool = False
    """replace existing files"""
    threads: int = 1
    """torch CPU threads"""


def main():
    args = C.cli(Args, description=__doc__)
    C.setup_torch(args.seed, args.threads, "cpu")
    C.check_env_level(args.env, "medium")
    for level in args.levels:
        C.check_env_level(args.env, level)
    snaps = Path(args.snapshots) if args.snapshots else C.AGENTS_DIR / args.env
    if args.snapshots is None:
        C.agent_manifest(args.env)  # says which command builds the agent when none is committed
    elif not (snaps / "manifest.json").is_file():
        raise C.UserError(f"no manifest.json in {snaps}; train with `python baselines/sac.py --snapshot-dir {snaps}`")
    out = Path(args.out)
    targets = {lv: out / f"{args.env}-{lv}.hdf5" for lv in args.levels}
    existing = [str(p) for p in targets.values() if p.exists()]
    if existing and not args.overwrite:
        raise C.UserError(f"{', '.join(existing)} already exist; pass --overwrite or another --out")
    man = C.load_manifest(snaps)
    refs = tuple(man["reference_returns"]) if "reference_returns" in man else \
        C.reference_returns(args.env, snaps, episodes=args.ref_episodes)
    print(f"reference returns: random {refs[0]:.1f}, expert {refs[1]:.1f}", flush=True)
    picks = C.pick_snapshots(man)
    print(f"medium = {picks['medium']['file']} (eval {picks['medium']['eval_return']:.0f}), "
          f"expert = {picks['expert']['file']} (eval {picks['expert']['eval_return']:.0f})", flush=True)
    tmpdir = None
    for level, path in sorted(targets.items(), key=lambda kv: kv[0] == "medium-expert"):
        if level == "medium-expert":  # D4RL's medium-expert: medium followed by expert
            parts = []
            for lv in ("medium", "expert"):
                if lv not in targets:
                    tmpdir = tmpdir or Path(tempfile.mkdtemp(prefix="aca-mx-"))
                    C.build_level(args.env, lv, tmpdir / f"{lv}.hdf5", snaps, args.steps_per_level, args.seed, refs)
                src = targets.get(lv, (tmpdir / f"{lv}.hdf5") if tmpdir else None)
                parts.append(C.read_d4rl_hdf5(src, args.env, lv))
            C.concat_levels(parts, path)
        else:
            C.build_level(args.env, level, path, snapshots=snaps, steps_per_level=args.steps_per_level,
                          seed=args.seed, refs=refs)
        ds = C.read_d4rl_hdf5(path, args.env, level)  # the file as every script reads it
        rets = ds.episode_returns()
        score, own = ds.score(rets.mean()), ds.own_score(rets.mean())
        print(f"{path}: {len(ds)} transitions, {len(rets)} episodes, mean return {rets.mean():.1f}, "
              f"D4RL score {score:.1f}, own-reference score {own:.1f}", flush=True)
    if tmpdir is not None:
        shutil.rmtree(tmpdir)


if __name__ == "__main__":
    C.run_main(main)
