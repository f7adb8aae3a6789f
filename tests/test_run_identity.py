"""A run directory belongs to one run: --resume continues only the run its record names (the same
script, input checkpoint by content, dataset and flags but the safe ones), never deletes another
script's results, and tensorboard gets no point twice."""

import json

import pytest

from conftest import ROOT, assert_user_error, run_script
from aca_common import checkpoints, runs

QUICK = ("--eval-episodes", "1")


@pytest.fixture(scope="module")
def aligned_offline(offline):
    """The module's finished offline run with its aligned checkpoint beside it (align.py's default place)."""
    al = run_script("align.py", "--ckpt", offline / "offline.pt", "--diag-samples", 100, "--no-figure")
    assert al.returncode == 0, al.stderr[-2000:]
    return offline


def snapshot(d):
    return {f.name: (f.stat().st_mtime_ns, f.stat().st_size) for f in d.iterdir() if f.name != ".lock"}


def sac_ml(data, run, *extra):
    return run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--eval-every", 10, *QUICK,
                      "--run-dir", run, *extra)


def test_resume_into_another_scripts_run_dir_is_refused_and_deletes_nothing(data, aligned_offline, tmp_path):
    before = snapshot(aligned_offline)
    # an online phase resumed into the offline run's directory (where its input lives)
    off = aligned_offline
    p = run_script("aca_online.py", "--ckpt", off / "aligned.pt", "--run-dir", off, "--resume", "--total-steps", 5,
                   *QUICK)
    assert_user_error(p, "sac_ml", "another --run-dir")
    assert snapshot(aligned_offline) == before
    # an offline script resumed into a finished online run's directory
    online = tmp_path / "online"
    p = run_script("aca_online.py", "--ckpt", aligned_offline / "aligned.pt", "--run-dir", online, "--total-steps", 5,
                   "--eval-every", 0, *QUICK)
    assert p.returncode == 0, p.stderr[-2000:]
    before = snapshot(online)
    assert_user_error(sac_ml(data, online, "--total-steps", 10, "--resume"), "aca_online", "another --run-dir")
    assert snapshot(online) == before
    # --overwrite replaces only a run of the same script
    assert_user_error(sac_ml(data, online, "--total-steps", 10, "--overwrite"), "aca_online")
    assert snapshot(online) == before


def test_a_directory_without_a_record_is_resumed_only_where_its_files_are_this_scripts(data, aligned_offline, tmp_path):
    run = tmp_path / "legacy"
    assert sac_ml(data, run, "--total-steps", 20).returncode == 0
    (run / "run.json").unlink()  # a run made before records existed
    (run / "summary.json").unlink()
    p = sac_ml(data, run, "--total-steps", 30, "--resume")
    assert p.returncode == 0 and "resumed" in p.stdout, p.stderr[-2000:]
    assert json.loads((run / "run.json").read_text())["script"] == "sac_ml"  # adopted
    # the offline dir holds aligned.pt (align.py's) and offline.pt: not aca_online's own
    (aligned_offline / "run.json").rename(aligned_offline / "run.json.bak")
    try:
        before = snapshot(aligned_offline)
        p = run_script("aca_online.py", "--ckpt", aligned_offline / "aligned.pt", "--run-dir", aligned_offline,
                       "--resume", "--total-steps", 5, *QUICK)
        assert_user_error(p, "did not write")
        assert snapshot(aligned_offline) == before
    finally:
        (aligned_offline / "run.json.bak").rename(aligned_offline / "run.json")


def test_resume_with_changed_flags_or_another_input_is_refused(data, aligned_offline, tmp_path):
    run = tmp_path / "r"
    assert sac_ml(data, run, "--total-steps", 20).returncode == 0
    (run / "summary.json").unlink()  # as if interrupted after its last checkpoint
    before = snapshot(run)
    for flag, value in (("--batch-size", 64), ("--seed", 2), ("--gamma", 0.9), ("--lambda-form", "paper"),
                        ("--z-target", "code"), ("--update-order", "paper")):
        assert_user_error(sac_ml(data, run, "--total-steps", 30, "--resume", flag, value), flag)
    assert snapshot(run) == before
    # the safe ones may change
    p = sac_ml(data, run, "--total-steps", 30, "--resume", "--eval-episodes", 2, "--threads", 1)
    assert p.returncode == 0, p.stderr[-2000:]
    # another input checkpoint (other content) under the same run dir
    online = tmp_path / "online"
    assert run_script("aca_online.py", "--ckpt", aligned_offline / "aligned.pt", "--run-dir", online, "--total-steps", 4,
                      "--eval-every", 0, "--ckpt-every", 2, *QUICK).returncode == 0
    (online / "summary.json").unlink()
    other = tmp_path / "other"
    assert sac_ml(data, other, "--total-steps", 10, "--seed", 3).returncode == 0
    assert run_script("align.py", "--ckpt", other / "offline.pt", "--diag-samples", 100,
                      "--no-figure").returncode == 0
    p = run_script("aca_online.py", "--ckpt", other / "aligned.pt", "--run-dir", online, "--total-steps", 6,
                   "--resume", *QUICK)
    assert_user_error(p, "was started from", "other content")
    # the same content at another path is the same input
    copy = tmp_path / "copy" / "aligned.pt"
    copy.parent.mkdir()
    copy.write_bytes((aligned_offline / "aligned.pt").read_bytes())
    p = run_script("aca_online.py", "--ckpt", copy, "--run-dir", online, "--total-steps", 6, "--eval-every", 0,
                   "--ckpt-every", 2, "--resume", *QUICK)
    assert p.returncode == 0, p.stderr[-2000:]


def scalars(run, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run))
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


def test_tensorboard_holds_no_point_twice_after_resume_and_overwrite_drops_old_events(data, tmp_path):
    run = tmp_path / "r"
    assert sac_ml(data, run, "--total-steps", 20).returncode == 0
    (run / "summary.json").unlink()
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(str(run))  # points a killed run logged past its last checkpoint (step 20)
    for step in (30, 40):
        w.add_scalar("eval/return_mean", -1.0, step)
    w.close()
    p = sac_ml(data, run, "--total-steps", 40, "--resume")
    assert p.returncode == 0, p.stderr[-2000:]
    steps = scalars(run, "eval/return_mean")
    assert steps == [0, 10, 20, 30, 40], steps
    p = sac_ml(data, run, "--total-steps", 20, "--overwrite")
    assert p.returncode == 0, p.stderr[-2000:]
    assert len(list(run.glob("events.out.tfevents.*"))) == 1
    assert scalars(run, "eval/return_mean") == [0, 10, 20]


def test_a_refused_run_leaves_no_events_file(data, tmp_path):
    run = tmp_path / "r"
    assert sac_ml(data, run, "--total-steps", 10).returncode == 0
    n = len(list(run.glob("events.out.tfevents.*")))
    assert_user_error(sac_ml(data, run, "--total-steps", 10), "already holds a run")
    assert_user_error(sac_ml(data, run, "--total-steps", 20, "--resume", "--batch-size", 7), "--batch-size")
    assert len(list(run.glob("events.out.tfevents.*"))) == n


def test_a_corrupt_record_is_one_line(data, tmp_path):
    run = tmp_path / "r"
    assert sac_ml(data, run, "--total-steps", 10).returncode == 0
    (run / "run.json").write_text("{trunc")
    assert_user_error(sac_ml(data, run, "--total-steps", 20, "--resume"), "run.json", "not a run record")
    p = sac_ml(data, run, "--total-steps", 10, "--overwrite")  # what the message offers works
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads((run / "run.json").read_text())["script"] == "sac_ml"


def test_record_names_script_inputs_data_and_flags(data, aligned_offline):
    rec = json.loads((aligned_offline / "run.json").read_text())
    assert rec["script"] == "sac_ml" and rec["checkpoints"] == ["offline.pt"] and rec["inputs"] == []
    assert rec["data"]["file"] == data.name and rec["data"]["transitions"] == 600
    assert rec["flags"]["total_steps"] == 20 and rec["flags"]["seed"] == 1
    assert set(runs.SAFE_ON_RESUME) >= {"total_steps", "eval_episodes", "threads", "device"}


def test_record_and_summary_name_the_commit_versions_and_device(data, aligned_offline):
    """run.json and summary.json say what made the run: this checkout's git commit (and whether its
    tracked files differ), the package versions, the device and torch's CPU capability."""
    import subprocess

    import gymnasium
    import mujoco
    import numpy
    import torch

    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    for name in ("run.json", "summary.json"):
        prov = json.loads((aligned_offline / name).read_text())["provenance"]
        assert prov["git_commit"] == (head or None) and isinstance(prov["git_dirty"], (bool, type(None)))
        assert prov["versions"]["torch"] == torch.__version__ and prov["versions"]["numpy"] == numpy.__version__
        assert prov["versions"]["gymnasium"] == gymnasium.__version__ and prov["versions"]["mujoco"] == mujoco.__version__
        assert prov["device"] == "cpu" and prov["cpu_capability"] == torch.backends.cpu.get_cpu_capability()


def test_align_refuses_an_unfinished_offline_checkpoint_unless_told(data, tmp_path):
    run = tmp_path / "off"
    assert sac_ml(data, run, "--total-steps", 20, "--ckpt-every", 10).returncode == 0
    blob = checkpoints.load_checkpoint(run / "offline.pt")
    blob["step"] = 10  # as a run stopped at its step-10 checkpoint
    import torch

    torch.save(blob, run / "offline.pt")
    assert_user_error(run_script("align.py", "--ckpt", run / "offline.pt", "--diag-samples", 100, "--no-figure"),
                      "step 10 of 20", "--allow-partial")
    p = run_script("align.py", "--ckpt", run / "offline.pt", "--diag-samples", 100, "--no-figure", "--allow-partial")
    assert p.returncode == 0, p.stderr[-2000:]


def test_align_z_fit_stops_on_sigterm_with_a_checkpoint_and_resumes_only_its_own_input(data, tmp_path):
    import signal
    import subprocess
    import sys
    from conftest import BASE_ENV, ROOT, wait_until

    a, b = tmp_path / "a", tmp_path / "b"
    for d, seed in ((a, 1), (b, 2)):
        assert sac_ml(data, d, "--total-steps", 10, "--seed", seed).returncode == 0
    out = tmp_path / "aligned"

    def align(ckpt_every):
        return [sys.executable, str(ROOT / "align.py"), "--ckpt", str(a / "offline.pt"), "--refine-steps", "1000000",
                "--ckpt-every", ckpt_every, "--diag-samples", "100", "--no-figure", "--run-dir", str(out)]
    cmd = align("0")
    proc = subprocess.Popen(align("200"), cwd=str(ROOT), env=BASE_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    wait_until((out / "align_zfit.pt").exists, proc)  # the fit is under way (its step-200 checkpoint), however slow the start
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM and "SIGTERM: stopped at step" in stdout, (stdout, stderr[-2000:])
    said = int(stdout.split("SIGTERM: stopped at step ")[1].split(";")[0])
    step = checkpoints.load_checkpoint(out / "align_zfit.pt", phases=("zfit",))["step"]
    assert step == said >= 200  # the checkpoint is the one the signal wrote, not the periodic one
    # another offline checkpoint into the same Z fit: refused, the fit kept
    p = run_script("align.py", "--ckpt", b / "offline.pt", "--refine-steps", step + 20, "--diag-samples", 100,
                   "--no-figure", "--run-dir", out, "--resume")
    assert_user_error(p, "was started from")
    assert (out / "align_zfit.pt").is_file()
    p = run_script("align.py", "--ckpt", a / "offline.pt", "--refine-steps", 1000000, "--ckpt-every", 0,
                   "--diag-samples", 100, "--no-figure", "--run-dir", out, "--resume", "--z-lr", 1e-3)
    assert_user_error(p, "--z-lr")
    # a second align.py into a directory in use is refused
    proc = subprocess.Popen(cmd + ["--resume"], cwd=str(ROOT), env=BASE_ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        # the first one holds the lock (its pid in .lock), however slow its start
        wait_until(lambda: (out / ".lock").read_text().strip() == str(proc.pid), proc, 120)
        assert_user_error(run_script(*cmd[1:], "--resume"), "in use by process")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=120)


def test_a_run_on_built_data_names_the_behaviour_snapshots_it_came_from(tiny_data, tmp_path):
    import h5py

    f = tiny_data / "hopper-medium.hdf5"
    with h5py.File(f, "r") as h:
        expect = json.loads(h["metadata"].attrs["provenance"])["snapshots"]
    p = run_script("sac_ml.py", "--dataset", f, "--env", "hopper", "--total-steps", 5, "--eval-every", 0, *QUICK,
                   "--run-dir", tmp_path / "r")
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["data"]["snapshots"] == expect and expect and all(s.startswith("policy_") for s in expect)


def test_overwriting_an_offline_run_moves_its_alignment_aside_and_online_names_a_changed_offline_pt(data, tmp_path):
    """sac_ml.py --overwrite never leaves the old aligned.pt beside the new offline.pt: it moves
    align.py's outputs into superseded/<time>/ and says so. An aligned.pt whose offline.pt has been
    continued since still runs, with one line naming both files and the command that aligns again,
    and the online run's record keeps the fact."""
    run = tmp_path / "off"
    assert sac_ml(data, run, "--total-steps", 20).returncode == 0
    al = run_script("align.py", "--ckpt", run / "offline.pt", "--diag-samples", 100, "--no-figure")
    assert al.returncode == 0, al.stderr[-2000:]
    import shutil

    kept = tmp_path / "kept.pt"
    shutil.copy(run / "aligned.pt", kept)
    p = sac_ml(data, run, "--total-steps", 30, "--resume")  # offline.pt moves on; aligned.pt stays
    assert p.returncode == 0, p.stderr[-2000:]
    online = tmp_path / "online"
    p = run_script("aca_online.py", "--ckpt", run / "aligned.pt", "--run-dir", online, "--total-steps", 5,
                   "--eval-every", 0, *QUICK)
    assert p.returncode == 0, p.stderr[-2000:]
    line = next(ln for ln in p.stdout.splitlines() if "has changed since" in ln)
    assert str(run / "offline.pt") in line and str(run / "aligned.pt") in line and "align.py --ckpt" in line
    for name in ("run.json", "summary.json"):
        assert "offline_changed_since_alignment" in json.loads((online / name).read_text())["notes"]
    p = sac_ml(data, run, "--total-steps", 20, "--overwrite")
    assert p.returncode == 0, p.stderr[-2000:]
    assert not (run / "aligned.pt").exists() and not (run / "align.json").exists()
    aside = next((run / "superseded").iterdir())
    assert (aside / "aligned.pt").read_bytes() == kept.read_bytes() and (aside / "align.json").is_file()
    assert "superseded" in p.stdout


def test_align_run_dir_follows_the_ownership_rules(data, aligned_offline, tmp_path):
    """align.py --run-dir writes beside its own offline.pt or into a directory of its own, never into
    another run's directory (an online run's, another offline run's), with or without --overwrite."""
    other = tmp_path / "other_offline"
    assert sac_ml(data, other, "--total-steps", 10).returncode == 0
    online = tmp_path / "online"
    p = run_script("aca_online.py", "--ckpt", aligned_offline / "aligned.pt", "--run-dir", online, "--total-steps", 5,
                   "--eval-every", 0, *QUICK)
    assert p.returncode == 0, p.stderr[-2000:]
    for d in (other, online):
        before = snapshot(d)
        for extra in ((), ("--overwrite",)):
            assert_user_error(run_script("align.py", "--ckpt", aligned_offline / "offline.pt", "--run-dir", d,
                                         "--diag-samples", 100, "--no-figure", *extra), "holds another run", "--run-dir")
        assert snapshot(d) == before
    p = run_script("align.py", "--ckpt", aligned_offline / "offline.pt", "--run-dir", tmp_path / "own",
                   "--diag-samples", 100, "--no-figure")
    assert p.returncode == 0 and (tmp_path / "own" / "aligned.pt").is_file(), p.stderr[-2000:]
