"""Run directories (tensorboard, evals.csv, diagnostics.csv, summary.json), the non-finite
guard, the progress bar, the online environment's episodes and the update timer."""

from __future__ import annotations

import csv
import fcntl
import json
import os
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
from .envs import evaluate, normalized_score, record_video

EVAL_FIELDS = ("phase", "step", "return_mean", "return_std", "normalized_score")
RUN_MARKERS = ("summary.json", "evals.csv", "offline.pt", "aligned.pt", "online.pt")


def default_run_dir(env: str, level: str, script: str, seed: int, dataset: Optional[str] = None) -> Path:
    tag = f"{env}-{level}"
    if dataset:  # a path: its file name; an id (minari:mujoco/hopper/medium-v0): the id, flattened
        tag = Path(dataset).stem if ":" not in dataset else dataset.split(":", 1)[1].replace("/", "_")
    return Path("runs") / f"{tag}__{script}__{seed}"


class Run:
    """A run directory, held by one process at a time. It refuses to reuse a directory that
    already holds a run unless `resume` (continue it) or `overwrite` (replace this script's own
    outputs, nothing else) is set."""

    def __init__(self, run_dir, args, script: str, resume: bool = False, overwrite: bool = False,
                 track: bool = False, extra_markers=(), ckpts=(), inputs=(), total_steps: Optional[int] = None):
        """`ckpts`: the checkpoint file names this script writes and resumes from; with `resume` and
        none of them written yet (a run stopped before its first checkpoint) the run starts again
        from step 0 and says so (`resuming` tells the script which happened). `inputs`: checkpoint
        paths the script reads, whose directory it refuses to overwrite. `total_steps`: a resume
        that asks for fewer steps than its checkpoint has done is refused."""
        self.dir = Path(run_dir)
        self.script, self.ckpts, self.total_steps = script, tuple(ckpts), total_steps
        self.stop_signal, self._sps0 = None, (0, time.time())
        self.bar, self.t_loop = None, time.time()
        if resume and overwrite:
            raise UserError("--resume and --overwrite contradict each other (continue the run, or replace it); drop one")
        if resume and not self.dir.is_dir():
            raise UserError(f"--resume: run dir {self.dir} does not exist: no run to resume; drop --resume, or check --run-dir")
        self._lock()
        held = [m for m in RUN_MARKERS + tuple(extra_markers) if (self.dir / m).exists()]
        if held and not resume:
            if not overwrite:
                raise UserError(f"run dir {self.dir} already holds a run ({', '.join(held)}); pass --resume to "
                                "continue it, --overwrite to replace it, or another --run-dir")
            mine = [p for p in inputs if Path(p).resolve().parent == self.dir.resolve()]
            if mine:
                raise UserError(f"--overwrite: {self.dir} holds this run's input {mine[0]}; write this run "
                                "elsewhere with --run-dir")
            own = [f for f in ("evals.csv", "diagnostics.csv", "summary.json", *self.ckpts) if (self.dir / f).exists()]
            print(f"--overwrite: replacing {', '.join(own) or 'nothing'} in {self.dir} (other files are kept)",
                  flush=True)
            for f in own:
                (self.dir / f).unlink()
        self.resuming = bool(resume and any((self.dir / c).is_file() for c in self.ckpts))
        if resume and not self.resuming:
            print(f"--resume: {self.dir} has no checkpoint yet (the run stopped before its first one); "
                  "starting again from step 0", flush=True)
            for f in ("evals.csv", "diagnostics.csv"):
                (self.dir / f).unlink(missing_ok=True)
        resume = self.resuming
        cfg = asdict(args) if is_dataclass(args) else dict(args)
        self.args = cfg
        if track:  # before the SummaryWriter: wandb's sync_tensorboard patches it when it is made
            self._wandb(cfg)
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(self.dir))
        if not resume:
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" +
                                 "\n".join(f"|{k}|{v}|" for k, v in cfg.items()))
        self.evals = self._read_evals() if resume else []
        self.diags = self._read_diagnostics() if resume else []
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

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
        if self.stop_signal is not None:  # a second signal: stop at once
            raise KeyboardInterrupt
        self.stop_signal = signum

    def steps(self, start: int, total: int, save: Callable[[int], None], ckpt_every: int, desc: Optional[str] = None):
        """The steps start .. total - 1 of a training loop, yielded one at a time. After the loop's
        body has run for a step: a resumable checkpoint `save(done)` every `ckpt_every` steps (0 =
        none; never after the last step, which the script saves itself), on SIGINT / SIGTERM a
        checkpoint and exit, and the progress bar (which shows the last evaluation's score)."""
        self.t_loop = time.time()
        self.bar = progress(total, start, desc=desc or self.script)
        try:
            for step in range(start, total):
                yield step
                done = step + 1
                if ckpt_every and done % ckpt_every == 0 and done != total:
                    save(done)
                if self.stop_signal:
                    self.interrupted(done, save)
                self.bar.update(1)
        finally:
            self.bar.close()
            self.bar = None

    def interrupted(self, step: int, save: Callable[[int], None]) -> None:
        """Called by a training loop when `stop_signal` is set (SIGINT, or SIGTERM as SLURM sends
        before a kill): write a checkpoint at this step, say so in one line, exit 128 + signal."""
        save(step)
        name = signal.Signals(self.stop_signal).name
        print(f"{name}: stopped at step {step}; checkpoint written to {self.dir}; continue with --resume", flush=True)
        self.close()
        sys.exit(128 + self.stop_signal)

    def _read_evals(self) -> list:
        f = self.dir / "evals.csv"
        if not f.is_file():
            return []
        with f.open() as fh:
            return [dict(phase=r["phase"], step=int(r["step"]), return_mean=float(r["return_mean"]),
                         return_std=float(r["return_std"]), normalized_score=float(r["normalized_score"]))
                    for r in csv.DictReader(fh)]

    def _read_diagnostics(self) -> list:
        f = self.dir / "diagnostics.csv"
        if not f.is_file():
            return []
        with f.open() as fh:
            return [dict(r, step=int(r["step"])) for r in csv.DictReader(fh)]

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
        tmp = self.dir / ".diagnostics.csv.tmp"
        with tmp.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(self.diags)
        os.replace(tmp, self.dir / "diagnostics.csv")

    def _write_evals(self) -> None:
        tmp = self.dir / ".evals.csv.tmp"
        with tmp.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=EVAL_FIELDS)
            w.writeheader()
            w.writerows(self.evals)
        os.replace(tmp, self.dir / "evals.csv")

    def save(self, path, phase: str, algo: str, meta: dict, modules: dict, opts: dict, **extra) -> None:
        """A resumable checkpoint: every module's state_dict (a tensor: its value), the optimisers'
        states by role, the RNG states, the evaluations so far, and `extra` (step counters etc.)."""
        rng = dict(torch=torch.get_rng_state())
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        states = {k: m.detach().cpu() if torch.is_tensor(m) else m.state_dict() for k, m in modules.items()}
        save_checkpoint(path, phase, algo, meta, **states, optimizers={k: o.state_dict() for k, o in opts.items()},
                        rng=rng, evals=self.evals, **extra)

    def restore(self, path, phase: str, algo: str, modules: dict, opts: dict, dims=None) -> Optional[dict]:
        """With --resume and a checkpoint to resume from: load `path`, put every module, tensor,
        optimiser and RNG state back, drop the evaluations and diagnostics past its step, and say
        so in one line. Returns the checkpoint (its counters), or None when there is none to resume.
        `dims` = (obs_dim, act_dim, what) checks the checkpoint against the env or dataset."""
        if not self.resuming:
            return None
        st = load_checkpoint(path, phases=(phase,), algos=(algo,))
        if dims is not None:
            check_ckpt_dims(st, path, *dims)
        if self.total_steps is not None and st["step"] > self.total_steps:
            raise UserError(f"--resume: {path} is at step {st['step']}, past --total-steps {self.total_steps}; "
                            f"pass --total-steps {st['step']} or more")
        if (self.dir / "summary.json").is_file() and st["step"] == self.total_steps:
            raise AlreadyDone(f"{self.dir} holds a finished run of {st['step']} steps (summary.json); nothing to "
                              "resume, nothing changed (a larger --total-steps continues it)")
        for k, m in modules.items():
            if torch.is_tensor(m):
                m.data.copy_(st[k])
            else:
                m.load_state_dict(st[k])
        for k, o in opts.items():
            o.load_state_dict(st["optimizers"][k])
        torch.set_rng_state(st["rng"]["torch"])
        if "cuda" in st["rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(st["rng"]["cuda"])
        self.truncate_evals(phase, st["step"])
        self._sps0 = (st["step"], time.time())
        print(f"resumed {path} at step {st['step']}", flush=True)
        return st

    def log(self, name: str, value: float, step: int) -> None:
        self.writer.add_scalar(name, value, step)

    def log_many(self, values: dict, step: int) -> None:
        """Log each name -> value (CleanRL's `losses/...`, `charts/...`) at `step`."""
        for name, v in values.items():
            self.log(name, v, step)

    def evaluate(self, actor, env_id: str, phase: str, step: int, refs, own_refs=None, last_step=None,
                 device="cpu") -> dict:
        """One evaluation: --eval-episodes deterministic episodes of `actor` (the same seeds at every
        evaluation of the run, from --seed), normalised by `refs` = (ref_min, ref_max), written by
        `log_eval`; with --capture-video one episode filmed at step 0 and at `last_step`."""
        rets, _ = evaluate(actor, env_id, self.args["eval_episodes"], seed=self.args["seed"] * 1000 + 7, device=device)
        self.capture(actor, env_id, phase, step, last_step, device)
        return self.log_eval(phase, step, rets, normalized_score(rets.mean(), *refs), own_refs)

    def log_eval(self, phase: str, step: int, returns: np.ndarray, score: float, own_refs=None) -> dict:
        """Append an evaluation to evals.csv and tensorboard; `own_refs` = (min, max) of the
        dataset's own reference returns, logged as eval/own_normalized_score."""
        row = dict(phase=phase, step=int(step), return_mean=float(np.mean(returns)),
                   return_std=float(np.std(returns)), normalized_score=float(score))
        if own_refs is not None and None not in own_refs:
            self.log("eval/own_normalized_score", normalized_score(row["return_mean"], *own_refs), step)
        self.evals.append(row)
        self._write_evals()
        self.log("eval/return_mean", row["return_mean"], step)
        self.log("eval/normalized_score", row["normalized_score"], step)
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
        self.writer.close()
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

    def update(self, step: int, out: dict) -> None:
        losses = {k: v for k, v in out.items() if k.endswith("_loss")}
        ok = torch.stack([torch.isfinite(v.detach()).all() for v in losses.values()])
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
    finished episode resets the env and logs charts/episodic_return and charts/episodic_length."""

    def __init__(self, env, run: "Run", seed: int, log_offset: int = 0):
        self.env, self.run, self.log_offset = env, run, log_offset
        self.obs, _ = env.reset(seed=seed)
        self.ret, self.len = 0.0, 0

    def step(self, action, step: int):
        """Take `action` at env step `step`; returns (obs, action, reward, next_obs, terminated) for
        the buffer: a time-limit truncation is not terminal (we bootstrap through it)."""
        obs = self.obs
        next_obs, reward, term, trunc, _ = self.env.step(action)
        self.ret, self.len, self.obs = self.ret + reward, self.len + 1, next_obs
        if term or trunc:
            self.run.log_many({"charts/episodic_return": self.ret, "charts/episodic_length": self.len},
                              self.log_offset + step)
            self.obs, _ = self.env.reset()
            self.ret, self.len = 0.0, 0
        return obs, action, reward, next_obs, term


def due(done: int, every: int, total: int) -> bool:
    """Whether a periodic event (an evaluation) falls after step `done`: every `every` steps
    (0 = never) and after the last step, `total`."""
    return bool(every and done % every == 0) or done == total


class Timer:
    """Accumulates wall seconds of the update loop alone (start-up and evaluation excluded)."""

    def __init__(self):
        self.seconds, self.count, self._t = 0.0, 0, None

    def __enter__(self):
        self._t = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds += time.perf_counter() - self._t
        self.count += 1

    def rate(self) -> float:
        """Timed blocks (updates) per second."""
        return self.count / self.seconds if self.seconds > 0 else float("nan")
