"""Run directories (tensorboard, evals.csv, diagnostics.csv, summary.json), the non-finite
guard, the progress bar, the online environment's episodes and the update timer."""

from __future__ import annotations

import csv
import fcntl
import hashlib
import json
import os
import shutil
import signal
import sys
import time
import uuid
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from .checkpoints import check_ckpt_dims, load_checkpoint, save_checkpoint
from .cli import AlreadyDone, NonFiniteError, UserError
from .envs import check_video, evaluate, normalized_score, record_video
from .replay import Staging

EVAL_FIELDS = ("phase", "step", "return_mean", "return_std", "normalized_score")
RUN_MARKERS = ("summary.json", "evals.csv", "offline.pt", "aligned.pt", "online.pt")
ALIGN_OUTPUTS = ("aligned.pt", "align.json", "align_report.json", "align_figure1.png", "align_zfit.pt", "align")
RUN_RECORD = "run.json"  # which script, input checkpoints, dataset and flags made the run in a directory
# Flags a --resume may change: none of them changes what the run computes.
SAFE_ON_RESUME = ("resume", "overwrite", "total_steps", "eval_episodes", "eval_every", "offline_eval_every", "threads",
                  "device", "compile", "capture_video", "track", "wandb_project_name", "wandb_entity", "wandb_group",
                  "check_every", "ckpt_every", "snapshot_dir")
MIN_FREE_BYTES = 256 * 2**20  # a 1M-transition replay buffer's checkpoint is about 170 MB
# Flags compared by what they name, not by their text: the run dir and the paths of its inputs
# (a run copied to another machine resumes from the same checkpoint and data at other paths).
BY_CONTENT = ("run_dir", "ckpt", "dataset")


def file_sha256(path) -> str:
    """The content hash that names an input checkpoint in a run's record."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


REPO_ROOT = Path(__file__).resolve().parents[1]


def provenance(device: Optional[str] = None) -> dict:
    """What made a run, for its run.json and summary.json: the git commit of this code (and whether
    tracked files differ from it), the versions of the packages that decide the arithmetic, the
    device and torch's CPU capability (which decides the CPU kernels, and so the last bits)."""
    import importlib.metadata as md
    import platform
    import subprocess

    def git(*cmd):
        try:
            return subprocess.run(["git", "-C", str(REPO_ROOT), *cmd], capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "HEAD") or None
    dirty = bool(git("status", "--porcelain", "--untracked-files=no")) if commit else None

    def version(name):
        try:
            return md.version(name)
        except md.PackageNotFoundError:
            return None

    dev = str(device) if device is not None else "cpu"
    out = dict(git_commit=commit, git_dirty=dirty,
               versions=dict(python=platform.python_version(), torch=torch.__version__,
                             **{n: version(n) for n in ("numpy", "gymnasium", "mujoco")}),
               device=dev, cpu_capability=torch.backends.cpu.get_cpu_capability(), cpu=platform.processor() or None)
    if dev.startswith("cuda") and torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(torch.device(dev))
    return out


def write_csv(path: Path, fields, rows) -> None:
    """Write `rows` to `path` through a temporary file renamed into place: a failed write (a full
    disk) leaves the old file as it was and no temporary one, and is one line naming the file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with tmp.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(fields), restval="")
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write {path}: {e.strerror or e}; free disk space or check the directory's permissions "
                        "(the file is as it was before this write)") from None


def _jsonable(v):
    return json.loads(json.dumps(v, default=str))


def default_run_dir(env: str, level: str, script: str, seed: int, dataset: Optional[str] = None) -> Path:
    tag = f"{env}-{level}"
    if dataset:  # a path: its file name; an id (minari:mujoco/hopper/medium-v0): the id, flattened
        tag = Path(dataset).stem if ":" not in dataset else dataset.split(":", 1)[1].replace("/", "_")
    return Path("runs") / f"{tag}__{script}__{seed}"


def read_evals(run_dir: Path) -> list:
    """A finished or running run's evals.csv as rows {phase, step, score} (empty where it has none);
    a file that is not an evals.csv is a one-line error naming it."""
    f = run_dir / "evals.csv"
    if not f.is_file():
        return []
    bad = (f"{f} is empty, truncated or not an evals.csv (a row lacks phase/step/normalized_score); re-run or "
           "--resume that run, or move it out of the report's folders")
    with f.open() as fh:
        try:
            rows = [dict(phase=r["phase"], step=int(r["step"]), score=float(r["normalized_score"]))
                    for r in csv.DictReader(fh)]
        except (KeyError, TypeError, ValueError, csv.Error):
            raise UserError(bad) from None
    if not rows:
        raise UserError(bad)
    return rows


def require_evals(run_dirs) -> None:
    """A one-line error naming the first of `run_dirs` that has no evals.csv."""
    missing = [d for d in run_dirs if not (Path(d) / "evals.csv").is_file()]
    if missing:
        raise UserError(f"{missing[0]} is not a run directory (no evals.csv); pass run directories")


def run_labels(run_dirs) -> list:
    """Each run's name in one table: its summary's method and seed, after its env and level where the
    finished runs come from more than one dataset; the directory's name for a run not finished yet."""
    sums = [json.loads(s.read_text()) if s.is_file() else None for s in (Path(d) / "summary.json" for d in run_dirs)]
    several = len({(j.get("env"), j.get("level")) for j in sums if j is not None}) > 1

    def label(d, j):
        if j is None:
            return Path(d).name
        where = f"{j['env']}-{j['level']} " if several and j.get("env") and j.get("level") else ""
        return f"{where}{j.get('method', Path(d).name)}, seed {j.get('seed')}"
    return [label(d, j) for d, j in zip(run_dirs, sums)]


class Run:
    """A run directory, held by one process at a time. It refuses to reuse a directory that
    already holds a run unless `resume` (continue it) or `overwrite` (replace this script's own
    outputs, nothing else) is set."""

    def __init__(self, run_dir, args, script: str, resume: bool = False, overwrite: bool = False,
                 track: bool = False, extra_markers=(), ckpts=(), inputs=(), total_steps: Optional[int] = None,
                 data: Optional[dict] = None, record: str = RUN_RECORD, markers: Optional[tuple] = None,
                 own: Optional[tuple] = None, beside_input: bool = False, tb_dir: Optional[str] = None,
                 env_id: Optional[str] = None, later: tuple = ()):
        """`ckpts`: the checkpoint file names this script writes and resumes from; with `resume` and
        none of them written yet (a run stopped before its first checkpoint) the run starts again
        from step 0 and says so (`resuming` tells the script which happened). `inputs`: checkpoint
        paths the script reads, whose directory it refuses to overwrite. `total_steps`: a resume
        that asks for fewer steps than its checkpoint has done is refused. `data`: the dataset the
        run trains on (its source and file name), part of the run's identity.

        A script that writes beside its input's run (align.py, into the offline run's directory)
        names its own `record` file, the `markers` that say its run is there, the files it `own`s
        (what --overwrite replaces), `beside_input` (its input lives there by design) and `tb_dir`
        (a subdirectory for its tensorboard events). `env_id`: with --capture-video, the env whose
        rendering and video writing are checked before any training. `later`: the files a later
        phase writes into this directory from this run's output (align.py's, beside offline.pt);
        --overwrite moves them into superseded/<time>/, so none is left beside the new output.

        The directory's record (run.json) names the script, its input checkpoints (path and content
        hash), the dataset and every flag; `--resume` continues only the run it names, with flags
        changed only among SAFE_ON_RESUME, and nothing is deleted that is not this script's own."""
        self.dir = Path(run_dir)
        self.script, self.ckpts, self.total_steps = script, tuple(ckpts), total_steps
        self.stop_signal, self._sps0 = None, (0, time.time())
        self.bar, self.t_loop = None, time.time()
        self._writer, self._purge_step = None, None
        self.episodes, self.restored = None, None  # the online env's episodes; the checkpoint resumed from
        self.record_name, self.tb_dir = record, self.dir / tb_dir if tb_dir else self.dir
        markers = RUN_MARKERS + tuple(extra_markers) if markers is None else tuple(markers)
        own = ("evals.csv", "diagnostics.csv", "summary.json", *self.ckpts) if own is None else tuple(own)
        if resume and overwrite:
            raise UserError("--resume and --overwrite contradict each other (continue the run, or replace it); drop one")
        if resume and not self.dir.is_dir():
            raise UserError(f"--resume: run dir {self.dir} does not exist: no run to resume; drop --resume, or check --run-dir")
        cfg = asdict(args) if is_dataclass(args) else dict(args)
        self.args = cfg
        self.record = dict(script=script, checkpoints=list(self.ckpts),
                           inputs=[dict(path=str(p), sha256=file_sha256(p)) for p in inputs if Path(p).is_file()],
                           data=_jsonable(data), flags=_jsonable(cfg), provenance=provenance(cfg.get("device")))
        where = next(p for p in (self.dir, *self.dir.resolve().parents) if p.exists())
        free = shutil.disk_usage(where).free
        if free < MIN_FREE_BYTES:
            raise UserError(f"{where} has {free / 2**20:.0f} MiB free, less than a checkpoint with a full replay buffer "
                            f"needs ({MIN_FREE_BYTES / 2**20:.0f} MiB); free disk space or choose another --run-dir")
        if cfg.get("capture_video") and env_id:  # before any training, not at the last evaluation
            check_video(env_id)
        self._lock()
        old = self._read_record(strict=not overwrite)  # --overwrite replaces a damaged record too
        held = [m for m in markers if (self.dir / m).exists()]
        foreign = (f"run dir {self.dir} holds a run of {old.get('script')}, not of {script}; "
                   f"{'--resume' if resume else '--overwrite'} acts only on this script's own run: use another "
                   "--run-dir") if old is not None and old.get("script") != script else None
        if foreign and resume:
            raise UserError(foreign)
        if held and not resume:
            if not overwrite:
                raise UserError(f"run dir {self.dir} already holds a run ({', '.join(held)}); pass --resume to "
                                "continue it, --overwrite to replace it, or another --run-dir")
            mine = [p for p in inputs if Path(p).resolve().parent == self.dir.resolve()]
            if mine and not beside_input:
                raise UserError(f"--overwrite: {self.dir} holds this run's input {mine[0]}; write this run "
                                "elsewhere with --run-dir")
            if foreign:
                raise UserError(foreign)
            own = [f for f in own if (self.dir / f).exists()]
            events = sorted(self.tb_dir.glob("events.out.tfevents.*"))
            print(f"--overwrite: replacing {', '.join(own) or 'nothing'}"
                  + (f" and {len(events)} tensorboard events file(s)" if events else "")
                  + f" in {self.dir} (other files are kept)", flush=True)
            for f in [self.dir / f for f in own] + events:
                f.unlink()
            made_from = [f for f in later if (self.dir / f).exists()]
            if made_from:  # what a later phase made from the replaced output is not left beside the new one
                aside = self.dir / "superseded" / time.strftime("%Y%m%d-%H%M%S", time.gmtime())
                aside.mkdir(parents=True, exist_ok=True)
                for f in made_from:
                    os.replace(self.dir / f, aside / f)
                print(f"--overwrite: moved {', '.join(made_from)} (made from the replaced run) to {aside}", flush=True)
        self.resuming = bool(resume and any((self.dir / c).is_file() for c in self.ckpts))
        if resume:
            self._check_resume(old, held)
        if resume and not self.resuming:
            print(f"--resume: {self.dir} has no checkpoint yet (the run stopped before its first one); "
                  "starting again from step 0", flush=True)
            for f in ("evals.csv", "diagnostics.csv"):
                if f in own:
                    (self.dir / f).unlink(missing_ok=True)
        if self.resuming and old is not None:  # a resumed run keeps where it started; each resume is added
            self.record["provenance"] = old.get("provenance")
            self.record["resumed"] = list(old.get("resumed") or []) + [provenance(cfg.get("device"))]
        if not self.resuming:  # a new run's record (a resumed one's is rewritten once it continues)
            self.write_record()
        if track:  # before the SummaryWriter: wandb's sync_tensorboard patches it when it is made
            self._wandb(cfg)
        self.evals = self._read_evals() if self.resuming else []
        self.diags = self._read_diagnostics() if self.resuming else []
        self._hparams = not self.resuming
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2):  # SIGUSR2: SLURM's warning before its limit
            signal.signal(sig, self._on_signal)

    def _read_record(self, strict: bool = True) -> Optional[dict]:
        f = self.dir / self.record_name
        if not f.is_file():
            return None
        try:
            rec = json.loads(f.read_text())
        except (OSError, ValueError):
            rec = None
        if not isinstance(rec, dict) or "script" not in rec:
            if not strict:
                return None
            raise UserError(f"{f} is not a run record (truncated or edited); restore it, or start the run "
                            "afresh with --overwrite or another --run-dir")
        return rec

    def write_record(self) -> None:
        """Write the run's record (run.json): a new run's, or a resumed one's with the safe flags as
        they are now (`restore` calls it once the run continues)."""
        tmp = self.dir / f".{self.record_name}.tmp"
        tmp.write_text(json.dumps(self.record, indent=2))
        os.replace(tmp, self.dir / self.record_name)

    def ran(self, **values) -> None:
        """Record flags whose value the code replaced, as they ran (a temperature carried from the
        checkpoint where `--init-alpha` was left unset): run.json's and summary.json's `ran`."""
        self.record.setdefault("ran", {}).update(_jsonable(values))
        self.write_record()

    def note(self, **values) -> None:
        """Record a fact about the run's inputs (an aligned checkpoint whose offline.pt has changed
        since, an unfinished offline checkpoint taken with --allow-partial): run.json's and
        summary.json's `notes`."""
        self.record.setdefault("notes", {}).update(_jsonable(values))
        self.write_record()

    def _check_resume(self, old: Optional[dict], held: list) -> None:
        """--resume continues only the run the directory's record names: the same script, the same
        input checkpoints (by content), the same dataset and the same flags but SAFE_ON_RESUME.
        A directory without a record (made before records existed) may be resumed only where every
        run file in it is this script's own."""
        how = "start a new run with another --run-dir (or --overwrite this one)"
        if old is None:
            foreign = [m for m in held if m.endswith(".pt") and m not in self.ckpts]
            if foreign or (held and not self.resuming):
                what = ", ".join(foreign) or ", ".join(held)
                raise UserError(f"--resume: {self.dir} holds {what}, which {self.script} did not write (the "
                                f"directory has no {self.record_name}); {how}")
            return
        if not self.resuming:  # stopped before its first checkpoint: nothing is continued, it starts over
            return
        old_in = {i.get("sha256") for i in old.get("inputs") or []}
        new_in = {i["sha256"] for i in self.record["inputs"]}
        if old_in != new_in:
            was = ", ".join(i.get("path", "?") for i in old.get("inputs") or []) or "none"
            now = ", ".join(i["path"] for i in self.record["inputs"]) or "none"
            raise UserError(f"--resume: {self.dir} was started from {was}, and this run asks for {now} (other "
                            f"content); resume with the run's own --ckpt, or {how}")
        old_data, new_data = old.get("data"), self.record["data"]
        if old_data and new_data and old_data != new_data:
            raise UserError(f"--resume: {self.dir} was trained on {old_data.get('source')} "
                            f"({old_data.get('file')}), and this run reads {new_data.get('source')} "
                            f"({new_data.get('file')}); resume on the run's own dataset, or {how}")
        old_f, new_f = old.get("flags") or {}, self.record["flags"]
        changed = [f"--{k.replace('_', '-')} {old_f[k]!r} -> {new_f[k]!r}" for k in sorted(set(old_f) & set(new_f))
                   if k not in SAFE_ON_RESUME + BY_CONTENT and old_f[k] != new_f[k]]
        if changed:
            raise UserError(f"--resume: flags differ from the run's ({'; '.join(changed)}); resume with the run's "
                            f"own values (only {', '.join('--' + k.replace('_', '-') for k in SAFE_ON_RESUME[2:])} "
                            f"may change), or {how}")

    @property
    def writer(self):
        """The tensorboard writer, made at the first point logged; after a resume it purges the
        points past the checkpoint (written before the stop, and written again now)."""
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.tb_dir), purge_step=self._purge_step)
            if self._hparams:
                self._writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" +
                                      "\n".join(f"|{k}|{v}|" for k, v in self.args.items()))
        return self._writer

    @classmethod
    def of(cls, args, script: str, env: str, level: str, dataset: Optional[str] = None, **kw) -> "Run":
        """The run a script's `args` ask for: `--run-dir`, or runs/<env>-<level>__<script>__<seed>
        (see `default_run_dir`), with `--resume`, `--overwrite` and `--track` from `args`; `kw` as for `Run`."""
        run_dir = args.run_dir or default_run_dir(env, level, script, args.seed, dataset)
        return cls(run_dir, args, script, resume=args.resume, overwrite=args.overwrite, track=args.track, **kw)

    def _lock(self) -> None:
        """Create the directory and hold an exclusive lock on its `.lock` file for the life of the
        process (the OS releases it however the process ends)."""
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._lock_fh = open(self.dir / ".lock", "a+")
        except (PermissionError, NotADirectoryError, FileExistsError, OSError) as e:
            raise UserError(f"cannot use run dir {self.dir} ({type(e).__name__}: {e.strerror or e}); "
                            "choose another --run-dir") from None
        try:
            fcntl.flock(self._lock_fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock_fh.seek(0)
            pid = self._lock_fh.read().strip() or "unknown"
            raise UserError(f"run dir {self.dir} is in use by process {pid} (another run writes there); wait for it "
                            "to end, or use another --run-dir") from None
        self._lock_fh.seek(0)
        self._lock_fh.truncate()
        self._lock_fh.write(str(os.getpid()))
        self._lock_fh.flush()

    def _wandb(self, cfg: dict) -> None:
        try:
            import wandb
        except ImportError:
            raise UserError("--track needs wandb: pip install wandb") from None
        id_file = self.dir / "wandb_id"  # the same W&B run across --resume
        run_id = id_file.read_text().strip() if id_file.is_file() else uuid.uuid4().hex[:12]
        id_file.write_text(run_id)
        wandb.init(project=cfg.get("wandb_project_name") or "aca", entity=cfg.get("wandb_entity"),
                   group=cfg.get("wandb_group"), name=self.dir.name, id=run_id, config=cfg,
                   sync_tensorboard=True, dir=str(self.dir), resume="allow")

    def _on_signal(self, signum, frame) -> None:
        """The first signal stops the loop at the end of its step, with a checkpoint. A second SIGINT
        (Ctrl-C again) stops at once; a repeated SIGTERM or SIGUSR2 changes nothing (SLURM signals
        every process of a job and the sweep passes the signal on too: both wait for the checkpoint)."""
        if self.stop_signal is not None:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.stop_signal = signum

    def steps(self, start: int, total: int, save: Callable[[int], None], desc: Optional[str] = None):
        """The steps start .. total - 1 of a training loop, yielded one at a time. After the loop's
        body has run for a step: on SIGINT / SIGTERM / SIGUSR2 a checkpoint `save(done)` and exit
        (`interrupted`), and the progress bar (which shows the last evaluation's score). The
        periodic checkpoints are the loop's own lines."""
        self.t_loop = time.time()
        self.bar = progress(total, start, desc=desc or self.script)
        try:
            for step in range(start, total):
                yield step
                if self.stop_signal:
                    self.interrupted(step + 1, save)
                self.bar.update(1)
        finally:
            self.bar.close()
            self.bar = None

    def interrupted(self, step: int, save: Callable[[int], None]) -> None:
        """Called by a training loop when `stop_signal` is set (SIGINT; SIGTERM, or SIGUSR2 as SLURM
        sends before a kill or a requeue): write a checkpoint at this step, say so in one line, exit
        128 + signal."""
        save(step)
        name = signal.Signals(self.stop_signal).name
        print(f"{name}: stopped at step {step}; checkpoint written to {self.dir}; continue with --resume", flush=True)
        self.close()
        sys.exit(128 + self.stop_signal)

    def _read_evals(self) -> list:
        f = self.dir / "evals.csv"
        if not f.is_file():
            return []
        try:
            with f.open() as fh:
                return [dict(phase=r["phase"], step=int(r["step"]), return_mean=float(r["return_mean"]),
                             return_std=float(r["return_std"]), normalized_score=float(r["normalized_score"]))
                        for r in csv.DictReader(fh)]
        except (KeyError, TypeError, ValueError, csv.Error):
            raise UserError(f"--resume: {f} is not this project's evals.csv (a column or value is missing or "
                            "malformed); restore it, or start afresh with --overwrite") from None

    def _read_diagnostics(self) -> list:
        f = self.dir / "diagnostics.csv"
        if not f.is_file():
            return []
        try:
            with f.open() as fh:
                return [dict(r, step=int(r["step"])) for r in csv.DictReader(fh)]
        except (KeyError, TypeError, ValueError, csv.Error):
            raise UserError(f"--resume: {f} is malformed; restore it, or start afresh with --overwrite") from None

    def truncate_evals(self, phase: str, upto_step: int) -> None:
        """On resume: drop evaluations and diagnostics past the checkpoint (they will be redone)."""
        self.evals = [e for e in self.evals if not (e["phase"] == phase and e["step"] > upto_step)]
        self._write_evals()
        self.diags = [e for e in self.diags if not (e["phase"] == phase and e["step"] > upto_step)]
        self._write_diagnostics()

    def log_diagnostics(self, phase: str, step: int, values: dict) -> None:
        """Append a row of diagnostics (name -> float) to diagnostics.csv (beside evals.csv) and log
        each as tensorboard `diagnostics/<name>`."""
        row = dict(phase=phase, step=int(step), **{k: float(v) for k, v in values.items()})
        self.diags.append(row)
        self._write_diagnostics()
        for k, v in values.items():
            self.log(f"diagnostics/{k}", float(v), step)

    def _write_diagnostics(self) -> None:
        if not self.diags:
            return
        fields = list(dict.fromkeys(k for r in self.diags for k in r))
        write_csv(self.dir / "diagnostics.csv", fields, self.diags)

    def _write_evals(self) -> None:
        write_csv(self.dir / "evals.csv", EVAL_FIELDS, self.evals)

    def save(self, path, phase: str, algo: str, meta: dict, modules: dict, opts: dict, **extra) -> None:
        """A resumable checkpoint: every module's state_dict (a tensor: its value), the optimisers'
        states by role, the RNG states, the evaluations so far, and `extra` (step counters etc.)."""
        _, keys, pos, has_gauss, cached = np.random.get_state()  # numpy's global stream (uniform random steps)
        rng = dict(torch=torch.get_rng_state(), numpy=dict(keys=torch.from_numpy(keys.astype(np.int64)), pos=int(pos),
                                                              has_gauss=int(has_gauss), cached=float(cached)))
        if torch.cuda.is_initialized():  # only a run that uses CUDA has a CUDA RNG state to keep
            rng["cuda"] = torch.cuda.get_rng_state_all()
        if self.episodes is not None and phase == "online" and "episodes" not in extra:
            extra["episodes"] = self.episodes.state()  # the episode it stopped in, continued on resume
        states = {k: m.detach().cpu() if torch.is_tensor(m) else m.state_dict() for k, m in modules.items()}
        save_checkpoint(path, phase, algo, meta, **states, optimizers={k: o.state_dict() for k, o in opts.items()},
                        rng=rng, evals=self.evals, **extra)

    def restore(self, path, phase: str, algo: str, modules: dict, opts: dict, dims=None,
                carry: bool = False) -> Optional[dict]:
        """With --resume and a checkpoint to resume from: load `path`, put every module, tensor,
        optimiser and RNG state back, drop the evaluations and diagnostics past its step, and say
        so in one line. Returns the checkpoint (its counters), or None when there is none to resume.
        `dims` = (obs_dim, act_dim, what) checks the checkpoint against the env or dataset.
        `carry`: a new run continues another run's checkpoint `path` (its evaluations too)."""
        if not (self.resuming or carry):
            return None
        st = load_checkpoint(path, phases=(phase,), algos=(algo,))
        if carry:
            self.evals = list(st.get("evals") or [])
        if dims is not None:
            check_ckpt_dims(st, path, *dims)
        if self.total_steps is not None and st["step"] > self.total_steps:
            raise UserError(f"--resume: {path} is at step {st['step']}, past --total-steps {self.total_steps}; "
                            f"pass --total-steps {st['step']} or more")
        if not carry and (self.dir / "summary.json").is_file() and st["step"] == self.total_steps:
            raise AlreadyDone(f"{self.dir} holds a finished run of {st['step']} steps (summary.json); nothing to "
                              "resume, nothing changed (a larger --total-steps continues it)")
        if not carry:
            self.write_record()
        for k, m in modules.items():
            if torch.is_tensor(m):
                m.data.copy_(st[k])
            else:
                m.load_state_dict(st[k])
        for k, o in opts.items():
            o.load_state_dict(st["optimizers"][k])
        torch.set_rng_state(st["rng"]["torch"])
        if "numpy" in st["rng"]:
            n = st["rng"]["numpy"]
            np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
        self.restored = st  # what Episodes continues from
        if "cuda" in st["rng"] and torch.cuda.is_available():  # as many GPUs as both machines have
            for i, state in enumerate(st["rng"]["cuda"][:torch.cuda.device_count()]):
                torch.cuda.set_rng_state(state, i)
        self.truncate_evals(phase, st["step"])
        if self._writer is None:  # tensorboard points past the checkpoint are written again: purge them
            self._purge_step = st["step"] + 1
        self._sps0 = (st["step"], time.time())
        print(f"{'continued' if carry else 'resumed'} {path} at step {st['step']}", flush=True)
        return st

    def log(self, name: str, value: float, step: int) -> None:
        self.writer.add_scalar(name, value, step)

    def log_many(self, values: dict, step: int) -> None:
        """Log each name -> value (CleanRL's `losses/...`, `charts/...`) at `step`."""
        for name, v in values.items():
            self.log(name, v, step)

    def evaluate(self, actor, env_id: str, phase: str, step: int, refs, own_refs=None, last_step=None,
                 device="cpu", tb_step: Optional[int] = None) -> dict:
        """One evaluation: --eval-episodes deterministic episodes of `actor` (the same seeds at every
        evaluation of the run, from --seed), normalised by `refs` = (ref_min, ref_max), written by
        `log_eval` (at `tb_step` in tensorboard where a run's phases share one axis, else `step`);
        with --capture-video one episode filmed at step 0 and at `last_step`."""
        rets, _ = evaluate(actor, env_id, self.args["eval_episodes"], seed=self.args["seed"] * 1000 + 7, device=device)
        self.capture(actor, env_id, phase, step, last_step, device)
        return self.log_eval(phase, step, rets, normalized_score(rets.mean(), *refs), own_refs, tb_step)

    def log_eval(self, phase: str, step: int, returns: np.ndarray, score: float, own_refs=None,
                 tb_step: Optional[int] = None) -> dict:
        """Append an evaluation to evals.csv and tensorboard; `own_refs` = (min, max) of the
        dataset's own reference returns, logged as eval/own_normalized_score."""
        at = step if tb_step is None else tb_step
        row = dict(phase=phase, step=int(step), return_mean=float(np.mean(returns)),
                   return_std=float(np.std(returns)), normalized_score=float(score))
        if own_refs is not None and None not in own_refs:
            self.log("eval/own_normalized_score", normalized_score(row["return_mean"], *own_refs), at)
        self.evals.append(row)
        self._write_evals()
        self.log("eval/return_mean", row["return_mean"], at)
        self.log("eval/normalized_score", row["normalized_score"], at)
        if self.bar is not None:
            self.bar.set_postfix(score=f"{row['normalized_score']:.1f}")
        return row

    def capture(self, actor, env_id: str, phase: str, step: int, last_step: int, device="cpu") -> None:
        """--capture-video: one evaluation episode to videos/<phase>-<step>.mp4 at the first and the
        last evaluation of a phase."""
        if self.args.get("capture_video") and step in (0, last_step):
            path = record_video(actor, env_id, self.dir / "videos" / f"{phase}-{step:07d}.mp4", device=device)
            print(f"video: {path}", flush=True)

    def sps(self, step: int) -> float:
        """CleanRL's charts/SPS: steps (environment steps, or offline updates) per second of wall
        time since this process started or resumed, evaluations included."""
        return (step - self._sps0[0]) / max(time.time() - self._sps0[1], 1e-9)

    def write_summary(self, **summary) -> None:
        summary.setdefault("args", self.args)  # every flag of the run, as parsed
        summary.setdefault("provenance", self.record.get("provenance"))  # the commit, versions and device
        if self.record.get("resumed"):
            summary.setdefault("resumed", self.record["resumed"])
        for key in ("ran", "notes"):  # flags whose value the code replaced, as they ran; facts about the inputs
            if self.record.get(key):
                summary.setdefault(key, self.record[key])
        if self.record.get("data"):  # the dataset (for built-in data: the behaviour snapshots it came from)
            summary.setdefault("data", self.record["data"])
        tmp = self.dir / ".summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2, default=float))
        os.replace(tmp, self.dir / "summary.json")

    def finish(self, next_step: Optional[str] = None, **summary) -> dict:
        """The end of a run: summary.json with the fields given, the last evaluation's return and
        normalised score, the change from `offline_normalized_score` where one is given (`delta`),
        the wall time of the training loop and every flag; then the directory is released, and one
        line says the result (and `next_step`, the command to run next). Returns the last evaluation."""
        final = self.evals[-1]
        summary.update(final_return=final["return_mean"], final_normalized_score=final["normalized_score"])
        off = summary.get("offline_normalized_score")
        if "offline_normalized_score" in summary:
            summary["delta"] = None if off is None else final["normalized_score"] - off
        summary.setdefault("wall_s", time.time() - self.t_loop)
        self.write_summary(**summary)
        self.close()
        print(f"{summary.get('method', self.script)}: return {final['return_mean']:.1f}, normalised score "
              f"{final['normalized_score']:.1f}" + ("" if off is None else f" (offline {off:.1f})") + f"; {self.dir}"
              + (f"\nnext: {next_step}" if next_step else ""), flush=True)
        return final

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        fcntl.flock(self._lock_fh, fcntl.LOCK_UN)  # the OS would at exit; a caller may open the dir again
        self._lock_fh.close()


class FiniteGuard:
    """Stops a run on a non-finite loss or parameter, naming it and the step. The losses (every
    entry of an update's dict whose name ends in `_loss`) are accumulated on the device each update
    (no host sync); they are read every `every` updates, together with the parameters of
    `modules`. The last good checkpoint is left as it is."""

    def __init__(self, every: int, ckpt_path, modules=()):
        self.every, self.ckpt_path, self.modules = max(1, int(every)), Path(ckpt_path), list(modules)
        self.ok, self.names, self.last_checked = None, None, 0

    def update(self, step: int, out: dict, flags: Optional[dict] = None) -> None:
        """Accumulate whether every `*_loss` of an update's dict is finite, and each of `flags`
        (name -> a device bool that is True while that value is finite), without a host read."""
        losses = {k: v for k, v in out.items() if k.endswith("_loss")}
        ok = torch.stack([torch.isfinite(v.detach()).all() for v in losses.values()] +
                         [f.reshape(()) for f in (flags or {}).values()])
        losses.update(flags or {})
        if self.ok is None:
            self.ok, self.names = ok, list(losses)
        else:
            self.ok = self.ok & ok
        if step % self.every == 0:
            self.check(step)

    def check(self, step: int) -> None:
        if self.ok is None:
            return
        bad = [n for n, good in zip(self.names, self.ok.tolist()) if not good]
        for m in self.modules:
            for name, p in m.named_parameters():
                if not torch.isfinite(p.detach()).all():
                    bad.append(f"parameter {type(m).__name__}.{name}")
                    break
        if bad:
            self.stop(", ".join(bad), f"step {step}" if step - self.last_checked <= 1
                      else f"steps {self.last_checked + 1}-{step}")
        self.last_checked = step

    def stop(self, what: str, when: str, hint: str = "lower the learning rates, or check the data's reward scale"):
        """Raise the guard's error for a non-finite `what` found at `when` (e.g. "step 12")."""
        kept = self.ckpt_path if self.ckpt_path.exists() else "none written yet"
        raise NonFiniteError(f"non-finite {what} at {when}; stopped, the last good checkpoint is {kept} ({hint})")


def progress(total: int, initial: int = 0, desc: str = ""):
    """A tqdm bar on a terminal; in a log (no terminal, or ACA_NO_PROGRESS=1 as sweep.py sets)
    one line a minute with the step, the rate, the last score and the time left."""
    if os.environ.get("ACA_NO_PROGRESS") == "1" or not sys.stderr.isatty():
        return LineProgress(total, initial, desc)
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, mininterval=1.0)


class LineProgress:
    """tqdm's update / set_postfix / close, printed as one line every `every_s` seconds."""

    def __init__(self, total: int, initial: int = 0, desc: str = "", every_s: float = 60.0):
        self.total, self.n, self.desc, self.every_s = total, initial, desc, every_s
        self.t0 = self.last = time.time()
        self.n0, self.post = initial, {}

    def set_postfix(self, **kw) -> None:
        self.post = kw

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.time()
        if now - self.last >= self.every_s:
            self.last = now
            rate = (self.n - self.n0) / max(now - self.t0, 1e-9)
            left = (self.total - self.n) / rate if rate > 0 else float("inf")
            eta = f"{int(left // 3600)}h{int(left % 3600 // 60):02d}m" if left != float("inf") else "?"
            extra = "".join(f", {k} {v}" for k, v in self.post.items())
            print(f"{self.desc}: step {self.n}/{self.total} ({100 * self.n / max(self.total, 1):.1f}%), "
                  f"{rate:.1f} steps/s{extra}, ETA {eta}", flush=True)

    def close(self) -> None:
        pass


class Episodes:
    """The online environment, one transition at a time: `obs` is the current observation, a
    finished episode resets the env and logs charts/episodic_return and charts/episodic_length.

    Its state goes into the run's checkpoints (`Run.save`), and a resumed run continues the episode
    it stopped in (`Run.restore`): the simulator's integration state (MuJoCo's mjSTATE_INTEGRATION:
    time, qpos, qvel, actuators, warm start), the env's random generator, the time limit's elapsed
    steps and the episode's return and length, so that a resumed run takes the same steps as an
    uninterrupted one. A checkpoint without it (written before) starts a new episode."""

    def __init__(self, env, run: "Run", seed: int, log_offset: int = 0):
        self.env, self.run, self.log_offset = env, run, log_offset
        self.obs, _ = env.reset(seed=seed)
        self.ret, self.len = 0.0, 0
        self._stage = None
        run.episodes = self  # Run.save keeps this episode's state
        restored = getattr(run, "restored", None) or {}
        if restored.get("phase") == "online" and restored.get("episodes"):
            self.load(restored["episodes"])

    def _time_limit(self):
        e = self.env
        while e is not None and not hasattr(e, "_elapsed_steps"):
            e = getattr(e, "env", None)
        return e

    def state(self) -> dict:
        """What continues this episode exactly: see the class's docstring."""
        import mujoco

        u = self.env.unwrapped
        sim = np.empty(mujoco.mj_stateSize(u.model, mujoco.mjtState.mjSTATE_INTEGRATION), dtype=np.float64)
        mujoco.mj_getState(u.model, u.data, sim, mujoco.mjtState.mjSTATE_INTEGRATION)
        tl = self._time_limit()
        return dict(obs=torch.from_numpy(np.array(self.obs, dtype=np.float64)), ret=float(self.ret), len=int(self.len),
                    elapsed=int(tl._elapsed_steps) if tl is not None else None,
                    np_random=u.np_random.bit_generator.state, sim=torch.from_numpy(sim))

    def load(self, st: dict) -> None:
        import mujoco

        u = self.env.unwrapped
        u.np_random.bit_generator.state = st["np_random"]
        mujoco.mj_setState(u.model, u.data, st["sim"].numpy(), mujoco.mjtState.mjSTATE_INTEGRATION)
        tl = self._time_limit()
        if tl is not None and st.get("elapsed") is not None:
            tl._elapsed_steps = st["elapsed"]
        self.obs, self.ret, self.len = st["obs"].numpy().astype(np.float64), st["ret"], st["len"]

    def obs_tensor(self, device) -> torch.Tensor:
        """`obs` as a (1, obs_dim) float32 tensor on `device` (the policy's input), through staging
        rows (on a GPU: pinned, copied asynchronously, no host sync)."""
        if self._stage is None:
            self._stage = Staging(len(self.obs), device)
        return self._stage.send(self.obs)[None]

    def step(self, action, step: int):
        """Take `action` at env step `step`; returns (next_obs, reward, terminated, truncated). A
        finished episode (either flag) is logged and the env reset, so `obs` is the next one to act on."""
        next_obs, reward, term, trunc, _ = self.env.step(action)
        self.ret, self.len, self.obs = self.ret + reward, self.len + 1, next_obs
        if term or trunc:
            self.run.log_many({"charts/episodic_return": self.ret, "charts/episodic_length": self.len},
                              self.log_offset + step)
            self.obs, _ = self.env.reset()
            self.ret, self.len = 0.0, 0
        return next_obs, reward, term, trunc


def due(done: int, every: int, total: int) -> bool:
    """Whether a periodic event (an evaluation) falls after step `done`: every `every` steps
    (0 = never) and after the last step, `total`."""
    return bool(every and done % every == 0) or done == total


class Timer:
    """Seconds spent in the timed blocks (the updates; start-up and evaluation excluded). On the
    CPU the wall time of each block. On CUDA, where the host only enqueues work, the GPU time
    between events recorded at each block's start and end, read in batches (one synchronisation
    per 1000 blocks, and at `rate()`)."""

    def __init__(self, device="cpu"):
        self.cuda = torch.device(device).type == "cuda"
        self.seconds, self.count, self._t, self._events = 0.0, 0, None, []

    def __enter__(self):
        if self.cuda:
            self._t = torch.cuda.Event(enable_timing=True)
            self._t.record()
        else:
            self._t = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.cuda:
            end = torch.cuda.Event(enable_timing=True)
            end.record()
            self._events.append((self._t, end))
            if len(self._events) >= 1000:
                self._drain()
        else:
            self.seconds += time.perf_counter() - self._t
        self.count += 1

    def _drain(self) -> None:
        if self._events:
            self._events[-1][1].synchronize()
            self.seconds += sum(a.elapsed_time(b) for a, b in self._events) / 1000.0  # ms -> s
            self._events = []

    def rate(self) -> float:
        """Timed blocks (updates) per second."""
        self._drain()
        return self.count / self.seconds if self.seconds > 0 else float("nan")
