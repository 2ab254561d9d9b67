"""What every command-line tool in tools/ shares: its exit codes and how errors reach the user (`run_command`).

Only command-line plumbing lives here; what a tool does is a library function (navsim_io, e2e) it calls.
"""

from __future__ import annotations

import sys
import traceback
from typing import Callable

from navsim_io.config import ConfigError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


def run_command(body: Callable[[], int], on_interrupt: str = "rerun the same command to resume") -> int:
    """A tool's exit codes, the same for every command: 2 for a usage error (its message alone), 130 when
    interrupted (with what to do next), 1 for any other failure (the traceback for bug reports, then a one-line
    reason). `--help` (SystemExit) passes through."""
    try:
        return body()
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"interrupted: {on_interrupt}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        traceback.print_exc()
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILURE
