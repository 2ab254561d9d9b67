"""What produced an output: the git commit of the code and the versions of the packages it ran with.

Every stamp the project writes (evaluation runs, checkpoints, experiment folders) takes these from here.
"""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Sequence

from navsim_io.paths import REPO_ROOT

STAMP_PACKAGES = ("demo-e2e", "numpy", "scipy", "shapely")


def git_commit(repo_dir: str | Path | None = None) -> str:
    """`<sha>` or `<sha>-dirty`; 'unknown' outside a git checkout."""
    repo_dir = Path(repo_dir or REPO_ROOT)
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo_dir, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo_dir,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return f"{sha}-dirty" if dirty else sha
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions(extra: Sequence[str] = ()) -> dict:
    """Python and the installed versions of STAMP_PACKAGES (+ `extra`), read from package metadata."""
    versions = {"python": platform.python_version()}
    for name in (*STAMP_PACKAGES, *extra):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def run_stamp(extra_packages: Sequence[str] = (), metric_version: str | None = None, **extra) -> dict:
    """Provenance of a run: git commit, package versions (+ `extra_packages`), metric version, host, command line,
    UTC time, then `extra`."""
    import sys
    import time

    out = {
        "git_commit": git_commit(),  # "<sha>", "<sha>-dirty" or "unknown"
        "packages": package_versions(extra_packages),
        "metric_version": metric_version,
        "platform": platform.platform(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv and sys.argv[0] else None,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out.update(extra)
    return out
