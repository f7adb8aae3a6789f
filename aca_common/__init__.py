"""Shared plumbing for every script of this project. No network and no loss lives here: those
are written out in each script (CleanRL style), and the interface between phases is the
checkpoint format.

  cli          one-line errors (exit status 2 / 3), the command line, torch's set-up
  envs         env ids, D4RL's reference returns, normalised scores, batched evaluation
  checkpoints  the versioned `.pt` format, validated on load; optimiser states by role
  datasets     D4RL / Minari / built-in data as one validated `Dataset`
  agents       behaviour agents' snapshot dirs, manifests and the level-selection rule
  replay       the replay buffer
  runs         run directories, the training loop's steps, the non-finite guard, progress, the timer
  optim        the update's networks as one module, optimisers by role with one `step`, `--compile`
  plots        align.py's Q-vs-action figure

Scripts use it as `import aca_common as C` and call `C.<name>`.
"""

import os

# Passive OpenMP waiting: with spin-waiting, two torch threads beside another busy process
# run orders of magnitude slower. Must be set before torch starts its thread pool.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .cli import *  # noqa: E402,F401,F403
from .envs import *  # noqa: E402,F401,F403
from .checkpoints import *  # noqa: E402,F401,F403
from .agents import *  # noqa: E402,F401,F403
from .datasets import *  # noqa: E402,F401,F403
from .replay import *  # noqa: E402,F401,F403
from .runs import *  # noqa: E402,F401,F403
from .optim import *  # noqa: E402,F401,F403
from .plots import *  # noqa: E402,F401,F403
