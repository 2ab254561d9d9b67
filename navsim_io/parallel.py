"""The one rule for how the project's process pools start their workers.

A pool whose workers must run exactly the parent's code and state asks for `inherit=True` and always forks: the
training feature cache hands its loader to the workers that way, and the synthetic generator's output must be
byte-identical whatever the number of workers (a spawned worker would also re-run the caller's main module).
Any other pool (the metric-cache build, the evaluation's scoring) forks while the parent is plain numpy, so that
workers start at once, and spawns once torch is loaded in the parent, so that workers never inherit a GPU context,
a large model or torch's threads.
"""

from __future__ import annotations

import multiprocessing
import sys


def pool_context(inherit: bool = False):
    """The multiprocessing context of a process pool (see the module docstring).

    inherit: the workers need the parent's state (fork; a platform without it raises ValueError, as
    `multiprocessing.get_context("fork")` does).
    """
    if inherit:
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("spawn" if "torch" in sys.modules else "fork")
