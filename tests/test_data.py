"""Reading D4RL / Minari / built-in data, validation, and one-line errors."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import assert_user_error, run_script, sac_ml, write_d4rl
from aca_common.agents import load_manifest, pick_snapshots
from aca_common.checkpoints import load_checkpoint
from aca_common.cli import UserError
from aca_common.datasets import level_from_name, read_d4rl_hdf5, resolve_dataset, trained_data
from aca_common.envs import LEVELS, evaluate, gym_module, normalized_score

import aca_online


def test_d4rl_float32_roundtrip(tmp_path):
    p = write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    ds = read_d4rl_hdf5(p, "hopper", "medium")
    assert len(ds) == 600 and ds.observations.dtype == np.float32
    assert ds.env_id == "Hopper-v4"
    # timeouts are not terminals, and episodes split at both
    assert ds.terminals.sum() == 1 and ds.timeouts.sum() == 6
    bounds = ds.episode_bounds()
    assert bounds[0] == (0, 51) and bounds[-1][1] == 600 and len(bounds) == 7


def test_a_file_datasets_source_names_the_same_file(tmp_path):
    """A checkpoint records a file dataset as its `source` (file:<path>); read back, it is that file."""
    p = write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    a = resolve_dataset("hopper", None, str(p), quiet=True)
    b = resolve_dataset("hopper", None, a.source, quiet=True)
    assert a.source == f"file:{p}" and b.source == a.source and b.level == a.level == "medium"
    assert np.array_equal(a.observations, b.observations) and np.array_equal(a.rewards, b.rewards)


def test_d4rl_float64_medium_replay(tmp_path):
    p = write_d4rl(tmp_path / "hopper_medium_replay-v2.hdf5", dtype=np.float64)
    ds = read_d4rl_hdf5(p, "hopper", "medium-replay")
    assert ds.observations.dtype == np.float32 and ds.rewards.dtype == np.float32
    with h5py.File(p) as f:
        np.testing.assert_allclose(ds.rewards, f["rewards"][()].astype(np.float32))


def test_d4rl_without_next_observations_uses_next_row(tmp_path):
    p = write_d4rl(tmp_path / "hopper_medium-v2.hdf5", drop=("next_observations",))
    with h5py.File(p) as f:
        obs, tout = f["observations"][()], f["timeouts"][()]
    ds = read_d4rl_hdf5(p, "hopper", "medium")
    assert len(ds) == 600 - tout.sum()  # timeout rows dropped (d4rl.qlearning_dataset), last row too
    np.testing.assert_array_equal(ds.next_observations[0], obs[1])


def test_d4rl_dir_lookup_and_default_resolution(tmp_path, monkeypatch, capsys):
    write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    ds = resolve_dataset(dataset="d4rl:hopper-medium-v2")
    assert ds.source == "d4rl:hopper-medium-v2" and len(ds) == 600
    ds2 = resolve_dataset("hopper", "medium")  # a local D4RL file wins over built-in
    assert ds2.source == "d4rl:hopper-medium-v2"
    assert "dataset: d4rl:hopper-medium-v2" in capsys.readouterr().out


def test_top_episodes_by_return(tmp_path):
    ds = read_d4rl_hdf5(write_d4rl(tmp_path / "hopper_medium-v2.hdf5"), "hopper", "medium")
    rets = ds.episode_returns()
    rows = aca_online.top_episodes(ds, 2)
    best = np.argsort(-rets)[:2]
    bounds = ds.episode_bounds()
    assert len(rows) == sum(bounds[i][1] - bounds[i][0] for i in best)
    assert ds.rewards[rows].sum() == pytest.approx(rets[best].sum(), rel=1e-5)


def test_minari_dataset_made_with_minari_api(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    rng = np.random.default_rng(0)
    buffers = []
    for ep, (t, term) in enumerate([(30, True), (40, False)]):
        buffers.append(EpisodeBuffer(
            id=ep, observations=list(rng.normal(size=(t + 1, 11))), actions=list(rng.uniform(-1, 1, (t, 3))),
            rewards=list(rng.normal(size=t)), terminations=[False] * (t - 1) + [term],
            truncations=[False] * (t - 1) + [not term]))
    env = gym_module().make("Hopper-v4")
    minari.create_dataset_from_buffers("mujoco/hopper/test-v0", buffers, env=env, ref_min_score=-1.0,
                                       ref_max_score=99.0, algorithm_name="test")
    ds = resolve_dataset(dataset="minari:mujoco/hopper/test-v0")
    assert len(ds) == 70 and ds.env_id == "Hopper-v4" and ds.env_name == "hopper"
    assert ds.level == ""  # "test" is no D4RL level: the per-level settings will ask for --level
    minari.create_dataset_from_buffers("mujoco/hopper/medium-v0", buffers, env=env, algorithm_name="test")
    med = resolve_dataset(dataset="minari:mujoco/hopper/medium-v0")
    assert med.level == "medium" and med.source == "minari:mujoco/hopper/medium-v0"
    assert ds.terminals.sum() == 1 and ds.timeouts.sum() == 1
    assert (ds.own_ref_min, ds.own_ref_max) == (-1.0, 99.0)
    assert ds.episode_bounds() == [(0, 30), (30, 70)]


def test_missing_minari_dataset_is_one_line_error(tmp_path):
    p = run_script("sac_ml.py", "--dataset", "minari:mujoco/hopper/absent-v0", "--run-dir", tmp_path / "r",
                   env={"MINARI_DATASETS_PATH": str(tmp_path)})
    assert_user_error(p, "absent-v0", "--download")


def test_builtin_build_all_levels(tiny_data, tiny_agent):
    for level in LEVELS:
        ds = read_d4rl_hdf5(tiny_data / f"hopper-{level}.hdf5", "hopper", level)
        assert len(ds) == (1600 if level == "medium-expert" else 800)
        assert (ds.own_ref_min, ds.own_ref_max) == (18.0, 2700.0)
        with h5py.File(tiny_data / f"hopper-{level}.hdf5") as f:
            assert f["terminals"].dtype == bool and f["timeouts"].dtype == bool
            assert f["infos/qpos"].shape == (len(ds), 6) and f["infos/qvel"].shape == (len(ds), 6)
            assert f["metadata"].attrs["env_id"] == "Hopper-v4"
            prov = json.loads(f["metadata"].attrs["provenance"])
            assert prov
    # actions were sampled from the stochastic policy: log-probs recorded, not all equal
    with h5py.File(tiny_data / "hopper-medium.hdf5") as f:
        lp = f["infos/action_log_probs"][()]
    assert np.isfinite(lp).all() and lp.std() > 0
    # medium-expert is medium followed by expert
    mx = read_d4rl_hdf5(tiny_data / "hopper-medium-expert.hdf5", "hopper", "medium-expert")
    med = read_d4rl_hdf5(tiny_data / "hopper-medium.hdf5", "hopper", "medium")
    np.testing.assert_array_equal(mx.observations[:800], med.observations)


def test_pick_snapshots(tiny_agent):
    picks = pick_snapshots(json.loads((tiny_agent / "manifest.json").read_text()))
    assert picks["expert"]["step"] == 3000
    assert picks["medium"]["step"] == 2000  # 900 is closest to 18 + (2700 - 18) / 3
    assert [s["step"] for s in picks["replay"]] == [0, 1000, 2000]


def test_builtin_source_builds_once_and_caches(tmp_path, tiny_agent, monkeypatch):
    """builtin:<env>-<level> is built on first use (by make_dataset.py --cache, in a subprocess
    that sees the same environment) and served from the cache afterwards."""
    monkeypatch.setenv("ACA_AGENTS_DIR", str(tiny_agent.parent))
    monkeypatch.setenv("ACA_BUILTIN_STEPS", "500")
    monkeypatch.setenv("ACA_DATA_DIR", str(tmp_path / "cache"))
    ds = resolve_dataset(dataset="builtin:hopper-medium")
    assert len(ds) == 500 and ds.source == "builtin:hopper-medium"
    files = list((tmp_path / "cache").glob("hopper-medium-*.hdf5"))
    assert len(files) == 1
    mtime = files[0].stat().st_mtime
    resolve_dataset(dataset="builtin:hopper-medium")
    assert files[0].stat().st_mtime == mtime


def test_builtin_without_agent_names_the_command(tmp_path):
    p = run_script("sac_ml.py", "--env", "walker2d", "--run-dir", tmp_path / "r",
                   env={"ACA_AGENTS_DIR": str(tmp_path / "none"), "ACA_DATA_DIR": str(tmp_path)})
    assert_user_error(p, "agents/train_agent.py --env walker2d")


@pytest.mark.parametrize("kind,needle", [
    ("missing_key", "lacks key"), ("wrong_dims", "dims"), ("nan", "not finite"),
])
def test_bad_dataset_files(tmp_path, kind, needle):
    p = tmp_path / "hopper_medium-v2.hdf5"
    if kind == "missing_key":
        write_d4rl(p, drop=("rewards",))
    elif kind == "wrong_dims":
        write_d4rl(p, obs_dim_override=17)
    else:
        write_d4rl(p, nan_row=123)
    proc = run_script("sac_ml.py", "--dataset", p, "--env", "hopper", "--run-dir", tmp_path / "r")
    assert_user_error(proc, needle)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args,needle", [
    (("--env", "ant"), "unknown env"), (("--level", "hard"), "unknown level"),
    (("--dataset", "foo:bar"), "unknown dataset"),
])
def test_unknown_env_level_dataset(tmp_path, args, needle):
    assert_user_error(run_script("sac_ml.py", *args, "--run-dir", tmp_path / "r"), needle)


def test_make_dataset_refuses_to_overwrite(tiny_data, tiny_agent):
    p = run_script("make_dataset.py", "--out", tiny_data, "--levels", "medium", "--steps-per-level", 100,
                   "--snapshots", tiny_agent)
    assert_user_error(p, "already exist")


def test_evaluate_batched_is_deterministic():
    actor = sac_ml.Actor(11, 3)
    from aca_common.envs import _EVAL_ENVS

    _EVAL_ENVS.clear()
    r1, l1 = evaluate(actor, "Hopper-v4", 3, seed=5)  # freshly made environments
    r2, l2 = evaluate(actor, "Hopper-v4", 3, seed=5)  # the same ones, reused
    np.testing.assert_array_equal(r1, r2)
    assert len(r1) == 3 and (l1 > 0).all()
    r3, _ = evaluate(actor, "Hopper-v4", 2, seed=5)  # fewer episodes: a prefix of the pool
    np.testing.assert_allclose(r3, r1[:2], rtol=1e-6)  # a batch of 2 rounds the forward differently
    assert not np.array_equal(evaluate(actor, "Hopper-v4", 3, seed=6)[0], r1)


def test_levels_json_pins_medium(tiny_agent, tmp_path):
    import shutil

    d = tmp_path / "hopper"
    shutil.copytree(tiny_agent, d)
    (d / "levels.json").write_text(json.dumps({"medium": "policy_0001000.pt"}))
    picks = pick_snapshots(load_manifest(d))
    assert picks["medium"]["step"] == 1000 and [s["step"] for s in picks["replay"]] == [0, 1000]
    (d / "levels.json").write_text(json.dumps({"medium": "policy_9.pt"}))
    with pytest.raises(UserError, match="policy_9.pt"):
        pick_snapshots(load_manifest(d))


def test_a_pin_into_another_agent_takes_medium_and_its_replay_from_that_agent(tiny_agent, tmp_path):
    """levels.json may pin medium to another agent's snapshot (a path relative to it): the medium
    level is that snapshot's rollout, row for row as built from its own agent, and medium-replay is
    that agent's run up to it, with that agent's uniform-random warm-up (300 of its 1000 steps up
    to the pin: 60 of 200 rows); a path to no agent, or to another env's, is refused."""
    import shutil

    import make_dataset

    own, other = tmp_path / "hopper", tmp_path / "hopper-s1"
    shutil.copytree(tiny_agent, own)
    shutil.copytree(tiny_agent, other)
    m = json.loads((other / "manifest.json").read_text())
    (other / "manifest.json").write_text(json.dumps(dict(m, random_steps=300)))
    (other / "levels.json").write_text(json.dumps({"medium": "policy_0001000.pt"}))
    (own / "levels.json").write_text(json.dumps({"medium": "../hopper-s1/policy_0001000.pt",
                                                 "expert": "policy_0003000.pt"}))
    picks = pick_snapshots(load_manifest(own))
    assert picks["medium"]["file"] == "../hopper-s1/policy_0001000.pt" and picks["expert"]["file"] == "policy_0003000.pt"
    assert [s["file"] for s in picks["replay"]] == ["../hopper-s1/policy_0000000.pt", "../hopper-s1/policy_0001000.pt"]
    assert picks["replay_random_steps"] == 300
    kw = dict(steps_per_level=200, refs=(0.0, 1.0))
    a = make_dataset.build_level("hopper", "medium", tmp_path / "a.hdf5", snapshots=own, **kw)
    b = make_dataset.build_level("hopper", "medium", tmp_path / "b.hdf5", snapshots=other, **kw)
    with h5py.File(a) as fa, h5py.File(b) as fb:
        np.testing.assert_array_equal(fa["observations"][:], fb["observations"][:])
    r = make_dataset.build_level("hopper", "medium-replay", tmp_path / "r.hdf5", snapshots=own, **kw)
    with h5py.File(r) as f:
        prov = json.loads(f["metadata"].attrs["provenance"])
    assert prov["snapshots"] == [None, "../hopper-s1/policy_0000000.pt"] and prov["steps"] == [60, 140]
    (own / "levels.json").write_text(json.dumps({"medium": "../nowhere/policy_0001000.pt"}))
    with pytest.raises(UserError, match="holds no manifest"):
        load_manifest(own)
    (other / "manifest.json").write_text(json.dumps(dict(m, env="walker2d")))
    (own / "levels.json").write_text(json.dumps({"medium": "../hopper-s1/policy_0001000.pt"}))
    with pytest.raises(UserError, match="walker2d, not hopper"):
        load_manifest(own)


@pytest.mark.parametrize("name,level", [("hopper_medium_replay-v2.hdf5", "medium-replay"),
                                        ("/x/hopper_expert-v2.hdf5", "expert"), ("walker2d-medium-expert.hdf5",
                                                                                  "medium-expert"),
                                        ("mujoco/hopper/medium-v0", "medium"), ("mujoco/hopper/expert-v0", "expert"),
                                        ("mujoco/hopper/simple-v0", None), ("data.hdf5", None)])
def test_level_read_from_the_datasets_name(name, level):
    assert level_from_name(name) == level


def test_level_comes_from_the_data_through_every_phase(tmp_path):
    """A D4RL file given by path is recorded as its own level (here expert: beta 15 online), a
    --level that contradicts it is refused, a file that cannot tell needs --level online, and
    --level on the online phase changes the settings, never the prefill data."""
    p = write_d4rl(tmp_path / "hopper_expert-v2.hdf5")
    off = tmp_path / "off"
    r = run_script("sac_ml.py", "--dataset", p, "--env", "hopper", "--total-steps", 10, "--eval-every", 0,
                   "--eval-episodes", 1, "--run-dir", off)
    assert r.returncode == 0, r.stderr[-2000:]
    blob = load_checkpoint(off / "offline.pt")
    assert blob["meta"]["level"] == "expert"
    assert_user_error(run_script("sac_ml.py", "--dataset", p, "--env", "hopper", "--level", "medium",
                                 "--run-dir", tmp_path / "x"), "expert data")
    r = run_script("align.py", "--ckpt", off / "offline.pt", "--diag-samples", 100, "--no-figure")
    assert r.returncode == 0 and "beta 15.0" in r.stdout, r.stdout
    r = run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--level", "medium", "--top-n", 2,
                   "--total-steps", 2, "--eval-every", 0, "--eval-episodes", 1, "--run-dir", tmp_path / "on")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"dataset: file:{p}" in r.stdout and "beta 7.0" in r.stdout  # the checkpoint's data, medium's beta
    q = write_d4rl(tmp_path / "mystery.hdf5")
    off2 = tmp_path / "off2"
    assert run_script("sac_ml.py", "--dataset", q, "--env", "hopper", "--total-steps", 10, "--eval-every", 0,
                      "--eval-episodes", 1, "--run-dir", off2).returncode == 0
    assert_user_error(run_script("align.py", "--ckpt", off2 / "offline.pt", "--no-figure"), "--level")


def _manifest(returns, sampled=None):
    snaps = [dict(file=f"p{i}.pt", step=1000 * i, eval_return=float(r)) for i, r in enumerate(returns)]
    for s, r in zip(snaps, sampled or []):
        s["sampled_return"] = float(r)
    return dict(snapshots=snaps, random_return=20.0)


def test_level_selection_prefers_sampled_returns_and_steady_neighbours():
    """Expert: the best return with sampled actions (what the data will hold), not the best
    deterministic one. Medium: closest to a third of the expert's return, an isolated spike
    counted against it (p2 at 1000 between 300 and 350 loses to p5 at 850 between 800 and 900)."""
    det = [20, 300, 1000, 350, 800, 850, 900, 2900, 3100]
    sampled = [20, 300, 1000, 350, 800, 850, 900, 2800, 2500]
    picks = pick_snapshots(_manifest(det, sampled))
    assert picks["expert"]["file"] == "p7.pt"  # 2800 sampled; p8 is the best deterministic one
    # target 20 + (2800 - 20) / 3 = 946.7; scores: p2 53 + 675, p4 147 + 200, p5 97 + 0, p6 47 + 925
    assert picks["medium"]["file"] == "p5.pt"
    assert [s["file"] for s in picks["replay"]] == [f"p{i}.pt" for i in range(6)]
    # without sampled returns the deterministic ones are used; pins win over the rule
    assert pick_snapshots(_manifest(det))["expert"]["file"] == "p8.pt"
    m = _manifest(det, sampled)
    m["pinned"] = {"medium": "p2.pt"}
    assert pick_snapshots(m)["medium"]["file"] == "p2.pt"


def test_level_selection_keeps_medium_in_its_band():
    """Medium comes from 0.2-0.55 of the expert's return where any snapshot lies there."""
    picks = pick_snapshots(_manifest([20, 100, 700, 1500, 3000]))
    assert picks["medium"]["file"] == "p2.pt"  # 700 is in [600, 1650]; 100 is nearer no band


def test_measure_snapshots_writes_sampled_returns(tiny_agent, tmp_path):
    import shutil

    agent = tmp_path / "hopper"
    shutil.copytree(tiny_agent, agent)
    p = run_script("make_dataset.py", "--env", "hopper", "--snapshots", agent, "--measure-snapshots",
                   "--measure-episodes", 2)
    assert p.returncode == 0, p.stderr[-2000:]
    man = json.loads((agent / "manifest.json").read_text())
    assert all("sampled_return" in s and s["sampled_episodes"] == 2 for s in man["snapshots"])
    assert "medium:" in p.stdout and "expert:" in p.stdout


def test_a_behaviour_agent_records_what_make_dataset_needs(tmp_path):
    """agents/train_agent.py writes a snapshot and its evaluation every --snapshot-every
    steps, and the manifest keeps the uniform-random warm-up length (medium-replay rolls it out
    first) and the command that trained the agent."""
    snaps = tmp_path / "agent"
    p = run_script("agents/train_agent.py", "--env", "hopper", "--total-steps", 300, "--random-steps", 100, "--batch-size", 32,
                   "--eval-every", 150, "--eval-episodes", 1, "--snapshot-dir", snaps, "--snapshot-every", 150,
                   "--run-dir", tmp_path / "run")
    assert p.returncode == 0, p.stderr[-2000:]
    man = json.loads((snaps / "manifest.json").read_text())
    assert [s["step"] for s in man["snapshots"]] == [0, 150, 300]
    assert all((snaps / s["file"]).is_file() for s in man["snapshots"])
    assert man["random_steps"] == 100 and "--snapshot-dir" in man["training_command"]
    assert man["env"] == "hopper" and man["env_id"] == "Hopper-v4"


def test_complete_episodes_leave_out_the_budget_cut(tmp_path):
    """A built level's mean return counts only whole episodes: ended by a termination or at the
    1000-step limit, not the last one of a rollout cut short by the step budget (medium-replay
    excepted, whose score is over all its episodes)."""
    import make_dataset
    # episodes: 1000 steps (time limit), 300 steps ending in a termination, 250 steps cut by the budget
    n = 1550
    ends = [1000, 1300, 1550]
    path = write_d4rl(tmp_path / "hopper_medium-v2.hdf5", n=n, ep_len=n)
    with h5py.File(path, "r+") as f:
        term, tout, rew = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.float32)
        tout[999], term[1299], tout[1549] = True, True, True
        rew[:1000], rew[1000:1300], rew[1300:] = 2.0, 1.0, 4.0
        f["terminals"][...], f["timeouts"][...], f["rewards"][...] = term, tout, rew
        f["observations"][1:] = f["next_observations"][:-1]  # rows continue each other
    ds = read_d4rl_hdf5(path, "hopper", "medium")
    assert [e for _, e in ds.episode_bounds()] == ends
    assert make_dataset.complete_episodes(ds).tolist() == [True, True, False]
    line = make_dataset.describe(path, "hopper", "medium")
    whole = (2000.0 + 300.0) / 2  # the two whole episodes' returns; the cut one (1000) is left out
    assert "3 episodes (2 complete)" in line and f"mean return {whole:.1f} over the complete ones" in line
    assert f"D4RL score {normalized_score(whole, ds.ref_min, ds.ref_max):.1f}" in line
    # medium-replay (many short rollouts, whose complete episodes are mostly early failures): over all
    mr = tmp_path / "hopper_medium-replay-v2.hdf5"
    mr.write_bytes(path.read_bytes())
    line = make_dataset.describe(mr, "hopper", "medium-replay")
    every = (2000.0 + 300.0 + 1000.0) / 3
    assert f"mean return {every:.1f} over all ({whole:.1f} over the complete ones)" in line
    assert f"D4RL score {normalized_score(every, ds.ref_min, ds.ref_max):.1f}" in line


def test_describe_prints_the_same_line_for_any_file(tmp_path):
    """--describe --files reads any dataset (here a D4RL-named file): its level from the name, the
    mean over complete episodes for medium, over all of them for medium-replay."""
    n, ep = 1500, 500  # three 500-step episodes, each ended by a termination, rewards 1, 2, 3 per step
    paths = [write_d4rl(tmp_path / f"hopper_{lv}-v2.hdf5", n=n, ep_len=ep) for lv in ("medium", "medium-replay")]
    for path in paths:
        with h5py.File(path, "r+") as f:
            term = np.zeros(n, bool)
            term[ep - 1::ep] = True
            f["terminals"][...], f["timeouts"][...] = term, np.zeros(n, bool)
            f["rewards"][...] = np.repeat(np.arange(1, 4, dtype=np.float32), ep)
            f["observations"][1:] = f["next_observations"][:-1]  # rows continue each other
    p = run_script("make_dataset.py", "--describe", "--files", *paths)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.strip().splitlines()
    mean = (500.0 + 1000.0 + 1500.0) / 3
    assert lines[0].startswith(f"{paths[0]}: 1500 transitions, 3 episodes (3 complete), mean return {mean:.1f} over the complete ones")
    assert f"mean return {mean:.1f} over all (" in lines[1]
    assert_user_error(run_script("make_dataset.py", "--files", paths[0]), "--describe")


def test_describe_names_missing_files(tmp_path):
    p = run_script("make_dataset.py", "--env", "hopper", "--out", tmp_path, "--levels", "medium", "--describe")
    assert_user_error(p, "hopper-medium.hdf5")


def test_medium_aims_at_d4rls_medium_return_for_a_d4rl_env():
    """For an env with a D4RL medium file, medium is the snapshot closest to that file's mean return
    (hopper 1422) among those within +-15% of it (1208.7-1635.3), a spike counted against it: p4 at
    1300 between 1250 and 1430 (score 122 + 40) beats p3 at 1250 (172 + 0) and p5 at 1430 between
    1300 and 900 (8 + 330); p2 at 1200 is outside the band."""
    m = _manifest([20, 600, 1200, 1250, 1300, 1430, 900, 2900, 3100])
    m["env"] = "hopper"
    picks = pick_snapshots(m)
    assert picks["medium"]["file"] == "p4.pt", picks["medium"]
    # an env without a D4RL file: a third of the expert's return (20 + 3080 / 3 = 1046.7) within 0.2-0.55 of
    # 3100: p3 1250 (203 + 0) beats p4 (253 + 40), p2 1200 (153 + 275), p5 (383 + 330), p6 900 (147 + 1265)
    assert pick_snapshots(dict(m, env="no-d4rl-env"))["medium"]["file"] == "p3.pt"


def test_an_online_phase_refuses_a_builtin_level_repinned_since_its_offline_phase(tmp_path, tiny_agent):
    """An online phase reads the data its offline phase trained on. With the pin unchanged it runs and
    its summary names that file; once builtin:<env>-<level> builds another file (medium re-pinned to
    another snapshot), it stops with one line naming --dataset, before building anything."""
    import shutil

    agents = tmp_path / "agents"
    shutil.copytree(tiny_agent, agents / "hopper")
    cache = tmp_path / "cache"
    env = {"ACA_AGENTS_DIR": str(agents), "ACA_BUILTIN_STEPS": "500", "ACA_DATA_DIR": str(cache)}
    p = run_script("sac_ml.py", "--dataset", "builtin:hopper-medium", "--total-steps", 10, "--eval-every", 0,
                   "--eval-episodes", 1, "--run-dir", tmp_path / "off", env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    built = sorted(f.name for f in cache.glob("*.hdf5"))
    assert len(built) == 1
    ckpt = tmp_path / "off" / "offline.pt"
    p = run_script("baselines/sac.py", "--ckpt", ckpt, "--total-steps", 5, "--eval-every", 0, "--eval-episodes", 1,
                   "--run-dir", tmp_path / "on1", env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads((tmp_path / "on1" / "summary.json").read_text())["data"]["file"] == built[0]
    medium = pick_snapshots(load_manifest(agents / "hopper"))["medium"]["file"]
    other = next(s["file"] for s in load_manifest(agents / "hopper")["snapshots"] if s["file"] != medium)
    (agents / "hopper" / "levels.json").write_text(json.dumps({"medium": other}))
    p = run_script("baselines/sac.py", "--ckpt", ckpt, "--total-steps", 5, "--eval-every", 0, "--eval-episodes", 1,
                   "--run-dir", tmp_path / "on2", env=env)
    assert_user_error(p, built[0], "--dataset")
    assert sorted(f.name for f in cache.glob("*.hdf5")) == built  # refused before building the new pin's file


def test_trained_data_is_the_checkpoints_data_record():
    """An online run that reads no data records its offline phase's: source, the file's name, size and
    snapshots from the checkpoint's dataset_info; nothing where the checkpoint names no data."""
    meta = dict(dataset_info=dict(source="builtin:hopper-medium", path="/c/hopper-medium-0123456789.hdf5",
                                  transitions=1000, snapshots=["policy_0200000.pt"], ref_min=0.0))
    assert trained_data(meta) == dict(source="builtin:hopper-medium", file="hopper-medium-0123456789.hdf5",
                                        transitions=1000, snapshots=["policy_0200000.pt"])
    assert trained_data({}) is None


def test_every_committed_agent_pins_snapshots_it_has():
    """Each committed behaviour agent's levels.json names snapshots its manifest lists and whose
    files are committed (a pin into another agent too), and each env has its agents/<env>."""
    root = Path(__file__).resolve().parents[1] / "agents"
    dirs = sorted(p.parent for p in root.glob("*/manifest.json"))
    assert {d.name for d in dirs} >= {"hopper", "walker2d", "halfcheetah"}
    for d in dirs:
        man = load_manifest(d)
        picks = pick_snapshots(man)
        for snap in [picks["medium"], picks["expert"], *picks["replay"]]:
            assert (d / snap["file"]).is_file(), f"{d.name}: {snap['file']} is not committed"
        if (d / "levels.json").is_file():
            pins = json.loads((d / "levels.json").read_text())
            assert {picks[lv]["file"] for lv in pins} == set(pins.values()), d.name
