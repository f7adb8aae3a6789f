"""Bad input, interruption (kill -9 then --resume), the non-finite guard, determinism."""

import csv
import os
import signal
import subprocess
import sys
import time

import h5py
import pytest

from conftest import ROOT, assert_user_error, run_script, wait_until, write_d4rl
from aca_common import checkpoints, cli, replay, runs

QUICK = ("--eval-episodes", "1")


@pytest.fixture(scope="module")
def offline_ckpts(tiny_data, tmp_path_factory):
    """A finished sac_ml run (with its aligned.pt) and a finished CQL run on tiny data."""
    root = tmp_path_factory.mktemp("ckpts")
    d = tiny_data / "hopper-medium-replay.hdf5"
    for script, name in (("sac_ml.py", "sacml"), ("baselines/cql.py", "cql")):
        p = run_script(script, "--dataset", d, "--env", "hopper", "--level", "medium-replay", "--total-steps", 20,
                       "--eval-every", 0, *QUICK, "--run-dir", root / name)
        assert p.returncode == 0, p.stderr[-2000:]
    p = run_script("align.py", "--ckpt", root / "sacml" / "offline.pt", "--diag-samples", 200, "--no-figure")
    assert p.returncode == 0, p.stderr[-2000:]
    return root


def evals(run_dir):
    with open(run_dir / "evals.csv") as f:
        return [(r["phase"], int(r["step"]), r["return_mean"]) for r in csv.DictReader(f)]


def kill_when(cmd, path, env, timeout=300):
    """Start cmd; kill -9 it as soon as `path` exists (a periodic checkpoint was written)."""
    proc = subprocess.Popen(cmd, cwd=str(ROOT), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    wait_until(path.exists, proc, timeout)
    time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return proc.returncode


def _phases(tiny_data, ck):
    d = tiny_data / "hopper-medium-replay.hdf5"
    data = ("--dataset", d, "--env", "hopper", "--level", "medium-replay")
    return {
        "sac_ml": ("sac_ml.py", [*data, "--total-steps", 240, "--ckpt-every", 40, "--eval-every", 40], "offline.pt",
                   "offline"),
        "cql": ("baselines/cql.py", [*data, "--total-steps", 60, "--ckpt-every", 10, "--eval-every", 10],
                "offline.pt", "offline"),
        "aca_online": ("aca_online.py", ["--ckpt", ck / "sacml" / "aligned.pt", "--total-steps", 240, "--top-n", 2,
                                         "--ckpt-every", 40, "--eval-every", 40], "online.pt", "online"),
        "sac_from_ckpt": ("baselines/sac.py", ["--ckpt", ck / "sacml" / "offline.pt", "--total-steps", 240,
                                               "--ckpt-every", 40, "--eval-every", 40], "online.pt", "online"),
        "br": ("baselines/balanced_replay.py", ["--ckpt", ck / "cql" / "offline.pt", "--total-steps", 240,
                                                "--ckpt-every", 40, "--eval-every", 40], "online.pt", "online"),
        "awac": ("baselines/awac.py", [*data, "--offline-steps", 120, "--total-steps", 120, "--ckpt-every", 40,
                                       "--eval-every", 40], "online.pt", "online"),
    }


@pytest.mark.parametrize("phase", ["sac_ml", "cql", "aca_online", "sac_from_ckpt", "br", "awac"])
def test_kill9_then_resume(phase, tiny_data, offline_ckpts, tmp_path):
    script, args, ckpt_name, ckpt_phase = _phases(tiny_data, offline_ckpts)[phase]
    run = tmp_path / "run"
    env = dict(os.environ, ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")
    cmd = [sys.executable, str(ROOT / script), *map(str, args), *QUICK, "--run-dir", str(run)]
    kill_when(cmd, run / ckpt_name, env)
    killed_at = checkpoints.load_checkpoint(run / ckpt_name)["step"]
    if ckpt_phase == "online":  # the checkpoint the resume starts from, kept to look into below
        import shutil

        shutil.copy(run / ckpt_name, run / "resume_point.pt")
    p = subprocess.run(cmd + ["--resume"], cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    import re

    m = re.search(r"resumed.*?(?:step|iteration) (\d+)", p.stdout)
    assert m, p.stdout
    every_ckpt = int(args[args.index("--ckpt-every") + 1])
    resumed_at = int(m.group(1))
    assert resumed_at == killed_at and killed_at >= every_ckpt  # lost at most one checkpoint interval
    if phase == "aca_online":  # the start-up line gives the prefill, and the resumed buffer apart from it
        line = next(ln for ln in p.stdout.splitlines() if ln.startswith("ACA online"))
        assert "top-2 episodes prefilled" in line and f"resumed at step {killed_at}, the buffer holds" in line
    final = checkpoints.load_checkpoint(run / ckpt_name, phases=(ckpt_phase,))
    total = int(args[args.index("--total-steps") + 1])
    assert final["step"] == total and killed_at < total
    rows = evals(run)
    every = int(args[args.index("--eval-every") + 1])
    for ph in {r[0] for r in rows}:
        steps = [r[1] for r in rows if r[0] == ph]
        n = total if ph == ckpt_phase or phase != "awac" else int(args[args.index("--offline-steps") + 1])
        assert steps == list(range(0, n + 1, every)), (ph, steps)  # no duplicates, no gaps
    if ckpt_phase == "online":  # exact online resume: the same evaluations, row for row, as a run never stopped
        killed = checkpoints.load_checkpoint(run / "resume_point.pt") if (run / "resume_point.pt").is_file() else None
        ref = tmp_path / "uninterrupted"
        ref_cmd = [sys.executable, str(ROOT / script), *map(str, args), *QUICK, "--run-dir", str(ref)]
        p = subprocess.run(ref_cmd, cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-3000:]
        assert evals(run) == evals(ref)
        assert killed is None or killed["episodes"]["len"] > 0  # the stop fell inside an episode


def kill_when_rows(cmd, run_dir, rows, env, timeout=300):
    """Start cmd; kill -9 it once evals.csv holds `rows` evaluations (before any checkpoint)."""
    proc = subprocess.Popen(cmd, cwd=str(ROOT), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    wait_until(lambda: (run_dir / "evals.csv").is_file() and len(evals(run_dir)) >= rows, proc, timeout)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


# the start-over path is the run plumbing's (Run.restore finds no checkpoint); one script of each
# shape runs it: an offline phase, an online phase with state of its own to restore (balanced
# replay's priorities), and a script of two phases. test_kill9_then_resume covers every script.
@pytest.mark.parametrize("phase", ["sac_ml", "br", "awac"])
def test_kill9_before_first_checkpoint_then_resume_starts_over(phase, tiny_data, offline_ckpts, tmp_path):
    """--resume after a crash before the first checkpoint starts again from step 0, says so in one
    line, and evals.csv holds only the new attempt's rows."""
    script, args, ckpt_name, ckpt_phase = _phases(tiny_data, offline_ckpts)[phase]
    args = list(args)
    args[args.index("--ckpt-every") + 1] = 0  # no periodic checkpoint: killed before any
    i = args.index("--total-steps") + 1
    total = int(args[i])
    run = tmp_path / "run"
    env = dict(os.environ, ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")
    long = list(args)
    long[i] = 100_000
    if phase == "awac":
        long[long.index("--offline-steps") + 1] = 100_000
    cmd = [sys.executable, str(ROOT / script), *map(str, long), *QUICK, "--run-dir", str(run)]
    kill_when_rows(cmd, run, 2, env)
    assert not (run / ckpt_name).exists() and len(evals(run)) >= 2
    cmd = [sys.executable, str(ROOT / script), *map(str, args), *QUICK, "--run-dir", str(run), "--resume"]
    p = subprocess.run(cmd, cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "starting again from step 0" in p.stdout, p.stdout
    assert checkpoints.load_checkpoint(run / ckpt_name, phases=(ckpt_phase,))["step"] == total
    every = int(args[args.index("--eval-every") + 1])
    rows = evals(run)
    for ph in {r[0] for r in rows}:
        steps = [r[1] for r in rows if r[0] == ph]
        n = total if ph == ckpt_phase or phase != "awac" else int(args[args.index("--offline-steps") + 1])
        assert steps == list(range(0, n + 1, every)), (ph, steps)


def test_align_zfit_kill9_then_resume(offline_ckpts, tmp_path):
    env = dict(os.environ, ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")
    cmd = [sys.executable, str(ROOT / "align.py"), "--ckpt", str(offline_ckpts / "cql" / "offline.pt"), "--z-steps",
           "1200", "--ckpt-every", "200", "--run-dir", str(tmp_path), "--no-figure", "--diag-samples", "200"]
    kill_when(cmd, tmp_path / "align_zfit.pt", env)
    assert not (tmp_path / "aligned.pt").exists()
    p = subprocess.run(cmd, cwd=str(ROOT), env=env, capture_output=True, text=True)
    assert_user_error(p, "--resume")
    p = subprocess.run(cmd + ["--resume"], cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resumed the Z fit" in p.stdout and not (tmp_path / "align_zfit.pt").exists()
    checkpoints.load_checkpoint(tmp_path / "aligned.pt", phases=("aligned",))


def test_non_finite_guard_names_loss_and_step(tmp_path):
    p = write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    with h5py.File(p, "r+") as f:
        f["rewards"][...] = 1e30  # finite data whose squared TD error overflows
    proc = run_script("sac_ml.py", "--dataset", p, "--env", "hopper", "--total-steps", 50, "--check-every", 1,
                      "--eval-every", 0, *QUICK, "--run-dir", tmp_path / "r")
    assert proc.returncode == 3, proc.stderr[-2000:]
    msg = proc.stderr.strip().splitlines()[-1]
    assert "non-finite" in msg and "qf_loss" in msg and "step 1" in msg and "Traceback" not in proc.stderr
    assert not (tmp_path / "r" / "offline.pt").exists()


def test_non_finite_guard_reads_only_losses(tmp_path):
    """The guard checks the entries of an update's dict named *_loss, and names the first bad one."""
    import torch
    g = runs.FiniteGuard(1, tmp_path / "none.pt")
    g.update(1, dict(qf_loss=torch.tensor(1.0), actor_loss=torch.tensor(0.0), q=torch.tensor(float("nan"))))  # q: no loss
    with pytest.raises(cli.NonFiniteError, match=r"non-finite actor_loss at step 2; .*none written yet"):
        g.update(2, dict(qf_loss=torch.tensor(1.0), actor_loss=torch.tensor(float("inf"))))


def test_non_finite_guard_keeps_last_good_checkpoint(tmp_path):
    """A run that diverges after a checkpoint: the message points at it, and it is intact."""
    p = write_d4rl(tmp_path / "hopper_medium-v2.hdf5")
    run = tmp_path / "r"
    proc = run_script("sac_ml.py", "--dataset", p, "--env", "hopper", "--total-steps", 20, "--ckpt-every", 10,
                      "--eval-every", 0, *QUICK, "--run-dir", run)
    assert proc.returncode == 0
    with h5py.File(p, "r+") as f:
        f["rewards"][...] = 1e30
    proc = run_script("sac_ml.py", "--dataset", p, "--env", "hopper", "--total-steps", 40, "--check-every", 1,
                      "--eval-every", 0, *QUICK, "--run-dir", run, "--resume")
    assert proc.returncode == 3 and str(run / "offline.pt") in proc.stderr
    assert checkpoints.load_checkpoint(run / "offline.pt")["step"] == 20


def test_same_seed_same_evaluations(tiny_data, offline_ckpts, tmp_path):
    d = tiny_data / "hopper-medium.hdf5"
    for i in (1, 2):
        p = run_script("sac_ml.py", "--dataset", d, "--env", "hopper", "--total-steps", 40, "--eval-every", 20,
                       *QUICK, "--run-dir", tmp_path / f"off{i}")
        assert p.returncode == 0, p.stderr[-2000:]
        p = run_script("aca_online.py", "--ckpt", offline_ckpts / "sacml" / "aligned.pt", "--total-steps", 300,
                       "--eval-every", 150, "--top-n", 2, *QUICK, "--run-dir", tmp_path / f"on{i}")
        assert p.returncode == 0, p.stderr[-2000:]
    assert evals(tmp_path / "off1") == evals(tmp_path / "off2")
    assert evals(tmp_path / "on1") == evals(tmp_path / "on2")
    assert len({r[2] for r in evals(tmp_path / "on1")}) > 1  # the policy did change


@pytest.mark.parametrize("script", ["sac_ml.py", "baselines/cql.py", "baselines/awac.py", "baselines/sac.py"])
def test_run_dir_holding_a_run_is_never_overwritten(script, tiny_data, tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    (run / "evals.csv").write_text("phase,step,return_mean,return_std,normalized_score\noffline,0,1,0,0\n")
    before = (run / "evals.csv").read_text()
    args = () if script == "baselines/sac.py" else ("--dataset", tiny_data / "hopper-medium.hdf5", "--env", "hopper")
    assert_user_error(run_script(script, *args, "--run-dir", run), "already holds a run", "--overwrite")
    assert (run / "evals.csv").read_text() == before


@pytest.mark.parametrize("script", ["align.py", "aca_online.py", "baselines/sac.py", "baselines/balanced_replay.py"])
def test_missing_and_corrupt_checkpoints(script, offline_ckpts, tmp_path):
    assert_user_error(run_script(script, "--ckpt", tmp_path / "missing.pt", "--run-dir", tmp_path / "a"),
                      "does not exist")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    assert_user_error(run_script(script, "--ckpt", bad, "--run-dir", tmp_path / "b"), "corrupt")


@pytest.mark.parametrize("script", ["baselines/sac.py", "baselines/balanced_replay.py", "align.py"])
def test_wrong_phase_for_offline_consumers(script, offline_ckpts, tmp_path):
    p = run_script(script, "--ckpt", offline_ckpts / "sacml" / "aligned.pt", "--run-dir", tmp_path / "x")
    assert_user_error(p, "'aligned' checkpoint")
    assert not (tmp_path / "x").exists()


def test_resume_without_a_run(tiny_data, tmp_path):
    assert_user_error(run_script("sac_ml.py", "--dataset", tiny_data / "hopper-medium.hdf5", "--env", "hopper",
                                 "--run-dir", tmp_path / "empty", "--resume"), "no run to resume")


def test_buffer_checkpoint_holds_only_its_contents(tmp_path):
    import torch

    rb = replay.ReplayBuffer(11, 3, 100_000, "cpu")
    rb.add_batch(*(torch.randn(10, d).numpy() for d in (11, 3)), torch.randn(10).numpy(), torch.randn(10, 11).numpy(),
                 torch.zeros(10).numpy())
    torch.save(rb.state_dict(), tmp_path / "b.pt")
    assert (tmp_path / "b.pt").stat().st_size < 20_000  # not the 100k-row capacity
