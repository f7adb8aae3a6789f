"""What a run records: CleanRL's tensorboard names (charts/episodic_return of training episodes,
charts/SPS), every flag in summary.json, progress lines in logs, and --capture-video."""

import json

import pytest

from conftest import assert_user_error, run_script, write_d4rl
from aca_common import runs


@pytest.fixture(scope="module")
def online_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("log")
    d = write_d4rl(root / "hopper_medium-v2.hdf5")
    assert run_script("sac_ml.py", "--dataset", d, "--env", "hopper", "--total-steps", 10, "--eval-every", 0,
                      "--eval-episodes", 1, "--run-dir", root / "off").returncode == 0
    p = run_script("baselines/sac.py", "--ckpt", root / "off" / "offline.pt", "--total-steps", 1200, "--eval-every", 600,
                   "--eval-episodes", 1, "--run-dir", root / "on")
    assert p.returncode == 0, p.stderr[-2000:]
    return root


def test_tensorboard_names_mean_what_they_mean_in_cleanrl(online_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(online_run / "on"))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    assert {"charts/episodic_return", "charts/SPS", "eval/normalized_score", "losses/qf_loss"} <= tags
    assert "charts/train_episodic_return" not in tags
    train = [e.value for e in ea.Scalars("charts/episodic_return")]
    evals = [e.value for e in ea.Scalars("eval/return_mean")]
    assert len(train) > len(evals)  # training episodes, not the three evaluations
    assert min(e.step for e in ea.Scalars("losses/qf_loss")) < 1000  # logged from the first updates
    assert all(e.value > 0 for e in ea.Scalars("charts/SPS"))


def test_summary_carries_every_flag(online_run):
    s = json.loads((online_run / "on" / "summary.json").read_text())
    assert s["args"]["total_steps"] == 1200 and s["args"]["eval_every"] == 600 and "carry_optimizers" in s["args"]


def test_progress_lines_for_logs(capsys):
    bar = runs.LineProgress(1000, 0, "sac_ml", every_s=0.0)
    bar.set_postfix(score="12.5")
    bar.update(250)
    out = capsys.readouterr().out
    assert out.startswith("sac_ml: step 250/1000 (25.0%)") and "score 12.5" in out and "ETA" in out


def test_capture_video_writes_mp4_or_says_why(tmp_path):
    d = write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    p = run_script("sac_ml.py", "--dataset", d, "--env", "hopper", "--total-steps", 10, "--eval-every", 5,
                   "--eval-episodes", 1, "--run-dir", tmp_path / "r", "--capture-video")
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:  # no encoder: one line that says what to install
        return assert_user_error(p, "--capture-video")
    if p.returncode == 2:  # no GL context on this machine: one line that says so
        return assert_user_error(p, "render")
    assert p.returncode == 0, p.stderr[-2000:]
    vids = sorted(f.name for f in (tmp_path / "r" / "videos").iterdir())
    assert vids == ["offline-0000000.mp4", "offline-0000010.mp4"]
    assert all((tmp_path / "r" / "videos" / v).stat().st_size > 1000 for v in vids)


def test_episodes_log_each_finished_episode_and_keep_truncation_non_terminal():
    """A scripted env ends its first episode by termination after 2 steps and its second by a
    time-limit truncation after 3; rewards are 1, 2, 3, ...: the logged returns are 1+2 and 3+4+5,
    the lengths 2 and 3, at the env step (plus the offset) where each episode ended; the transition
    returned is (obs after, reward, terminated, truncated), and `obs` is the reset's after an end."""

    class Scripted:
        ends = {2: (True, False), 5: (False, True)}  # step count -> (terminated, truncated)

        def __init__(self):
            self.t, self.resets = 0, []

        def reset(self, seed=None):
            self.resets.append(seed)
            return f"o{self.t}", {}

        def step(self, action):
            self.t += 1
            term, trunc = self.ends.get(self.t, (False, False))
            return f"o{self.t}", float(self.t), term, trunc, {}

    class Log:
        def __init__(self):
            self.rows = []

        def log_many(self, values, step):
            self.rows.append((step, values))

    env, log = Scripted(), Log()
    ep = runs.Episodes(env, log, seed=7, log_offset=100)
    before, out = [], []
    for i in range(5):
        before.append(ep.obs)
        out.append(ep.step(f"a{i}", i))
    assert env.resets == [7, None, None]
    assert [o[2] for o in out] == [False, True, False, False, False]  # terminated
    assert [o[3] for o in out] == [False, False, False, False, True]  # truncated, reported apart
    assert out[0] == ("o1", 1.0, False, False) and before[2] == "o2"  # after a reset, obs is the reset's
    assert log.rows == [(101, {"charts/episodic_return": 3.0, "charts/episodic_length": 2}),
                        (104, {"charts/episodic_return": 12.0, "charts/episodic_length": 3})]
    assert ep.ret == 0.0 and ep.len == 0


def test_run_scalars_reads_each_step_from_the_latest_event_file_beside_the_first_phases_score(tmp_path):
    """checks/run_scalars.py: the tag's value at each asked step (a resumed run's later event file
    wins where both logged it), the first phase's evaluation at that step, "-" where either is
    missing; a directory without evals.csv is a one-line error."""
    import os
    import time
    from torch.utils.tensorboard import SummaryWriter
    run = tmp_path / "r__awac__1"
    run.mkdir()
    w = SummaryWriter(str(run), filename_suffix=".a")
    for step, v in [(1000, 1.5), (2000, 2.5)]:
        w.add_scalar("losses/qf_values", v, step)
    w.close()
    w = SummaryWriter(str(run), filename_suffix=".b")
    w.add_scalar("losses/qf_values", 7.0, 2000)  # the resumed start logs 2000 again
    w.close()
    for f, t in ((next(run.glob("*.a")), 1700000000), (next(run.glob("*.b")), 1700000100)):  # start times in the names
        parts = f.name.split(".")
        f.rename(run / ".".join(parts[:3] + [str(t)] + parts[4:]))
    later = next(run.glob("*1700000100*"))
    os.utime(later, (time.time() - 600, time.time() - 600))  # a checkout's times say nothing: the names decide
    (run / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\n"
                                   "offline,1000,10,0,12.34\noffline,3000,10,0,5\nonline,2000,10,0,99\n")
    (run / "summary.json").write_text(json.dumps({"method": "AWAC [batch_size=1024]", "seed": 1}))
    p = run_script("checks/run_scalars.py", run, "--steps", 1000, 2000, 3000)
    assert p.returncode == 0, p.stderr
    row = [line for line in p.stdout.splitlines() if line.startswith("| AWAC")]
    assert row == ["| AWAC [batch_size=1024], seed 1 | 1.5 (12.3) | 7 (-) | - (5.0) |"], p.stdout
    assert_user_error(run_script("checks/run_scalars.py", tmp_path), "no evals.csv")


def test_eval_spans_sums_up_each_span_of_the_chosen_phase(tmp_path):
    """checks/eval_spans.py: per span A:B (both ends included) the mean score, how many fall below
    the threshold and the lowest, over the chosen phase only; the mean of the last N; a bad span
    and a run without evaluations of that phase are one-line errors."""
    run = tmp_path / "r__sac_from_cql__1"
    run.mkdir()
    online = [(1000, 100.0), (2000, 80.0), (3000, 95.0), (4000, 30.0), (5000, 99.0)]
    (run / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\noffline,1000,1,0,5\n"
                                   + "".join(f"online,{t},1,0,{v}\n" for t, v in online))
    (run / "summary.json").write_text(json.dumps({"method": "CQL->SAC", "seed": 1}))
    p = run_script("checks/eval_spans.py", run, "--spans", "1000:2000", "3000:5000", "--below", 90, "--last", 2)
    assert p.returncode == 0, p.stderr
    row = [line for line in p.stdout.splitlines() if line.startswith("| CQL->SAC")]
    # (100 + 80) / 2 = 90.0, one below 90; (95 + 30 + 99) / 3 = 74.67, one below; the last two: (30 + 99) / 2
    assert row == ["| CQL->SAC, seed 1 | 90.0 (1 of 2 below 90; min 80.0) | 74.7 (1 of 3 below 90; min 30.0) | 64.5 |"], p.stdout
    other = tmp_path / "o__sac_from_sac_ml__1"  # a run of another dataset: each row then names its dataset
    other.mkdir()
    (other / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\nonline,1000,1,0,50\n")
    (other / "summary.json").write_text(json.dumps({"method": "SAC->SAC", "seed": 1, "env": "walker2d", "level": "medium"}))
    (run / "summary.json").write_text(json.dumps({"method": "CQL->SAC", "seed": 1, "env": "hopper", "level": "expert"}))
    p = run_script("checks/eval_spans.py", run, other, "--spans", "1000:2000", "--last", 0)
    assert p.returncode == 0, p.stderr
    assert [ln.split(" | ")[0] for ln in p.stdout.splitlines()[2:]] == ["| hopper-expert CQL->SAC, seed 1",
                                                                     "| walker2d-medium SAC->SAC, seed 1"], p.stdout
    p = run_script("checks/eval_spans.py", run, "--spans", "1000:2000", "--last", 0)  # one dataset: not named
    assert p.stdout.splitlines()[2].startswith("| CQL->SAC, seed 1 | "), p.stdout
    assert_user_error(run_script("checks/eval_spans.py", run, "--spans", "3000-5000"), "two step numbers")
    assert_user_error(run_script("checks/eval_spans.py", run, "--phase", "aligned"), "no aligned evaluations")
