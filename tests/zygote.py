"""Runs the project's scripts as `python script.py args` would, each in its own process forked from
this interpreter, which has imported torch, MuJoCo and the plumbing once (the suite starts about
150 scripts; importing them costs a few seconds each time).

Protocol, one JSON line each way: the test sends {"argv", "cwd", "env", "out", "err"}; this
process forks a child, answers {"pid": ...} at once and {"rc": ...} when the child has exited.
The child runs the script as __main__ with its own argv, sys.path[0], environment and working
directory, stdout and stderr written to the two files, and exits with the script's status (a
traceback and 1 for an uncaught exception, as the interpreter does), atexit handlers included.
"""

import json
import os
import sys

before = dict(os.environ)
import atexit  # noqa: E402
import runpy  # noqa: E402
import signal  # noqa: E402
import traceback  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import aca_common  # noqa: E402,F401
import gymnasium  # noqa: E402,F401
import gymnasium.envs.mujoco  # noqa: E402,F401
import h5py  # noqa: E402,F401
import torch.utils.tensorboard  # noqa: E402,F401
import tyro  # noqa: E402,F401

ADDED = {k: v for k, v in os.environ.items() if k not in before}  # what the imports set (OMP_WAIT_POLICY)
sys.path.pop(0)


def child(req: dict) -> None:
    os.setsid()
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    for fd, path in ((1, req["out"]), (2, req["err"])):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    for k, v in ADDED.items():
        os.environ.setdefault(k, v)
    script = req["argv"][0]
    sys.argv = list(req["argv"])
    sys.path[0] = os.path.dirname(os.path.abspath(script))
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:
        if e.code is None:
            code = 0
        elif isinstance(e.code, int):
            code = e.code
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    try:
        atexit._run_exitfuncs()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def main() -> None:
    for line in sys.stdin.buffer:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            child(req)
        print(json.dumps({"pid": pid}), flush=True)
        _, status = os.waitpid(pid, 0)
        print(json.dumps({"rc": os.waitstatus_to_exitcode(status)}), flush=True)


if __name__ == "__main__":
    main()
