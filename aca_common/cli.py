"""One-line errors (exit status 2 for bad input, 3 for a diverged run), the command line, and
torch's set-up (seeds, threads, device)."""

from __future__ import annotations

import sys
from typing import Callable, Optional

import numpy as np
import torch

class UserError(Exception):
    """Bad input from the user: printed as one line, exit status 2, no traceback."""


class NonFiniteError(Exception):
    """Training diverged (a non-finite loss or parameter): one line, exit status 3."""


def cli(args_cls, description: Optional[str] = None):
    """Parse `args_cls` (a dataclass) with tyro."""
    import tyro

    return tyro.cli(args_cls, description=description)


def run_main(main: Callable[[], None]) -> None:
    """Call `main()`; a `UserError` becomes `error: ...` on stderr and exit status 2."""
    try:
        main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)


def setup_torch(seed: int, threads: int, device: str) -> torch.device:
    """Seed every RNG, set torch's thread count explicitly, and check the device."""
    if threads < 1:
        raise UserError(f"--threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
    np.random.seed(seed)
    torch.manual_seed(seed)
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {device} asked for, but CUDA is not available here; use --device cpu")
    return dev

