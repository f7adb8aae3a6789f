"""A tiny grid end to end (local processes and submitit's local executor), then the report."""

import csv
import json
import shlex
import shutil

import pytest

from conftest import assert_user_error, run_script
from aca_common import checkpoints, cli, runs

GRID = ("--envs", "hopper", "--levels", "medium", "--seeds", "1", "--offline-steps", "20", "--online-steps", "100",
        "--eval-every", "50", "--eval-episodes", "1", "--z-steps", "20")


def test_sweep_local_then_report_then_skip(tiny_data, tmp_path):
    root = tmp_path / "sweep"
    args = (*GRID, "--methods", "SAC-ACA", "SAC-SAC", "CQL-BR", "--dataset-template",
            str(tiny_data / "hopper-{level}.hdf5"), "--root", root, "--workers", "2")
    p = run_script("sweep.py", *args)
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    assert "2 jobs, 0 already done" in p.stdout
    # SAC->ACA and SAC->SAC share one SAC+ML run
    assert sorted(d.name for d in (root / "hopper-medium").iterdir()) == [
        "cql__1", "cql_br__1", "sac_ml__1", "sac_ml_aca__1", "sac_ml_sac__1"]
    for d in ("sac_ml_aca__1", "sac_ml_sac__1", "cql_br__1"):
        s = json.loads((root / "hopper-medium" / d / "summary.json").read_text())
        assert s["steps"] == 100 and s["offline_normalized_score"] is not None
    out = tmp_path / "report"
    p = run_script("report.py", root, "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    md = (out / "table2.md").read_text()
    for m in ("SAC->ACA", "SAC->SAC", "CQL->BR", "hopper-medium", "total"):
        assert m in md
    with open(out / "table2.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"SAC->ACA", "SAC->SAC", "CQL->BR"}
    aca = json.loads((root / "hopper-medium" / "sac_ml_aca__1" / "summary.json").read_text())
    row = next(r for r in rows if r["method"] == "SAC->ACA")
    assert float(row["final_mean"]) == aca["final_normalized_score"]
    assert float(row["delta_mean"]) == aca["final_normalized_score"] - aca["offline_normalized_score"]
    assert (out / "figure2.png").stat().st_size > 10_000 and (out / "transfer_drop.csv").is_file()
    # run dirs copied without their checkpoints (as results/ keeps them) still report, with the
    # offline curve found beside each online run
    copy = tmp_path / "copied"
    shutil.copytree(root / "hopper-medium", copy / "hopper-medium", ignore=shutil.ignore_patterns("*.pt"))
    saved = root.rename(tmp_path / "moved-away")
    p = run_script("report.py", copy, "--out", tmp_path / "report2")
    saved.rename(root)
    assert p.returncode == 0, p.stderr[-3000:]
    with open(tmp_path / "report2" / "curves.csv") as f:
        curves = list(csv.DictReader(f))
    assert {r["phase"] for r in curves if r["method"] == "SAC->ACA"} == {"offline", "online"}
    assert (tmp_path / "report2" / "table2.md").read_text() == md
    # an interrupted sweep continues where it stopped: remove one result, run again
    (root / "hopper-medium" / "cql_br__1" / "summary.json").unlink()
    p = run_script("sweep.py", *args)
    assert p.returncode == 0 and "2 jobs, 1 already done, 1 to run" in p.stdout, p.stdout
    assert (root / "hopper-medium" / "cql_br__1" / "summary.json").is_file()


def test_sweep_submitit_local_executor(tiny_data, tmp_path):
    root = tmp_path / "sweep"
    p = run_script("sweep.py", *GRID, "--methods", "AWAC", "--dataset-template", str(tiny_data / "hopper-{level}.hdf5"),
                   "--root", root, "--executor", "submitit-local")
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    assert (root / "hopper-medium" / "awac__1" / "summary.json").is_file()
    assert list((root / "submitit").iterdir())


def test_sweep_unknown_method(tmp_path):
    assert_user_error(run_script("sweep.py", "--methods", "TD3", "--root", tmp_path), "unknown method")


def test_sweep_cql_bf16_reaches_cql_only(tmp_path):
    p = run_script("sweep.py", "--methods", "SAC-ACA", "CQL-SAC", "--cql-bf16", "--force-bf16", "--root", tmp_path,
                   "--dry-run")
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [ln for ln in p.stdout.splitlines() if ".py" in ln]
    assert [("--bf16" in ln) for ln in lines] == [("baselines/cql.py" in ln) for ln in lines]
    assert [("--force-bf16" in ln) for ln in lines] == [("--bf16" in ln) for ln in lines]
    assert any("baselines/cql.py" in ln for ln in lines)


def test_sweep_bf16_reaches_every_phase_that_has_it(tmp_path):
    p = run_script("sweep.py", "--methods", "SAC-ACA", "SAC-SAC", "CQL-SAC", "--bf16", "--force-bf16", "--root",
                   tmp_path, "--dry-run")
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [ln for ln in p.stdout.splitlines() if ".py" in ln]
    has = ("sac_ml.py", "baselines/cql.py", "aca_online.py")
    assert [("--bf16" in ln) for ln in lines] == [any(h in ln for h in has) for ln in lines]
    assert all(any(h in ln for ln in lines) for h in has) and any("baselines/sac.py" in ln for ln in lines)


def test_sweep_compile_reaches_every_training_phase(tmp_path):
    """--compile goes to every script that trains (balanced replay too), not to align.py."""
    p = run_script("sweep.py", "--methods", "SAC", "SAC-ACA", "SAC-SAC", "CQL-SAC", "CQL-BR", "AWAC", "--compile",
                   "--root", tmp_path, "--dry-run")
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [ln for ln in p.stdout.splitlines() if ".py" in ln]
    assert [("--compile" in ln) for ln in lines] == [("align.py" not in ln) for ln in lines]
    assert any("baselines/balanced_replay.py" in ln for ln in lines) and any("align.py" in ln for ln in lines)


def test_offline_phases_evaluate_on_their_own_interval(tmp_path):
    """--offline-eval-every reaches the offline phases (SAC+ML, CQL, AWAC's offline part) and only
    them; the online phases keep --eval-every."""
    p = run_script("sweep.py", "--methods", "SAC-ACA", "CQL-SAC", "AWAC", "SAC", "--eval-every", 1000,
                   "--offline-eval-every", 5000, "--root", tmp_path, "--dry-run")
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [shlex.split(ln) for ln in p.stdout.splitlines() if ".py" in ln and not ln.startswith("#")]

    def flag(cmd, name):
        return [cmd[i + 1] for i, a in enumerate(cmd) if a == name]

    scripts = {}
    for cmd in lines:
        script = next(a for a in cmd if a.endswith(".py"))
        scripts[script] = (flag(cmd, "--eval-every"), flag(cmd, "--offline-eval-every"))
    assert scripts["sac_ml.py"] == (["5000"], []) and scripts["baselines/cql.py"] == (["5000"], [])
    assert scripts["baselines/awac.py"] == (["1000"], ["5000"])
    assert scripts["aca_online.py"] == (["1000"], []) and scripts["baselines/sac.py"] == (["1000"], [])
    assert "align.py" in scripts


def test_slurm_script_has_account_memory_array_and_requeue_signal(tmp_path):
    """The sbatch script a cluster user gets (rendered, not submitted): the pass-through options, a
    job array with its concurrency cap, a GPU for --device cuda, and the USR2 signal before the
    limit on which submitit checkpoints and requeues the job."""
    import sweep
    from submitit.slurm import slurm

    args = sweep.Args(slurm_account="acct", slurm_mem="16G", slurm_qos="normal", slurm_partition="gpu",
                      device="cuda", slurm_additional_parameters=("constraint=a100",), slurm_array_parallelism=4)
    text = slurm._make_sbatch_string(command="python -m x", folder=tmp_path, map_count=12,
                                     **sweep.slurm_parameters(args))
    for line in ("--account=acct", "--mem=16G", "--qos=normal", "--partition=gpu", "--array=0-11%4",
                 "--gpus-per-node=1", "--constraint=a100", "--signal=USR2@120", "--time=720"):
        assert f"#SBATCH {line}" in text, line
    text = slurm._make_sbatch_string(command="python -m x", folder=tmp_path, map_count=3,
                                     **sweep.slurm_parameters(args, after="4242"))
    # a wave of phase jobs starts once its previous phase ended well, and is cancelled where it failed
    assert "#SBATCH --dependency=afterok:4242" in text and "#SBATCH --kill-on-invalid-dep=yes" in text
    assert "export PYTHONPATH=" in text  # the task imports aca_common.jobs from this checkout
    # SIGUSR2 follows the limit: a quarter of it, at most 2 minutes; or the flag
    short = slurm._make_sbatch_string(command="x", folder=tmp_path, **sweep.slurm_parameters(sweep.Args(slurm_time=2)))
    assert "#SBATCH --signal=USR2@30" in short
    flag = sweep.slurm_parameters(sweep.Args(slurm_time=2, slurm_signal_delay=50))
    assert flag["signal_delay_s"] == 50
    with pytest.raises(cli.UserError):
        sweep.slurm_parameters(sweep.Args(slurm_time=1, slurm_signal_delay=60))
    assert sweep.still_queued("PENDING") and sweep.still_queued("REQUEUED") and not sweep.still_queued("COMPLETED")
    with pytest.raises(cli.UserError):
        sweep.slurm_parameters(sweep.Args(slurm_additional_parameters=("noequals",)))


def test_dry_run_prints_jobs_and_hours(tmp_path):
    p = run_script("sweep.py", "--envs", "hopper", "--levels", "medium", "--seeds", 1, 2, "--methods", "SAC-ACA",
                   "CQL-SAC", "--offline-steps", 500000, "--online-steps", 100000, "--root", tmp_path / "s",
                   "--dry-run")
    assert p.returncode == 0, p.stderr[-2000:]
    hours = [float(ln.split("about ")[1].split(" h")[0]) for ln in p.stdout.splitlines() if ln.startswith("# job ")]
    assert len(hours) == 4 and all(h > 1 for h in hours)
    # SAC+ML at 80 updates/s: 500k updates alone are 1.7 h; the CQL job is the longest
    assert "4 jobs" in p.stdout and "requeued" in p.stdout
    split = [ln for ln in p.stdout.splitlines() if "submitted as" in ln]  # the jobs over 720 min: CQL's
    assert len(split) == 2 and all("-cql-" in ln and max(hours) * 60 > 720 for ln in split)


def test_sweep_run_from_another_directory_uses_one_absolute_root(tmp_path):
    """--root is resolved once: done-ness, logs and runs all land under it, wherever it is run from."""
    import subprocess
    import sys

    from conftest import ROOT

    p = subprocess.run([sys.executable, str(ROOT / "sweep.py"), "--methods", "SAC-ACA", "--offline-steps", "10",
                        "--online-steps", "10", "--root", "rel", "--dry-run"], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"--run-dir {tmp_path / 'rel'}/hopper-medium/sac_ml__1" in p.stdout


def test_a_job_over_the_time_limit_is_split_by_phase(tiny_data, tmp_path):
    """A job whose estimated length exceeds --slurm-time is submitted one phase per job, in waves
    (locally: each wave after the last; on SLURM: each array after the last one ends), and the
    phases still chain through their checkpoints."""
    import sweep

    args = sweep.Args(slurm_time=1, offline_steps=500_000, online_steps=100_000)
    steps = [(["python", "sac_ml.py"], "a", None, None), (["python", "align.py"], "b", None, None),
             (["python", "aca_online.py"], "c", None, None)]
    split = sweep.parts([("long", steps), ("short", steps[2:])], args)
    assert [[n for n, _ in job] for job in split] == [["long.0", "long.1", "long.2"], ["short"]]
    assert [st for _, st in split[0]] == [[s] for s in steps]
    # on SLURM, long.1 waits for long.0's own array task, also when that part is still queued from
    # an earlier run of the sweep; the whole job "short" is no one's predecessor
    assert sweep.wave_after(split, 0, {}) is None
    assert sweep.wave_after(split, 1, {"long.0": "77_3", "short": "80_1"}) == "77_3"
    assert sweep.wave_after(split, 2, {"long.1": "91_0"}) == "91_0"
    assert sweep.wave_after(split, 1, {"long.0": "77_3"}, names={"long.1"}) == "77_3"
    assert sweep.wave_after(split, 1, {"long.0": "77_3"}, names={"other.1"}) is None
    root = tmp_path / "sweep"
    p = run_script("sweep.py", *GRID, "--methods", "SAC-ACA", "--dataset-template",
                   str(tiny_data / "hopper-{level}.hdf5"), "--root", root, "--executor", "submitit-local",
                   "--slurm-time", 1)
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    assert "submitted as 3 phase jobs" in p.stdout
    assert (root / "hopper-medium" / "sac_ml_aca__1" / "summary.json").is_file()
    queued = json.loads((root / "submitit" / "queued.json").read_text())
    assert sorted(queued) == [f"hopper-medium-sac_ml-1.{k}" for k in range(3)]  # SAC+ML, align, ACA online
    assert len(set(queued.values())) == 3  # three submissions


def test_a_finished_step_made_with_other_flags_is_not_done(tiny_data, tmp_path):
    """A sweep run again with other steps or flags does not count the old runs as done: it names
    them and stops (exit 2) unless --resume-changed, which continues them with the new flags."""
    root = tmp_path / "sweep"
    base = ("--envs", "hopper", "--levels", "medium", "--seeds", "1", "--methods", "SAC-SAC", "--dataset-template",
            str(tiny_data / "hopper-{level}.hdf5"), "--root", root, "--offline-steps", 40, "--eval-every", 20,
            "--eval-episodes", 1)
    p = run_script("sweep.py", *base, "--online-steps", 30)
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    online = root / "hopper-medium" / "sac_ml_sac__1"
    before = (online / "summary.json").read_text()
    p = run_script("sweep.py", *base, "--online-steps", 50)
    assert_user_error(p, "--resume-changed")
    assert "--total-steps 30 -> 50" in p.stdout and (online / "summary.json").read_text() == before
    p = run_script("sweep.py", *base, "--online-steps", 50, "--resume-changed")
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    assert json.loads((online / "summary.json").read_text())["steps"] == 50
    p = run_script("sweep.py", *base, "--online-steps", 50)  # now it is done
    assert p.returncode == 0 and "1 already done, 0 to run" in p.stdout, p.stdout


def test_runs_per_gpu_packs_jobs_into_one_task(tiny_data, tmp_path):
    """--runs-per-gpu 2: two jobs run side by side in one array task, both finish."""
    root = tmp_path / "sweep"
    p = run_script("sweep.py", "--envs", "hopper", "--levels", "medium", "--seeds", "1", "2", "--methods", "AWAC",
                   "--offline-steps", "20", "--online-steps", "20", "--eval-every", "10", "--eval-episodes", "1",
                   "--dataset-template", str(tiny_data / "hopper-{level}.hdf5"), "--root", root,
                   "--executor", "submitit-local", "--runs-per-gpu", "2")
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    for seed in (1, 2):
        assert (root / "hopper-medium" / f"awac__{seed}" / "summary.json").is_file()
    queued = json.loads((root / "submitit" / "queued.json").read_text())
    assert len(queued) == 2 and len(set(queued.values())) == 1  # one task holds both


def test_a_longer_offline_phase_remakes_the_alignment_and_the_online_runs_from_it(tiny_data, tmp_path):
    """--resume-changed with a longer --offline-steps continues the offline run; the alignment and
    both online runs made from the shorter one are then made again, each from its input as it is
    now: their records name the new offline.pt and aligned.pt by content."""
    root = tmp_path / "sweep"
    base = ("--envs", "hopper", "--levels", "medium", "--seeds", "1", "--methods", "SAC-ACA", "SAC-SAC",
            "--dataset-template", str(tiny_data / "hopper-{level}.hdf5"), "--root", root, "--online-steps", 30,
            "--eval-every", 30, "--eval-episodes", 1, "--offline-eval-every", 20)
    p = run_script("sweep.py", *base, "--offline-steps", 20)
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    d = root / "hopper-medium"
    p = run_script("sweep.py", *base, "--offline-steps", 40, "--resume-changed")
    assert p.returncode == 0, p.stderr[-3000:] + p.stdout[-3000:]
    assert checkpoints.load_checkpoint(d / "sac_ml__1" / "offline.pt")["step"] == 40
    offline, aligned = runs.file_sha256(d / "sac_ml__1" / "offline.pt"), runs.file_sha256(d / "sac_ml__1" / "aligned.pt")
    assert json.loads((d / "sac_ml__1" / "align.json").read_text())["inputs"][0]["sha256"] == offline
    assert json.loads((d / "sac_ml_aca__1" / "run.json").read_text())["inputs"][0]["sha256"] == aligned
    assert json.loads((d / "sac_ml_sac__1" / "run.json").read_text())["inputs"][0]["sha256"] == offline
    last_offline = [e for e in runs.read_evals(d / "sac_ml__1") if e["phase"] == "offline"][-1]["score"]
    for run in ("sac_ml_aca__1", "sac_ml_sac__1"):  # the online runs start from the 40-step policy
        assert json.loads((d / run / "summary.json").read_text())["offline_normalized_score"] == last_offline
    # an offline.pt replaced behind the sweep's back is named, and nothing is redone without --resume-changed
    blob = checkpoints.load_checkpoint(d / "sac_ml__1" / "offline.pt")
    blob["meta"]["note"] = "changed"
    import torch

    torch.save(blob, d / "sac_ml__1" / "offline.pt")
    p = run_script("sweep.py", *base, "--offline-steps", 40)
    assert_user_error(p, "--resume-changed")
    assert "has changed since" in p.stdout


@pytest.mark.parametrize("flags, needle", [
    (("--seeds", "1", "1", "--workers", "2"), "--seeds names 1 twice"),
    (("--methods",), "--methods names no method"),
    (("--envs", "hopper", "hopper"), "--envs names hopper twice"),
    (("--seeds", "-1", "--dry-run"), "--seeds must be in"),
    (("--dry-run", "--extra=--tau=2"), "sac_ml.py refuses this sweep's flags: --tau"),
])
def test_a_sweep_that_cannot_run_as_asked_is_refused_before_any_job(tmp_path, flags, needle):
    p = run_script("sweep.py", "--root", tmp_path / "sweep", "--methods", "SAC-ACA", *flags)
    assert_user_error(p, needle)
    assert not (tmp_path / "sweep").exists()


def test_the_dry_run_prices_the_z_fit_only_where_one_runs_and_at_this_cpus_rates(tmp_path):
    """align.py fits Z only for a CQL checkpoint: a SAC+ML job's estimate has no Z fit in it; the
    rates follow torch's CPU capability and --compile."""
    import sweep
    import torch

    args = sweep.Args(methods=("SAC-ACA",), root=str(tmp_path), offline_steps=0, online_steps=0, eval_every=0)
    (name, steps), = sweep.build_jobs(args)
    align = [st for st in steps if st[0][1] == "align.py"]
    assert sweep.estimate_hours(align, args) == pytest.approx(60.0 / 3600)  # no Z fit
    cql = sweep.Args(methods=("CQL-ACA",), root=str(tmp_path), offline_steps=0, online_steps=0, eval_every=0)
    (_, steps), = sweep.build_jobs(cql)
    align = [st for st in steps if st[0][1] == "align.py"]
    assert sweep.estimate_hours(align, cql) == pytest.approx((60.0 + cql.z_steps / 300.0) / 3600)
    avx512 = torch.backends.cpu.get_cpu_capability().startswith("AVX512")
    expect = 80.0 * (1.0 if avx512 else 29.5 / 52.3)
    assert sweep.rate("sac_ml.py", args) == pytest.approx(expect)
    assert sweep.rate("sac_ml.py", sweep.Args(compile=True)) == pytest.approx(expect * 0.75)  # run 10: the compiled textbook update at 0.75x of eager
