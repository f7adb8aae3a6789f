"""Published constants and the rules around the updates: D4RL's reference returns and the
normalised score, episode boundaries, medium-replay's proportions, the k schedule as the online
loop applies it, App. F's beta x 1.5, and report.py's statistics on a synthetic grid."""

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import ROOT, assert_user_error, run_script, sac_ml
from aca_common.checkpoints import load_checkpoint
from aca_common.datasets import Dataset, checkpoint_dataset, read_d4rl_hdf5
from aca_common.envs import check_env_level, evaluate, normalized_score
from aca_common.runs import EVAL_FIELDS

import aca_online

# D4RL's infos.py REF_MIN_SCORE / REF_MAX_SCORE for the -v2 MuJoCo datasets
D4RL_REFS = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "walker2d": (1.629008, 4592.3)}


@pytest.mark.parametrize("env", sorted(D4RL_REFS))
def test_reference_returns_and_normalised_score(env):
    info = check_env_level(env, "medium")
    lo, hi = D4RL_REFS[env]
    assert (info.ref_min, info.ref_max) == (lo, hi)
    ret = 1234.5
    assert normalized_score(ret, info.ref_min, info.ref_max) == pytest.approx(100 * (ret - lo) / (hi - lo))
    assert normalized_score(hi, lo, hi) == pytest.approx(100.0) and normalized_score(lo, lo, hi) == 0.0


def _dataset(obs, nxt, term, tout, rew):
    n = len(obs)
    return Dataset(observations=np.asarray(obs, np.float32), actions=np.zeros((n, 1), np.float32),
                     rewards=np.asarray(rew, np.float32), next_observations=np.asarray(nxt, np.float32),
                     terminals=np.asarray(term, bool), timeouts=np.asarray(tout, bool), env_id="Hopper-v4",
                     ref_min=0.0, ref_max=1.0, source="test", path="")


def test_episode_bounds_split_where_next_observation_does_not_continue():
    """Rows 0-1 chain, row 2 starts elsewhere (no terminal, no timeout); row 3 terminal; row 5 timeout."""
    obs = [[0], [1], [5], [6], [7], [8], [9]]
    nxt = [[1], [2], [6], [7], [8], [9], [10]]
    term = [0, 0, 0, 1, 0, 0, 0]
    tout = [0, 0, 0, 0, 0, 1, 0]
    ds = _dataset(obs, nxt, term, tout, [1, 2, 3, 4, 5, 6, 7])
    assert ds.episode_bounds() == [(0, 2), (2, 4), (4, 6), (6, 7)]
    np.testing.assert_allclose(ds.episode_returns(), [3, 7, 11, 7])
    np.testing.assert_array_equal(np.sort(aca_online.top_episodes(ds, 1)), [4, 5])


def test_medium_replay_proportions_follow_training_steps(tiny_data, tiny_agent):
    """Medium-replay rolls out every snapshot before the medium one for the training steps it
    stood for: tiny agent at steps 0, 1000, 2000 (medium), 3000 -> snapshots 0 and 1000, half each."""
    import h5py

    with h5py.File(tiny_data / "hopper-medium-replay.hdf5", "r") as f:
        prov = json.loads(f["metadata"].attrs["provenance"])
        n = len(f["rewards"])
    assert prov["snapshots"] == ["policy_0000000.pt", "policy_0001000.pt"]
    assert prov["steps"] == [n // 2, n - n // 2] and n == 800


def test_medium_replay_proportions_with_random_warmup(tiny_agent, tmp_path):
    """With 500 uniform-random warm-up steps, spans are random 500, snapshot 0 for 1000 - 500,
    snapshot 1000 for 1000: proportions 1 : 1 : 2."""
    import shutil

    import h5py

    agent = tmp_path / "hopper"
    shutil.copytree(tiny_agent, agent)
    man = json.loads((agent / "manifest.json").read_text())
    man["random_steps"] = 500
    (agent / "manifest.json").write_text(json.dumps(man))
    p = run_script("make_dataset.py", "--env", "hopper", "--out", tmp_path / "d", "--steps-per-level", 800,
                   "--snapshots", agent, "--levels", "medium-replay")
    assert p.returncode == 0, p.stderr[-2000:]
    with h5py.File(tmp_path / "d" / "hopper-medium-replay.hdf5", "r") as f:
        prov = json.loads(f["metadata"].attrs["provenance"])
    assert prov["snapshots"] == [None, "policy_0000000.pt", "policy_0001000.pt"]
    assert prov["steps"] == [200, 200, 400]


def test_medium_replay_holds_whole_episodes(tiny_data):
    """The built medium-replay cuts no episode but the file's last: every other one ends by a
    termination or at the 1000-step limit, and the rows of the parts add up to the level's size."""
    import h5py

    path = tiny_data / "hopper-medium-replay.hdf5"
    ds = read_d4rl_hdf5(path, "hopper", "medium-replay")
    bounds = ds.episode_bounds()
    assert len(bounds) > 5
    for s, e in bounds[:-1]:
        assert ds.terminals[e - 1] or e - s == 1000, (s, e)
    with h5py.File(path, "r") as f:
        prov = json.loads(f["metadata"].attrs["provenance"])
    assert prov["replay_recipe"] == "episodes" and sum(prov["rows"]) == len(ds) == 800


@pytest.fixture(scope="module")
def aligned(tiny_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("aligned")
    p = run_script("sac_ml.py", "--dataset", tiny_data / "hopper-medium-replay.hdf5", "--env", "hopper", "--level",
                   "medium-replay", "--total-steps", 20, "--eval-every", 0, "--eval-episodes", 1, "--run-dir", root)
    assert p.returncode == 0, p.stderr[-2000:]
    p = run_script("align.py", "--ckpt", root / "offline.pt", "--diag-samples", 200, "--no-figure")
    assert p.returncode == 0, p.stderr[-2000:]
    return root / "aligned.pt"


def test_k_decays_once_per_update_in_the_loop(aligned, tmp_path):
    """k <- max(k - k0 / (K * 1000), k_min) once per update: after U updates, k = k0 - U k0/(K 1000)."""
    p = run_script("aca_online.py", "--ckpt", aligned, "--total-steps", 300, "--eval-every", 0, "--eval-episodes", 1,
                   "--top-n", 3, "--k0", 1.0, "--k-decay-k", 1.0, "--k-min", 0.0, "--alpha-lr", 1e-4, "--run-dir", tmp_path / "on")
    assert p.returncode == 0, p.stderr[-2000:]
    # a setting changed from the level's (medium-replay: k0 1, K 40, k_min 0.5, top-50) or from the flags'
    # defaults names the run's method
    assert json.loads((tmp_path / "on" / "summary.json").read_text())["method"] == (
        "SAC->ACA [K=1, k_min=0, top_n=3, alpha_lr=0.0001]")  # and a changed rate
    st = load_checkpoint(tmp_path / "on" / "online.pt")
    u = st["updates"]
    assert 0 < u <= 300
    assert st["k"] == pytest.approx(1.0 - u * 1.0 / 1000.0, abs=1e-9)


@pytest.mark.parametrize("level,expect", [("expert", 22.5), ("medium-expert", 22.5), ("medium-replay", 10.5),
                                          ("medium", 7.0)])
def test_no_offline_data_raises_beta_by_half_where_appendix_f_says(aligned, tmp_path, level, expect):
    p = run_script("aca_online.py", "--ckpt", aligned, "--level", level, "--no-offline-data", "--total-steps", 2,
                   "--eval-every", 0, "--eval-episodes", 1, "--run-dir", tmp_path / level)
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"beta {expect}," in p.stdout and "top-0 episodes" in p.stdout, p.stdout


def test_a_refined_z_names_the_online_runs_method(aligned, tmp_path):
    """Z refined in align.py (--refine-steps) is a variant of the paper's alignment: the online run's
    method says so, as it does for a changed setting."""
    off = aligned.parent / "offline.pt"
    p = run_script("align.py", "--ckpt", off, "--refine-steps", 5, "--diag-samples", 200, "--no-figure",
                   "--run-dir", tmp_path / "al")
    assert p.returncode == 0, p.stderr[-2000:]
    p = run_script("aca_online.py", "--ckpt", tmp_path / "al" / "aligned.pt", "--total-steps", 30, "--eval-every", 0,
                   "--eval-episodes", 1, "--run-dir", tmp_path / "on")
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads((tmp_path / "on" / "summary.json").read_text())["method"] == "SAC->ACA [Z refined 5]"


def _fake_run(root, name, method, seed, offline, online, level="medium", offline_curve=(), diag=None, **summary):
    d = root / name
    d.mkdir(parents=True)
    if diag:  # {column: [value at online step 1000, 2000, ...]}
        with (d / "diagnostics.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["phase", "step", *diag])
            for i, vals in enumerate(zip(*diag.values())):
                w.writerow(["online", (i + 1) * 1000, *vals])
    with (d / "evals.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(EVAL_FIELDS)
        for i, v in enumerate(offline_curve):  # AWAC's layout: both phases in one file
            w.writerow(["offline", i * 5000, v * 10, 0.0, v])
        for i, v in enumerate(online):
            w.writerow(["online", i * 1000, v * 10, 0.0, v])
    (d / "summary.json").write_text(json.dumps(dict(method=method, env="hopper", level=level, seed=seed,
                                                    final_normalized_score=online[-1],
                                                    offline_normalized_score=offline, **summary)))


def test_report_statistics_on_a_synthetic_grid(tmp_path):
    """Two methods, two seeds, known numbers: every cell of table2 and of the transfer drop."""
    runs = tmp_path / "runs"
    _fake_run(runs, "a1", "SAC->ACA", 1, 50.0, [50, 40, 60, 70])
    _fake_run(runs, "a2", "SAC->ACA", 2, 40.0, [40, 45, 50, 90])
    _fake_run(runs, "s1", "SAC->SAC", 1, 50.0, [50, 5, 10, 20])
    p = run_script("report.py", runs, "--out", tmp_path / "rep", "--first-evals", 3)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = {r["method"]: r for r in csv.DictReader((tmp_path / "rep" / "table2.csv").open())}
    # SAC->ACA finals 70, 90: mean 80, population std 10; deltas 20, 50: mean 35, std 15
    assert float(rows["SAC->ACA"]["final_mean"]) == pytest.approx(80.0)
    assert float(rows["SAC->ACA"]["final_std"]) == pytest.approx(10.0)
    assert float(rows["SAC->ACA"]["delta_mean"]) == pytest.approx(35.0)
    assert float(rows["SAC->ACA"]["delta_std"]) == pytest.approx(15.0)
    assert float(rows["SAC->SAC"]["final_mean"]) == pytest.approx(20.0)
    md = (tmp_path / "rep" / "table2.md").read_text()
    assert "80.00±10.00 (+35.00)" in md and "20.00 (n=1) (-30.00)" in md
    drops = {r["method"]: r for r in csv.DictReader((tmp_path / "rep" / "transfer_drop.csv").open())}
    # min over the first 3 online evaluations minus the last offline: ACA 40-50=-10, 40-40=0; SAC 5-50=-45
    assert float(drops["SAC->ACA"]["drop_mean"]) == pytest.approx(-5.0)
    assert float(drops["SAC->ACA"]["drop_std"]) == pytest.approx(5.0)
    assert float(drops["SAC->SAC"]["drop_mean"]) == pytest.approx(-45.0)
    per_run = list(csv.DictReader((tmp_path / "rep" / "runs.csv").open()))
    got = {(r["method"], r["seed"]): (float(r["min_first_3"]), float(r["mean_first_3"]), float(r["delta"]))
           for r in per_run}
    # first three online evaluations: 50, 40, 60 (mean 50); 40, 45, 50 (45); 50, 5, 10 (21.67)
    assert got == {("SAC->ACA", "1"): (40.0, 50.0, 20.0), ("SAC->ACA", "2"): (40.0, 45.0, 50.0),
                   ("SAC->SAC", "1"): (5.0, pytest.approx(65 / 3), -30.0)}
    # the paper's hopper-medium row under ours: SAC->ACA 96.54 (+42.24), SAC->SAC 73.39 (+19.08)
    assert "*96.54 (+42.24)*" in md and "*73.39 (+19.08)*" in md
    assert float(rows["SAC->ACA"]["paper_final"]) == 96.54 and float(rows["SAC->SAC"]["paper_delta"]) == 19.08


def test_results_table_gives_the_transfer_and_the_verdict_by_the_stated_rules(tmp_path):
    """The front page's table, from known numbers (first 3 online evaluations, bar 0.8 x the last-10
    offline mean, a change within +-5 points is level):
      hopper-expert SAC->ACA: last-10 offline mean (80 x 9 + 90) / 10 = 81; first three 90, 80, 85:
        the lowest 80 >= 64.8, kept; final 85, change -5 from the last offline 90: level, as the
        paper's -0.67; against the last-10 mean +4.
      hopper-expert SAC->SAC: first three 90, 10, 80, mean 60 < 64.8: collapses; final 60, -30: a
        drop, as the paper's -82.68. So the row's verdict is "as the paper".
      hopper-medium SAC->ACA: last-10 mean 50; first three 50, 30, 60: the lowest 30 < 40, the mean
        46.67 >= 40: dips; final 52, +2: level, where the paper's +42.24 is a gain."""
    runs, runs2 = tmp_path / "study" / "runs", tmp_path / "study2" / "runs"
    for st in ("study", "study2"):
        (tmp_path / st).mkdir()
        (tmp_path / st / "README.md").write_text("# a study\n")
    curve = [80] * 9 + [90]
    _fake_run(runs, "ae", "SAC->ACA", 1, 90.0, [90, 80, 85], level="expert", offline_curve=curve)
    _fake_run(runs, "se", "SAC->SAC", 1, 90.0, [90, 10, 80, 60], level="expert", offline_curve=curve)
    _fake_run(runs2, "am", "SAC->ACA", 1, 50.0, [50, 30, 60, 52], level="medium", offline_curve=[50] * 10)
    readme = tmp_path / "README.md"
    readme.write_text("# front\n\n<!-- report.py results_table: begin -->\nold\n<!-- report.py results_table: end -->\nrest\n")
    p = run_script("report.py", runs, runs2, "--out", tmp_path / "rep", "--first-evals", 3, "--into", readme)
    assert p.returncode == 0, p.stderr[-2000:]
    table = (tmp_path / "rep" / "results_table.md").read_text()
    rows = {ln.split(" | ")[0].lstrip("| "): ln.split(" | ") for ln in table.splitlines()[2:]}
    expert, medium = rows["hopper-expert"], rows["hopper-medium"]
    assert expert[1:6] == ["1", "110.21 (-0.67)", "85.00 (n=1) (-5.00)", "28.20 (-82.68)", "60.00 (n=1) (-30.00)"]
    assert expert[6:9] == ["kept 1/1", "collapses 1/1", "as the paper"]
    assert medium[3] == "52.00 (n=1) (+2.00)" and medium[6] == "dips 1/1" and medium[7] == "-"
    assert medium[8] == "SAC->ACA stays level, paper gains" and "study2/README.md" in medium[9]
    assert "study/README.md" in expert[9]
    # the README's block is the table, the rest of the file as it was
    assert readme.read_text() == ("# front\n\n<!-- report.py results_table: begin -->\n" + table
                                  + "<!-- report.py results_table: end -->\nrest\n")
    # table2 gives both changes: from the last offline evaluation and from the last-10 mean
    assert "85.00 (n=1) (-5.00 / +4.00)" in (tmp_path / "rep" / "table2.md").read_text()
    per_run = {r["method"] + r["dataset"]: r for r in csv.DictReader((tmp_path / "rep" / "runs.csv").open())}
    assert per_run["SAC->ACAhopper-expert"]["transfer"] == "kept" and float(per_run["SAC->ACAhopper-expert"]["delta_10"]) == 4.0
    # a file without the markers is refused, and left as it was
    # rows of one study: no column naming it on every row
    p = run_script("report.py", runs, "--out", tmp_path / "rep1", "--first-evals", 3)
    assert p.returncode == 0, p.stderr[-2000:]
    one = (tmp_path / "rep1" / "results_table.md").read_text().splitlines()
    assert one[0].endswith("| verdict (final score) |") and one[1] == "|---" * 9 + "|" and "README" not in one[2]
    readme.write_text("no block\n")
    assert_user_error(run_script("report.py", runs, runs2, "--out", tmp_path / "rep", "--into", readme), "--into",
                      "marker")
    assert readme.read_text() == "no block\n"


def test_report_names_every_run_dir_it_leaves_out_and_why(tmp_path):
    runs = tmp_path / "runs"
    _fake_run(runs, "a1", "SAC->ACA", 1, 50.0, [50, 60])
    (runs / "half").mkdir()
    (runs / "half" / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\nonline,0,1,0,10\n")
    (runs / "off").mkdir()
    (runs / "off" / "summary.json").write_text(json.dumps(dict(script="sac_ml.py", final_normalized_score=3.0)))
    p = run_script("report.py", runs, "--out", tmp_path / "rep")
    assert p.returncode == 0, p.stderr[-2000:]
    left = [ln for ln in p.stdout.splitlines() if ln.startswith("left out")]
    assert len(left) == 2
    assert any("not finished: no summary.json" in ln and ln.endswith("half") for ln in left)
    assert any("an offline run that no online run here names" in ln and ln.endswith("off") for ln in left)


def test_report_keeps_runs_of_different_online_lengths_apart(tmp_path):
    """A 30k-step variant and a 100k-step run of one method on one dataset get a cell each, their
    method naming the length; runs of one length stay one cell with a mean over seeds."""
    runs = tmp_path / "runs"
    _fake_run(runs, "short", "SAC->ACA", 1, 50.0, [50, 40, 60], steps=30000)
    _fake_run(runs, "long1", "SAC->ACA", 1, 50.0, [50, 70, 90], steps=100000)
    _fake_run(runs, "long2", "SAC->ACA", 2, 50.0, [50, 70, 70], steps=100000)
    _fake_run(runs, "sac", "SAC->SAC", 1, 50.0, [50, 5, 20], steps=100000)
    p = run_script("report.py", runs, "--out", tmp_path / "rep")
    assert p.returncode == 0, p.stderr[-2000:]
    rows = {r["method"]: r for r in csv.DictReader((tmp_path / "rep" / "table2.csv").open())}
    assert set(rows) == {"SAC->ACA (30,000 steps)", "SAC->ACA (100,000 steps)", "SAC->SAC"}
    assert float(rows["SAC->ACA (30,000 steps)"]["final_mean"]) == pytest.approx(60.0)
    assert float(rows["SAC->ACA (100,000 steps)"]["final_mean"]) == pytest.approx(80.0)  # (90 + 70) / 2
    assert int(rows["SAC->ACA (100,000 steps)"]["seeds"]) == 2


def test_report_puts_scratch_sac_in_every_row_of_its_env_with_a_changed_flag_too(tmp_path):
    """SAC from scratch reads no dataset, so it stands in each of its env's rows, also where its method
    names a changed setting ("SAC [critic_lr=0.001]"); its own level label adds no row."""
    runs = tmp_path / "runs"
    _fake_run(runs, "am", "SAC->ACA", 1, 50.0, [50, 60], level="medium")
    _fake_run(runs, "ae", "SAC->ACA", 1, 90.0, [90, 95], level="expert")
    _fake_run(runs, "sc", "SAC [critic_lr=0.001]", 1, None, [0, 30], level="medium-replay")
    p = run_script("report.py", runs, "--out", tmp_path / "rep")
    assert p.returncode == 0, p.stderr[-2000:]
    got = sorted((r["dataset"], r["method"]) for r in csv.DictReader((tmp_path / "rep" / "runs.csv").open()))
    assert got == [("hopper-expert", "SAC [critic_lr=0.001]"), ("hopper-expert", "SAC->ACA"),
                   ("hopper-medium", "SAC [critic_lr=0.001]"), ("hopper-medium", "SAC->ACA")]


def test_report_adds_the_longer_cql_row_only_where_a_cql_method_ran(tmp_path):
    """Table 12 (CQL trained 1M updates longer) stands under hopper-expert once CQL->SAC or CQL->BR is
    in the report: the paper's 94.56 (-13.95) and 79.32 (-29.19); a report of SAC methods alone and a
    dataset Table 12 lacks get no such row."""
    runs = tmp_path / "runs"
    _fake_run(runs, "a1", "SAC->ACA", 1, 50.0, [50, 60], level="expert")
    p = run_script("report.py", runs, "--out", tmp_path / "rep1")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "Table 12" not in (tmp_path / "rep1" / "table2.md").read_text()
    _fake_run(runs, "c1", "CQL->SAC", 1, 50.0, [50, 40], level="expert")
    _fake_run(runs, "b1", "CQL->BR", 1, 50.0, [50, 45], level="expert")
    _fake_run(runs, "m1", "CQL->SAC", 1, 50.0, [50, 40], level="medium")
    p = run_script("report.py", runs, "--out", tmp_path / "rep2")
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [ln for ln in (tmp_path / "rep2" / "table2.md").read_text().splitlines() if "Table 12" in ln]
    assert len(lines) == 1  # hopper-expert's; hopper-medium is not in Table 12
    assert "*94.56 (-13.95)*" in lines[0] and "*79.32 (-29.19)*" in lines[0] and "*110.21 (-0.67)*" in lines[0]


def test_report_splits_one_source_by_the_offline_runs_data_file(tmp_path, offline):
    """Online runs that record no data file are counted on their offline run's: from its run.json, or
    else from its checkpoint's meta. Two files of one built-in source are two rows."""
    import shutil

    runs = tmp_path / "runs"
    off_a = runs / "off_a"
    off_a.mkdir(parents=True)
    (off_a / "run.json").write_text(json.dumps(dict(data=dict(source="builtin:hopper-medium", file="a.hdf5"))))
    off_b = runs / "off_b"
    off_b.mkdir()
    shutil.copy(offline / "offline.pt", off_b / "offline.pt")  # its meta: trained on hopper_medium-v2.hdf5
    _fake_run(runs, "a1", "SAC->ACA", 1, 50.0, [50, 60], offline_run_dir=str(off_a), dataset="builtin:hopper-medium")
    _fake_run(runs, "b1", "SAC->ACA", 1, 50.0, [50, 70], offline_run_dir=str(off_b), dataset="builtin:hopper-medium")
    p = run_script("report.py", runs, "--out", tmp_path / "rep")
    assert p.returncode == 0, p.stderr[-2000:]
    rows = {r["dataset"]: float(r["final_mean"]) for r in csv.DictReader((tmp_path / "rep" / "table2.csv").open())}
    assert rows == {"hopper-medium (builtin:hopper-medium [a.hdf5])": 60.0,
                    "hopper-medium (builtin:hopper-medium [hopper_medium-v2.hdf5])": 70.0}


def test_transfer_share_is_the_first_online_mean_over_the_last_offline_mean(tmp_path):
    """share = mean of the first N online evaluations / mean of the last 10 offline ones: offline
    curve 0, 10, then ten evaluations at 40 (the last ten: mean 40); online 20, 30, 40, then 90 ->
    with N = 3 the mean is 30, the share 0.75 (the first two offline evaluations are not among the last ten)."""
    runs = tmp_path / "runs"
    _fake_run(runs, "w1", "AWAC", 1, 40.0, [20, 30, 40, 90], offline_curve=[0, 10] + [40] * 10)
    p = run_script("report.py", runs, "--out", tmp_path / "rep", "--first-evals", 3)
    assert p.returncode == 0, p.stderr[-2000:]
    row = next(csv.DictReader((tmp_path / "rep" / "transfer_drop.csv").open()))
    assert float(row["share_mean"]) == pytest.approx(0.75) and float(row["drop_mean"]) == pytest.approx(-20.0)


def test_diagnostics_table_takes_each_runs_row_at_the_asked_steps(tmp_path):
    """diagnostics.csv holds each run's diagnostics row at each --diag-steps step, beside its
    evaluation there; a column a run's script does not write stays empty for it."""
    runs = tmp_path / "runs"
    _fake_run(runs, "a1", "SAC->ACA", 1, 50.0, [50, 40, 60, 70], diag=dict(k=[0.98, 0.96, 0.94], drift=[0.5, 0.7, 0.9]))
    _fake_run(runs, "s1", "SAC->SAC", 1, 50.0, [50, 5, 10, 20], diag=dict(grad_q_norm=[1.5, 1.6, 1.7],
                                                                          drift=[600.0, 500.0, 400.0]))
    p = run_script("report.py", runs, "--out", tmp_path / "rep", "--diag-steps", 1000, 3000)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = list(csv.DictReader((tmp_path / "rep" / "diagnostics.csv").open()))
    got = [(r["method"], r["step"], r["score"], r["k"], r["grad_q_norm"], r["drift"]) for r in rows]
    # evaluations every 1000 steps from 0: the score at 1000 is the second, at 3000 the fourth
    assert got == [("SAC->SAC", "1000", "5.0", "", "1.5", "600.0"), ("SAC->SAC", "3000", "20.0", "", "1.7", "400.0"),
                   ("SAC->ACA", "1000", "40.0", "0.98", "", "0.5"), ("SAC->ACA", "3000", "70.0", "0.94", "", "0.9")]


def test_report_finds_a_moved_offline_run_in_offline_dirs(tmp_path):
    """An online run whose offline run was moved (its recorded path gone, not beside it) gets its
    offline curve from --offline-dirs; without it the report says the curve is missing."""
    runs, offline = tmp_path / "variants", tmp_path / "runs" / "off1"
    _fake_run(runs, "a1", "SAC->ACA", 1, 40.0, [20, 30, 40, 90])
    summ = runs / "a1" / "summary.json"
    summ.write_text(json.dumps(dict(json.loads(summ.read_text()), offline_run_dir="/gone/off1")))
    offline.mkdir(parents=True)
    with (offline / "evals.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(EVAL_FIELDS)
        for i, v in enumerate([0, 10] + [40] * 10):
            w.writerow(["offline", i * 5000, v * 10, 0.0, v])
    p = run_script("report.py", runs, "--out", tmp_path / "rep0", "--first-evals", 3)
    assert p.returncode == 0 and "no offline curve" in p.stdout, p.stdout
    assert next(csv.DictReader((tmp_path / "rep0" / "transfer_drop.csv").open()))["share_mean"] == ""
    p = run_script("report.py", runs, "--offline-dirs", tmp_path / "runs", "--out", tmp_path / "rep", "--first-evals", 3)
    assert p.returncode == 0 and "no offline curve" not in p.stdout, p.stdout
    # the first 3 online evaluations' mean 30 over the last 10 offline ones' 40
    assert float(next(csv.DictReader((tmp_path / "rep" / "transfer_drop.csv").open()))["share_mean"]) == 0.75
    # a second run of the same method and seed (a variant from another checkpoint) is its own row,
    # not taken for a copy of the first
    _fake_run(runs, "a1-variant", "SAC->ACA", 1, 35.0, [10, 20, 30, 60])
    p = run_script("report.py", runs, "--out", tmp_path / "rep2")
    assert p.returncode == 0 and "counted once" not in p.stdout, p.stdout
    assert len(list(csv.DictReader((tmp_path / "rep2" / "runs.csv").open()))) == 2


def test_one_source_built_into_two_files_is_two_datasets(tmp_path):
    """Runs whose summaries name the same built-in source but record different data files (a level
    re-pinned between studies) are two rows, each named by its file; runs of one file stay one row."""
    runs = tmp_path / "runs"
    old, new = "hopper-medium-aaaa.hdf5", "hopper-medium-bbbb.hdf5"
    for name, seed, file, final in (("old1", 1, old, 40), ("old2", 2, old, 50), ("new1", 1, new, 90)):
        _fake_run(runs, name, "SAC->ACA", seed, 30.0, [30, final], dataset="builtin:hopper-medium",
                  data=dict(source="builtin:hopper-medium", file=file))
    p = run_script("report.py", runs, "--out", tmp_path / "rep")
    assert p.returncode == 0 and "counted once" not in p.stdout, p.stdout
    rows = {r["dataset"]: r for r in csv.DictReader((tmp_path / "rep" / "table2.csv").open())
            if r["dataset"].startswith("hopper")}
    assert {k: float(v["final_mean"]) for k, v in rows.items()} == {
        "hopper-medium (builtin:hopper-medium [hopper-medium-aaaa.hdf5])": 45.0,
        "hopper-medium (builtin:hopper-medium [hopper-medium-bbbb.hdf5])": 90.0}


@pytest.mark.parametrize("ablation,source", [("none", "rf"), ("r-init-by-q", "qf_offline"), ("bc-only", "qf_offline")])
def test_online_critic_starts_from_z_or_from_the_offline_q(aligned, tmp_path, ablation, source):
    """ACA's R starts as R = Z (Algorithm 2); both ablations of section 6.5 start R from the
    offline Q. One step without offline data makes no update, so online.pt holds the start."""
    p = run_script("aca_online.py", "--ckpt", aligned, "--ablation", ablation, "--no-offline-data", "--total-steps", 1,
                   "--eval-every", 0, "--eval-episodes", 1, "--run-dir", tmp_path / "on")
    assert p.returncode == 0, p.stderr[-2000:]
    st, al = load_checkpoint(tmp_path / "on" / "online.pt"), load_checkpoint(aligned)
    assert st["updates"] == 0
    for k, v in al[source].items():
        assert torch.equal(st["rf"][k], v), k


def test_iqm_and_stratified_bootstrap():
    """IQM: the mean of the middle half. Stratified bootstrap: runs are redrawn within each task, so
    a task of zeros and a task of hundreds always give the same IQM (an unstratified bootstrap
    would mix them)."""
    import report

    assert report.iqm([10, 20, 30, 100]) == pytest.approx(25.0)
    assert report.iqm(np.arange(1, 9)) == pytest.approx(4.5)
    point, lo, hi = report.iqm_ci([np.zeros(4), np.full(4, 100.0)])
    assert point == lo == hi == pytest.approx(50.0)
    point, lo, hi = report.iqm_ci([np.array([1.0, 2.0, 3.0, 4.0, 10.0])])
    assert lo <= point <= hi and lo < hi


def test_report_keeps_dataset_sources_apart_and_draws_the_grid(tmp_path):
    runs = tmp_path / "runs"
    for i, (src, lv) in enumerate([("builtin:hopper-medium", "medium"), ("minari:mujoco/hopper/medium-v0", "medium"),
                                   ("builtin:hopper-expert", "expert")]):
        d = runs / f"r{i}"
        d.mkdir(parents=True)
        (d / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\n"
                                     "online,0,1,0,10\nonline,1000,1,0,20\n")
        (d / "summary.json").write_text(json.dumps(dict(method="SAC->ACA", env="hopper", level=lv, seed=1,
                                                        dataset=src, final_normalized_score=20.0 + i,
                                                        offline_normalized_score=10.0)))
    p = run_script("report.py", runs, "--out", tmp_path / "rep")
    assert p.returncode == 0, p.stderr[-2000:]
    rows = [r["dataset"] for r in csv.DictReader((tmp_path / "rep" / "table2.csv").open())]
    assert sorted(rows) == ["hopper-expert", "hopper-medium (builtin:hopper-medium)",
                            "hopper-medium (minari:mujoco/hopper/medium-v0)"]
    agg = list(csv.DictReader((tmp_path / "rep" / "aggregate.csv").open()))
    assert agg[0]["runs"] == "3" and float(agg[0]["final_iqm"]) == pytest.approx(21.0)
    assert (tmp_path / "rep" / "figure2.png").stat().st_size > 10_000


def _png_size(path):
    """(width, height) in pixels from a PNG's IHDR chunk."""
    head = Path(path).read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


@pytest.mark.parametrize("datasets,panels", [
    (["hopper-medium", "hopper-expert", "walker2d-medium", "walker2d-expert"], (2, 2)),  # the full grid
    (["hopper-medium", "walker2d-expert"], (1, 2)),  # a diagonal: side by side, not a 2 x 2 grid
    (["hopper-medium", "hopper-expert", "walker2d-expert", "halfcheetah-medium"], (2, 3)),  # 4 of 6: three to a row
])
def test_figure_is_the_level_by_env_grid_only_where_the_datasets_fill_it(tmp_path, datasets, panels):
    runs = tmp_path / "runs"
    for i, ds in enumerate(datasets):
        env, lv = ds.split("-", 1)
        d = runs / f"r{i}"
        d.mkdir(parents=True)
        (d / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\n"
                                     "online,0,1,0,10\nonline,1000,1,0,20\n")
        (d / "summary.json").write_text(json.dumps(dict(method="SAC->ACA", env=env, level=lv, seed=1, dataset=ds,
                                                        final_normalized_score=20.0, offline_normalized_score=10.0)))
    p = run_script("report.py", runs, "--out", tmp_path / "rep")
    assert p.returncode == 0, p.stderr[-2000:]
    rows, cols = panels
    legend_in = 0.22 + 0.15  # one method and the seeds' key: one legend row
    w, h = _png_size(tmp_path / "rep" / "figure2.png")
    assert w == pytest.approx(5.2 * cols * 110, abs=1) and h == pytest.approx((3.1 * rows + legend_in) * 110, abs=1)


def test_track_syncs_tensorboard_to_wandb_offline(tmp_path):
    """wandb.init comes before the SummaryWriter (CleanRL's order), or nothing is synced; a resume
    reuses the same W&B run id."""
    pytest.importorskip("wandb")
    from conftest import write_d4rl

    d = write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    env = {"WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    args = ("sac_ml.py", "--dataset", d, "--env", "hopper", "--eval-every", 500, "--eval-episodes", 1,
            "--run-dir", tmp_path / "r", "--track")
    p = run_script(*args, "--total-steps", 1000, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    files = list((tmp_path / "r" / "wandb").glob("offline-run-*/run-*.wandb"))
    assert files and all(f.read_bytes().count(b"eval/normalized_score") > 0 for f in files)
    run_id = (tmp_path / "r" / "wandb_id").read_text()
    assert files[0].name == f"run-{run_id}.wandb"


def test_iqm_equals_rliables_aggregate_iqm():
    """The written-out IQM against rliable's own (scipy's 25% trimmed mean), for run counts that do
    and do not divide by four."""
    metrics = pytest.importorskip("rliable.metrics")
    import report

    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 5, 7, 10, 13):
        x = rng.normal(50, 20, size=n)
        assert report.iqm(x) == pytest.approx(float(metrics.aggregate_iqm(x)))


def test_policy_fragility_check_shifts_the_mean_by_sigma_times_delta(aligned):
    """checks/policy_fragility.py: at d = 0 the policy's own deterministic score; at d > 0 the
    evaluated action is tanh(mu + sigma delta) with ||delta||^2 = d."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("policy_fragility", ROOT / "checks" / "policy_fragility.py")
    pf = importlib.util.module_from_spec(spec)
    sys.modules["policy_fragility"] = pf  # its dataclass looks its module up there
    spec.loader.exec_module(pf)
    blob = load_checkpoint(aligned)
    actor = aca_online.Actor.from_state(blob["actor_config"], blob["actor"], "cpu")
    obs = torch.randn(7, blob["actor_config"]["obs_dim"])
    delta = torch.tensor([0.3, -0.4, 0.0])
    mu, log_std = actor(obs)
    assert torch.allclose(pf.Shifted(actor, delta).act(obs), torch.tanh(mu + log_std.exp() * delta))
    p = run_script("checks/policy_fragility.py", aligned, "--drifts", 0, 0.25, "--directions", 2, "--episodes", 2)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = [ln.split("|")[1:-1] for ln in p.stdout.splitlines() if "aligned.pt" in ln]
    assert [float(r[1]) for r in rows] == [0.0, 0.25]
    info = check_env_level(blob["meta"]["env"], blob["meta"]["level"])
    rets, _ = evaluate(actor, blob["meta"]["env_id"], 2, seed=0)
    assert float(rows[0][2]) == pytest.approx(normalized_score(float(rets.mean()), info.ref_min, info.ref_max), abs=0.06)
    # two checkpoints of one name in different folders are told apart in the table
    assert pf.labels(["/x/a/r/offline.pt", "/y/b/r/offline.pt", "/y/b/s/offline.pt"]) == [
        "a/r/offline.pt", "b/r/offline.pt", "b/s/offline.pt"]


def test_frozen_critic_ascent_takes_sacs_actor_step_and_starts_from_the_offline_policy(aligned):
    """checks/frozen_critic_ascent.py: one actor step moves every parameter by Adam's first step,
    -lr * g / (|g| + eps), with g the gradient of mean(alpha log pi(a~|s) - min_i Q_i(s,a~)) written
    from the Gaussian density and the tanh Jacobian; the critic does not move. Its table starts at
    the offline policy's own score with drift 0, and the drift grows once the actor steps."""
    import copy
    import importlib.util

    spec = importlib.util.spec_from_file_location("frozen_critic_ascent", ROOT / "checks" / "frozen_critic_ascent.py")
    fca = importlib.util.module_from_spec(spec)
    sys.modules["frozen_critic_ascent"] = fca  # its dataclass looks its module up there
    spec.loader.exec_module(fca)
    off = aligned.parent / "offline.pt"
    blob = load_checkpoint(off)
    actor = aca_online.Actor.from_state(blob["actor_config"], blob["actor"], "cpu")
    ref = copy.deepcopy(actor)
    qf = sac_ml.Twin(blob["actor_config"]["obs_dim"] + blob["actor_config"]["act_dim"])
    qf.load_state_dict(blob["qf"])
    q_before = [p.detach().clone() for p in qf.parameters()]
    alpha, lr = torch.tensor(0.3), 1e-3
    s = torch.randn(32, blob["actor_config"]["obs_dim"])
    torch.manual_seed(5)
    fca.actor_step(actor, qf, alpha, s, torch.optim.Adam(actor.parameters(), lr=lr))
    torch.manual_seed(5)
    mu, log_std = ref(s)
    u = mu + log_std.exp() * torch.randn_like(mu)
    sd = log_std.exp()
    logp = (-0.5 * ((u - mu) / sd) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1) \
        - torch.log(1 - torch.tanh(u) ** 2).sum(-1)
    qv = qf(torch.cat([s, torch.tanh(u)], -1))
    loss = (alpha * logp - torch.minimum(qv[0], qv[1])).mean()
    grads = torch.autograd.grad(loss, list(ref.parameters()))
    for p_new, p_old, gr in zip(actor.parameters(), ref.parameters(), grads):
        step, big = p_new.detach() - p_old.detach(), gr.abs() > 1e-5  # below, g / (|g| + eps) hangs on g's last digits
        assert torch.allclose(step[big], (-lr * gr / (gr.abs() + 1e-8))[big], atol=1e-7, rtol=0)
        assert step.abs().max() <= lr * (1 + 1e-4)
    assert sum(int((g.abs() > 1e-5).sum()) for g in grads) > 0.5 * sum(g.numel() for g in grads)
    assert all(torch.equal(a, b.detach()) for a, b in zip(q_before, qf.parameters()))
    p = run_script("checks/frozen_critic_ascent.py", off, "--steps", 0, 20, "--episodes", 2, "--diag-states", 100)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = [[c.strip() for c in ln.split("|")[1:-1]] for ln in p.stdout.splitlines() if "offline.pt" in ln]
    assert [r[1] for r in rows] == ["0", "20"] and float(rows[0][3]) == 0 and float(rows[1][3]) > 0
    info = check_env_level(blob["meta"]["env"], blob["meta"]["level"])
    rets, _ = evaluate(aca_online.Actor.from_state(blob["actor_config"], blob["actor"], "cpu"), blob["meta"]["env_id"], 2, seed=0)
    assert float(rows[0][2]) == pytest.approx(normalized_score(float(rets.mean()), info.ref_min, info.ref_max), abs=0.06)
    assert_user_error(run_script("checks/frozen_critic_ascent.py", off, "--steps", 20, 0), "increasing step counts")
    assert_user_error(run_script("checks/frozen_critic_ascent.py", aligned), "offline.pt")


def test_critic_calibration_check_returns_and_values_against_direct_formulas(aligned):
    """checks/critic_calibration.py: G_t = sum_k gamma^k r_{t+k} within an episode; of a truncated
    episode only the steps whose unseen tail weighs at most --tail count; the dataset columns are
    min_i Q_i at the data's actions; it reads offline checkpoints and refuses others in one line."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("critic_calibration", ROOT / "checks" / "critic_calibration.py")
    cc = importlib.util.module_from_spec(spec)
    sys.modules["critic_calibration"] = cc  # its dataclass looks its module up there
    spec.loader.exec_module(cc)
    x = np.array([1.0, -2.0, 0.5, 3.0])
    direct = [sum(0.9 ** k * x[t + k] for k in range(len(x) - t)) for t in range(len(x))]
    np.testing.assert_allclose(cc.discounted_returns(x, 0.9), direct)
    assert cc.usable(4, True, 0.5, 0.1).all()
    # step t's unseen tail starts n - t steps on: 0.5^6, 0.5^5, 0.5^4 = 0.0625 <= 0.1 < 0.5^3
    assert cc.usable(6, False, 0.5, 0.1).tolist() == [True, True, True, False, False, False]
    off = aligned.parent / "offline.pt"
    blob = load_checkpoint(off)
    actor = aca_online.Actor.from_state(blob["actor_config"], blob["actor"], "cpu")
    qf = sac_ml.Twin(blob["actor_config"]["obs_dim"] + blob["actor_config"]["act_dim"])
    qf.load_state_dict(blob["qf"])
    ds = checkpoint_dataset(blob, off)
    idx = torch.randperm(len(ds), generator=torch.Generator().manual_seed(3))[:100].numpy()
    with torch.no_grad():
        q_data = qf(torch.cat([torch.as_tensor(ds.observations[idx]), torch.as_tensor(ds.actions[idx])], -1)).min(0).values
    dv = cc.data_values(actor, lambda s, a: qf(torch.cat([s, a], -1)).min(0).values, blob, off, 100, 3)
    assert dv["data"] == pytest.approx(q_data.mean().item(), rel=1e-6)
    p = run_script("checks/critic_calibration.py", off, "--episodes", 2, "--data-states", 100, "--tail", 1.0,
                   "--branches", 3)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = [ln.split("|")[1:-1] for ln in p.stdout.splitlines() if "offline.pt" in ln]
    assert len(rows) == 2 and rows[0][1].strip() == "sac_ml" and rows[1][1].strip() == "3"  # rollouts, branches
    q, g, gb, dq, dqb = (float(c) for c in rows[0][5:10])
    assert dq == pytest.approx(q - g, abs=0.11) and dqb == pytest.approx(q - gb, abs=0.11)
    q_pi, q_uni, gap = (float(rows[1][i]) for i in (2, 4, 6))
    assert gap == pytest.approx(q_pi - q_uni, abs=0.11)
    assert_user_error(run_script("checks/critic_calibration.py", aligned), "offline critic")
    assert_user_error(run_script("checks/critic_calibration.py", off, "--tail", 0), "tail weight")


@pytest.mark.parametrize("unknown", [None, ""])
def test_an_aligned_checkpoint_of_unknown_level_asks_for_level(aligned, tmp_path, unknown):
    """The per-level settings need a level: an aligned checkpoint whose dataset has none (a file
    named neither by D4RL's nor by our scheme, no metadata) is a one-line error asking for --level,
    and --level makes it run."""
    blob = load_checkpoint(aligned)
    blob["meta"]["level"] = unknown
    bad = tmp_path / "aligned.pt"
    torch.save(blob, bad)
    assert_user_error(run_script("aca_online.py", "--ckpt", bad, "--total-steps", 5, "--run-dir", tmp_path / "a"),
                      "pass --level")
    p = run_script("aca_online.py", "--ckpt", bad, "--level", "medium", "--total-steps", 5, "--eval-every", 0,
                   "--eval-episodes", 1, "--run-dir", tmp_path / "b")
    assert p.returncode == 0, p.stderr[-2000:]


def test_the_readmes_results_table_is_the_one_report_py_makes_from_the_committed_runs(tmp_path):
    """The front page's table is generated: regenerating it from the committed run directories (as
    results/regenerate.sh does) gives the README's block and results/report/results_table.md byte for byte."""
    dirs = [*sorted((ROOT / "results/hopper-protocol/runs").glob("hopper-expert__*")),
            ROOT / "results/aca-vs-sac-protocol/runs", ROOT / "results/hopper-expert-table2/runs",
            ROOT / "results/awac-medium/runs"]
    readme = tmp_path / "README.md"
    readme.write_text("<!-- report.py results_table: begin -->\n<!-- report.py results_table: end -->\n")
    p = run_script("report.py", *dirs, "--out", tmp_path / "rep", "--into", readme)
    assert p.returncode == 0, p.stderr[-2000:]
    table = (tmp_path / "rep" / "results_table.md").read_text()
    assert table == (ROOT / "results/report/results_table.md").read_text()
    front = (ROOT / "README.md").read_text()
    begin, end = "<!-- report.py results_table: begin -->\n", "<!-- report.py results_table: end -->"
    assert front.split(begin, 1)[1].split(end, 1)[0] == table
    assert (tmp_path / "rep" / "table2.md").read_text() == (ROOT / "results/report/table2.md").read_text()
    # the study's README carries its own report's table the same way
    study = ROOT / "results/aca-vs-sac-protocol"
    p = run_script("report.py", study / "runs", "--out", tmp_path / "study")
    assert p.returncode == 0, p.stderr[-2000:]
    table = (tmp_path / "study" / "results_table.md").read_text()
    assert (study / "README.md").read_text().split(begin, 1)[1].split(end, 1)[0] == table


def test_report_never_replaces_a_report_of_other_runs_and_writes_nowhere_in_results_by_default(tmp_path):
    """--out holding another report (of other run directories) is refused unless --overwrite, and
    left as it was; the same report again is rewritten; the default --out is ./report, not results/."""
    a, b = tmp_path / "a", tmp_path / "b"
    _fake_run(a, "r1", "SAC->ACA", 1, 50.0, [50, 60])
    _fake_run(b, "r1", "SAC->ACA", 1, 50.0, [50, 70])
    out = tmp_path / "rep"
    assert run_script("report.py", a, "--out", out).returncode == 0
    before = (out / "table2.md").read_text()
    assert_user_error(run_script("report.py", b, "--out", out), "holds the report of", "--overwrite")
    assert (out / "table2.md").read_text() == before
    assert run_script("report.py", a, "--out", out).returncode == 0  # the same report: rewritten
    p = run_script("report.py", b, "--out", out, "--overwrite")
    assert p.returncode == 0 and (out / "table2.md").read_text() != before
    import report

    assert report.Args().out == "report"
