"""A behaviour agent continues on another machine from what is committed beside its snapshots
(agent_state.pt: networks, optimisers, temperature, RNG, step; no replay buffer)."""

import json

import h5py
import torch

from conftest import assert_user_error, run_script
from aca_common import checkpoints, datasets


def first_300_steps(tmp_path, seed, every):
    """A hopper agent's first 300 steps, snapshots and checkpoints every `every`; its command (for
    the continuation), its snapshot dir and the committed state it leaves there."""
    snaps = tmp_path / "agents" / "hopper"
    first = ("agents/train_agent.py", "--env", "hopper", "--seed", seed, "--random-steps", 0, "--eval-every", every, "--eval-episodes", 1,
             "--snapshot-every", every, "--ckpt-every", every, "--snapshot-dir", snaps)
    p = run_script(*first, "--total-steps", 300, "--run-dir", tmp_path / "run-a")
    assert p.returncode == 0, p.stderr[-2000:]
    return first, snaps, checkpoints.load_checkpoint(snaps / "agent_state.pt", phases=("online",))


def test_an_agent_continues_from_its_committed_state_without_its_buffer(tmp_path):
    first, snaps, state = first_300_steps(tmp_path, 3, 20)
    assert state["step"] == 300 and "buffer" not in state and "qf" in state and "optimizers" in state
    assert "buffer" in checkpoints.load_checkpoint(tmp_path / "run-a" / "online.pt")  # the run's own keeps it
    # another machine: a new run dir, the committed snapshot dir
    p = run_script(*first, "--total-steps", 600, "--run-dir", tmp_path / "run-b", "--continue-from",
                   snaps / "agent_state.pt")
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"continued {snaps / 'agent_state.pt'} at step 300" in p.stdout
    steps = [s["step"] for s in json.loads((snaps / "manifest.json").read_text())["snapshots"]]
    assert steps == list(range(0, 601, 20)), steps
    evals = (tmp_path / "run-b" / "evals.csv").read_text().splitlines()
    assert evals[1].split(",")[1] == "0" and evals[-1].split(",")[1] == "600"  # the agent's whole history
    after = checkpoints.load_checkpoint(snaps / "agent_state.pt")
    assert after["step"] == 600
    assert any(not torch.equal(after["actor"][k], v) for k, v in state["actor"].items())  # it trained on


def test_learning_starts_holds_updates_until_the_buffer_refills(tmp_path):
    """A continued agent with --learning-starts N acts with its policy but does not update until its
    empty buffer holds N transitions: 350 new steps (more than a batch) under N = 400 leave every network
    as it was."""
    first, snaps, state = first_300_steps(tmp_path, 4, 50)
    p = run_script(*first, "--total-steps", 650, "--run-dir", tmp_path / "run-b", "--learning-starts", 400,
                   "--continue-from", snaps / "agent_state.pt")
    assert p.returncode == 0, p.stderr[-2000:]
    after = checkpoints.load_checkpoint(snaps / "agent_state.pt")
    assert after["step"] == 650 and after["updates"] == state["updates"]
    for part in ("actor", "qf"):
        assert all(torch.equal(after[part][k], v) for k, v in state[part].items()), part


def test_sac_baseline_has_no_behaviour_agent_flag():
    """baselines/sac.py is SAC from scratch, SAC->SAC and CQL->SAC; agents/train_agent.py trains behaviour agents."""
    p = run_script("baselines/sac.py", "--help")
    assert p.returncode == 0
    for flag in ("--snapshot-dir", "--snapshot-every", "--continue-from", "--prefill", "--random-steps", "--learning-starts"):
        assert flag not in p.stdout, flag


def test_a_continued_agent_refills_its_buffer_from_its_own_snapshots(tmp_path):
    """make_dataset.py --replay-until T rolls each snapshot out for the steps it stood for (snapshot
    i for [s_i, s_i+1), the last up to T): one transition per training step; agents/train_agent.py --prefill puts
    them into the continued agent's buffer before its own steps."""
    first, snaps, state = first_300_steps(tmp_path, 5, 50)
    p = run_script("make_dataset.py", "--env", "hopper", "--snapshots", snaps, "--replay-until", 300,
                   "--out", tmp_path / "data")
    assert p.returncode == 0, p.stderr[-2000:]
    path = tmp_path / "data" / "hopper-replay-300.hdf5"
    ds = datasets.read_d4rl_hdf5(path, "hopper", "medium-replay")
    assert len(ds) == 300
    with h5py.File(path, "r") as f:
        prov = json.loads(f["metadata"].attrs["provenance"])
    assert prov["snapshots"] == [f"policy_{s:07d}.pt" for s in range(0, 300, 50)] and prov["steps"] == [50] * 6
    assert prov["replay_until"] == 300 and sum(prov["rows"]) == 300
    p = run_script(*first, "--total-steps", 400, "--run-dir", tmp_path / "run-b", "--continue-from",
                   snaps / "agent_state.pt", "--prefill", path)
    assert p.returncode == 0, p.stderr[-2000:]
    buf = checkpoints.load_checkpoint(tmp_path / "run-b" / "online.pt")["buffer"]
    assert buf["size"] == 300 + 100
    assert torch.equal(buf["obs"][:300], torch.as_tensor(ds.observations))  # the refill first, then its own steps
    p = run_script(*first, "--total-steps", 400, "--run-dir", tmp_path / "run-c", "--prefill", path)
    assert_user_error(p, "--continue-from")
