"""Nothing a user has is lost: --overwrite replaces only a script's own outputs, one writer per
run directory, sweep re-runs continue every step, env identity beyond dims, every numeric flag
checked before work starts, resume edge cases, SIGINT / SIGTERM, and OS errors as one line."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from conftest import ROOT, assert_user_error, run_script, wait_until, write_d4rl
from aca_common import checkpoints, cli, runs

QUICK = ("--eval-episodes", "1")
ENV = dict(os.environ, ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")


def start(script, *args):
    return subprocess.Popen([sys.executable, str(ROOT / script), *map(str, args)], cwd=str(ROOT), env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def test_overwrite_replaces_only_own_outputs(data, offline, tmp_path):
    run = tmp_path / "r"
    args = ("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 10, "--eval-every", 0, *QUICK,
            "--run-dir", run)
    assert run_script(*args).returncode == 0
    (run / "notes.txt").write_text("mine")
    (run / "aligned.pt").write_bytes(b"another phase's file")
    p = run_script(*args, "--overwrite")
    assert p.returncode == 0, p.stderr[-2000:]
    assert (run / "notes.txt").read_text() == "mine"  # not this script's: kept
    # what align.py made from the replaced run is moved aside, not left beside the new offline.pt
    assert not (run / "aligned.pt").exists()
    assert next((run / "superseded").iterdir()).joinpath("aligned.pt").read_bytes() == b"another phase's file"
    assert "replacing" in p.stdout and "other files are kept" in p.stdout and "superseded" in p.stdout
    # an online phase refuses to overwrite the directory its input checkpoint lives in
    al = run_script("align.py", "--ckpt", offline / "offline.pt", "--diag-samples", 100, "--no-figure")
    assert al.returncode == 0, al.stderr[-2000:]
    before = sorted(p.name for p in offline.iterdir())
    assert_user_error(run_script("aca_online.py", "--ckpt", offline / "aligned.pt", "--run-dir", offline,
                                 "--overwrite", "--total-steps", 5, *QUICK), "input")
    assert sorted(p.name for p in offline.iterdir()) == before


def test_one_writer_per_run_dir(data, tmp_path):
    run = tmp_path / "r"
    first = start("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 100_000, "--eval-every", 10,
                  *QUICK, "--run-dir", run)
    try:
        wait_until((run / "evals.csv").exists, first)
        p = run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 10, *QUICK,
                       "--run-dir", run, "--resume")
        assert_user_error(p, f"in use by process {first.pid}")
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    # a killed holder releases the lock: the run can be resumed (here: started over)
    p = run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 10, "--eval-every", 0, *QUICK,
                   "--run-dir", run, "--resume")
    assert p.returncode == 0, p.stderr[-2000:]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_writes_a_checkpoint_then_resume_continues(data, tmp_path, sig):
    run = tmp_path / "r"
    proc = start("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 100_000, "--eval-every", 20,
                 "--ckpt-every", 0, *QUICK, "--run-dir", run)
    wait_until((run / "evals.csv").exists, proc)
    time.sleep(0.5)
    os.kill(proc.pid, sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, (out[-1000:], err[-1000:])
    assert "Traceback" not in err and f"{signal.Signals(sig).name}: stopped at step" in out
    st = checkpoints.load_checkpoint(run / "offline.pt")
    assert st["step"] > 0
    p = run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", st["step"] + 10,
                   "--eval-every", 20, *QUICK, "--run-dir", run, "--resume")
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"resumed {run / 'offline.pt'} at step {st['step']}" in p.stdout


def test_resume_edge_cases(data, offline, tmp_path):
    args = ("sac_ml.py", "--dataset", data, "--env", "hopper", *QUICK, "--run-dir", offline)
    stamp = {f.name: f.stat().st_mtime_ns for f in offline.iterdir() if f.name != ".lock"}
    p = run_script(*args, "--total-steps", 20, "--resume")
    assert p.returncode == 0 and "finished run" in p.stdout, (p.stdout, p.stderr[-1000:])
    assert {f.name: f.stat().st_mtime_ns for f in offline.iterdir() if f.name in stamp} == stamp  # nothing changed
    assert_user_error(run_script(*args, "--resume", "--overwrite"), "contradict")
    # fewer steps than the checkpoint holds
    run = tmp_path / "r"
    assert run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 40, "--ckpt-every", 20,
                      "--eval-every", 0, *QUICK, "--run-dir", run).returncode == 0
    (run / "summary.json").unlink()  # as if it had been interrupted after its step-40 checkpoint
    assert_user_error(run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 20, *QUICK,
                                 "--run-dir", run, "--resume"), "past --total-steps")


def test_checkpoint_from_another_env_with_the_same_dims_is_refused(tmp_path):
    walker = write_d4rl(tmp_path / "walker2d_medium-v2.hdf5", n=400, obs_dim=17, act_dim=6)
    cheetah = write_d4rl(tmp_path / "halfcheetah_medium-v2.hdf5", n=400, obs_dim=17, act_dim=6, seed=1)
    off = tmp_path / "off"
    p = run_script("sac_ml.py", "--dataset", walker, "--env", "walker2d", "--total-steps", 10, "--eval-every", 0,
                   *QUICK, "--run-dir", off)
    assert p.returncode == 0, p.stderr[-2000:]
    assert_user_error(run_script("baselines/sac.py", "--ckpt", off / "offline.pt", "--dataset", cheetah,
                                 "--env", "halfcheetah", "--total-steps", 5, *QUICK, "--run-dir", tmp_path / "x"),
                      "trained on Walker2d")
    assert_user_error(run_script("align.py", "--ckpt", off / "offline.pt", "--dataset", cheetah, "--env",
                                 "halfcheetah"), "trained on Walker2d")
    # --env alone is compared with the checkpoint's env before any dataset of that env is looked up
    assert_user_error(run_script("baselines/sac.py", "--ckpt", off / "offline.pt", "--env", "halfcheetah",
                                 "--total-steps", 5, *QUICK, "--run-dir", tmp_path / "y"), "trained on Walker2d")


@pytest.mark.parametrize("script,flag,value", [
    ("sac_ml.py", "--eval-episodes", 0), ("sac_ml.py", "--total-steps", -5), ("sac_ml.py", "--batch-size", 0),
    ("sac_ml.py", "--gamma", 1.5), ("baselines/sac.py", "--buffer-size", 0), ("baselines/sac.py", "--tau", 0),
    ("make_dataset.py", "--steps-per-level", 0), ("sweep.py", "--workers", 0), ("sweep.py", "--offline-steps", -1),
    ("baselines/cql.py", "--critic-lr", -1e-4), ("sac_ml.py", "--eval-every", -1)])
def test_every_numeric_flag_is_checked_before_work(script, flag, value, tmp_path):
    extra = ("--ckpt", tmp_path / "none.pt") if script in ("aca_online.py",) else ()
    p = run_script(script, *extra, flag, value, "--run-dir" if script.endswith(("sac_ml.py", "sac.py", "cql.py"))
                   else "--out" if script == "make_dataset.py" else "--root", tmp_path / "x")
    assert_user_error(p, flag)
    assert not (tmp_path / "x").exists()  # refused before any work


def test_make_dataset_leaves_no_invalid_file(tiny_agent, tmp_path):
    assert_user_error(run_script("make_dataset.py", "--env", "hopper", "--out", tmp_path, "--steps-per-level", 0,
                                 "--snapshots", tiny_agent), "--steps-per-level")
    assert list(tmp_path.iterdir()) == []


def test_os_errors_and_half_written_inputs_are_one_line(data, offline, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert_user_error(run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--total-steps", 5, *QUICK,
                                 "--run-dir", afile / "run"), "run dir")
    assert_user_error(run_script("sac_ml.py", "--dataset", tmp_path, "--env", "hopper", "--run-dir", tmp_path / "r"),
                      "is a directory")
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        assert_user_error(run_script("sac_ml.py", "--dataset", data, "--env", "hopper", "--run-dir", ro / "r"),
                          "run dir")
    # report.py: no arguments, a truncated summary.json, a truncated evals.csv, the user's own table2.md
    assert_user_error(run_script("report.py"), "run directories")
    rep = tmp_path / "rep"
    (rep / "a").mkdir(parents=True)
    (rep / "a" / "summary.json").write_text('{"method": "SAC->ACA", "env": "hop')
    assert_user_error(run_script("report.py", rep, "--out", tmp_path / "o"), "summary.json")
    (rep / "a" / "summary.json").write_text(json.dumps(dict(method="SAC->ACA", env="hopper", level="medium", seed=1,
                                                            final_normalized_score=1.0, offline_normalized_score=0.5)))
    (rep / "a" / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\nonline,0,1.0,0.0,1.0\nonline,10")
    assert_user_error(run_script("report.py", rep, "--out", tmp_path / "o"), "evals.csv")
    (rep / "a" / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\nonline,0,1.0,0.0,1.0\n")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "table2.md").write_text("my own table")
    assert_user_error(run_script("report.py", rep, "--out", mine), "did not write")
    assert (mine / "table2.md").read_text() == "my own table"
    assert run_script("report.py", rep, "--out", tmp_path / "o").returncode == 0
    assert run_script("report.py", rep, "--out", tmp_path / "o").returncode == 0  # its own files: replaced


def test_a_read_only_run_dir_is_a_one_line_error(tmp_path, monkeypatch):
    """What a non-root user meets in a read-only directory, simulated where permission bits are
    ignored (as root): creating the run dir fails with EACCES."""
    from pathlib import Path

    def denied(self, *a, **k):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", denied)
    with pytest.raises(cli.UserError, match=r"cannot use run dir .*PermissionError: Permission denied"):
        runs.Run(tmp_path / "ro" / "r", dict(a=1), "x")


def test_a_multi_line_library_message_is_printed_as_one_line(capsys):
    def main():  # e.g. imageio's "no backend" text, which lists plugins on several lines
        raise cli.UserError("cannot write x.mp4 (no backend.\n  FFMPEG:  pip install imageio[ffmpeg]\n\n)")

    with pytest.raises(SystemExit) as e:
        cli.run_main(main)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err == "error: cannot write x.mp4 (no backend. FFMPEG: pip install imageio[ffmpeg] )\n"


def test_fractional_terminals_are_refused(tmp_path):
    p = write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    with h5py.File(p, "r+") as f:
        del f["terminals"]
        t = np.zeros(600, np.float32)
        t[10] = 0.3
        f.create_dataset("terminals", data=t)
    assert_user_error(run_script("sac_ml.py", "--dataset", p, "--env", "hopper", "--run-dir", tmp_path / "r"),
                      "0/1")


def test_sweep_rerun_continues_every_interrupted_step(tmp_path):
    """A re-run passes --resume to every step whose run dir exists (the scripts continue from their
    checkpoint, or start over with none), and to align.py always (an interrupted Z fit continues)."""
    from aca_common import jobs

    run_dir = tmp_path / "awac__1"
    run_dir.mkdir()
    (run_dir / "offline.pt").write_bytes(b"x")  # offline phase done, online not started
    echo = [sys.executable, "-c", "import sys; print(sys.argv[1:])"]
    steps = [(echo + ["awac"], tmp_path / "awac__1" / "summary.json", run_dir, "online.pt"),
             (echo + ["align"], tmp_path / "aligned.pt", None, None),
             (echo + ["fresh"], tmp_path / "new" / "summary.json", tmp_path / "new", "online.pt")]
    jobs.run_job("j", steps, str(tmp_path / "logs"))
    log = (tmp_path / "logs" / "j.log").read_text()
    assert "['awac', '--resume']" in log and "['align', '--resume']" in log and "['fresh']" in log
    assert "--overwrite" not in log


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_stopping_the_sweep_stops_its_training_processes(tiny_data, tmp_path, sig):
    """SIGTERM (or a hang-up, which reaches the run as SIGTERM) to sweep.py reaches the run it
    started: the run writes its checkpoint and exits, its run dir is left to a re-run (which
    resumes it, as the test above checks)."""
    root = tmp_path / "sweep"
    args = ("--envs", "hopper", "--levels", "medium", "--seeds", "1", "--methods", "SAC-ACA", "--offline-steps",
            "100000", "--online-steps", "10", "--eval-every", "20", "--eval-episodes", "1", "--z-steps", "10",
            "--dataset-template", str(tiny_data / "hopper-{level}.hdf5"), "--root", root, "--workers", "1")
    sweep = start("sweep.py", *args)
    run = root / "hopper-medium" / "sac_ml__1"
    try:
        wait_until((run / "evals.csv").exists, sweep)
        child = int((run / ".lock").read_text())
        os.kill(sweep.pid, sig)
        sweep.communicate(timeout=120)
    finally:
        if sweep.poll() is None:
            os.killpg(sweep.pid, signal.SIGKILL)
    assert sweep.returncode == 128 + sig
    with pytest.raises(ProcessLookupError):
        os.kill(child, 0)  # the training process is gone, not left writing beside a re-run
    step = checkpoints.load_checkpoint(run / "offline.pt")["step"]
    assert step > 0
    assert "SIGTERM: stopped at step" in "".join(p.read_text() for p in (root / "logs").glob("*.log"))


def test_a_slurm_requeue_checkpoints_the_running_step_and_the_requeued_job_resumes_it(data, tmp_path):
    """SLURM's SIGUSR2 reaches the job (submitit's handler calls the job's checkpoint(), which
    signals the running training step and waits for it, then exits to be requeued); the step writes
    its checkpoint; the requeued job resumes it; no evaluation is lost or repeated."""
    run, logs = tmp_path / "r", tmp_path / "logs"
    step = [sys.executable, "sac_ml.py", "--dataset", str(data), "--env", "hopper", "--eval-every", "20",
            "--eval-episodes", "1", "--ckpt-every", "0", "--run-dir", str(run)]
    job = (f"import json, signal, sys\nsys.path.insert(0, {str(ROOT)!r})\nfrom aca_common import jobs\n"
           "def requeue(signum, frame):\n    jobs.signal_children(signum)\n    print('requeued', flush=True)\n"
           "    sys.exit(0)\n"
           "signal.signal(signal.SIGUSR2, requeue)\n"
           "jobs.run_job('j', [(json.loads(sys.argv[1]), sys.argv[2], sys.argv[3], 'offline.pt')], sys.argv[4])\n")
    first = subprocess.Popen([sys.executable, "-c", job, json.dumps(step + ["--total-steps", "100000"]),
                              str(run / "summary.json"), str(run), str(logs)], cwd=str(ROOT), env=ENV,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until((run / "evals.csv").exists, first)
    time.sleep(0.5)
    first.send_signal(signal.SIGUSR2)
    out, err = first.communicate(timeout=120)
    assert first.returncode == 0 and "requeued" in out, (out, err[-2000:])
    log = (logs / "j.log").read_text()
    assert "SIGUSR2: stopped at step" in log, log[-2000:]
    done = checkpoints.load_checkpoint(run / "offline.pt")["step"]
    from aca_common import jobs

    jobs.run_job("j", [(step + ["--total-steps", str(done + 40)], run / "summary.json", run, "offline.pt")], logs)
    assert f"resumed {run / 'offline.pt'} at step {done}" in (logs / "j.log").read_text()
    rows = [ln.split(",")[1] for ln in (run / "evals.csv").read_text().splitlines()[1:]]
    assert rows == [str(s) for s in sorted(set(range(0, done + 41, 20)) | {done + 40})], (done, rows)
