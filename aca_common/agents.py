"""Behaviour agents: the snapshot dirs that agents/train_agent.py writes and
make_dataset.py reads (policy files, manifest.json, the levels.json pins), and the rule that
picks which snapshots make a built-in dataset's medium and expert levels."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import torch

from .cli import UserError
from .envs import D4RL_MEDIUM_RETURNS, evaluate

REPO_ROOT = Path(__file__).resolve().parents[1]


def agents_dir() -> Path:
    """The committed behaviour agents (agents/<env>/), or $ACA_AGENTS_DIR (read at each call)."""
    return Path(os.environ.get("ACA_AGENTS_DIR", REPO_ROOT / "agents"))


def load_manifest(snapshots_dir) -> dict:
    """A snapshot dir's manifest.json, with the level pins of levels.json beside it (if any):
    {"medium": "<file>", "expert": "<file>"} fixes those choices once training is done. A pin may
    name another agent's snapshot of the same env by a path relative to this dir
    ("../halfcheetah-s1/policy_0260000.pt"): that agent's snapshots are then listed under
    "linked" (their files as paths relative to this dir), so a level and, for medium, its
    medium-replay come from the agent that holds the pinned snapshot."""
    d = Path(snapshots_dir)
    man = json.loads((d / "manifest.json").read_text())
    if (d / "levels.json").is_file():
        man["pinned"] = json.loads((d / "levels.json").read_text())
    for lv, f in man.get("pinned", {}).items():
        prefix = Path(f).parent.as_posix()
        if prefix == "." or prefix in man.get("linked", {}):
            continue
        other = d / prefix / "manifest.json"
        if not other.is_file():
            raise UserError(f"levels.json in {d} pins {lv} to {f}, but {d / prefix} holds no manifest.json; "
                            "fix the path (relative to that levels.json) or check out that agent")
        om = json.loads(other.read_text())
        if om.get("env") != man.get("env"):
            raise UserError(f"levels.json in {d} pins {lv} to {f}, an agent of {om.get('env')}, not {man.get('env')}; "
                            "pin a snapshot of the same env")
        man.setdefault("linked", {})[prefix] = dict(
            random_steps=om.get("random_steps", 0),
            snapshots=[dict(s, file=f"{prefix}/{s['file']}") for s in om["snapshots"]])
    return man


def write_manifest(snapshots_dir, manifest: dict) -> None:
    """Write a snapshot dir's manifest.json atomically (a temporary file, then a rename)."""
    d = Path(snapshots_dir)
    tmp = d / ".manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, d / "manifest.json")


class PolicySnapshots:
    """A behaviour agent's snapshot dir (agents/train_agent.py --snapshot-dir), which make_dataset.py
    reads: policy_<step>.pt files (actor_config, actor) and manifest.json, the env, the trainer,
    a uniform-random policy's return, the uniform-random warm-up steps (medium-replay rolls them out
    too), the training command, and each snapshot's evaluated return. A dir that already holds a
    manifest is continued only with `resume`."""

    def __init__(self, directory, resume: bool, env: str, env_id: str, seed: int, episodes: int,
                 random_steps: int = 0):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        mf = self.dir / "manifest.json"
        if mf.is_file() and not resume:
            raise UserError(f"snapshot dir {self.dir} already holds a manifest; use another --snapshot-dir or --resume")
        self.manifest = json.loads(mf.read_text()) if mf.is_file() else dict(
            env=env, env_id=env_id, seed=seed, trainer="agents/train_agent.py", snapshots=[], random_steps=random_steps,
            training_command=" ".join(["python", *sys.argv]),
            random_return=float(evaluate(None, env_id, episodes, 10_000, random_actions=True)[0].mean()))

    def add(self, step: int, actor, row: dict) -> None:
        """Snapshot `actor` at `step` with its evaluation `row` (return_mean, return_std)."""
        name = f"policy_{step:07d}.pt"
        torch.save(dict(actor_config=actor.config, actor={k: v.cpu() for k, v in actor.state_dict().items()}),
                   self.dir / name)
        snaps = [s for s in self.manifest["snapshots"] if s["step"] != step]
        self.manifest["snapshots"] = snaps + [dict(file=name, step=step, eval_return=float(row["return_mean"]),
                                                   eval_return_std=float(row["return_std"]))]
        write_manifest(self.dir, self.manifest)


def agent_manifest(env: str) -> dict:
    """The committed behaviour-agent snapshots of `env` (agents/<env>/manifest.json)."""
    f = agents_dir() / env / "manifest.json"
    if not f.is_file():
        raise UserError(f"no behaviour agent for {env} is committed (agents/{env}/manifest.json); build one with "
                        f"`python agents/train_agent.py --env {env} --total-steps 1000000 --random-steps 5000 "
                        f"--snapshot-dir agents/{env}`")
    return load_manifest(f.parent)


def snapshot_return(snap: dict) -> float:
    """What a level built from this snapshot will contain: its return with SAMPLED actions (as the
    dataset's), measured over >= 20 episodes by `make_dataset.py --measure-snapshots`, where the
    manifest has it; otherwise its deterministic evaluation return."""
    return snap.get("sampled_return", snap["eval_return"])


def pick_snapshots(manifest: dict) -> dict:
    """expert = the snapshot with the best return (`snapshot_return`); medium = among the snapshots
    before it, the one closest to a target return, where an isolated spike counts against a
    snapshot: the score is |return - target| + |return - the mean of its neighbours' returns|. The
    target is the mean return of D4RL's medium file for the manifest's env (D4RL_MEDIUM_RETURNS),
    among the snapshots within +-15% of it; for an env D4RL has no file of, a third of the expert's
    return above the random return, among those at 0.2-0.55 of the expert's (all of them where none
    is in the band). replay = every snapshot up to medium, of the agent that holds medium, and
    replay_random_steps that agent's uniform-random warm-up. levels.json ("pinned") fixes medium
    and/or expert by file, in this agent or in a linked one (`load_manifest`)."""
    snaps = sorted(manifest["snapshots"], key=lambda s: s["step"])
    if not snaps:
        raise UserError("behaviour-agent manifest lists no snapshots")
    linked = manifest.get("linked", {})
    by_file = {s["file"]: s for s in snaps} | {s["file"]: s for a in linked.values() for s in a["snapshots"]}
    pins = manifest.get("pinned", {})
    for lv, f in pins.items():
        if f not in by_file:
            raise UserError(f"levels.json pins {lv} to {f}, which the manifest does not list")
    r_rand = manifest.get("random_return", 0.0)
    ret = [snapshot_return(x) for x in snaps]
    expert = by_file[pins["expert"]] if "expert" in pins else snaps[max(range(len(snaps)), key=ret.__getitem__)]
    r_exp = snapshot_return(expert)
    d4rl = D4RL_MEDIUM_RETURNS.get(manifest.get("env"))
    target = d4rl if d4rl is not None else r_rand + (r_exp - r_rand) / 3.0
    lo, hi = (0.85 * d4rl, 1.15 * d4rl) if d4rl is not None else (0.2 * r_exp, 0.55 * r_exp)

    def score(i: int) -> float:
        nb = [ret[k] for k in (i - 1, i + 1) if 0 <= k < len(snaps)]
        return abs(ret[i] - target) + (abs(ret[i] - sum(nb) / len(nb)) if nb else 0.0)

    before = [i for i, x in enumerate(snaps) if x["step"] < expert["step"]] or [snaps.index(expert)]
    band = [i for i in before if lo <= ret[i] <= hi] or before
    medium = by_file[pins["medium"]] if "medium" in pins else snaps[min(band, key=score)]
    source = linked.get(Path(medium["file"]).parent.as_posix(), dict(snapshots=snaps, random_steps=manifest.get("random_steps", 0)))
    replay = sorted((x for x in source["snapshots"] if x["step"] <= medium["step"]), key=lambda s: s["step"])
    return dict(expert=expert, medium=medium, replay=replay, replay_random_steps=source["random_steps"])
