"""Who may write an evaluation's output folder, and whether the results there still belong to this run.

A run holds a lock on what it writes (`OutputLock`: `<out>/.<stem>.lock`, an `flock`ed file naming pid, host and
start time), so a second run into the same output is refused instead of appending every row a second time; a
lock left by a run that died is taken over with a warning. `drop_stale_results` removes results made with other
weights or another dataset before a run resumes into the folder.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import sys
import threading
import time
from pathlib import Path

from navsim_io.fileio import atomic_write_bytes
from navsim_io.pdm.rows import EvaluationError


def output_stem(shard: tuple[int, int] | None) -> str:
    return "pdm_score" if shard is None else f"shard_{shard[0]}_of_{shard[1]}"



class OutputLockedError(EvaluationError):
    """Another run is writing the same output; the message names the lock file and the pid holding it."""


LOCK_SUFFIX = ".lock"
_HELD_LOCKS: dict[str, list] = {}  # lock path -> [fd, depth, thread id] of the locks this process holds
_HELD_GUARD = threading.Lock()


def lock_path(out_dir: str | Path, stem: str) -> Path:
    """`<out_dir>/.<stem>.lock` (hidden: the stale-result cleanup's `pdm_score*` / `shard_*` globs never see it)."""
    return Path(out_dir) / f".{stem}{LOCK_SUFFIX}"


def _read_holder(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 65536).decode(errors="replace")
        return json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {}


def _pid_alive(pid) -> bool | None:
    """Whether `pid` runs on this host (None when it cannot be told)."""
    if not isinstance(pid, int) or pid <= 0:
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    except OSError:
        return None
    return True


def _holder_text(holder: dict) -> str:
    if not holder:
        return "a process that has not written its pid yet"
    text = f"pid {holder.get('pid')} on host {holder.get('host')} (started {holder.get('started')})"
    if holder.get("host") == socket.gethostname() and _pid_alive(holder.get("pid")) is False:
        text += "; that pid is not running, so one of its worker processes still holds the lock"
    return text


class OutputLock:
    """Exclusive right to write the outputs `<stem>.*` of `out_dir`, for one process at a time.

    `fcntl.flock` on `.<stem>.lock`, which holds the owner's pid, host and start time for the message a second
    run gets; the kernel drops the lock when its process dies, and a file left by a dead run is taken over with a
    warning naming it. Re-entrant in the thread that holds it (the CLI locks around its stale-result cleanup and
    the evaluation, which locks again); another thread or process gets `OutputLockedError`.
    """

    def __init__(self, out_dir: str | Path, stem: str) -> None:
        self.path = lock_path(out_dir, stem)

    def __enter__(self) -> "OutputLock":
        self.acquire()
        return self

    def __exit__(self, *exc_info) -> None:
        self.release()

    def _key(self) -> str:
        return str(self.path.resolve())

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        key = self._key()
        with _HELD_GUARD:
            held = _HELD_LOCKS.get(key)
            if held is not None:
                if held[2] != threading.get_ident():
                    raise OutputLockedError(f"{self.path.parent} is being written by another thread of this "
                                            f"process (lock file {self.path}, pid {os.getpid()})")
                held[1] += 1
                return
            fd = self._lock_file()
            _HELD_LOCKS[key] = [fd, 1, threading.get_ident()]

    def _lock_file(self) -> int:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _read_holder(fd)
                os.close(fd)
                raise OutputLockedError(
                    f"{self.path.parent} is being written by another evaluation: lock file {self.path} is held by "
                    f"{_holder_text(holder)}. Wait for it to finish or use another out= directory; two runs "
                    f"into one output would mix their rows") from None
            try:  # a holder that just finished unlinked the file we opened: lock the new one instead
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = _read_holder(fd)
        if previous:
            print(f"warning: taking over the stale lock {self.path} of pid {previous.get('pid')} on host "
                  f"{previous.get('host')} (started {previous.get('started')}), which is no longer running; "
                  f"its outputs are resumed or redone as usual", file=sys.stderr, flush=True)
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                  "argv": sys.argv}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(holder).encode())
        os.fsync(fd)
        return fd

    def release(self) -> None:
        key = self._key()
        with _HELD_GUARD:
            held = _HELD_LOCKS.get(key)
            if held is None:
                return
            held[1] -= 1
            if held[1] > 0:
                return
            del _HELD_LOCKS[key]
            try:
                self.path.unlink(missing_ok=True)  # while still locked: a waiting opener re-checks the inode
            finally:
                os.close(held[0])


def locks_held_by_others(out_dir: str | Path) -> list[tuple[Path, str]]:
    """(lock file, holder) of every output lock in `out_dir` held by another process (or thread) right now."""
    out_dir = Path(out_dir)
    busy = []
    for path in sorted(out_dir.glob(f".*{LOCK_SUFFIX}")) if out_dir.is_dir() else []:
        with _HELD_GUARD:
            held = _HELD_LOCKS.get(str(path.resolve()))
        if held is not None:
            if held[2] != threading.get_ident():
                busy.append((path, f"another thread of this process (pid {os.getpid()})"))
            continue
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        except FileNotFoundError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            busy.append((path, _holder_text(_read_holder(fd))))
        finally:
            os.close(fd)
    return busy


RESULTS_KEY_FILE = "results_key.json"


def file_key(path: str | Path) -> dict:
    """What identifies a weights file's content cheaply: resolved path, size and modification time (a rewritten
    last.pt changes it)."""
    stat = Path(path).stat()
    return {"path": str(Path(path).resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def drop_stale_results(out_dir: Path, key: dict) -> None:
    """Remove the scores in `out_dir` if they were made under another `key` (dataset, weights), then record `key`.

    The evaluator resumes from the rows already in `out_dir`; its stamp names the agent, the metric and the token
    names, not the weights or the dataset behind them, so rows of other weights (training went on, another
    checkpoint) or of another dataset (same token names) would otherwise be reused as they are.
    """
    out_dir = Path(out_dir)
    marker = out_dir / RESULTS_KEY_FILE
    if marker.is_file() and json.loads(marker.read_text()) != key:
        busy = locks_held_by_others(out_dir)
        if busy:
            raise OutputLockedError(
                f"{out_dir} holds results of other weights or another dataset, but another run is writing there "
                f"(lock file {busy[0][0]} is held by {busy[0][1]}): its files are not removed. Wait for it to "
                f"finish or use another out= directory")
        stale = [*out_dir.glob("pdm_score*"), *out_dir.glob("shard_*_of_*")]
        for path in stale:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        print(f"{out_dir}: removed {len(stale)} result files of other weights or another dataset", flush=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(marker, (json.dumps(key, sort_keys=True) + "\n").encode())
