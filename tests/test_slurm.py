"""sweep.py --executor slurm on a real one-node SLURM cluster (tests/slurm/cluster.sh: munged,
MariaDB, slurmdbd, slurmctld, slurmd): a time limit requeues a job that then finishes with nothing
lost, and every other way a job ends is handled. Timing comes from SLURM itself: a 1-minute
--slurm-time, SIGUSR2 a quarter of it before the end (SLURM's resolution is about 30 s), and SLURM's
own wait of about 2 minutes before a requeued job starts again. Skipped only where the cluster's
packages cannot be installed."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, write_d4rl

CLUSTER = ROOT / "tests" / "slurm" / "cluster.sh"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The cluster, started for this module and stopped after it; the environment its clients need."""
    if shutil.which("apt-get") is None and shutil.which("slurmctld") is None and not Path("/usr/sbin/slurmctld").exists():
        pytest.skip("no SLURM packages and no apt-get to install them")
    d = tmp_path_factory.mktemp("slurm")
    p = subprocess.run(["bash", str(CLUSTER), "start", str(d)], capture_output=True, text=True, timeout=900)
    if p.returncode == 3:
        pytest.skip(f"the SLURM packages cannot be installed here: {p.stderr.strip()[-300:]}")
    assert p.returncode == 0, p.stderr[-3000:]
    env = dict(os.environ, SLURM_CONF=str(d / "etc" / "slurm.conf"), PATH=os.environ["PATH"] + ":/usr/sbin",
               ACA_NO_PROGRESS="1", PYTHONWARNINGS="ignore")
    yield env
    subprocess.run(["bash", str(CLUSTER), "stop", str(d)], capture_output=True, timeout=120)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_d4rl(tmp_path_factory.mktemp("slurmdata") / "hopper_medium-v2.hdf5", n=2000)


def sweep(env, root, data, *flags, timeout=1500):
    cmd = [sys.executable, str(ROOT / "sweep.py"), "--envs", "hopper", "--levels", "medium",
           "--dataset-template", str(data), "--root", str(root), "--eval-episodes", "2", *map(str, flags)]
    return subprocess.run(cmd, cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=timeout)


def evals(run_dir):
    with open(Path(run_dir) / "evals.csv") as f:
        return [(r["phase"], r["step"], r["return_mean"]) for r in csv.DictReader(f)]


GRID = ("--methods", "SAC-ACA", "SAC-SAC", "--online-steps", 400, "--eval-every", 200, "--offline-eval-every", 1000)


def test_a_time_limit_requeues_a_packed_task_that_finishes_as_a_local_sweep_does(cluster, data, tmp_path):
    """Two seeds packed into one task (--runs-per-gpu 2), an offline phase several times longer than
    what one 1-minute allocation runs: SIGUSR2 comes, both runs checkpoint, the task is requeued
    (SLURM's Restarts counts it) and resumes both; the later phases wait for it and run once it has
    finished; every run ends with its summary.json and evaluations equal, row for row, to an
    uninterrupted local sweep of the same seeds."""
    flags = (*GRID, "--seeds", 1, 2, "--offline-steps", 5000, "--extra=--ckpt-every=500")
    root = tmp_path / "slurm"
    p = sweep(cluster, root, data, *flags, "--executor", "slurm", "--slurm-partition", "debug", "--slurm-time", 1,
              "--slurm-cpus", 2, "--runs-per-gpu", 2)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "2 of 2 jobs ok, 0 failed" in p.stdout and "requeued" in p.stdout, p.stdout[-3000:]
    logs = "".join(f.read_text() for f in (root / "logs").glob("*.log"))
    assert "SIGUSR2: stopped at step" in logs and "resumed" in logs
    local = tmp_path / "local"
    q = sweep(cluster, local, data, *flags, "--workers", 2)
    assert q.returncode == 0, q.stdout[-3000:] + q.stderr[-3000:]
    for seed in (1, 2):
        for run in ("sac_ml", "sac_ml_aca", "sac_ml_sac"):
            a, b = root / "hopper-medium" / f"{run}__{seed}", local / "hopper-medium" / f"{run}__{seed}"
            assert (a / "summary.json").is_file() and evals(a) == evals(b), (run, seed)
    # the later phases started only once the offline phase had finished (afterok), by SLURM's clock
    queued = json.loads((root / "submitit" / "queued.json").read_text())
    times = {}
    for part in ("0", "1", "2"):
        jid = queued[f"hopper-medium-sac_ml-1.{part}"]
        out = subprocess.run(["sacct", "-n", "-X", "-P", "-j", str(jid), "-o", "Start,End,State"], env=cluster,
                             capture_output=True, text=True).stdout.split("\n")[0].split("|")
        times[part] = out
    assert times["0"][2] == "COMPLETED" and times["1"][0] >= times["0"][1] and times["2"][0] >= times["1"][1]


def test_scancel_or_a_killed_job_step_then_the_same_sweep_again_resumes_with_one_writer(cluster, data, tmp_path):
    """scancel of a running job: its training step checkpoints on SIGTERM, the sweep names the
    cancelled job with its run dir and log, and the same command again resumes it. A job step killed
    outright (kill -9 of every process of the job, as a node failure does): the same command resumes
    from the last periodic checkpoint. No second process ever writes into a run dir (its lock)."""
    flags = ("--methods", "SAC-SAC", "--online-steps", 200, "--eval-every", 100, "--offline-eval-every", 1000,
             "--seeds", 1, "--offline-steps", 8000, "--extra=--ckpt-every=300", "--executor", "slurm",
             "--slurm-partition", "debug", "--slurm-time", 30, "--slurm-cpus", 1)
    root = tmp_path / "s"
    off = root / "hopper-medium" / "sac_ml__1"
    cmd = [sys.executable, str(ROOT / "sweep.py"), "--envs", "hopper", "--levels", "medium", "--dataset-template",
           str(data), "--root", str(root), "--eval-episodes", "2", *map(str, flags)]

    def start():
        return subprocess.Popen(cmd, cwd=str(ROOT), env=cluster, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)

    def wait_ckpt(after=0):
        deadline = time.time() + 300
        while time.time() < deadline:
            if (off / "offline.pt").is_file() and (off / "offline.pt").stat().st_mtime > after:
                return
            time.sleep(1)
        raise AssertionError("no checkpoint written")

    def running_offline():
        p = subprocess.run(["squeue", "-h", "-t", "R", "-o", "%i"], env=cluster, capture_output=True, text=True)
        return [j for j in p.stdout.split()]

    proc = start()
    wait_ckpt()
    ids = running_offline()
    assert ids, "the offline job is not running"
    subprocess.run(["scancel", ids[0]], env=cluster, check=True)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 2 and "CANCELLED" in out + err and str(off) in out + err, out[-2000:] + err[-2000:]
    stopped = json.loads((off / "run.json").read_text())
    assert stopped["script"] == "sac_ml"
    # a node failure: every process of the job killed at once, no checkpoint on the way out
    t0 = time.time()
    proc = start()
    wait_ckpt(after=t0)
    ids = running_offline()
    listed = subprocess.run(["scontrol", "listpids", ids[0]], env=cluster, capture_output=True, text=True).stdout
    pids = {int(ln.split()[0]) for ln in listed.splitlines()[1:] if ln.split() and ln.split()[0].isdigit()}
    pids = {p for p in pids if p > 1 and p != os.getpid()}  # the job's processes (the first column), never 0 or us
    assert pids, listed
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.communicate(timeout=300)
    assert proc.returncode != 0
    p = subprocess.run(cmd, cwd=str(ROOT), env=cluster, capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    logs = (root / "logs" / "hopper-medium-sac_ml-1.log").read_text() if (root / "logs" / "hopper-medium-sac_ml-1.log").is_file() \
        else "".join(f.read_text() for f in (root / "logs").glob("*.log"))
    assert logs.count("resumed") >= 2 and "locked" not in logs
    assert (root / "hopper-medium" / "sac_ml_sac__1" / "summary.json").is_file()
    steps = [int(s) for ph, s, _ in evals(off) if ph == "offline"]
    assert steps == sorted(set(steps)) and steps[-1] == 8000  # no evaluation twice, none missing at the end


def test_a_failed_phase_stops_its_later_phases_and_the_error_names_the_log(cluster, data, tmp_path):
    """An offline phase that fails (a bad flag only the script sees at run time): its later phases
    never run (SLURM cancels them: afterok, kill-on-invalid-dep), and the sweep's lines name each
    failed job with its run dir, its log and SLURM's state."""
    root = tmp_path / "f"
    bad = tmp_path / "missing.hdf5"
    p = sweep(cluster, root, bad, "--methods", "SAC-ACA", "--offline-steps", 100000, "--online-steps", 100000,
              "--executor", "slurm", "--slurm-partition", "debug", "--slurm-time", 1, "--slurm-cpus", 1, timeout=600)
    assert p.returncode == 2, p.stdout[-3000:] + p.stderr[-3000:]
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("failed: ")]
    assert any("FAILED" in ln and "hopper-medium-sac_ml-1.0.log" in ln for ln in lines), p.stdout[-3000:]
    assert any("not run: the phase before it did not finish" in ln for ln in lines), p.stdout[-3000:]
    assert "0 of 1 jobs ok, 1 failed" in p.stdout
    assert not (root / "hopper-medium" / "sac_ml_aca__1").exists()  # never started


def test_the_dry_run_asks_the_clusters_own_sbatch(cluster, data, tmp_path):
    base = [sys.executable, str(ROOT / "sweep.py"), "--methods", "SAC-ACA", "--root", str(tmp_path / "d"),
            "--executor", "slurm", "--dry-run"]
    p = subprocess.run(base + ["--slurm-partition", "debug"], cwd=str(ROOT), env=cluster, capture_output=True,
                       text=True)
    assert p.returncode == 0 and "sbatch --test-only: sbatch: Job" in p.stdout, p.stdout[-2000:] + p.stderr[-2000:]
    p = subprocess.run(base + ["--slurm-partition", "nowhere"], cwd=str(ROOT), env=cluster, capture_output=True,
                       text=True)
    assert p.returncode == 2 and "sbatch refuses" in p.stderr and "partition" in p.stderr
    assert not (tmp_path / "d").exists()


def test_running_out_of_requeues_is_reported_with_the_run_dir_to_resume(cluster, data, tmp_path):
    """--slurm-max-requeues 0: the first time limit ends the job (TIMEOUT); the sweep says it ran out
    of requeues, names the run dir, and the same sweep again continues it from its checkpoint."""
    root = tmp_path / "t"
    p = sweep(cluster, root, data, "--methods", "SAC-SAC", "--seeds", 1, "--offline-steps", 20000, "--online-steps",
              100, "--eval-every", 100, "--offline-eval-every", 5000, "--extra=--ckpt-every=500", "--executor",
              "slurm", "--slurm-partition", "debug", "--slurm-time", 1, "--slurm-cpus", 1, "--slurm-max-requeues", 0,
              timeout=900)
    assert p.returncode == 2, p.stdout[-3000:] + p.stderr[-3000:]
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("failed: ") and "sac_ml-1.0" in ln)
    assert "ran out of requeues" in line and str(root / "hopper-medium" / "sac_ml__1") in line
    assert (root / "hopper-medium" / "sac_ml__1" / "offline.pt").is_file()  # its checkpoint, to continue from
