"""Bad input at the edges is one line and exit status 2, never a traceback: seeds and devices out of
range, a policy's log_std floor above its ceiling, empty or malformed files (datasets, checkpoints,
evals.csv, summary.json), a level that contradicts the dataset, a sweep's dataset template, and
--bf16 where the CPU has no native bf16."""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from conftest import ROOT, assert_user_error, run_script
from aca_common.checkpoints import save_checkpoint
from aca_common.cli import UserError, check_bf16
from aca_common.plots import plot_q_vs_action
from aca_common.replay import ReplayBuffer
from aca_common.runs import Run

QUICK = ("--eval-episodes", "1")


@pytest.mark.parametrize("flags, needle", [
    (("--seed", "-1"), "--seed"), (("--seed", "99999999999"), "--seed"),
    (("--device", "foo"), "not a torch device"), (("--device", "meta"), "cpu or cuda"),
    (("--log-std-min", "5"), "--log-std-min")])
def test_flags_out_of_range_are_refused_before_a_run_dir_exists(data, tmp_path, flags, needle):
    run = tmp_path / "r"
    p = run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 5, *QUICK, "--run-dir", run,
                   *flags)
    assert_user_error(p, needle)
    assert not run.exists()


@pytest.mark.parametrize("flags, needle", [
    (("--continue-from", "agent_state.pt", "--snapshot-dir", "s", "--init-alpha", "0.5"), "drop --init-alpha"),
    (("--prefill", "d.hdf5", "--snapshot-dir", "s"), "add --continue-from")])
def test_agent_flags_that_contradict_each_other_are_refused_before_a_run_dir_exists(tmp_path, flags, needle):
    run = tmp_path / "r"
    p = run_script("agents/train_agent.py", *flags, "--run-dir", run)
    assert_user_error(p, needle)
    assert not run.exists()


def test_an_empty_dataset_without_next_observations_is_one_line(tmp_path):
    f = tmp_path / "hopper_medium-v2.hdf5"
    with h5py.File(f, "w") as h:
        for k, shape in (("observations", (0, 11)), ("actions", (0, 3)), ("rewards", (0,)), ("terminals", (0,)),
                         ("timeouts", (0,))):
            h.create_dataset(k, data=np.zeros(shape, np.float32))
    assert_user_error(run_script("sac_ml.py", "--dataset", f, "--env", "hopper", "--total-steps", 5, "--run-dir",
                                 tmp_path / "r"), "no transitions")


def test_a_level_that_contradicts_a_named_dataset_is_refused(tmp_path):
    p = run_script("sac_ml.py", "--dataset", "builtin:hopper-medium", "--level", "expert", "--total-steps", 5,
                   "--run-dir", tmp_path / "r")
    assert_user_error(p, "medium data", "--level expert")


def _edited_checkpoint(offline, tmp_path, edit):
    blob = torch.load(offline / "offline.pt", weights_only=True)
    edit(blob["actor"])
    out = tmp_path / "run" / "offline.pt"
    out.parent.mkdir()
    torch.save(blob, out)
    return out


@pytest.mark.parametrize("what, edit, needle", [
    ("missing tensor", lambda a: a.pop(next(iter(a))), "does not match"),
    ("mis-shaped tensor", lambda a: a.update({k: torch.zeros(3, 3) for k in list(a)[:1]}), "does not match"),
    ("NaN weights", lambda a: a.update({k: torch.full_like(v, float("nan")) for k, v in list(a.items())[:1]}),
     "non-finite")])
def test_a_damaged_policy_in_a_checkpoint_is_one_line(offline, tmp_path, what, edit, needle):
    ckpt = _edited_checkpoint(offline, tmp_path, edit)
    assert_user_error(run_script("align.py", "--ckpt", ckpt, "--diag-samples", 100, "--no-figure"), needle)


def test_resume_with_a_garbage_evals_csv_is_one_line(data, tmp_path):
    run = tmp_path / "r"
    assert run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 10, "--eval-every", 5,
                      *QUICK, "--run-dir", run).returncode == 0
    (run / "summary.json").unlink()
    (run / "evals.csv").write_text("phase,step\noffline,five\n")
    assert_user_error(run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 20,
                                 "--eval-every", 5, *QUICK, "--run-dir", run, "--resume"), "evals.csv")


def _online_run(d, seed=1, summary=None, evals="phase,step,return_mean,return_std,normalized_score\n"
                "offline,0,1,0,10\nonline,0,1,0,10\nonline,5,2,0,20\n"):
    d.mkdir(parents=True)
    (d / "evals.csv").write_text(evals)
    (d / "summary.json").write_text(json.dumps(summary if summary is not None else dict(
        method="AWAC", env="hopper", level="medium", seed=seed, final_normalized_score=20.0,
        offline_normalized_score=10.0)))


def test_report_refuses_bad_summaries_and_evals_and_counts_each_run_once(tmp_path):
    good = tmp_path / "runs" / "a"
    _online_run(good)
    # overlapping folders name the run once; an unfinished online run is listed, not counted
    (tmp_path / "runs" / "b").mkdir()
    (tmp_path / "runs" / "b" / "online.pt").write_bytes(b"x")
    p = run_script("report.py", tmp_path / "runs", good, "--out", tmp_path / "rep")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "not finished" in p.stdout and str(tmp_path / "runs" / "b") in p.stdout
    runs_csv = (tmp_path / "rep" / "runs.csv").read_text().splitlines()
    assert len(runs_csv) == 2, runs_csv
    # the same run copied elsewhere (results/ keeps copies) is counted once too
    import shutil

    shutil.copytree(good, tmp_path / "copy" / "a")
    p = run_script("report.py", tmp_path / "runs", tmp_path / "copy", "--out", tmp_path / "rep-copy")
    assert p.returncode == 0 and "counted once" in p.stdout, p.stdout
    assert len((tmp_path / "rep-copy" / "runs.csv").read_text().splitlines()) == 2
    for i, (summary, evals, needle) in enumerate([
            (None, "", "empty"),
            (None, "phase,step,return_mean,return_std,normalized_score\nonline,3", "truncated"),
            ("null", None, "not a run's summary"),
            (dict(method="AWAC", final_normalized_score=1.0, offline_normalized_score=0.0), None, "seed")]):
        root = tmp_path / f"bad{i}"
        kw = {} if evals is None else dict(evals=evals)
        _online_run(root / "r", summary=None if summary in (None, "null") else summary, **kw)
        if summary == "null":
            (root / "r" / "summary.json").write_text("null")
        assert_user_error(run_script("report.py", root, "--out", tmp_path / f"rep{i}"), needle)
    bad = tmp_path / "bad-diag"
    _online_run(bad / "r")
    (bad / "r" / "diagnostics.csv").write_text("phase,step,drift\nonline,1000,0.5\nonline,20")
    assert_user_error(run_script("report.py", bad, "--out", tmp_path / "rep-diag"), "diagnostics.csv")


def test_sweep_dataset_template_with_an_unknown_field_is_one_line(tmp_path):
    p = run_script("sweep.py", "--methods", "SAC-ACA", "--dataset-template", "data/{env}-{lvl}.hdf5", "--root",
                   tmp_path, "--dry-run")
    assert_user_error(p, "--dataset-template", "{env} and {level}")


def test_bf16_is_refused_where_the_cpu_has_no_native_bf16(monkeypatch):
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    monkeypatch.setattr(sys.modules["aca_common.cli"], "_cpuinfo", lambda field: None)  # no bf16 instructions
    args = SimpleNamespace(bf16=True, force_bf16=False, device="cpu")
    with pytest.raises(UserError, match="AVX2.*drop it"):
        check_bf16(args)
    check_bf16(SimpleNamespace(bf16=True, force_bf16=True, device="cpu"))  # forced
    check_bf16(SimpleNamespace(bf16=False, force_bf16=False, device="cpu"))
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    check_bf16(args)  # native there


def test_capture_video_is_checked_before_training(data, tmp_path):
    """--capture-video where MuJoCo cannot render (here: an unknown GL backend) stops before any
    training with one line, not at the final evaluation."""
    run = tmp_path / "r"
    p = run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 100000, *QUICK,
                   "--capture-video", "--run-dir", run, env=dict(MUJOCO_GL="no-such-backend"))
    assert_user_error(p, "--capture-video")
    assert not (run / "evals.csv").exists()


def test_a_failed_checkpoint_write_is_one_line_and_leaves_no_partial_file(tmp_path, monkeypatch):
    def full_disk(obj, f, *a, **k):
        open(f, "wb").write(b"partial")
        raise RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(UserError, match="cannot write checkpoint.*--resume"):
        save_checkpoint(tmp_path / "offline.pt", "offline", "sac_ml", {}, actor={})
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(UserError, match="cannot write checkpoint"):  # a directory that cannot be made
        (tmp_path / "file").write_text("")
        save_checkpoint(tmp_path / "file" / "offline.pt", "offline", "sac_ml", {}, actor={})


def test_resume_with_a_smaller_buffer_is_one_line():
    rb = ReplayBuffer(2, 1, 10, "cpu")
    rb.add_batch(np.zeros((6, 2)), np.zeros((6, 1)), np.zeros(6), np.zeros((6, 2)), np.zeros(6))
    small = ReplayBuffer(2, 1, 4, "cpu")
    with pytest.raises(UserError, match="--buffer-size 6 or more"):
        small.load_state_dict(rb.state_dict())


def test_a_run_dir_without_room_for_a_checkpoint_is_refused_before_work(tmp_path, monkeypatch):
    import shutil
    from types import SimpleNamespace as NS

    monkeypatch.setattr(shutil, "disk_usage", lambda p: NS(total=1 << 30, used=(1 << 30) - (10 << 20), free=10 << 20))
    with pytest.raises(UserError, match="MiB free"):
        Run(tmp_path / "r", dict(seed=1), "sac_ml")
    assert not (tmp_path / "r").exists()


def test_the_next_command_is_quoted_for_paths_with_spaces(data, tmp_path):
    run = tmp_path / "with space" / "r"
    p = run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 5, "--eval-every", 0, *QUICK,
                   "--run-dir", run)
    assert p.returncode == 0, p.stderr[-2000:]
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("next: "))
    import shlex

    assert shlex.split(line[6:]) == ["python", "align.py", "--ckpt", str(run / "offline.pt")]


def test_awac_logs_its_online_evaluations_after_its_offline_ones(data, tmp_path):
    """AWAC's two phases share one tensorboard axis: online evaluations at offline steps + step."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "r"
    p = run_script("baselines/awac.py", "--dataset", data, "--env", "hopper", "--offline-steps", 20, "--total-steps", 20,
                   "--eval-every", 10, *QUICK, "--run-dir", run)
    assert p.returncode == 0, p.stderr[-2000:]
    acc = EventAccumulator(str(run))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("eval/return_mean")]
    assert steps == [0, 10, 20, 20, 30, 40], steps  # offline 0-20, online 0-20 shifted by 20


@pytest.mark.skipif(importlib.util.find_spec("d3rlpy") is not None, reason="d3rlpy is installed here")
def test_d3rlpy_comparison_without_d3rlpy_says_how_to_install_it(tmp_path):
    """checks/d3rlpy_awac.py reads d3rlpy, which is not a dependency: without it, one line that
    names it and where the install command is, exit status 2, and nothing written."""
    out = tmp_path / "out"
    p = run_script("checks/d3rlpy_awac.py", "--out", out)
    assert_user_error(p, "d3rlpy 1.1", "docstring")
    assert not out.exists()


def test_a_non_finite_critic_is_refused_at_load_naming_the_tensor(offline, tmp_path):
    """Every network of a checkpoint is checked at load, not only the policy: a NaN in R stops
    aca_online.py before any training, with a line naming the tensor."""
    p = run_script("align.py", "--ckpt", offline / "offline.pt", "--run-dir", tmp_path / "al", "--diag-samples", 100,
                   "--no-figure")
    assert p.returncode == 0, p.stderr[-2000:]
    blob = torch.load(tmp_path / "al" / "aligned.pt", weights_only=True)
    name = next(iter(blob["rf"]))
    blob["rf"][name] = torch.full_like(blob["rf"][name], float("nan"))
    bad = tmp_path / "bad" / "aligned.pt"
    bad.parent.mkdir()
    torch.save(blob, bad)
    p = run_script("aca_online.py", "--ckpt", bad, "--total-steps", 5, "--run-dir", tmp_path / "on")
    assert_user_error(p, f"rf.{name}", "non-finite")
    assert not (tmp_path / "on" / "evals.csv").exists()


def test_a_directory_or_a_pickled_payload_as_ckpt_is_named_for_what_it_is(offline, tmp_path):
    assert_user_error(run_script("align.py", "--ckpt", offline), "is a directory", "offline.pt")
    evil = tmp_path / "evil.pt"
    torch.save({"format": "x", "payload": SimpleNamespace(a=1)}, evil)  # an object, pickled
    assert_user_error(run_script("align.py", "--ckpt", evil), "unsafe")


@pytest.mark.parametrize("script", ["baselines/sac.py", "baselines/balanced_replay.py"])
def test_online_baselines_refuse_an_unfinished_offline_checkpoint_unless_told(offline, tmp_path, script):
    blob = torch.load(offline / "offline.pt", weights_only=True)
    blob["step"], blob["total_steps"] = 10, 20  # as a run stopped at its step-10 checkpoint
    part = tmp_path / "off" / "offline.pt"
    part.parent.mkdir()
    torch.save(blob, part)
    assert_user_error(run_script(script, "--ckpt", part, "--total-steps", 5, "--run-dir", tmp_path / "a"),
                      "step 10 of 20", "--allow-partial")
    p = run_script(script, "--ckpt", part, "--total-steps", 5, "--eval-every", 0, "--eval-episodes", 1,
                   "--run-dir", tmp_path / "b", "--allow-partial")
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert "offline 10 of 20 steps" in s["method"] and s["notes"]["unfinished_offline"] == dict(step=10, total_steps=20)
    if script == "baselines/sac.py":  # the checks/ tools read it, and say what it is
        p = run_script("checks/policy_fragility.py", part, "--drifts", 0, "--directions", 1, "--episodes", 1)
        assert p.returncode == 0 and "unfinished offline checkpoint (step 10 of 20)" in p.stderr, p.stderr[-2000:]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_a_first_use_build_stops_the_build_too(tmp_path, sig):
    """SIGTERM or SIGINT to a script building builtin:<env>-<level> on first use reaches the build:
    no make_dataset process is left running, no unfinished file is left in the cache, and one line
    says how to start again (exit 128 + the signal)."""
    cache = tmp_path / "cache"
    env = dict(os.environ, ACA_DATA_DIR=str(cache), ACA_BUILTIN_STEPS="300000", ACA_NO_PROGRESS="1")
    proc = subprocess.Popen([sys.executable, str(ROOT / "sac_ml.py"), "--env", "hopper", "--level", "medium",
                             "--total-steps", "10", "--run-dir", str(tmp_path / "run")], cwd=str(ROOT), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if "building builtin:hopper-medium" in line:
            break
    children = []
    deadline = time.time() + 60
    while not children and time.time() < deadline:  # the build's process, once it has started
        children = [int(c) for t in Path(f"/proc/{proc.pid}/task").iterdir()
                    for c in (t / "children").read_text().split()]
        time.sleep(0.2)
    assert children
    time.sleep(2)  # inside the build
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err[-2000:]
    assert "run the same command again" in err and "Traceback" not in err
    for pid in children:  # reaped by the script: gone
        assert not Path(f"/proc/{pid}").exists()
    assert not [f.name for f in cache.rglob("*") if f.is_file() and not f.name.endswith(".lock")]


@pytest.mark.parametrize("flags, needle", [
    (("--k0", "0.5", "--k-min", "2"), "k schedule"),
    (("--top-n", "3", "--buffer-size", "50"), "prefill would be cut"),
])
def test_an_online_run_that_cannot_follow_its_settings_is_refused(offline, tmp_path, flags, needle):
    p = run_script("align.py", "--ckpt", offline / "offline.pt", "--run-dir", tmp_path / "al", "--diag-samples", 100,
                   "--no-figure")
    assert p.returncode == 0, p.stderr[-2000:]
    assert_user_error(run_script("aca_online.py", "--ckpt", tmp_path / "al" / "aligned.pt", "--total-steps", 5,
                                 "--run-dir", tmp_path / "on", *flags), needle)
    assert not (tmp_path / "on").exists()


@pytest.mark.parametrize("script", ["sac_ml.py", "baselines/cql.py", "baselines/awac.py"])
def test_a_dataset_smaller_than_a_batch_is_refused(tmp_path, script):
    from conftest import write_d4rl

    small = write_d4rl(tmp_path / "hopper_medium-v2.hdf5", n=100)
    assert_user_error(run_script(script, "--dataset", small, "--env", "hopper", "--total-steps", 5,
                                 "--run-dir", tmp_path / "r"), "100 transitions", "--batch-size 256")


def test_figure_1_names_its_axes(tmp_path):
    x = np.linspace(-1, 1, 5)
    names = plot_q_vs_action(tmp_path / "f.png", x, [("dataset", [(x, x, 0.0), (None, x, 0.1)])])
    assert names == [("offline Q", "aligned Q"), ("", "aligned Q")] and (tmp_path / "f.png").stat().st_size > 1000


def test_the_help_names_the_real_default_run_dir_and_no_flag_twice():
    out = run_script("baselines/sac.py", "--help").stdout
    assert "__sac_from_<sac_ml or cql>__" in out and "__sac__<seed>" not in out
    online = run_script("aca_online.py", "--help").stdout
    assert "--no-no-offline-data" not in online and "--no-offline-data" in online
    assert "(unset: the level's)" in " ".join(online.split())  # not a second "(default: ...)" beside tyro's


def test_the_readme_smoke_run_writes_where_it_says():
    """The front page's one-minute run: each script that makes a run directory is given its own
    under runs/smoke*, so that a later protocol run never collides with it."""
    text = (ROOT / "README.md").read_text()
    block = text.split("All three phases end to end", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    lines = [ln for ln in block.splitlines() if ln.startswith("python ")]
    for ln in lines:
        if ln.split()[1] in ("sac_ml.py", "aca_online.py"):
            assert "--run-dir runs/smoke" in ln, ln
    dirs = [ln.split("--run-dir ")[1].split()[0] for ln in lines if "--run-dir" in ln]
    assert len(dirs) == len(set(dirs)) == 2


def test_an_aligned_checkpoint_without_r_says_so(offline, tmp_path):
    p = run_script("align.py", "--ckpt", offline / "offline.pt", "--run-dir", tmp_path / "al", "--diag-samples", 100,
                   "--no-figure")
    assert p.returncode == 0, p.stderr[-2000:]
    blob = torch.load(tmp_path / "al" / "aligned.pt", weights_only=True)
    del blob["rf"]
    torch.save(blob, tmp_path / "al" / "aligned.pt")
    p = run_script("aca_online.py", "--ckpt", tmp_path / "al" / "aligned.pt", "--total-steps", 5, "--run-dir", tmp_path / "on")
    assert_user_error(p, "lacks R (rf)")
    assert "offline Q" not in p.stderr


def test_a_failed_csv_write_leaves_the_old_file_and_no_temporary_one(tmp_path, monkeypatch):
    """A full disk while evals.csv is rewritten: one line naming the file, the old file as it was,
    no .tmp left beside it."""
    from aca_common import runs

    f = tmp_path / "evals.csv"
    runs.write_csv(f, ["a"], [{"a": 1}])
    before = f.read_text()
    real_replace = os.replace

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(runs.os, "replace", full_disk)
    with pytest.raises(UserError, match="cannot write .*evals.csv: No space left on device; free disk space"):
        runs.write_csv(f, ["a"], [{"a": 2}])
    monkeypatch.setattr(runs.os, "replace", real_replace)
    assert f.read_text() == before and [p.name for p in tmp_path.iterdir()] == ["evals.csv"]


def test_capture_video_without_an_mp4_writer_is_one_line_with_its_install_command(monkeypatch, tmp_path):
    import imageio.v3 as iio

    from aca_common import envs

    def no_writer(*a, **k):
        raise ValueError("Could not find a backend to open `x.mp4` with iomode `w`.\nBased on the extension, ...")

    class Frames:  # an env that renders without a GL context (this machine may have none)
        metadata = {"render_fps": 30}
        action_space = SimpleNamespace(shape=(3,))

        def reset(self, seed=None):
            return np.zeros(11), {}

        def step(self, a):
            return np.zeros(11), 0.0, True, False, {}

        def render(self):
            return np.zeros((4, 4, 3), dtype=np.uint8)

        def close(self):
            pass

    monkeypatch.setattr(envs, "gym_module", lambda: SimpleNamespace(make=lambda *a, **k: Frames()))
    monkeypatch.setattr(iio, "imwrite", no_writer)
    with pytest.raises(UserError) as e:
        envs.record_video(None, "Hopper-v4", tmp_path / "v.mp4", max_steps=1)
    msg = str(e.value)
    assert "\n" not in msg and "pip install 'imageio[ffmpeg]'" in msg and "drop --capture-video" in msg
