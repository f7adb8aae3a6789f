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
  plots        align.py's Q-vs-action figure
  jobs         the sweep's jobs: checkpointable, signal-forwarding (local and SLURM)

Scripts import the modules they use and call them by module (`from aca_common import runs`, then
`runs.Run`), so that each name says which file to open; nothing is star-imported here.
"""

import os

# Passive OpenMP waiting: with spin-waiting, two torch threads beside another busy process
# run orders of magnitude slower. Must be set before torch starts its thread pool.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
